"""Speed of read_log + solve + last covariance against an all-C++ GTSAM graph, in one run.

Peer: the same campaign as a graph built directly from in-memory arrays with GTSAM's C++
``BearingRangeFactor3D`` (equivalent noise; building it is timed), started from the same initial
values (computed outside its timing), solved by one LM run / one iSAM2 update per parent stop, then the marginal
of the last stop.  Ours: ``read_log`` from disk + ``solve`` + ``covariance(last)`` (initialisation
included).  Also the Python ``CustomFactor`` reference model, at the smallest size.

    python benchmarks/bench_solve.py [--cycles 250 1000 4000] [--repeats 3] [--clock wall|cpu] [--no-reference]
        [--qc-cycles 1000 5000 20000] [--qc-reference 1000]

Solve + full quality control (``--qc-cycles``, each size in its own process for its peak RSS): time
and peak memory per size and their growth (log-log slope: 1 = linear); at ``--qc-reference`` cycles
the QC figures (redundancy, w, MDB) against an independent sparse-LU reference (scipy SuperLU on
N = AᵀA: r_i = 1 - a_i N⁻¹ a_iᵀ for every component).

``--clock cpu`` times with the process's CPU time: on this shared 2-core machine the wall clock of one
run swung 0.56-0.75 s for the same C++ LM graph (other engineers' jobs), while GTSAM here runs on one
thread (no TBB), so CPU time is the same work and far less noisy.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np

from cpsgraph import read_log, solve, write_log
from cpsgraph.estimation import factors
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.solve import batch_marginals, isam2_params, lm_params
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import simulate


def campaign_for(cycles: int, slope_x: float = 0.03):
    config = ScenarioConfig.model_validate(
        {
            "name": f"bench{cycles}",
            "seed": 5,
            "terrain": {"slope_x": slope_x},
            "route": {"waypoints_xy_m": [[0, 0], [10.0 * cycles, 0]], "step_m": 10.0, "n_stops": cycles + 1},
            "formation": {
                "children": [
                    {"name": "c1", "forward_m": 10, "left_m": 50},
                    {"name": "c2", "forward_m": 10, "left_m": -50},
                ]
            },
        }
    )
    return simulate(config)


def peer_graph(log, guess, keys):
    """All-C++ graph from arrays (what a user would write by hand with GTSAM's built-in factors)."""
    graph = gtsam.NonlinearFactorGraph()
    first = next(iter(log.control.values()))
    graph.add(
        gtsam.PriorFactorPose3(
            keys[first.name],
            gtsam.Pose3(gtsam.Rot3.Yaw(first.yaw_rad), first.xyz_m),
            gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-7, 1e-7, 1e-7, 1e-6, 1e-6, 1e-6])),
        )
    )
    per_update = []
    for run in guess.update_order:
        ids = []
        for i in run.shot_indices:
            z, s = log.shots_rae[i], log.shot_sigmas_rae[i]
            u, noise = factors.level_shot_noise(z, s)
            ids.append(graph.size())
            graph.add(gtsam.BearingRangeFactor3D(keys[run.station], keys[log.shot_target[i]], u, float(z[0]), noise))
        if run.station != first.name:
            ids.append(graph.size())
            graph.add(
                gtsam.AttitudeFactorPose3(
                    keys[run.station], factors.UNIT_Z, gtsam.noiseModel.Isotropic.Sigma(2, 1e-7), factors.UNIT_Z
                )
            )
        per_update.append(ids)
    per_update[0].insert(0, 0)
    return graph, per_update


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
clock = CLOCKS["wall"]


def best_of(repeats: int, fn):
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append(clock() - start)
    return min(times)


def best_of_pair(repeats: int, ours, peer) -> tuple[float, float]:
    """Best of ``repeats`` for each, ours and the peer alternating: under the shifting load of a shared
    machine (load average 2-23 on 2 cores during one evening) blocks of one then the other saw
    different loads, e.g. the same C++ iSAM2 graph at 0.29 s in one run and 0.47 s in the next."""
    ours_s, peer_s = [], []
    for _ in range(repeats):
        ours_s.append(best_of(1, ours))
        peer_s.append(best_of(1, peer))
    return min(ours_s), min(peer_s)


