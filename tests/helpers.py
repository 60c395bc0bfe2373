"""Small scene builders shared by the tests (closed-form cases need exact, simple geometry)."""

import numpy as np

import warpshadow as ws


def quad(corners):
    """Two triangles over four corners given counter-clockwise."""
    return np.asarray(corners, dtype=np.float32), np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


def merge(*parts):
    """Concatenate (points, indices) pairs."""
    pts, idx, off = [], [], 0
    for p, i in parts:
        pts.append(p)
        idx.append(i + off)
        off += len(p)
    return np.concatenate(pts), np.concatenate(idx)


def random_soup(rng, n_tri, *, spread=1.0, size=0.5):
    """Small random triangles in a cube of half-width ``spread``."""
    centers = rng.uniform(-spread, spread, (n_tri, 1, 3))
    pts = (centers + rng.uniform(-size, size, (n_tri, 3, 3))).reshape(-1, 3)
    return pts.astype(np.float32), np.arange(3 * n_tri, dtype=np.int32).reshape(-1, 3)


def icosphere(subdivisions=2, radius=1.0, center=(0.0, 0.0, 0.0)):
    """Closed, outward-wound icosphere."""
    t = (1.0 + 5**0.5) / 2.0
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
         (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    for _ in range(subdivisions):
        cache, nf = {}, []

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = nf
    pts = np.asarray(verts) * radius + np.asarray(center)
    return pts.astype(np.float32), np.asarray(f, dtype=np.int32)


def scene(points, indices, **kw):
    return ws.Scene.from_arrays(points, indices, **kw)
