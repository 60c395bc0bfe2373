"""A light probe moving through the Cornell box, its soft-shadow visibility by SSV one point at a time.

SSV decides each receiver on its own: no receivers are gathered first (HPC needs them all at
once), so a simulation can ask about one point, then the next, as they come. Every answer is
checked against shadow rays with the same samples.

Run:  python examples/ssv_probe.py [--steps 20 --samples 256]
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

import warpshadow as ws
from warpshadow.raycast import raycast

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run(steps: int = 20, samples: int = 256, quiet: bool = False) -> list[float]:
    scene = ws.load_usd(ROOT / "usd_scenes" / "cornell.usda")
    light = scene.lights["/World/CeilingLight"]
    lo, hi = scene.bounds
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    out = []
    for k in range(steps):
        t = k / max(steps - 1, 1)
        # a sweep across the room at a tenth of its height, through the blocks' shadows (and
        # through the blocks themselves: visibility 0 there)
        p = lo + (hi - lo) * np.array([0.1 + 0.8 * t, 0.1, 0.3 + 0.4 * np.sin(3.0 * t)])
        probe = ws.Receivers.from_points(p[None, :])
        t0 = time.perf_counter()
        res = ws.shadows(scene, probe, light, method="ssv", samples=samples)
        dt = time.perf_counter() - t0
        ref = raycast(scene, probe, light, samples=samples)
        if not np.array_equal(res.blocked_bits, ref.blocked_bits):
            raise AssertionError(f"step {k}: SSV differs from shadow rays")
        out.append(float(res.visibility[0]))
        if not quiet:
            print(f"step {k:3d}  probe {np.round(p, 3)}  visibility {res.visibility[0]:.4f}  "
                  f"silhouettes {res.counters['ssv/silhouette edges']:3d}  {dt * 1e3:.1f} ms")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--samples", type=int, default=256)
    args = ap.parse_args(argv)
    run(args.steps, args.samples)
    return 0


if __name__ == "__main__":
    sys.exit(main())
