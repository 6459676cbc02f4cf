"""Reliability by design (issue 21): why a CPS dance's azimuths have almost no redundancy, what a crew's
additions reach, and what ``--snoop`` locates before and after them.

1. Open ground, two children, eight 20 m legs (no scene): the smallest redundancy of each component kind by
   the product's quality control (``quality.adjust``) with the children on opposite sides of the stops (the
   planner's formation) and both ahead subtending an angle, at 20-300 m.
2. A planned campaign (``cpsgraph plan`` on the scene, the reduced search of run_plan_replan.py): the plan and
   every addition the planner tries for a reliability constraint (``additions.reliability_options``: 1-6
   landmark prisms, a third and fourth child, children holding still 2 or 3 parent moves so that every child
   point is shot from 3 or 4 stops - backsights -, combinations) - smallest redundancy per kind, share of
   azimuths at 0.2 or more, largest MDB effect, duration.
3. ``--snoop`` on ``--trials`` seeded runs of the plan and of the addition with the highest smallest
   redundancy: one +0.5 m range or 0.01 rad azimuth blunder a run (``studies.quality_control.inject``), the
   share the global test detects and the share whose first adapted hypothesis names the wrong shot (located).

    .venv/bin/python experiments/run_plan_reliability.py [--scene outdoor_building] [--trials 200]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from cpsgraph.io.atomic import atomic_path  # noqa: E402

LEG_M = 20.0
N_CYCLES = 8


def open_ground_case(placement: str, distance_m: float, angle_deg: float = 0.0) -> dict:
    """Two children per cycle at ``distance_m``: opposite sides of the move's end, or both ahead ``angle_deg`` apart."""
    from cpsgraph.sim.scenario import ScenarioConfig
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.studies.planner.dance import planned_dance
    from cpsgraph.studies.planner.reliability import predicted_reliability

    if placement == "opposite":
        offsets = [(0.0, distance_m), (0.0, -distance_m)]
    else:
        half = np.radians(angle_deg / 2)
        offsets = [
            (distance_m * np.cos(half), distance_m * np.sin(half)),
            (distance_m * np.cos(half), -distance_m * np.sin(half)),
        ]
    children = [
        {"name": f"child{j + 1}", "stops_xy_m": [[LEG_M * (k + 1) + f, left] for k in range(N_CYCLES)]}
        for j, (f, left) in enumerate(offsets)
    ]
    scenario = ScenarioConfig.model_validate(
        {
            "name": "open",
            "route": {"stops_xy_m": [[LEG_M * k, 0.0] for k in range(N_CYCLES + 1)]},
            "formation": {"children": children},
            "dance": planned_dance(N_CYCLES, ["child1", "child2"], set()),
            "noise": False,
        }
    )
    s = predicted_reliability(simulate(scenario)).summary()
    return {"placement": placement, "distance_m": distance_m, "angle_deg": angle_deg} | {
        "min_redundancy_by_component": s["min_redundancy_by_component"],
        "mean_redundancy": s["mean_redundancy"],
    }


def reliability_row(label: str, campaign, duration_s: float) -> dict:  # noqa: ANN001 (a SimulatedCampaign)
    from cpsgraph.studies.planner.reliability import predicted_reliability

    rel = predicted_reliability(campaign)
    az = rel.redundancy[[i for i, k in enumerate(rel.component) if k == "azimuth"]]
    s = rel.summary()
    return {
        "variant": label,
        "campaign_duration_s": duration_s,
        "dof": s["dof"],
        "n_components": s["n_components"],
        "min_redundancy_by_component": s["min_redundancy_by_component"],
        "azimuth_median_redundancy": float(np.median(az)),
        "azimuth_share_at_least_0.2": float(np.mean(az >= 0.2)),
        "max_mdb_effect_m": s["max_mdb_effect_m"],
    }


def component_statistics(campaign) -> dict[tuple[str, str, str], tuple[float, float, float]]:  # noqa: ANN001
    """(station, target, component) -> (redundancy, MDB, sigma) of a noise-free campaign, by ``quality.adjust``
    (the geometry's, not the noise's: the same for every seeded run of the dance)."""
    from cpsgraph.estimation.quality import adjust
    from cpsgraph.estimation.solve import solve

    solution = solve(campaign.log)
    return {
        (c.station, c.target, c.component): (c.redundancy, c.mdb, c.sigma)
        for c in adjust(solution.built, solution.values).components
    }


