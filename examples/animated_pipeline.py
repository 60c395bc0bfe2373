"""A ball bobbing over a floor under a sliding area light: shadows and irradiance every frame from
one ShadowPipeline, which keeps its structures and kernels between frames.

Run:  python examples/animated_pipeline.py [--frames 10 --samples 64 --method auto]
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

import warpshadow as ws
from warpshadow.pipeline import ShadowPipeline

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from helpers import icosphere, merge, quad  # noqa: E402


def run(frames: int = 10, samples: int = 64, method: str = "auto", quiet: bool = False):
    floor = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    ball = icosphere(3, radius=0.6, center=(0.0, 1.2, 0.0))
    pts, idx = merge(floor, ball)
    nfloor = len(floor[0])
    scene = ws.Scene.from_arrays(pts, idx)
    light = ws.RectLight(center=(0.0, 3.5, 0.0), normal=(0, -1, 0), width=1.0, height=1.0, intensity=10.0)
    pipe = ShadowPipeline(scene, light, receivers="vertices", method=method, samples=samples)
    out = []
    for f in range(frames):
        t = f / max(frames - 1, 1)
        moved = pts.astype(np.float64).copy()
        moved[nfloor:, 1] += 0.5 * np.sin(2 * np.pi * t)  # the ball bobs
        pipe.update(points=moved, light=ws.RectLight(center=(1.5 * np.cos(2 * np.pi * t), 3.5, 0.0),
                                                     normal=(0, -1, 0), width=1.0, height=1.0, intensity=10.0))
        frame = pipe.run()
        vis = frame.visibility.numpy()
        irr = frame.irradiance.numpy()
        out.append((float(vis.mean()), float(irr[:, 0].mean())))
        if not quiet:
            print(f"frame {f:3d}  {frame.result.method:8s} mean visibility {vis.mean():.4f}  "
                  f"mean irradiance {irr[:, 0].mean():.4f}  "
                  + "  ".join(f"{k} {v * 1e3:.1f} ms" for k, v in frame.seconds.items()))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--method", default="auto")
    args = ap.parse_args(argv)
    run(args.frames, args.samples, args.method)
    return 0


if __name__ == "__main__":
    sys.exit(main())
