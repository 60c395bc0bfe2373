"""Charts from ``bench/run.py``'s JSON lines: speed against accuracy per scene, and scaling.

- ``speed_accuracy_<scene>.png``: per scene (its largest size, unscaled), one panel for the hard
  light and one for the soft light; time (median seconds) across, RMSE of visibility against the
  reference up; one line per method through its knob (samples M, shadow-map resolution), bias
  variants as separate points. Exact results (RMSE 0) sit on the floor line, marked.
- ``scaling_<scene>.png``: time against receivers (the sizes), triangles (the scaled copies) and
  light samples (M, soft light), one line per method.

The newest row wins where a configuration was run more than once.

Run:  python bench/plot.py [--data bench/out/run.jsonl --out bench/out]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
FLOOR = 1e-5  # where RMSE 0 is drawn on the log axis
STYLE = {"raycast": ("o", "tab:blue"), "afsm": ("s", "tab:green"), "hpc": ("D", "tab:red"),
         "embree": ("^", "tab:purple"), "shadowmap": ("v", "tab:orange"), "spsv": ("P", "tab:brown"),
         "ssv": ("X", "tab:pink")}


def load(path):
    """The newest row per configuration."""
    rows = {}
    for line in pathlib.Path(path).read_text().splitlines():
        r = json.loads(line)
        if r.get("bench") != "run" or "skipped" in r:
            continue
        key = (r["scene"], r["size"], r["kind"], r["method"], r["knob"])
        if key not in rows or r["time"] >= rows[key]["time"]:
            rows[key] = r
    return list(rows.values())


def _log_axes(ax, plt):
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_minor_formatter(plt.NullFormatter())


def _knob_order(r):
    return (r.get("samples", 0), r.get("resolution", 0), r.get("bias_scale", 1.0))


def speed_accuracy(rows, scene, out, plt):
    mine = [r for r in rows if r["scene"] == scene and r["copies"] == 1]
    size = max(r["size"] for r in mine)
    mine = [r for r in mine if r["size"] == size]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, kind in zip(axes, ("hard", "soft")):
        sub = [r for r in mine if r["kind"] == kind]
        for method in sorted({r["method"] for r in sub}):
            marker, color = STYLE.get(method, ("o", None))
            pts = sorted((r for r in sub if r["method"] == method), key=_knob_order)
            main = [r for r in pts if r.get("bias_scale", 1.0) == 1.0]
            xs = [r["seconds"] for r in main]
            ys = [max(r["rmse"], FLOOR) for r in main]
            ax.plot(xs, ys, marker=marker, color=color, label=method)
            for r in main:
                ax.annotate(r["knob"] if r["knob"] not in ("exact",) else "exact (0)" if r["rmse"] == 0 else "",
                            (r["seconds"], max(r["rmse"], FLOOR)), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
            for r in pts:
                if r.get("bias_scale", 1.0) != 1.0:
                    ax.plot([r["seconds"]], [max(r["rmse"], FLOOR)], marker=marker, color=color, fillstyle="none",
                            linestyle="none")
                    ax.annotate(f"bias x{r['bias_scale']:g}", (r["seconds"], max(r["rmse"], FLOOR)), fontsize=7,
                                xytext=(3, -9), textcoords="offset points")
        ax.axhline(FLOOR, color="0.7", linewidth=0.8, linestyle=":")
        _log_axes(ax, plt)
        ax.set_xlabel("time [s], median")
        ax.set_ylabel("RMSE of visibility vs reference")
        light = sub[0]["light"] if sub else ""
        ref = sub[0]["reference"] if sub else ""
        ax.set_title(f"{scene}, {size}x{size}, {kind} ({light}); reference {ref}", fontsize=9)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"speed_accuracy_{scene}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def scaling(rows, scene, out, plt):
    base = scene.split(" x")[0]
    mine = [r for r in rows if r["scene"].split(" x")[0] == base]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    panels = (("receivers", lambda r: r["copies"] == 1 and r["kind"] == "hard" and r["knob"] in ("exact", "2048^2")),
              ("triangles", lambda r: r["kind"] == "hard" and r["knob"] in ("exact", "2048^2")),
              ("samples", lambda r: r["copies"] == 1 and r["kind"] == "soft" and "samples" in r))
    smallest = min((r["size"] for r in mine), default=0)
    largest = max((r["size"] for r in mine), default=0)
    for ax, (var, keep) in zip(axes, panels):
        sub = [r for r in mine if keep(r)]
        if var == "triangles":
            sub = [r for r in sub if r["size"] == smallest]
        if var == "samples":
            sub = [r for r in sub if r["size"] == largest]
        for method in sorted({r["method"] for r in sub}):
            marker, color = STYLE.get(method, ("o", None))
            pts = sorted((r for r in sub if r["method"] == method), key=lambda r: r[var])
            ax.plot([r[var] for r in pts], [r["seconds"] for r in pts], marker=marker, color=color, label=method)
        _log_axes(ax, plt)
        ax.set_xlabel(var)
        ax.set_ylabel("time [s], median")
        ax.set_title(f"{base}: time against {var}" + (" (soft light)" if var == "samples" else " (hard light)"),
                     fontsize=9)
        if sub:
            ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"scaling_{base}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(ROOT / "bench" / "out" / "run.jsonl"))
    parser.add_argument("--out", default=str(ROOT / "bench" / "out"))
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = load(args.data)
    if not rows:
        print(f"no bench/run.py rows in {args.data}", file=sys.stderr)
        return 1
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for scene in sorted({r["scene"] for r in rows if r["copies"] == 1}):
        print(speed_accuracy(rows, scene, out, plt))
        print(scaling(rows, scene, out, plt))
    return 0


if __name__ == "__main__":
    sys.exit(main())
