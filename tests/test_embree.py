"""The Embree baseline: the same segments and samples as ``raycast``, Embree's own triangle test.

Away from ties the two agree bit for bit; the cases here are generic (random soups, no receiver on
a caster's plane or edge), so no mismatch is allowed.
"""

import numpy as np
import pytest

import warpshadow as ws
from helpers import merge, quad, random_soup
from warpshadow.raycast import raycast

pytest.importorskip("embreex")
from warpshadow.baselines.embree import embree  # noqa: E402

LIGHTS = {
    "point": ws.PointLight(position=(0.31, 2.7, -0.13)),
    "directional": ws.DirectionalLight(direction=(0.23, -1.0, 0.41)),
    "rect": ws.RectLight(center=(0.13, 2.6, -0.07), normal=(0.05, -1.0, 0.1), width=1.3, height=0.8),
    "disk": ws.DiskLight(center=(-0.21, 2.3, 0.17), normal=(-0.1, -1.0, 0.05), radius=0.7),
    "sphere": ws.SphereLight(center=(0.2, 2.4, 0.1), radius=0.3),
}


def _case(rng):
    ground = quad([(-3, -1.5, -3), (-3, -1.5, 3), (3, -1.5, 3), (3, -1.5, -3)])
    scene = ws.Scene.from_arrays(*merge(random_soup(rng, 150, spread=1.0, size=0.3), ground))
    air = rng.uniform(-1.4, 1.4, (400, 3))
    floor = np.c_[rng.uniform(-3, 3, 400), np.full(400, -1.49), rng.uniform(-3, 3, 400)]
    return scene, ws.Receivers.from_points(np.concatenate([air, floor]))


@pytest.mark.parametrize("light_name", list(LIGHTS))
@pytest.mark.parametrize("m", [1, 33])
def test_embree_equals_raycast_away_from_ties(rng, light_name, m):
    scene, rec = _case(rng)
    light = LIGHTS[light_name]
    res = embree(scene, rec, light, samples=m, seed=4)
    ref = raycast(scene, rec, light, samples=m, seed=4)
    assert res.method == "embree" and res.num_samples == ref.num_samples
    assert np.array_equal(res.visibility, ref.visibility)
    if ref.blocked_bits is None:
        assert res.blocked_bits is None
    else:
        assert np.array_equal(res.blocked_bits, ref.blocked_bits)
    assert 0.05 < res.visibility.mean() < 0.95


def test_threads_batches_dispatch_and_errors(rng, monkeypatch):
    from warpshadow.baselines import embree as module

    scene, rec = _case(rng)
    light = LIGHTS["rect"]
    one = embree(scene, rec, light, samples=40, threads=1)
    monkeypatch.setattr(module, "BATCH_RAYS", 1000)  # many batches
    calls = []
    two = embree(scene, rec, light, samples=40, threads=2, progress=lambda d, t: calls.append((d, t)))
    assert np.array_equal(one.blocked_bits, two.blocked_bits)
    assert len(calls) > 10 and calls[-1] == (len(rec), len(rec))
    assert "embree" in ws.available_methods()
    via = ws.shadows(scene, rec, light, method="embree", samples=40)
    assert np.array_equal(via.blocked_bits, one.blocked_bits)
    translucent = ws.Scene.from_arrays(scene.points, scene.indices, opacity=np.full(scene.num_triangles, 0.5))
    with pytest.raises(ValueError, match="binary visibility"):
        embree(translucent, rec, light)
    with pytest.raises(ValueError, match="takes no config"):
        ws.shadows(scene, rec, light, method="embree", config=object())
    nothing = ws.Scene.from_arrays(scene.points, scene.indices, opacity=np.zeros(scene.num_triangles, np.float32))
    assert np.all(embree(nothing, rec, light, samples=8).visibility == 1.0)