def bench(cycles: int, repeats: int, with_reference: bool) -> dict:
    campaign = campaign_for(cycles)
    log = campaign.log
    last = campaign.parent_stops[-1]
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = write_log(log, Path(tmp) / "log")
        built = build_graph(log, "fast")
        initial = built.initial
        new_keys = []
        for _factor_ids, names in built.updates:
            new_keys.append([built.keys[n] for n in names])

        def ours_batch():
            solution = solve(read_log(log_dir), "batch")
            solution.covariance(last)

        def ours_isam2():
            solution = solve(read_log(log_dir), "isam2")
            solution.covariance(last)

        def peer_batch():
            graph, _ = peer_graph(log, built.guess, built.keys)
            values = gtsam.LevenbergMarquardtOptimizer(graph, initial, lm_params()).optimize()
            batch_marginals(graph, values).marginalCovariance(built.keys[last])  # Cholesky, QR if it fails

        def peer_isam2():
            graph, per_update = peer_graph(log, built.guess, built.keys)
            isam = gtsam.ISAM2(isam2_params())
            for ids, keys in zip(per_update, new_keys, strict=True):
                g = gtsam.NonlinearFactorGraph()
                for i in ids:
                    g.add(graph.at(i))
                v = gtsam.Values()
                for k in keys:
                    v.insert(k, initial.atPose3(k) if gtsam.Symbol(k).chr() == ord("x") else initial.atPoint3(k))
                isam.update(g, v)
            isam.marginalCovariance(built.keys[last])

        row = {"cycles": cycles, "shots": log.n_shots}
        row["ours_batch_s"], row["peer_batch_s"] = best_of_pair(repeats, ours_batch, peer_batch)
        row["ours_isam2_s"], row["peer_isam2_s"] = best_of_pair(repeats, ours_isam2, peer_isam2)
        row["batch_ratio"] = row["ours_batch_s"] / row["peer_batch_s"]
        row["isam2_ratio"] = row["ours_isam2_s"] / row["peer_isam2_s"]
        if with_reference:

            def reference_batch():
                solution = solve(read_log(log_dir), "batch", model="reference")
                solution.covariance(last)

            row["reference_custom_factor_batch_s"] = best_of(1, reference_batch)
            row["reference_ratio"] = row["reference_custom_factor_batch_s"] / row["peer_batch_s"]
    return row


def qc_one(cycles: int, reference: bool) -> dict:
    """Solve + adjust (the quality control of every ``cpsgraph solve``) at ``cycles``; this process's
    peak RSS; with ``reference``, the largest difference of r, w and MDB from a sparse-LU reference."""
    import resource

    from cpsgraph.estimation.quality import adjust, design
    from cpsgraph.estimation.solve import solve_built

    log = campaign_for(cycles).log
    start = time.perf_counter()
    built = build_graph(log, "fast")
    solution = solve_built(built, "batch")
    solved = time.perf_counter()
    adjustment = adjust(built, solution.values)
    row = {
        "cycles": cycles,
        "components": len(adjustment.components),
        "solve_s": solved - start,
        "qc_s": time.perf_counter() - solved,
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
    }
    if reference:
        row.update(_qc_reference_differences(design(built, solution.values), adjustment))
    return row


