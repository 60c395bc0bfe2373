"""Shadow design: recover an occluder's position, or a light's, from a target soft shadow.

A rect light over a floor of receivers; the target is the floor's irradiance with the occluder
(an icosphere) and the light where they truly are. From a wrong guess, gradient descent (Adam) on
the mean squared irradiance error moves the occluder (``--target occluder``: its 3D translation)
or the light (``--target light``: its centre in its plane, two occluders fixed). Each step
recomputes the shadows exactly (ray casting, the same light samples), and the gradient comes from
``DirectLighting(..., geometry_grad=True)`` on a ``wp.Tape``: the silhouette boundary term for the
occluder, and for the light the samples' smooth term plus the shadows' motion.

Run:  python examples/shadow_design.py [--target occluder|light] [--iters 60 --samples 128]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import warp as wp

import warpshadow as ws
from warpshadow.shading import DirectLighting

LIGHT_HEIGHT = 2.5


def _icosphere(radius: float, center) -> tuple[np.ndarray, np.ndarray]:
    """Closed icosahedron subdivided once (42 vertices), outward wound."""
    t = (1.0 + 5**0.5) / 2.0
    v = np.array([(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
                  (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)], float)
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts, faces, mid = list(v / np.linalg.norm(v, axis=1, keepdims=True)), [], {}

    def midpoint(a, b):
        key = (min(a, b), max(a, b))
        if key not in mid:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            mid[key] = len(verts) - 1
        return mid[key]

    for a, b, c in f:
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
    return np.asarray(verts) * radius + np.asarray(center, float), np.asarray(faces, np.int32)


class Design:
    """The fixed parts: the floor's receivers, the occluders' shapes and the light's shape."""

    def __init__(self, target: str, grid: int, samples: int, seed: int = 0):
        self.target, self.samples, self.seed = target, samples, seed
        xs = np.linspace(-1.5, 1.5, grid)
        floor = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
        self.rec = ws.Receivers.from_points(np.column_stack([floor, np.zeros(len(floor))]),
                                            np.tile([0.0, 0.0, 1.0], (len(floor), 1)))
        self.shapes = [_icosphere(0.3, (0.0, 0.0, 0.0))]
        if target == "light":  # a second occluder at another height pins the light down
            self.shapes.append(_icosphere(0.2, (0.0, 0.0, 0.0)))
        self.offsets = [np.array([0.0, 0.0, 1.0]), np.array([-0.7, 0.5, 0.6])]

    def scene(self, occluder: np.ndarray) -> ws.Scene:
        """The occluders, the first one moved to ``occluder`` (its centre)."""
        pts, idx, base = [], [], 0
        for k, (p, f) in enumerate(self.shapes):
            pts.append(p + (occluder if k == 0 else self.offsets[k]))
            idx.append(f + base)
            base += len(p)
        return ws.Scene.from_arrays(np.concatenate(pts), np.concatenate(idx))

    def light(self, centre_xy: np.ndarray) -> ws.RectLight:
        return ws.RectLight(center=(centre_xy[0], centre_xy[1], LIGHT_HEIGHT), normal=(0, 0, -1), u_axis=(1, 0, 0),
                            width=1.2, height=0.8)

    def shade(self, occluder, centre_xy, target_e=None):
        """Irradiance at the floor, and with ``target_e`` the loss and its gradients in the
        occluder's translation (3,) and the light's centre (2,)."""
        scene, light = self.scene(occluder), self.light(centre_xy)
        res = ws.shadows(scene, self.rec, light, method="raycast", samples=self.samples, seed=self.seed)
        shade = DirectLighting(self.rec, light, res, seed=self.seed, requires_grad=True, scene=scene,
                               geometry_grad=target_e is not None)
        tape = wp.Tape()
        with tape:
            shade.evaluate()
        e = shade.irradiance.numpy()[:, 0].astype(np.float64)
        if target_e is None:
            return e
        resid = e - target_e
        adj = np.zeros((len(e), 3), np.float32)
        adj[:, 0] = 2.0 * resid / len(e)
        tape.backward(grads={shade.irradiance: wp.array(adj, dtype=wp.vec3)})
        n0 = len(self.shapes[0][0])
        g_occ = shade.points.grad.numpy()[:n0].astype(np.float64).sum(axis=0)  # a translation moves all
        g_light = shade.position.grad.numpy()[0, :2].astype(np.float64)
        return e, float(np.mean(resid**2)), g_occ, g_light


def run(target: str = "occluder", iters: int = 60, samples: int = 128, grid: int = 24, lr: float = 0.05,
        decay: float = 0.95, quiet: bool = False) -> dict:
    """Gradient descent from a wrong guess: Adam, its step ``lr * decay**k`` [scene units].

    Returns ``losses`` (per iteration, and after the last step) and the 3D ``start``, ``found`` and
    ``truth`` positions of the occluder's centre or the light's."""
    if target not in ("occluder", "light"):
        raise ValueError(f"target must be 'occluder' or 'light', got {target!r}")
    d = Design(target, grid, samples)
    true_occ, true_light = np.array([0.25, -0.15, 1.1]), np.array([0.2, 0.1])
    target_e = d.shade(true_occ, true_light)
    occ, light = true_occ.copy(), true_light.copy()
    if target == "occluder":
        occ = np.array([-0.05, 0.1, 0.85])
    else:
        light = np.array([-0.25, 0.35])
    x = occ.copy() if target == "occluder" else light.copy()
    truth = true_occ if target == "occluder" else true_light
    start = x.copy()
    m, v, losses = np.zeros_like(x), np.zeros_like(x), []
    for k in range(iters):
        _, loss, g_occ, g_light = d.shade(x if target == "occluder" else occ,
                                          x if target == "light" else light, target_e)
        g = g_occ if target == "occluder" else g_light
        losses.append(loss)
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        step = lr * (decay**k) * (m / (1 - 0.9 ** (k + 1))) / (np.sqrt(v / (1 - 0.999 ** (k + 1))) + 1e-12)
        x = x - step
        if not quiet:
            print(f"iter {k:3d}  loss {loss:.3e}  {target} {np.array2string(x, precision=4)}"
                  f"  error {np.linalg.norm(x - truth):.2e}")
    final = d.shade(x if target == "occluder" else occ, x if target == "light" else light, target_e)[1]
    losses.append(final)
    if target == "light":  # positions in 3D: the light's height is known
        start, x, truth = (np.append(a, LIGHT_HEIGHT) for a in (start, x, truth))
    return {"losses": losses, "start": start, "found": x, "truth": truth}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", choices=["occluder", "light"], default="occluder")
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--samples", type=int, default=128)
    ap.add_argument("--grid", type=int, default=24, help="receivers per side of the floor")
    args = ap.parse_args(argv)
    out = run(args.target, args.iters, args.samples, args.grid)
    err0 = np.linalg.norm(out["start"] - out["truth"])
    err = np.linalg.norm(out["found"] - out["truth"])
    print(f"loss {out['losses'][0]:.3e} -> {out['losses'][-1]:.3e}; {args.target} position error {err0:.3e} -> "
          f"{err:.3e} ({100 * err / np.linalg.norm(out['truth']):.2f}% of its distance from the origin)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