def snoop_summary(kind: str, per_trial: list[dict]) -> dict:
    """Shares detected / located, and located by the blunder component's redundancy (below / at least 0.2)."""
    n = len(per_trial)
    out = {"kind": kind, "trials": n}
    out["detected"] = sum(t["detected"] for t in per_trial) / n
    out["located"] = sum(t["located"] for t in per_trial) / n
    for name, keep in (("r_below_0.2", lambda r: r < 0.2), ("r_at_least_0.2", lambda r: r >= 0.2)):
        part = [t for t in per_trial if keep(t["redundancy"])]
        out[f"located_{name}"] = {"trials": len(part), "located": sum(t["located"] for t in part) / max(len(part), 1)}
    named = [t["named"] for t in per_trial if not t["located"]]
    out["not_located_named"] = {k: named.count(k) for k in sorted(set(named))}
    out["blunder_over_mdb_median"] = float(np.median([t["blunder_over_mdb"] for t in per_trial]))
    return out


def snoop_study(scenario, sight, trials: int, kind: str, stats: dict) -> tuple[dict, list[dict]]:  # noqa: ANN001
    """``trials`` seeded runs with one blunder each; the summary and one record a trial (the blunder's shot,
    its component's redundancy and MDB in ``stats``, detected, located, what the first hypothesis named)."""
    from cpsgraph.estimation.build import build_graph
    from cpsgraph.estimation.snooping import solve_with_quality_control
    from cpsgraph.estimation.solve import NotConvergedError
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.studies.quality_control import AZIMUTH_BLUNDER_RAD, RANGE_BLUNDER_M, inject

    size = {"range": RANGE_BLUNDER_M, "azimuth": AZIMUTH_BLUNDER_RAD}[kind]
    per_trial = []
    for k in range(trials):
        campaign = simulate(scenario, line_of_sight=sight, seed=3000 + k)
        injected = inject(campaign, kind, np.random.default_rng(3000 + k))
        shot = injected.shots[0]
        wrong = {injected.log.shot_rows[s] for s in injected.shots}
        key = (injected.log.shot_station[shot], injected.log.shot_target[shot], kind)
        r, mdb, _ = stats.get(key, (float("nan"),) * 3)
        record = {
            "seed": 3000 + k,
            "shot_row": int(injected.log.shot_rows[shot]),
            "station": key[0],
            "target": key[1],
            "redundancy": float(r),
            "blunder_over_mdb": float(size / mdb),
        }
        try:
            # Only the first adapted hypothesis is scored, and the DIA adapts one hypothesis at a time, so stopping
            # after it gives the same first hypothesis; measured: on the small hall's constrained plan the DIA then
            # went on to adapt 5-11 more hypotheses (25-40 s a trial, mostly swap searches; the clean runs' global
            # test below says why).
            result = solve_with_quality_control(build_graph(injected.log), snoop=True, max_removals=1)
        except NotConvergedError:  # no adapted network converges: detected, not located
            per_trial.append(record | {"detected": True, "located": False, "named": "not converged"})
            continue
        hypotheses = result.adjustment.hypotheses  # adapted only when the global test failed (detection)
        detected = bool(hypotheses) or result.adjustment.global_test.passed is False
        located = bool(hypotheses) and bool(set(hypotheses[0]["rows"]) & wrong)
        named = "nothing" if not hypotheses else located_text(hypotheses[0], injected.log, shot)
        per_trial.append(record | {"detected": detected, "located": located, "named": named})
    return snoop_summary(kind, per_trial), per_trial


def false_alarm_study(scenario, sight, trials: int) -> dict:  # noqa: ANN001 (ScenarioConfig, a sight test)
    """The same seeded runs without a blunder: the share whose global test fails (the DIA would adapt a hypothesis
    where there is no blunder), and the median vTPv / dof."""
    from cpsgraph.estimation.quality import adjust
    from cpsgraph.estimation.solve import solve
    from cpsgraph.sim.simulate import simulate

    failed, ratio = 0, []
    for k in range(trials):
        solution = solve(simulate(scenario, line_of_sight=sight, seed=3000 + k).log)
        adjustment = adjust(solution.built, solution.values)
        failed += adjustment.global_test.passed is False
        ratio.append(adjustment.vtpv / max(adjustment.dof, 1))
    return {
        "kind": "none",
        "trials": trials,
        "global_test_failed": failed / trials,
        "vtpv_over_dof_median": float(np.median(ratio)),
    }


def located_text(hypothesis: dict, log, shot: int) -> str:  # noqa: ANN001 (a CampaignLog)
    """What the first adapted hypothesis named, against the blunder's shot."""
    if log.shot_rows[shot] in hypothesis["rows"]:
        return "the shot"
    same_target = hypothesis["targets"][0] == log.shot_target[shot]
    same_station = hypothesis["station"] == log.shot_station[shot]
    where = "same target" if same_target else "same station" if same_station else "elsewhere"
    return f"another shot, {where}"


