"""Speed of read_log + solve + last covariance against an all-C++ GTSAM graph, in one run.

Peer: the same campaign as a graph built directly from in-memory arrays with GTSAM's C++
``BearingRangeFactor3D`` (equivalent noise; building it is timed), started from the same initial
values (computed outside its timing), solved by one LM run / one iSAM2 update per parent stop, then the marginal
of the last stop.  Ours: ``read_log`` from disk + ``solve`` + ``covariance(last)`` (initialisation
included).  Also the Python ``CustomFactor`` reference model, at the smallest size.

    python benchmarks/bench_solve.py [--cycles 250 1000 4000] [--repeats 3] [--clock wall|cpu] [--no-reference]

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, nargs="+", default=[250, 1000, 4000])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall")
    parser.add_argument("--no-reference", action="store_true", help="skip the slow CustomFactor reference run")
    args = parser.parse_args()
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
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
