"""The scenes of ``bench/ssv.py``: rows SSV was not tuned for, each with its receivers and area light.

- ``blobs``: 80 small closed icospheres (25,600 triangles) over a ground, a large 3 x 3 RectLight;
  receivers on a ground grid.
- ``soup``: a random soup of 3,000 triangles over a ground, a 0.8 x 0.8 RectLight; ground grid.
- ``slivers``: a soup of 3,000 near-collinear triangles (the third corner 1e-6 of the size off the
  line of the other two) over a ground: the degenerate-orientation path, counted in fallbacks.
- ``bunny``: Warp's bundled bunny (``warp.examples``, 12k triangles) on a ground quad, a RectLight
  above; ground grid.
- ``city``: ``usd_scenes/city.usda`` with its DiskLight, receivers at its vertices (what ``bake``
  shadows).
- ``million``: 49 closed icospheres of 20,480 triangles each (1.0M) over a ground, 64k ground
  receivers (M = 64 in the benchmark).

Ground grids: ``side x side`` receivers just above ``y = 0`` over the ground's middle.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np

import warpshadow as ws

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from helpers import icosphere, merge, quad, random_soup  # noqa: E402

NAMES = ("blobs", "soup", "slivers", "bunny", "city", "million")


def ground_grid(side: int, half: float, y: float = 1e-3) -> ws.Receivers:
    """``side x side`` receivers over ``[-half, half]^2`` at height ``y`` (normals up)."""
    t = (np.arange(side) + 0.5) / side * 2 * half - half
    x, z = np.meshgrid(t, t)
    pts = np.stack([x.ravel(), np.full(x.size, y), z.ravel()], 1)
    return ws.Receivers.from_points(pts, np.tile([0.0, 1.0, 0.0], (len(pts), 1)))


def _ground(half):
    return quad([(-half, 0, -half), (-half, 0, half), (half, 0, half), (half, 0, -half)])


def blobs(side):
    rng = np.random.default_rng(7)
    parts = [_ground(4.0)]
    for c in rng.uniform([-2.5, 0.4, -2.5], [2.5, 1.6, 2.5], (80, 3)):
        parts.append(icosphere(2, radius=rng.uniform(0.12, 0.25), center=tuple(c)))
    light = ws.RectLight(center=(0.0, 4.0, 0.0), normal=(0, -1, 0), width=3.0, height=3.0)
    return ws.Scene.from_arrays(*merge(*parts)), ground_grid(side, 3.0), light


def soup(side):
    rng = np.random.default_rng(11)
    p, i = random_soup(rng, 3000, spread=1.5, size=0.15)
    p = p.copy()
    p[:, 1] += 1.8
    light = ws.RectLight(center=(0.1, 4.0, -0.1), normal=(0, -1, 0), width=0.8, height=0.8)
    return ws.Scene.from_arrays(*merge(_ground(4.0), (p, i))), ground_grid(side, 2.5), light


def sliver_soup(rng, n_tri, *, spread=1.5, size=0.15, thin=1e-6):
    """``n_tri`` near-collinear triangles: two corners at random, the third on their segment moved
    ``thin * size`` off it (the slivers of bad meshes and of boolean operations)."""
    a = rng.uniform(-spread, spread, (n_tri, 3))
    b = a + rng.uniform(-size, size, (n_tri, 3))
    off = rng.normal(size=(n_tri, 3))
    c = a + rng.uniform(0.2, 0.8, (n_tri, 1)) * (b - a) + thin * size * off / np.linalg.norm(off, axis=1, keepdims=True)
    pts = np.stack([a, b, c], 1).reshape(-1, 3).astype(np.float32)
    return pts, np.arange(3 * n_tri, dtype=np.int32).reshape(-1, 3)


def slivers(side):
    rng = np.random.default_rng(13)
    p, i = sliver_soup(rng, 3000)
    p[:, 1] += 1.8
    light = ws.RectLight(center=(0.1, 4.0, -0.1), normal=(0, -1, 0), width=0.8, height=0.8)
    return ws.Scene.from_arrays(*merge(_ground(4.0), (p, i))), ground_grid(side, 2.5), light


def bunny(side):
    import warp.examples

    b = ws.load_usd(pathlib.Path(warp.examples.get_asset_directory()) / "bunny.usd")
    pts = b.points.astype(np.float64)
    pts[:, 1] += 0.05 - pts[:, 1].min()
    light = ws.RectLight(center=(0.3, 3.5, 0.2), normal=(0, -1, 0), width=1.2, height=1.2)
    scene = ws.Scene.from_arrays(*merge(_ground(3.0), (pts.astype(np.float32), b.indices)))
    return scene, ground_grid(side, 1.8), light


def city(side=None):
    scene = ws.load_usd(ROOT / "usd_scenes" / "city.usda")
    return scene, ws.receivers_from_vertices(scene), scene.lights["/World/SkyDisk"]


def million(side):
    parts = [_ground(8.0)]
    sp, si = icosphere(5, radius=0.4)
    for gx in range(7):
        for gz in range(7):
            parts.append((sp + np.array([-4.5 + 1.5 * gx, 1.2, -4.5 + 1.5 * gz], np.float32), si))
    light = ws.RectLight(center=(0.0, 6.0, 0.0), normal=(0, -1, 0), width=2.0, height=2.0)
    return ws.Scene.from_arrays(*merge(*parts)), ground_grid(side, 6.0), light


BUILDERS = {"blobs": blobs, "soup": soup, "slivers": slivers, "bunny": bunny, "city": city, "million": million}


def build(name: str, side: int):
    """``(scene, receivers, light)`` of row ``name`` with ``side x side`` ground receivers."""
    return BUILDERS[name](side)
