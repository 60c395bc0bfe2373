"""Synthetic crowded scenes for the ray-casting and AFSM benchmarks: a triangle soup and small closed blobs
over a ground, with ground-grid receivers (fixed seeds, so every run sees the same scene)."""

from __future__ import annotations

import pathlib
import sys

import numpy as np

import warpshadow as ws

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from helpers import icosphere  # noqa: E402


def ground_grid(k, half):
    """``k x k`` receivers on a grid just above the ground ``y = 0``, within ``[-half, half]``."""
    g = (np.arange(k) + 0.5) / k * 2 * half - half
    x, z = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), np.full(k * k, 1e-3), z.ravel()], 1)
    return ws.Receivers.from_points(pts.astype(np.float32))


def _ground(half):
    pts = np.array([(-half, 0, -half), (-half, 0, half), (half, 0, half), (half, 0, -half)], np.float32)
    return pts, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def soup(k=256, n=20000):
    """``n`` small random triangles crowding the segments from a ``k x k`` ground grid to a point light."""
    rng = np.random.default_rng(7)
    centres = rng.uniform((-2.0, 0.3, -2.0), (2.0, 1.5, 2.0), (n, 1, 3))
    tri = (centres + rng.uniform(-0.06, 0.06, (n, 3, 3))).reshape(-1, 3)
    gp, gi = _ground(3.0)
    pts = np.concatenate([gp, tri]).astype(np.float32)
    idx = np.concatenate([gi, np.arange(3 * n).reshape(-1, 3) + 4]).astype(np.int32)
    return ws.Scene.from_arrays(pts, idx), ground_grid(k, 2.5), ws.PointLight(position=(0.3, 4.0, -0.2))


def _icosphere(sub):
    """A closed unit icosphere, the tests' own (``tests/helpers.py``)."""
    return icosphere(sub)


def blobs(k=128):
    """80 small closed icospheres (25.6k triangles) over a ``k x k`` ground grid, under a disk light."""
    rng = np.random.default_rng(3)
    sv, sf = _icosphere(2)  # 320 triangles
    parts_p, parts_i, off = [], [], 0
    gp, gi = _ground(3.0)
    parts_p.append(gp), parts_i.append(gi)
    off = 4
    for _ in range(80):
        c = rng.uniform((-2.0, 0.4, -2.0), (2.0, 1.6, 2.0))
        parts_p.append(sv * rng.uniform(0.08, 0.2) + c)
        parts_i.append(sf + off)
        off += len(sv)
    scene = ws.Scene.from_arrays(np.concatenate(parts_p).astype(np.float32), np.concatenate(parts_i).astype(np.int32))
    light = ws.DiskLight(center=(0.2, 3.5, 0.1), normal=(0, -1, 0), radius=0.8)
    return scene, ground_grid(k, 2.5), light
