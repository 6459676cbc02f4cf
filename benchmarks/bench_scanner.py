"""One full LMS200 + yaw-table scan (361 x 720 rays): against Open3D's raw ``cast_rays`` and the real 37.8 s.

Run: ``python benchmarks/bench_scanner.py [--scene datasets/indoor_hall.yaml] [--repeats 9]``.
Side by side in one process, interleaved so that both see the same machine load:

* ``raw``: Open3D's ``RaycastingScene.cast_rays`` on the very rays of the scan (prepared float32
  tensor), the floor any scan simulation pays;
* ``scan``: :func:`cpsgraph.sim.scan.simulate_scan` with the experiments' scanner effects (range bias,
  mixed pixels at edges, yaw-table axis offset and encoder error): ray generation, the cast, the
  effects, noise, gating, body mask.

Goals: scan / raw <= 2 (issue 10; was 4.9x: 82 ms vs 16.8 ms, then 2.40x, then 2.06-2.34x on an idle
machine) and >= 100x faster than the real scanner.  The idle machine is the hard case: Open3D casts on
both cores, the rest of the scan runs on one or two, so the ratio is higher idle than loaded.  The
load average is printed with the figures; compare runs at similar loads.

Where the time beyond the cast goes (full resolution, indoor hall, load < 0.5; medians of 28 scans side
by side with the serial code it replaced): 7.8 ms against 13.8.  Ray table 1.2-1.4 ms (one batched
float32 matmul into a reused buffer), mixed pixels 1.2 ms (was 1.9: the edge finder's neighbour test
first, contiguous passes), then 5.0 ms (was 10.5) for the range pipeline: the range noise (2.6 ms of
float32 normals, one generator stream) drawn chunk by chunk on a helper thread while the main thread
tests the body box (two float32 comparisons per return) and writes the ray indices, ranges and points.
Earlier: the body mask's rotated point-in-box test 8 + 4 ms (then a range
interval per ray, cached: 2.5 ms), the ray table's strided column writes 4.5 ms.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from cpsgraph.config import read_yaml  # noqa: E402
from cpsgraph.sensors.laser_scanner import REAL_SCAN_DURATION_S, LaserScannerConfig  # noqa: E402
from cpsgraph.sim.scan import _BUFFERS, ScannerEffectsConfig, simulate_scan  # noqa: E402
from cpsgraph.sim.scene import SceneRaycaster, load_scene  # noqa: E402

GOAL_SPEEDUP = 100.0
GOAL_RATIO_TO_RAW = 2.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=REPO / "datasets" / "indoor_hall.yaml")
    parser.add_argument(
        "--experiment",
        type=Path,
        default=REPO / "experiments" / "indoor_hall.yaml",
        help="scanner effects from its scenario.errors.scanner",
    )
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()

    scene, terrain = load_scene(args.scene)
    t0 = time.perf_counter()
    raycaster = SceneRaycaster.from_scene(scene, terrain)
    build_s = time.perf_counter() - t0
    config = LaserScannerConfig()
    effects = ScannerEffectsConfig.model_validate(read_yaml(args.experiment)["scenario"]["errors"]["scanner"])
    rng = np.random.default_rng(0)
    T_world_body = np.eye(4)
    T_world_body[:3, 3] = [10.0, 5.0, float(terrain.height(10.0, 5.0))]
    load_before = os.getloadavg()

    t0 = time.perf_counter()
    scan = simulate_scan(raycaster, T_world_body, config, rng, effects)  # warm-up (ray table cache, BVH)
    first_s = time.perf_counter() - t0
    # The raw cast gets the very rays the scan cast (its reused ray buffer: table effects included).
    tensor = raycaster._o3c.Tensor(_BUFFERS.rays.copy())
    raycaster._scene.cast_rays(tensor)
    raw_s, scan_s = [], []
    for i in range(args.repeats):
        # Each pair back to back, in alternating order (neither always finds the other's caches warm).
        for job in ("raw", "scan") if i % 2 == 0 else ("scan", "raw"):
            t0 = time.perf_counter()
            if job == "raw":
                raycaster._scene.cast_rays(tensor)
                raw_s.append(time.perf_counter() - t0)
            else:
                scan = simulate_scan(raycaster, T_world_body, config, rng, effects)
                scan_s.append(time.perf_counter() - t0)
    load_after = os.getloadavg()
    raw, median = statistics.median(raw_s), statistics.median(scan_s)
    # Each scan is timed next to its raw cast: the ratio of a pair sees the same machine load, so
    # the median of the paired ratios is the figure (the ratio of medians swings with the load of a
    # shared machine: 1.4-2.3x at load 16-23 on 2 cores, 1.3-1.9x at load 3-4).  The load matters
    # even so: on an idle machine Open3D casts on every core while the rest of the scan runs on one,
    # so the ratio is HIGHER idle (2.06x before this change) than loaded (1.5-1.7x).
    paired = sorted(s / r for r, s in zip(raw_s, scan_s, strict=True))
    ratio = statistics.median(paired)
    speedup = REAL_SCAN_DURATION_S / median
    peak_rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux

    print(
        f"scene            {args.scene.name}: {len(raycaster.mesh.triangles)} triangles "
        f"(built in {build_s * 1e3:.1f} ms)"
    )
    print(f"rays per scan    {scan.n_rays} ({scan.n_rays // 720} x 720), points returned {len(scan)}")
    print(f"effects          {effects.model_dump()}")
    print(f"first scan       {first_s * 1e3:.1f} ms")
    print(f"raw cast_rays    median of {args.repeats}: {raw * 1e3:.1f} ms (min {min(raw_s) * 1e3:.1f})")
    print(
        f"simulate_scan    median of {args.repeats}: {median * 1e3:.1f} ms (min {min(scan_s) * 1e3:.1f}, "
        f"max {max(scan_s) * 1e3:.1f})"
    )
    print(
        f"scan / raw       {ratio:.2f}x median of {args.repeats} paired ratios (min {paired[0]:.2f}, max "
        f"{paired[-1]:.2f}; ratio of medians {median / raw:.2f}x) "
        f"(goal <= {GOAL_RATIO_TO_RAW:g}x: {'met' if ratio <= GOAL_RATIO_TO_RAW else 'NOT met'})"
    )
    print(f"throughput       {scan.n_rays / median / 1e6:.1f} Mrays/s")
    print(
        f"vs real scanner  {speedup:.0f}x faster than {REAL_SCAN_DURATION_S} s (goal >= {GOAL_SPEEDUP:.0f}x: "
        f"{'met' if speedup >= GOAL_SPEEDUP else 'NOT met'})"
    )
    print(
        f"machine load     {load_before[0]:.2f} / {load_before[1]:.2f} / {load_before[2]:.2f} (1 / 5 / 15 min) before, "
        f"{load_after[0]:.2f} after, on {os.cpu_count()} cores (idle: below 1; the cast uses every core)"
    )
    print(f"peak memory      {peak_rss_mib:.0f} MiB RSS (whole process, incl. Open3D import)")
    return 0 if speedup >= GOAL_SPEEDUP and ratio <= GOAL_RATIO_TO_RAW else 1


if __name__ == "__main__":
    raise SystemExit(main())
