"""The examples run, and check themselves against shadow rays as they go."""

import importlib.util

import numpy as np


def _load(repo_root, name):
    spec = importlib.util.spec_from_file_location(name, repo_root / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ssv_probe_one_point_at_a_time(repo_root, sample_scene):
    vis = _load(repo_root, "ssv_probe").run(steps=6, samples=32, quiet=True)
    assert len(vis) == 6 and all(0.0 <= v <= 1.0 for v in vis)
    assert len(set(np.round(vis, 4))) > 1  # the probe passes through light and shadow


def test_animated_pipeline(repo_root):
    out = _load(repo_root, "animated_pipeline").run(frames=3, samples=16, quiet=True)
    assert len(out) == 3 and all(0.0 < v < 1.0 for v, _ in out) and all(e > 0.0 for _, e in out)
