"""Relative precision at scale: 1e5 pairs on a 1000-cycle log, against GTSAM's joint marginals.

    python benchmarks/bench_relative_precision.py [--cycles 1000] [--pairs 100000] [--check 30]

Timed first: the standard pairs alone (every consecutive stop, every stop to the first: what
``cpsgraph solve`` always computes).  Then pairs: the standard ones, then random pairs of stops and points up to
``--pairs`` (seeded).  Timed: :func:`cpsgraph.estimation.relative_precision.relative_precision`
(design, GTSAM multifrontal QR, selected inversion, the sparse solves, the ellipses).  Checked:
``--check`` pairs (consecutive, to the first, random) against ``gtsam.Marginals.jointMarginalCovariance``
(GTSAM's own Cholesky of the same graph) -- the 95 % semi-axes to 1e-9 m.
"""

from __future__ import annotations

import argparse
import json
import time

import gtsam
import numpy as np
from bench_solve import campaign_for

from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.relative_precision import relative_precision, standard_pairs
from cpsgraph.estimation.solve import solve_built


def world_jacobian(solution, name: str) -> np.ndarray:  # noqa: ANN001
    if solution.is_station(name):
        return np.hstack([np.zeros((3, 3)), solution.values.atPose3(solution.built.keys[name]).rotation().matrix()])
    return np.eye(3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cycles", type=int, default=1000)
    parser.add_argument("--pairs", type=int, default=100_000)
    parser.add_argument("--check", type=int, default=30)
    args = parser.parse_args()
    campaign = campaign_for(args.cycles)
    built = build_graph(campaign.log)
    solution = solve_built(built)
    pairs = standard_pairs(solution.stations)
    start = time.perf_counter()
    relative_precision(built, solution.values, pairs)
    standard_s = time.perf_counter() - start
    names = solution.stations + solution.points
    rng = np.random.default_rng(7)
    while len(pairs) < args.pairs:
        i, j = rng.choice(len(names), 2, replace=False)
        pairs.append((names[i], names[j], "random"))
    start = time.perf_counter()
    rp = relative_precision(built, solution.values, pairs)
    elapsed = time.perf_counter() - start
    marginals = gtsam.Marginals(built.graph, solution.values)
    check = sorted(set(np.linspace(0, len(pairs) - 1, args.check).astype(int).tolist()))
    worst_axis, worst_cov = 0.0, 0.0
    from cpsgraph.estimation.relative_precision import ellipse_axes

    for i in check:
        a, b, _ = pairs[i]
        S = marginals.jointMarginalCovariance(gtsam.KeyVector([built.keys[a], built.keys[b]])).fullMatrix()
        M = np.hstack([-world_jacobian(solution, a), world_jacobian(solution, b)])
        C = M @ S @ M.T
        a95, b95, _ = ellipse_axes(C[:2, :2][None])
        worst_axis = max(worst_axis, abs(float(a95[0]) - rp.a95_m[i]), abs(float(b95[0]) - rp.b95_m[i]))
        worst_cov = max(worst_cov, float(np.abs(C - rp.covariance_xyz[i]).max()))
    print(
        json.dumps(
            {
                "cycles": args.cycles,
                "unknowns": len(names),
                "standard_pairs": 2 * args.cycles - 1,
                "standard_pairs_s": round(standard_s, 3),
                "pairs": len(pairs),
                "relative_precision_s": round(elapsed, 3),
                "checked_pairs": len(check),
                "max_axis_difference_m": worst_axis,
                "max_covariance_difference_m2": worst_cov,
                "n_exceeding_alta": int((~rp.passed).sum()),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