def scene_file(name: str) -> Path:
    """datasets/<name>.yaml; the small test hall (``small_hall``) is the planner tests' scene."""
    if name == "small_hall":
        return HERE.parent / "tests" / "data" / "plan_small_hall.yaml"
    return HERE.parent / "datasets" / f"{name}.yaml"


def planned_variants(name: str, runs: Path) -> tuple[list[tuple[str, object, float, dict]], object]:
    """(label, noise-free campaign, duration, experiment) of the plan and of every addition the planner tries."""
    from run_plan_replan import plan_config

    from cpsgraph.studies.planner.additions import reliability_options
    from cpsgraph.studies.planner.plan import load_plan_config, make_plan

    config = load_plan_config(plan_config(name, runs))
    plan = make_plan(scene_file(name), config, runs / f"reliability_{name}")
    chosen = plan.chosen
    rows = [("plan", chosen.campaign, chosen.duration_s, chosen.experiment)]
    for a in reliability_options(chosen, plan.site, plan.config):
        rows.append((a.text, a.candidate.campaign, a.candidate.duration_s, a.candidate.experiment))
    return rows, plan.site


def snoop_variants(planned: list[dict], which: list[str]) -> list[int]:
    """Row indices of the variants to snoop (``--snoop``); "meeting" falls back to "best" when none meets."""
    smallest = [min(row["min_redundancy_by_component"].values()) for row in planned]
    best = max(range(len(planned)), key=lambda i: smallest[i])
    meeting = [i for i in range(len(planned)) if smallest[i] >= 0.2]
    shortest = min(meeting, key=lambda i: planned[i]["campaign_duration_s"]) if meeting else best
    picks = {"plan": 0, "meeting": shortest, "best": best}
    return list(dict.fromkeys(picks[w] for w in which))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=HERE.parent / "runs")
    parser.add_argument("--out", type=Path, default=HERE / "plan_reliability.json")
    parser.add_argument("--scene", default="outdoor_building")
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument(
        "--snoop",
        nargs="+",
        choices=("plan", "meeting", "best"),
        default=["plan", "meeting"],
        help="variants snooped: the plan, the shortest addition with every redundancy >= 0.2, the one with the "
        "highest smallest redundancy",
    )
    parser.add_argument("--trials-out", type=Path, default=None, help="one record a snoop trial (JSON)")
    parser.add_argument("--no-open-ground", action="store_true", help="skip the open-ground cases")
    args = parser.parse_args(argv)
    args.runs.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(HERE))
    result: dict = {"scene": args.scene}
    if not args.no_open_ground:
        result["open_ground"] = [open_ground_case("opposite", d) for d in (10.0, 20.0, 50.0, 100.0, 300.0)]
        result["open_ground"] += [open_ground_case("ahead", d, a) for a in (30.0, 90.0) for d in (20.0, 100.0)]
        print(json.dumps(result["open_ground"]), flush=True)
    rows, site = planned_variants(args.scene, args.runs)
    result["planned"] = [reliability_row(label, c, t) for label, c, t, _ in rows]
    for row in result["planned"]:
        print(json.dumps(row), flush=True)
    chosen = snoop_variants(result["planned"], args.snoop)
    from cpsgraph.studies.mapping_run import load_mapping_experiment

    result["snoop"] = {}
    trials: dict = {}
    for i in chosen:
        label, campaign, _, experiment = rows[i]
        scenario = load_mapping_experiment(dict(experiment, scene_file=str(site.source.resolve())), None)[0].scenario
        stats = component_statistics(campaign)
        result["snoop"][label], trials[label] = [], {}
        for kind in ("range", "azimuth"):
            t0 = time.perf_counter()
            summary, trials[label][kind] = snoop_study(scenario, site.raycaster.line_of_sight, args.trials, kind, stats)
            result["snoop"][label].append(summary | {"wall_s": round(time.perf_counter() - t0, 1)})
            print(label, json.dumps(result["snoop"][label][-1]), flush=True)
        result["snoop"][label].append(false_alarm_study(scenario, site.raycaster.line_of_sight, args.trials))
        print(label, json.dumps(result["snoop"][label][-1]), flush=True)
        result["snoop"][label].append({"campaign_duration_s": rows[i][2], "extra_duration_s": rows[i][2] - rows[0][2]})
    if args.trials_out is not None:
        with atomic_path(args.trials_out) as tmp:
            tmp.write_text(json.dumps(trials) + "\n")
    with atomic_path(args.out) as tmp:
        tmp.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
