"""Split-plane shadow volumes: the work and modelled cycles of every mode, as JSON lines, a table,
a bar chart and false-colour images of the per-pixel stencil work.

For each scene of ``bench/scenes.py`` and its hard light (cornell and city: a spot light; tree:
``/World/Sun``, and ``/World/Lamp``, a point light), at ``--size`` pixels wide (default 512), every
mode of ``warpshadow.spsv.render`` with the default ``HwParams`` and ``SpsvConfig``, then the split
plane's variants (``p1``, ``p2``, no decomposition). Counts are exact; cycles are the model's
(``spsv/hwmodel.py``: rates and latencies from the ATTILA simulator's defaults, not measured).
Every row also gives the mismatches against ``raycast`` on the same receivers (expected 0 but
for ``zpass`` where the near plane or the eye lies in a volume) and the CPU seconds of the render
(one run; the rasterizer is a model, not a renderer to race).

Run:  python bench/spsv.py [--size 512 --scenes cornell,city,tree --out bench/out/spsv.jsonl]
Writes the JSON lines, ``spsv_<scene>.png`` (bars: stencil updates, pixels processed, modelled
cycles, each relative to ``zfail+bounds``), ``spsv_work_<scene>_<mode>.png`` (per-pixel stencil
work, one colour scale per scene and light) and ``spsv_work_<scene>.png`` (Z-pass, Z-fail and
split side by side, as in the thesis' Figure 4.3, each panel labelled, with a colour bar of
fragments per pixel) next to them. Seconds are those of one ``render`` per row (every row
prepares its own depth, volumes and binning), on whatever else the machine was running.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

wp.config.log_level = wp.LOG_ERROR
wp.config.quiet = True

import warpshadow as ws  # noqa: E402
from warpshadow.io.exr import write_png  # noqa: E402
from warpshadow.raycast import raycast  # noqa: E402
from warpshadow.spsv import MODES, SpsvConfig, render  # noqa: E402
from warpshadow.spsv.render import WORK_RAMP, false_colour  # noqa: E402

import scenes  # noqa: E402
from common import emitter, provenance  # noqa: E402

VARIANTS = {"split (p1)": SpsvConfig(plane="p1"), "split (p2)": SpsvConfig(plane="p2"),
            "split (one volume per prim)": SpsvConfig(piece_size=None)}
FIELDS = ("stencil_updates", "pixels", "tiles", "culled_scissor", "culled_bounds", "culled_zpass", "culled_zfail",
          "triangles", "depth_pass", "depth_fail", "bytes", "fallback_pixels", "volumes", "volumes_near_unsafe",
          "volume_tiles_zpass", "volume_tiles_zfail", "stencil_wrap8")


def _cases(names):
    for name in names:
        b = scenes.load(name)
        yield name, b, "hard", b.hard
        if name == "tree":
            yield name, b, "/World/Lamp", b.scene.lights["/World/Lamp"]


def _chart(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = next(r for r in rows if r["mode"] == "zfail+bounds")
    metrics = (("stencil_updates", "stencil updates"), ("pixels", "pixels processed"), ("cycles", "modelled cycles"))
    fig, ax = plt.subplots(figsize=(10, 4.5))
    x = np.arange(len(rows))
    for k, (key, label) in enumerate(metrics):
        vals = [r[key] / base[key] if base[key] else 0.0 for r in rows]
        ax.bar(x + (k - 1) * 0.27, vals, 0.27, label=label)
    ax.set_xticks(x, [r["mode"] for r in rows], rotation=25, ha="right")
    ax.set_ylabel("relative to zfail+bounds")
    ax.set_title(f"SPSV on {rows[0]['scene']} ({rows[0]['light']}), {rows[0]['width']}x{rows[0]['height']}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _strip(works: dict, top: float, path: pathlib.Path, title: str):
    """The thesis' Figure 4.3 (b, c, d): per-pixel work of Z-pass, Z-fail and split, one colour
    scale, each panel labelled with its mode and total, and a colour bar of fragments per pixel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LinearSegmentedColormap, Normalize

    cmap = LinearSegmentedColormap.from_list("work", WORK_RAMP)
    h, w = next(iter(works.values())).shape
    fig, axes = plt.subplots(1, len(works), figsize=(3.6 * len(works) + 1.0, 3.6 * h / w + 0.9), squeeze=False)
    labels = {"zpass": "Z-pass", "zfail": "Z-fail", "split": "split (SPSV)"}
    for ax, (mode, work) in zip(axes[0], works.items()):
        ax.imshow(false_colour(work, top), interpolation="nearest")
        ax.set_title(f"{labels.get(mode, mode)}: {int(work.sum()):,} fragments", fontsize=9)
        ax.set_axis_off()
    bar = fig.colorbar(plt.cm.ScalarMappable(norm=Normalize(0, top), cmap=cmap), ax=axes[0].tolist(), fraction=0.025,
                       pad=0.02, shrink=0.7)
    bar.set_label("fragments processed per pixel", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--scenes", default="cornell,city,tree", help="comma-separated scenes of bench/scenes.py")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "spsv.jsonl"))
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    common = provenance("spsv", 1)
    rows = []
    with open(out, "w") as f:
        emit = emitter(f, common, rows, lambda r: (
            f"{r['scene']:8s} {r['light']:12s} {r['mode']:28s} updates {r['stencil_updates']:>9d}  pixels "
            f"{r['pixels']:>9d}  cycles {r['cycles']:>11.0f}  culled {r['culled']:>7d}  mismatches {r['mismatches']}"
            f"  {r['seconds']:.1f} s"))
        for name, b, light_name, light in _cases(args.scenes.split(",")):
            rec = ws.receivers_from_camera(b.scene, b.camera, args.size, b.camera.image_height(args.size))
            h, w = rec.shape
            ref = raycast(b.scene, rec, light, samples=1).visibility
            group, images = [], {}
            for mode, cfg in [(m, None) for m in MODES] + [("split", c) for c in VARIANTS.values()]:
                label = mode if cfg is None else next(k for k, v in VARIANTS.items() if v is cfg)
                t0 = time.perf_counter()
                img = render(b.scene, b.camera, light, width=w, height=h, mode=mode, config=cfg, receivers=rec)
                seconds = time.perf_counter() - t0
                c = img.report.counts
                row = {"scene": name, "light": light_name, "mode": label, "width": w, "height": h,
                       **{k: c[k] for k in FIELDS}, "cycles": img.report.cycles,
                       "stage_cycles": img.report.stage_cycles,
                       "culled": c["culled_scissor"] + c["culled_bounds"] + c["culled_zpass"] + c["culled_zfail"],
                       "mismatches": int(np.count_nonzero(img.result.visibility != ref)), "seconds": seconds}
                emit(row)
                group.append(row)
                if cfg is None:
                    images[mode] = img.work
            top = max(float(v.max(initial=0)) for v in images.values()) or 1.0
            tag = name if light_name == "hard" else f"{name}_lamp"
            for mode, work in images.items():
                write_png(out.parent / f"spsv_work_{tag}_{mode.replace('+', '_')}.png", false_colour(work, top))
            _strip({m: images[m] for m in ("zpass", "zfail", "split")}, top, out.parent / f"spsv_work_{tag}.png",
                   f"per-pixel stencil work, {name}, {'its hard light' if light_name == 'hard' else light_name}, "
                   f"{w} x {h}")
            _chart(group, out.parent / f"spsv_{tag}.png")
    print("\n| scene | light | mode | stencil updates | pixels processed | tiles culled | modelled cycles |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['light']} | {r['mode']} | {r['stencil_updates']} | {r['pixels']} | {r['culled']} | "
              f"{r['cycles']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
