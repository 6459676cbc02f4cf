"""Quality control (``quality.adjust``) of a 200-stop campaign with and without one loop-closing shot.

The route is a square of 2000 m (step 10 m) that returns to its start; the loop-closing shot is the
last stop shooting the first child point (simulated from the truth with the datasheet's noise).  The
issue asks for the same time within 20 %: the selected inversion on the Bayes tree costs each clique
its size cubed, and one closing shot only widens the cliques along the loop's separator.

    .venv/bin/python benchmarks/bench_qc_loop_closure.py [--stops 200] [--repeats 3]
"""

from __future__ import annotations

import argparse
import copy
import json
import time

import numpy as np

from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import adjust
from cpsgraph.estimation.solve import solve_built
from cpsgraph.geometry import predict_shot, wrap_angle
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import SimulatedCampaign, simulate
from cpsgraph.studies.quality_control import qc_scenario


def loop_scenario(n_stops: int, seed: int = 1) -> ScenarioConfig:
    side = n_stops * 10.0 / 4.0
    data = qc_scenario(seed, n_stops).model_dump()
    data["route"]["waypoints_xy_m"] = [(0.0, 0.0), (side, 0.0), (side, side), (0.0, side), (0.0, 0.0)]
    return ScenarioConfig.model_validate(data)


def with_closing_shot(campaign: SimulatedCampaign, seed: int = 2) -> tuple[object, float]:
    """The log plus one shot from the last stop to the first shot's target; its length (m)."""
    log = copy.deepcopy(campaign.log)
    last, first_point = log.shot_station[-1], log.shot_target[0]
    T = campaign.T_world_station[last]
    z = predict_shot(T.translation(), T.rotation().yaw(), campaign.p_world_point[first_point])
    sigma = np.array(log.shot_sigmas_rae[-1], float)
    z = z + np.random.default_rng(seed).normal(size=3) * sigma
    z[1] = wrap_angle(z[1])
    closed = log.with_shots(list(range(log.n_shots)) + [log.n_shots - 1])
    closed.shot_target[-1] = first_point
    closed.shots_rae[-1], closed.shot_sigmas_rae[-1] = z, sigma
    return closed, float(z[0])


def time_adjust(log: object, repeats: int) -> dict[str, float]:
    built = build_graph(log)  # type: ignore[arg-type]
    values = solve_built(built).values
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        a = adjust(built, values)
        times.append(time.perf_counter() - start)
    return {"adjust_s": min(times), "dof": a.dof, "components": len(a.components), "sigma0": a.sigma0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stops", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    campaign = simulate(loop_scenario(args.stops))
    closed, length_m = with_closing_shot(campaign)
    open_ = time_adjust(campaign.log, args.repeats)
    loop = time_adjust(closed, args.repeats)
    result = {
        "stops": args.stops,
        "closing_shot_m": length_m,
        "open": open_,
        "closed": loop,
        "ratio": loop["adjust_s"] / open_["adjust_s"],
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
