"""How much an ICP link knows beside CPS: the calibrated ICP factor's heading sigma against CPS's own
marginal sigma of the same relative heading, for every accepted link of consecutive scans.

    .venv/bin/python experiments/diagnose_icp_information.py compare_outdoor_dense 0,1

(trial indices: seeds 1000 + k, as ``cpsgraph compare``). Used for the CPS + ICP diagnosis in
experiments/README.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gtsam
import numpy as np

from cpsgraph.registration.icp import register
from cpsgraph.studies.compare import calibrate, load_compare
from cpsgraph.studies.compare_methods import Trial, TrialJob

HERE = Path(__file__).resolve().parent


def heading_sigmas(name: str, trials: list[int]) -> np.ndarray:
    """(CPS relative-heading sigma, ICP factor heading sigma) in rad per accepted link."""
    loaded = load_compare(HERE / f"{name}.yaml")
    calibration, why = calibrate(loaded, np.random.default_rng(loaded.config.seed))
    if calibration is None:
        raise SystemExit(f"{name}: ICP could not be calibrated ({why})")
    rows = []
    for k in trials:
        job = TrialJob(
            loaded.mapping,
            loaded.scene,
            loaded.terrain,
            loaded.config.seed + k,
            loaded.config.icp,
            calibration,
            ("cps",),
            None,
        )
        trial = Trial.simulate(job)
        solution, _, _ = trial.cps(False)
        marginals = gtsam.Marginals(solution.built.graph, solution.values)
        pairs = zip(trial.stations[:-1], trial.stations[1:], trial.scans_body[:-1], trial.scans_body[1:], strict=True)
        for a, b, scan_a, scan_b in pairs:
            T_a_b = np.linalg.inv(solution.pose(a).matrix()) @ solution.pose(b).matrix()
            registration = register(scan_b, scan_a, T_a_b, loaded.config.icp)
            if not registration.accepted:
                continue
            J = marginals.jointMarginalCovariance([solution.built.keys[a], solution.built.keys[b]]).fullMatrix()
            cps_var = J[2, 2] + J[8, 8] - 2 * J[2, 8]  # tangent [rot; trans]: yaw of b minus yaw of a (level poses)
            rows.append((np.sqrt(cps_var), np.sqrt(calibration.covariance_for(registration)[2, 2])))
    return np.array(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("setting", help="a compare config of this folder, e.g. compare_outdoor_dense")
    parser.add_argument("trials", help="comma-separated trial indices, e.g. 0,1")
    args = parser.parse_args()
    rows = heading_sigmas(args.setting, [int(k) for k in args.trials.split(",")])
    cps, icp = np.median(rows, axis=0) * 1e6
    print(
        f"{args.setting}: {len(rows)} accepted links; median CPS relative-heading sigma {cps:.0f} urad, "
        f"ICP factor heading sigma {icp:.0f} urad; median ratio ICP / CPS {np.median(rows[:, 1] / rows[:, 0]):.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
