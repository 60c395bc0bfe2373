"""Child process of ``test_hpc.test_streamed_triangles_peak_rss``: streams a dense scene's caster rows
``copies`` times through :func:`hpc` and prints the peak RSS, the bits' digest and the triangle count
as JSON. RSS, not ``tracemalloc``: Warp's buffers are not Python allocations."""

import hashlib
import json
import os
import resource
import sys

os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                                      ".warp_cache"))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

wp.config.quiet = True
wp.config.log_level = wp.LOG_ERROR

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import warpshadow as ws  # noqa: E402
from helpers import icosphere, merge  # noqa: E402
from warpshadow.hpc import HpcConfig, hpc  # noqa: E402

CHUNK = 1024


def scene_and_receivers():
    """Six closed icospheres (7,680 triangles) over a grid of ground receivers, a rect light above."""
    rng = np.random.default_rng(3)
    centres = rng.uniform([-1.2, 0.3, -1.2], [1.2, 0.9, 1.2], (6, 3))
    scene = ws.Scene.from_arrays(*merge(*[icosphere(3, radius=0.2, center=c) for c in centres]))
    g = np.linspace(-2.0, 2.0, 32)
    x, z = np.meshgrid(g, g)
    rec = ws.Receivers.from_points(np.stack([x.ravel(), np.full(x.size, -0.1), z.ravel()], 1))
    light = ws.RectLight(center=(0.1, 2.0, -0.05), normal=(0.0, -1.0, 0.0), width=1.0, height=0.8)
    return scene, rec, light


def main(copies: int) -> None:
    scene, rec, light = scene_and_receivers()
    rows = scene.caster_table()[0]

    def stream(k):
        for _ in range(k):
            for i in range(0, len(rows), CHUNK):
                yield rows[i:i + CHUNK].copy()  # fresh arrays, as a reader of tiles from disk would give

    config = HpcConfig(chunk_size=CHUNK)
    hpc(stream(1), rec, light, samples=32, config=config)  # module loads and first-use buffers
    res = hpc(stream(copies), rec, light, samples=32, config=config)
    print(json.dumps({"peak_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                      "bits": hashlib.sha1(res.blocked_bits.tobytes()).hexdigest(),
                      "triangles": res.counters["hpc/triangles"], "storage": res.counters["hpc/bit storage bytes"]}))


if __name__ == "__main__":
    main(int(sys.argv[1]))
