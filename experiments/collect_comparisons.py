"""Collect runs/compare_*/comparison.json into the markdown tables of experiments/README.md.

    python experiments/collect_comparisons.py [--runs runs] > tables.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cpsgraph.studies.compare import comparison_markdown

ORDER = ["indoor_dense", "indoor_sparse", "outdoor_dense", "outdoor_sparse", "long_dense", "long_sparse"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=Path, default=Path("runs"))
    args = parser.parse_args()
    for name in ORDER:
        path = args.runs / f"compare_{name}" / "comparison.json"
        if not path.is_file():
            print(f"### {name}\n\n(not run)\n")
            continue
        comparison = json.loads(path.read_text())
        meta = comparison["_meta"]
        summary = {k: v for k, v in comparison.items() if not k.startswith("_")}
        print(comparison_markdown(name, summary, meta["trials"], meta))
        cal = meta["icp_calibration"]
        if cal.get("mode") == "unavailable":
            cal_text = f"ICP calibration unavailable ({cal['reason']}): no ICP factor entered the graph"
        else:
            cal_text = (
                f"ICP noise: {cal['mode']} (held-out NEES mean {cal['test_nees_mean']:.2f}, "
                f"{100 * cal['test_nees_chi2_p95_fraction']:.0f} % under the χ²(6) 95 % quantile; raw Open3D NEES "
                f"{cal['raw_test_nees_mean']:.3g})"
            )
        floor = meta.get("map_accuracy_true_poses_rms_m")
        floor_text = f" Map floor (the same points at the true poses): {1000 * floor:.1f} mm RMS." if floor else ""
        print(
            f"Wall time {meta['wall_time_s']:.0f} s on {meta['workers']} workers "
            f"(calibration {meta['calibration_s']:.0f} s); "
            f"ICP is {100 * meta['icp_share_of_trial_time']:.0f} % of the trials' compute. {cal_text}.{floor_text}\n"
        )


if __name__ == "__main__":
    main()
