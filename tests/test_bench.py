"""bench/run.py --quick and bench/plot.py on a tiny stage: rows for every method, charts drawn."""

import json
import sys

import pytest


def test_run_quick_and_plot_on_a_tiny_stage(tiny_stage, tmp_path, repo_root, monkeypatch):
    pytest.importorskip("matplotlib")
    monkeypatch.syspath_prepend(str(repo_root / "bench"))
    import plot
    import run

    import warpshadow as ws

    data = tmp_path / "run.jsonl"
    assert run.main(["--quick", "--stage", str(tiny_stage), "--out", str(data)]) == 0
    rows = [json.loads(line) for line in data.read_text().splitlines()]
    methods = {m for m in ws.available_methods() if m != "auto"}
    for kind in ("hard", "soft"):
        assert {r["method"] for r in rows if r["kind"] == kind} == methods  # every method keeps its row
    exact = [r for r in rows if r["kind"] == "hard" and r["method"] in ("raycast", "afsm", "hpc")]
    assert exact and all(r["rmse"] == 0.0 and r["mismatch_rate"] == 0.0 for r in exact)
    done = [r for r in rows if "skipped" not in r]
    assert all(r["seconds"] > 0 and r["peak_python_bytes"] > 0 and "commit" in r and "warp" in r for r in done)
    soft = sorted((r for r in done if r["kind"] == "soft" and r["method"] == "raycast"), key=lambda r: r["samples"])
    assert [r["samples"] for r in soft] == [4, 16]
    assert plot.main(["--data", str(data), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "speed_accuracy_tiny.png").stat().st_size > 10000
    assert (tmp_path / "scaling_tiny.png").stat().st_size > 10000
    sys.modules.pop("run", None), sys.modules.pop("plot", None), sys.modules.pop("scenes", None)
