"""Wall time and peak memory of the full indoor mapping experiment (paper section 3.2).

Run: ``python benchmarks/bench_experiments.py [--config experiments/indoor_hall.yaml] [--keep DIR]``.
23 scans of 361 x 720 rays, solve, map, accuracy on the raw points (true and solved poses), and
every export (PLY, LAS, TUM, log, rerun recording, plot).  Goal: < 60 s on the 2-core dev box.
Prints the total, the per-stage timings from results.json and the peak RSS (ru_maxrss).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cpsgraph.config import read_yaml  # noqa: E402
from cpsgraph.studies.mapping_run import run_mapping  # noqa: E402

GOAL_S = 60.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=REPO / "experiments" / "indoor_hall.yaml")
    parser.add_argument("--keep", type=Path, default=None, help="write the outputs here instead of a temporary folder")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-experiments-") as tmp:
        out = args.keep or Path(tmp) / "run"
        start = time.perf_counter()
        results = run_mapping(read_yaml(args.config), args.config, out, progress=False)
        wall_s = time.perf_counter() - start
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    print(
        f"{args.config.name}: {results['n_scans']} scans, {results['n_rays'] / 1e6:.2f} M rays, "
        f"{results['n_raw_points'] / 1e6:.2f} M points, "
        f"{results['n_map_points'] / 1e6:.2f} M map points"
    )
    for stage, seconds in results["timings"].items():
        if isinstance(seconds, dict):  # a stage's own breakdown (scans to world: threads overlap, so no sum)
            print(f"  {stage:20s} " + ", ".join(f"{k} {v:.2f} s" for k, v in seconds.items()))
        else:
            print(f"  {stage:20s} {seconds:7.2f} s")
    print(
        f"wall time {wall_s:.1f} s (goal < {GOAL_S:.0f} s: {'OK' if wall_s < GOAL_S else 'MISSED'}); peak RSS "
        f"{peak_mib:.0f} MiB"
    )
    return 0 if wall_s < GOAL_S else 1


if __name__ == "__main__":
    raise SystemExit(main())
