"""Shadow volumes: closed oriented surfaces whose winding number counts the crossed triangles.

Checked independently of any rasterizer: the volumes are extruded to a finite distance far beyond
the test points, and the winding number at a point is counted along a random ray with a float64
ray-triangle test. It must equal the number of caster triangles the segment from the point to the
light crosses (the predicate, in numpy float64), at generic points, for open, closed and
non-manifold casters.
"""

import numpy as np
import pytest

import warpshadow as ws
from helpers import icosphere, random_soup
from warpshadow.spsv.volumes import shadow_volumes

LIGHTS = {"point": ws.PointLight(position=(0.31, 2.7, -0.13)),
          "spot": ws.SpotLight(position=(-0.4, 2.2, 0.3), direction=(0.1, -1.0, 0.0), cone_angle_deg=30.0),
          "directional": ws.DirectionalLight(direction=(0.23, -1.0, 0.41))}
FAR = 1e3


def _soup(vol, light):
    """(F, 3, 3) triangles and (F,) weights of the volumes, extruded FAR along their directions."""
    q = vol.quads
    a, b = q[:, 0, :3], q[:, 1, :3]
    far_a, far_b = a + FAR * q[:, 3, :3], b + FAR * q[:, 2, :3]  # corners 3 and 2 are a's and b's images
    cap = vol.light_cap[..., :3]
    if vol.directional:
        far = cap[:, ::-1] + FAR * np.asarray(light.direction)
    else:
        far = cap[:, ::-1] + FAR * (cap[:, ::-1] - np.asarray(light.position))
    tris = [np.stack([a, b, far_b], 1), np.stack([a, far_b, far_a], 1), cap, far]
    weights = [vol.weights, vol.weights, np.ones(len(cap), np.int64), np.ones(len(cap), np.int64)]
    return np.concatenate(tris), np.concatenate(weights)


def _hits(p, d, tris):
    """Which triangles the ray ``p + t d`` meets at ``t > 0`` (float64), and at which ``t``."""
    v0 = tris[:, 0]
    e1, e2 = tris[:, 1] - v0, tris[:, 2] - v0
    pv = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p - v0
    u = np.einsum("ij,ij->i", s, pv) * inv
    qv = np.cross(s, e1)
    v = (qv @ d) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    return ok & (u > 0) & (v > 0) & (u + v < 1) & (t > 0), t


def _winding(points, tris, weights, rng):
    """Winding numbers: signed crossings of a random ray from each point (outward normal: +1)."""
    normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    out = np.zeros(len(points), np.int64)
    for i, p in enumerate(points):
        r = rng.normal(size=3)
        hit, _ = _hits(p, r, tris)
        out[i] = int(np.sum(weights[hit] * np.sign(normal[hit] @ r)))
    return out


def _crossings(points, tris, light):
    """How many triangles the open segment from each point to the light crosses (float64)."""
    t = tris.astype(np.float64)
    out = np.zeros(len(points), np.int64)
    for i, p in enumerate(points):
        if isinstance(light, ws.DirectionalLight):
            d = -np.asarray(light.direction) * 1e4
        else:
            d = np.asarray(light.position) - p
        hit, tt = _hits(p, d, t)
        out[i] = int(np.count_nonzero(hit & (tt < 1)))
    return out


def _casters(kind, rng):
    if kind == "open soup":
        pts, idx = random_soup(rng, 40, spread=1.0, size=0.4)
    elif kind == "closed sphere":
        pts, idx = icosphere(1, radius=0.7, center=(0.1, 0.0, -0.05))
    else:  # three triangles on one edge, and a fan with a flipped member
        pts = np.array([[0, 0, 0], [1, 0, 0], [0.5, 0.8, 0.1], [0.5, -0.7, 0.2], [0.4, 0.1, 0.9],
                        [0.2, 0.3, -0.8]], np.float32)
        idx = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [0, 2, 5], [2, 5, 1]], np.int32)
    return pts[idx].astype(np.float32)


@pytest.mark.parametrize("light_name", list(LIGHTS))
@pytest.mark.parametrize("kind", ["open soup", "closed sphere", "non-manifold"])
def test_winding_number_counts_the_crossed_triangles(rng, light_name, kind):
    light = LIGHTS[light_name]
    casters = _casters(kind, rng)
    vol = shadow_volumes(casters, light)
    tris, weights = _soup(vol, light)
    points = rng.uniform(-1.6, 1.6, (600, 3))
    crossed = _crossings(points, casters, light)
    assert np.count_nonzero(crossed) > 25 and crossed.max() >= 2  # in shadow, and of more than one
    assert np.array_equal(_winding(points, tris, weights, rng), crossed)


def test_silhouettes_of_a_closed_mesh_have_multiplicity_two(rng):
    casters = _casters("closed sphere", rng)
    vol = shadow_volumes(casters, LIGHTS["point"])
    assert vol.num_silhouette_edges > 0 and np.all(vol.weights == 2)
    assert vol.num_silhouette_edges < 3 * len(casters) / 2 / 2  # far fewer than the edges
    single = shadow_volumes(casters[:1], LIGHTS["point"])
    assert single.num_silhouette_edges == 3 and np.all(single.weights == 1)
    assert len(single.dark_cap) == 1 and np.all(single.dark_cap[..., 3] == 0.0)
    assert len(shadow_volumes(casters, LIGHTS["directional"]).dark_cap) == 0


def test_triangles_in_the_lights_plane_and_bad_input():
    light = ws.PointLight(position=(0.25, 2.5, -0.125))  # dyadic: exactly on the float32 plane below
    p = np.asarray(light.position)
    edge_on = np.array([[p + (1, 0, 0), p + (0, 0, 1), p + (1, 0, 1)]], np.float32)  # holds the light
    assert len(shadow_volumes(edge_on, light).light_cap) == 0
    with pytest.raises(ValueError, match="point, spot and directional"):
        shadow_volumes(edge_on, ws.RectLight(center=(0, 3, 0), normal=(0, -1, 0), width=1, height=1))
    with pytest.raises(ValueError, match=r"\(T, 3, 3\)"):
        shadow_volumes(np.zeros((2, 3)), light)