def _qc_reference_differences(D, adjustment) -> dict:  # noqa: ANN001
    """r_i = 1 - a_i N⁻¹ a_iᵀ from SuperLU (column-scaled N, 256 right-hand sides at a time)."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    A = D.A.tocsc()
    N = (A.T @ A).tocsc()
    scale = 1.0 / np.sqrt(N.diagonal())
    lu = splu((sp.diags(scale) @ N @ sp.diags(scale)).tocsc(), permc_spec="MMD_AT_PLUS_A")
    n_comp = len(adjustment.components)
    rows = A.tocsr()[:n_comp]
    r = np.empty(n_comp)
    for lo in range(0, n_comp, 256):
        block = rows[lo : lo + 256].toarray().T * scale[:, None]
        r[lo : lo + 256] = 1.0 - np.einsum("ij,ij->j", block, lu.solve(block))
    ours = np.array([c.redundancy for c in adjustment.components])
    w_ref = np.array([c.residual / c.sigma for c in adjustment.components]) / np.sqrt(r)
    w = np.array([c.w for c in adjustment.components])
    mdb_ref = np.array([c.sigma for c in adjustment.components]) * np.sqrt(17.0 / r)  # ratio only
    mdb = np.array([c.mdb for c in adjustment.components])
    return {
        "max_abs_r_diff": float(np.abs(ours - r).max()),
        "max_abs_w_diff": float(np.abs(w - w_ref).max()),
        "max_rel_mdb_diff": float(np.abs(mdb / mdb_ref / (mdb[0] / mdb_ref[0]) - 1.0).max()),
        "sum_r_minus_dof": float(ours.sum() - adjustment.dof),
    }


def qc_scaling(sizes: list[int], reference_at: int | None) -> list[dict]:
    import subprocess
    import sys

    rows = []
    for cycles in sizes:
        args = [sys.executable, __file__, "--qc-one", str(cycles)]
        if cycles == reference_at:
            args.append("--qc-with-reference")
        done = subprocess.run(args, capture_output=True, text=True)
        if done.returncode != 0:
            tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
            rows.append({"cycles": cycles, "failed": tail})
            print(json.dumps(rows[-1]), flush=True)
            continue
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    good = [r for r in rows if "failed" not in r]
    print(f"{'cycles':>7} {'components':>10} {'solve s':>8} {'QC s':>8} {'QC ms/cycle':>11} {'peak GB':>8}")
    for r in good:
        print(
            f"{r['cycles']:7d} {r['components']:10d} {r['solve_s']:8.2f} {r['qc_s']:8.2f} "
            f"{1000 * r['qc_s'] / r['cycles']:11.2f} {r['peak_rss_gb']:8.2f}"
        )
    if len(good) >= 2:
        a, b = good[0], good[-1]
        span = np.log(b["cycles"] / a["cycles"])
        print(
            f"growth {a['cycles']}->{b['cycles']} cycles: QC time slope {np.log(b['qc_s'] / a['qc_s']) / span:.2f}, "
            f"solve time slope {np.log(b['solve_s'] / a['solve_s']) / span:.2f}, "
            f"peak memory slope {np.log(b['peak_rss_gb'] / a['peak_rss_gb']) / span:.2f} (1 = linear)"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, nargs="+", default=[250, 1000, 4000])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall")
    parser.add_argument("--no-reference", action="store_true", help="skip the slow CustomFactor reference run")
    parser.add_argument("--qc-cycles", type=int, nargs="*", default=[1000, 5000, 20000])
    parser.add_argument("--qc-reference", type=int, default=1000, help="cycles where QC meets the reference")
    parser.add_argument("--qc-one", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--qc-with-reference", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.qc_one is not None:
        print(json.dumps(qc_one(args.qc_one, args.qc_with_reference)))
        return
    global clock
    clock = CLOCKS[args.clock]
    rows = []
    for c in args.cycles:
        rows.append(bench(c, args.repeats, with_reference=not args.no_reference and c == min(args.cycles)))
        print(json.dumps(rows[-1]), flush=True)
    print(
        f"{'cycles':>7} {'shots':>6} {'ours LM':>9} {'C++ LM':>9} {'ratio':>6} {'ours iSAM2':>10} "
        f"{'C++ iSAM2':>10} {'ratio':>6}"
    )
    for r in rows:
        print(
            f"{r['cycles']:7d} {r['shots']:6d} {r['ours_batch_s']:9.3f} {r['peer_batch_s']:9.3f} "
            f"{r['batch_ratio']:6.2f} "
            f"{r['ours_isam2_s']:10.3f} {r['peer_isam2_s']:10.3f} {r['isam2_ratio']:6.2f}"
        )
    small, big = rows[0], rows[-1]
    growth = big["cycles"] / small["cycles"]
    print(
        f"growth {small['cycles']}->{big['cycles']} cycles (x{growth:g}): ours batch "
        f"x{big['ours_batch_s'] / small['ours_batch_s']:.1f}, "
        f"ours iSAM2 x{big['ours_isam2_s'] / small['ours_isam2_s']:.1f} (linear = x{growth:g})"
    )
    if "reference_ratio" in small:
        print(
            f"reference CustomFactor model at {small['cycles']} cycles: "
            f"{small['reference_custom_factor_batch_s']:.2f} s = "
            f"{small['reference_ratio']:.0f}x the C++ graph"
        )
    qc_rows = qc_scaling(args.qc_cycles, args.qc_reference) if args.qc_cycles else []
    if args.json:
        args.json.write_text(json.dumps({"solve": rows, "quality_control": qc_rows}, indent=2))


if __name__ == "__main__":
    main()
