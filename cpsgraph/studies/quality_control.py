"""Monte Carlo of the quality control on simulated campaigns: the global test's false-alarm rate
and the distribution of w on clean logs; blunders injected into logs (a range, an azimuth, two
swapped target names, a child that moved between being shot from two stops) and whether data
snooping finds and removes them.

Run the full figures with ``python -m cpsgraph.studies.quality_control --trials 400``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import stats

from cpsgraph.campaign import kinds
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.campaign.ties import Tie
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import DEFAULT_ALPHA, Component, Observation, adjust, w_correlations
from cpsgraph.estimation.snooping import robust_solve, robustified, solve_with_quality_control
from cpsgraph.estimation.solve import NotConvergedError, Solution, solve_built
from cpsgraph.geometry import predict_shot, wrap_angle
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import SimulatedCampaign, simulate

logger = logging.getLogger(__name__)

# Three children: 5 degrees of freedom a cycle, enough to *locate* a blunder.  With the paper's two
# children (2 a cycle) the test detects blunders but the w of four components are equal to 0.1 %
# (one condition ties them), so no test can tell which of them is wrong (see the note).
THREE_CHILDREN = ((6.0, 12.0), (6.0, -12.0), (15.0, 0.0))
TWO_CHILDREN = ((6.0, 12.0), (6.0, -12.0))
BLUNDER_KINDS = ("range", "azimuth", "swap", "moved")
RANGE_BLUNDER_M = 0.5
AZIMUTH_BLUNDER_RAD = 0.01
CHILD_MOVE_M = 0.3
ROBUST_CHOICES = ("huber", "cauchy", "gnc")
SEPARABLE_RHO = 0.99  # |correlation| of two w above which no test tells the two components apart


def qc_scenario(
    seed: int, n_stops: int = 12, children: tuple[tuple[float, float], ...] = THREE_CHILDREN
) -> ScenarioConfig:
    return ScenarioConfig.model_validate(
        {
            "name": "qc",
            "seed": seed,
            "terrain": {
                "slope_x": 0.05,
                "slope_y": 0.02,
                "undulation_amplitude_m": 0.3,
                "undulation_wavelength_m": 60.0,
            },
            "route": {"waypoints_xy_m": [(0.0, 0.0), (1000.0, 0.0)], "step_m": 10.0, "n_stops": n_stops},
            "formation": {
                "children": [
                    {"name": f"c{i + 1}", "forward_m": fwd, "left_m": left} for i, (fwd, left) in enumerate(children)
                ]
            },
        }
    )


@dataclass
class Injected:
    log: CampaignLog
    shots: list[int]  # the shots made wrong
    components: list[int]  # their wrong components (all three for a swap or a moved child)


def _redundant_shots(campaign: SimulatedCampaign) -> list[int]:
    """Shots whose target is shot more than once (a target shot once has redundancy 0)."""
    log = campaign.log
    counts: dict[str, int] = {}
    for t in log.shot_target:
        counts[t] = counts.get(t, 0) + 1
    return [i for i, t in enumerate(log.shot_target) if counts[t] > 1]


def inject(campaign: SimulatedCampaign, kind: str, rng: np.random.Generator, shot: int | None = None) -> Injected:
    """A copy of the campaign's log with one blunder of ``kind``."""
    log = copy.deepcopy(campaign.log)
    candidates = _redundant_shots(campaign)
    i = int(rng.choice(candidates)) if shot is None else shot
    sign = float(rng.choice([-1.0, 1.0]))
    if kind == "range":
        log.shots_rae[i, 0] += sign * RANGE_BLUNDER_M
        return Injected(log, [i], [0])
    if kind == "azimuth":
        log.shots_rae[i, 1] = wrap_angle(log.shots_rae[i, 1] + sign * AZIMUTH_BLUNDER_RAD)
        return Injected(log, [i], [1])
    if kind == "swap":  # the target names of two shots of one stop exchanged
        station = log.shot_station[i]
        partners = [
            j
            for j in candidates
            if j != i and log.shot_station[j] == station and log.shot_target[j] != log.shot_target[i]
        ]
        j = int(rng.choice(partners))
        log.shot_target[i], log.shot_target[j] = log.shot_target[j], log.shot_target[i]
        return Injected(log, [i, j], [0, 1, 2])
    if kind == "moved":  # the child moved before this shot: the point it reports is elsewhere
        station, target = log.shot_station[i], log.shot_target[i]
        T = campaign.T_world_station[station]
        p = campaign.p_world_point[target]
        heading = rng.uniform(-math.pi, math.pi)
        moved = p + CHILD_MOVE_M * np.array([math.cos(heading), math.sin(heading), 0.0])
        yaw = T.rotation().yaw()
        noise = log.shots_rae[i] - predict_shot(T.translation(), yaw, p)
        noise[1] = wrap_angle(noise[1])
        log.shots_rae[i] = predict_shot(T.translation(), yaw, moved) + noise
        log.shots_rae[i, 1] = wrap_angle(log.shots_rae[i, 1])
        return Injected(log, [i], [0, 1, 2])
    raise ValueError(f"unknown blunder kind {kind!r}: {', '.join(BLUNDER_KINDS)}")


def false_alarm_study(
    trials: int, alpha: float = DEFAULT_ALPHA, first_seed: int = 1000, n_stops: int = 12
) -> dict[str, float]:
    """Clean logs: the global test's rejection rate, and the pooled w (mean, std, KS p-value)."""
    rejected = 0
    pooled: list[float] = []
    every: list[float] = []
    dof = 0
    rng = np.random.default_rng(first_seed)
    for k in range(trials):
        campaign = simulate(qc_scenario(first_seed + k, n_stops))
        built = build_graph(campaign.log)
        solution = solve_built(built)
        adjustment = adjust(built, solution.values, alpha=alpha)
        dof = adjustment.dof
        rejected += not adjustment.global_test.passed
        # The KS test takes one w per trial (a random component): w of one adjustment are correlated.
        w = [c.w for c in adjustment.components if math.isfinite(c.w)]
        pooled.append(w[int(rng.integers(len(w)))])
        every.extend(w)
    w_arr, w_all = np.array(pooled), np.array(every)
    rate = rejected / trials
    return {
        "trials": trials,
        "alpha": alpha,
        "dof": dof,
        "false_alarm_rate": rate,
        "mc_std_error": math.sqrt(alpha * (1 - alpha) / trials),
        "w_mean_all": float(w_all.mean()),
        "w_std_all": float(w_all.std(ddof=1)),
        "n_w_all": len(w_all),
        "w_ks_pvalue_one_per_trial": float(stats.kstest(w_arr, "norm").pvalue),
    }


def _sigmas_from(clean: Solution, solution: Solution) -> float:
    """Distance of the last stop from the clean solution, in the clean solution's σ (Mahalanobis)."""
    last = clean.stations[-1]
    d = solution.position(last) - clean.position(last)
    return float(math.sqrt(d @ np.linalg.solve(clean.covariance(last)[:3, :3], d)))


def _located(injected: Injected, kind: str, hypothesis: dict[str, object] | None) -> tuple[bool, bool]:
    """(strict, or an inseparable partner): the first adapted hypothesis names the wrong shot(s);
    for a moved child also the other shot of its target (the whole-shot tests of a target shot
    twice are identical, so "the target moved between these two stops" is all the data can say)."""
    if hypothesis is None:
        return False, False
    log = injected.log
    wrong_rows = {log.shot_rows[s] for s in injected.shots}
    rows = set(hypothesis["rows"])  # type: ignore[arg-type]
    if kind == "swap":  # the same two names exchanged at the other stop that shoots both fits exactly as well
        strict = hypothesis["kind"] == "swap" and rows == wrong_rows
        partners = [set(pair) for pair in hypothesis.get("inseparable_rows", [])]  # type: ignore[union-attr]
        return strict, strict or (hypothesis["kind"] == "swap" and wrong_rows in partners)
    strict = bool(rows & wrong_rows)
    targets = {log.shot_target[s] for s in injected.shots}
    partner = strict or (kind == "moved" and bool(set(hypothesis["targets"]) & targets))  # type: ignore[arg-type]
    return strict, partner


def blunder_trial(
    seed: int,
    kind: str,
    n_stops: int = 12,
    robust: bool = False,
    robust_as_before: bool = False,
    baseline: bool = True,
) -> dict[str, object]:
    """One campaign, one blunder: test verdict, whether the blunder has the largest |w|, what the
    DIA (--snoop) identifies first, whether the solution recovers (global test passes and the last
    stop is within 3σ of the clean solution); the same for one-component snooping, and with
    ``robust`` the last stop's distance (σ) for least squares and every --robust choice."""
    campaign = simulate(qc_scenario(seed, n_stops))
    rng = np.random.default_rng(seed)
    clean = solve_built(build_graph(campaign.log))
    injected = inject(campaign, kind, rng)
    built = build_graph(injected.log)
    try:
        least_squares = solve_built(built)
        converged = True
    except NotConvergedError as exc:  # detected already: the least squares has no optimum to test
        least_squares, converged = Solution(built, "batch", exc.values, 0.0, 0), False
    first = adjust(built, least_squares.values)
    if not converged:
        first.global_test.passed = False
    wrong = {(s, c) for s in injected.shots for c in injected.components}
    worst = first.suspected[0] if first.suspected else None
    largest = worst is not None and worst.key in wrong
    snooped = solve_with_quality_control(built, snoop=True)
    hypotheses = snooped.adjustment.hypotheses
    located, located_or_partner = _located(injected, kind, hypotheses[0] if hypotheses else None)
    one_at_a_time = None
    if baseline:
        try:
            one_at_a_time = solve_with_quality_control(built, snoop=True, hypotheses=("component",))
        except NotConvergedError:  # no single removal gives a network that converges: not recovered
            one_at_a_time = None
    removed = one_at_a_time.adjustment.removed if one_at_a_time else []
    removed_first = bool(removed) and removed[0]["row"] in {injected.log.shot_rows[s] for s in injected.shots}
    distance = _sigmas_from(clean, snooped.solution)
    out: dict[str, object] = {
        "seed": seed,
        "kind": kind,
        "test_failed": not first.global_test.passed,
        "largest_w": largest,
        "removed_first": removed_first,
        "first_hypothesis": hypotheses[0]["kind"] if hypotheses else "none",
        "located": located,
        "located_or_partner": located_or_partner,
        "n_hypotheses": len(hypotheses),
        "passed_after": snooped.adjustment.global_test.passed,
        "last_stop_sigmas_from_clean": distance,
        "recovered": snooped.adjustment.global_test.passed and distance < 3.0,
    }
    if baseline:
        out["one_at_a_time_recovered"] = bool(
            one_at_a_time is not None
            and one_at_a_time.adjustment.global_test.passed
            and _sigmas_from(clean, one_at_a_time.solution) < 3.0
        )
    logger.info("trial %s", json.dumps(out))
    if robust:
        out["sigmas_least_squares"] = _sigmas_from(clean, least_squares)
        for method in ROBUST_CHOICES:
            out[f"sigmas_{method}"] = _sigmas_from(clean, robust_solve(built, method, least_squares))  # type: ignore[arg-type]
    if robust_as_before:  # the first --robust: from the sequential start, LM's 100 iterations
        for method in ("huber", "cauchy"):
            out[f"sigmas_{method}_as_before"] = _sigmas_from(clean, solve_built(robustified(built, method)))  # type: ignore[arg-type]
    if robust:
        logger.info("robust %s", json.dumps(out))
    return out


def with_bias(log: CampaignLog, observation: Observation, component: str, bias: float) -> CampaignLog:
    """A copy of ``log`` with ``bias`` (the component's unit) added to one observation's component:
    a shot's kind (the registry says where the log keeps it) or a tie's value."""
    if observation.is_tie:
        ties = list(log.ties)
        t = ties[observation.index]
        value = t.value + bias
        ties[observation.index] = dataclasses.replace(t, value=value if t.kind.is_length else float(wrap_angle(value)))
        return dataclasses.replace(log, ties=ties)
    entry = kinds.kind(component)
    return entry.with_value(log, observation.index, float(entry.values(log)[observation.index]) + bias)


# Ties of the study's logs with ties (:func:`with_ties`): a levelled height difference between the
# children's points of consecutive stops, a digital level over ~20 m with one turning point
# (0.3 mm per station, sqrt(2) of it); and one GNSS (network RTK) vector from the first child point
# to the last, 8 mm horizontal / 15 mm vertical per axis (a receiver's typical datasheet, 1 sigma).
LEVEL_SIGMA_M = 0.0005
GNSS_SIGMA_M = (0.008, 0.008, 0.015)


def with_ties(campaign: SimulatedCampaign, seed: int = 0) -> CampaignLog:
    """The campaign's log with height differences and one GNSS vector between its children's true
    points, plus noise of those sigmas (``ties.csv``, rows numbered as written): a log with ties for the studies."""
    rng = np.random.default_rng(seed)
    truth = campaign.p_world_point
    points = list(dict.fromkeys(t for t in campaign.log.shot_target if t in truth))
    ties: list[Tie] = []
    for a, b in zip(points[:-1], points[1:], strict=True):
        dh = float(truth[b][2] - truth[a][2] + rng.normal(0.0, LEVEL_SIGMA_M))
        ties.append(Tie(len(ties), "height_difference", a, b, dh, LEVEL_SIGMA_M, row=len(ties) + 2))
    number = len(ties)
    d = truth[points[-1]] - truth[points[0]]
    for axis, sigma in enumerate(GNSS_SIGMA_M):
        value = float(d[axis] + rng.normal(0.0, sigma))
        ties.append(Tie(number, f"vector_{'xyz'[axis]}", points[0], points[-1], value, sigma, row=len(ties) + 2))
    return dataclasses.replace(copy.deepcopy(campaign.log), ties=ties)


def mdb_trial(
    seed: int,
    size_in_mdb: float,
    n_stops: int = 12,
    prepare: Callable[[SimulatedCampaign], CampaignLog] | None = None,
    pick: Callable[[Component], bool] | None = None,
) -> dict[str, object]:
    """A bias of ``size_in_mdb`` times its own MDB on one random component (of redundancy > 0.05).
    detected: the global test fails; found: the DIA's first adapted hypothesis is that component
    (a one-component hypothesis); in_hypothesis: or a whole-shot hypothesis containing it;
    found_or_inseparable: or a component whose w the tests cannot tell from it (|ρ| >= 0.99).
    ``prepare``: the log to test made from the simulated campaign (e.g. with horizontal distances,
    :func:`with_ties`); ``pick``: only components it accepts are biased (e.g. a tie's)."""
    campaign = simulate(qc_scenario(seed, n_stops))
    clean_log = campaign.log if prepare is None else prepare(campaign)
    rng = np.random.default_rng(seed + 7)
    built = build_graph(clean_log)
    values = solve_built(built).values
    clean = adjust(built, values)
    eligible = [c for c in clean.components if c.redundancy > 0.05 and (pick is None or pick(c))]
    target = eligible[int(rng.integers(len(eligible)))]
    sign = float(rng.choice([-1.0, 1.0]))
    log = with_bias(clean_log, target.observation, target.component, sign * size_in_mdb * target.mdb)
    biased = build_graph(log)
    first = adjust(biased, solve_built(biased).values)
    snooped = solve_with_quality_control(biased, snoop=True)
    hypotheses = snooped.adjustment.hypotheses
    h = hypotheses[0] if hypotheses else None
    on_row = h is not None and h["file"] == target.observation.file and target.row in h["rows"]  # type: ignore[operator]
    found = on_row and h["kind"] == "component" and h["component"] == target.component  # type: ignore[index]
    in_hypothesis = found or (on_row and h["kind"] == "shot")  # type: ignore[index]
    partner = in_hypothesis
    if h is not None and h["kind"] == "component" and not in_hypothesis:
        rho = w_correlations(built, values, clean.components.index(target))
        j = next(
            k
            for k, c in enumerate(clean.components)
            if c.observation.file == h["file"] and c.row == h["rows"][0] and c.component == h["component"]  # type: ignore[index]
        )
        partner = bool(abs(rho[j]) >= SEPARABLE_RHO)
    result = {
        "seed": seed,
        "size_in_mdb": size_in_mdb,
        "component": target.component,
        "file": target.observation.file,
        "redundancy": target.redundancy,
        "detected": not first.global_test.passed,
        "found": found,
        "in_hypothesis": in_hypothesis,
        "found_or_inseparable": partner,
        "n_hypotheses": len(hypotheses),
    }
    logger.info("mdb %s", json.dumps(result))
    return result


# Swapped names: every robust solve stays tens of km off, and Huber takes 500+ LM iterations (30 s) on
# them; the comparison is measured on the first ROBUST_SWAP_TRIALS of those trials only.
ROBUST_SWAP_TRIALS = 20
ROBUST_TRIALS = 100  # trials of each kind with the --robust comparison
AS_BEFORE_TRIALS = 40  # trials of each kind (not swaps) that also run the first --robust, for the diagnosis


def blunder_study(
    trials: int,
    first_seed: int = 2000,
    n_stops: int = 12,
    robust_trials: int = ROBUST_TRIALS,
    kinds: tuple[str, ...] = BLUNDER_KINDS,
    baseline: bool = True,
) -> dict[str, dict[str, float]]:
    """Every kind of blunder on the same seeds; the --robust comparison on the first
    ``robust_trials`` of them (Huber on Python factors is the slow part)."""
    out: dict[str, dict[str, float]] = {}
    for kind in kinds:
        n_robust = min(trials, robust_trials, ROBUST_SWAP_TRIALS if kind == "swap" else trials)
        before = 0 if kind == "swap" else min(n_robust, AS_BEFORE_TRIALS)
        results = [
            blunder_trial(first_seed + k, kind, n_stops, k < n_robust, k < before, baseline) for k in range(trials)
        ]
        shares = (
            "test_failed",
            "largest_w",
            "located",
            "located_or_partner",
            "passed_after",
            "recovered",
        ) + (("removed_first", "one_at_a_time_recovered") if baseline else ())
        out[kind] = {key: float(np.mean([r[key] for r in results])) for key in shares}
        out[kind]["within_3_sigma"] = float(np.mean([r["last_stop_sigmas_from_clean"] < 3.0 for r in results]))
        for first in ("component", "shot", "swap", "none"):
            out[kind][f"first_is_{first}"] = float(np.mean([r["first_hypothesis"] == first for r in results]))
        if n_robust:
            out[kind]["robust_trials"] = n_robust
            for method in ("least_squares", *ROBUST_CHOICES):
                d = np.array([r[f"sigmas_{method}"] for r in results[:n_robust]])
                out[kind][f"median_sigmas_{method}"] = float(np.median(d))
                out[kind][f"within_3_sigma_{method}"] = float(np.mean(d < 3.0))
        for method in ("huber", "cauchy") if before else ():
            d = np.array([r[f"sigmas_{method}_as_before"] for r in results[:before]])
            out[kind][f"median_sigmas_{method}_as_before"] = float(np.median(d))
            out[kind][f"within_3_sigma_{method}_as_before"] = float(np.mean(d < 3.0))
        if before:
            d = np.array([r["sigmas_least_squares"] for r in results[:before]])
            out[kind]["median_sigmas_least_squares_first_trials"] = float(np.median(d))
            out[kind]["as_before_trials"] = before
        out[kind]["trials"] = trials
    return out


def mdb_study(
    trials: int,
    sizes: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0),
    first_seed: int = 3000,
    ties: bool = False,
) -> dict[str, dict[str, float]]:
    """:func:`mdb_trial` over seeds; ``ties``: on logs with ties (:func:`with_ties`), biasing tie parts."""
    prepare = (lambda campaign: with_ties(campaign, campaign.scenario.seed)) if ties else None
    pick = (lambda c: c.observation.is_tie) if ties else None
    out = {}
    for size in sizes:
        results = [mdb_trial(first_seed + k, size, prepare=prepare, pick=pick) for k in range(trials)]
        keys = ("detected", "found", "in_hypothesis", "found_or_inseparable", "n_hypotheses")
        out[f"{size:g}_mdb"] = {key: float(np.mean([r[key] for r in results])) for key in keys}
        out[f"{size:g}_mdb"]["trials"] = trials
    return out


def two_children_correlation(seed: int = 1, n_stops: int = 12) -> dict[str, float]:
    """The paper's two children: the largest |ρ| between the w of a random shot component and the
    other components (the condition that ties them makes blunders inseparable), and the share of
    components with a partner above SEPARABLE_RHO."""
    campaign = simulate(qc_scenario(seed, n_stops, children=TWO_CHILDREN))
    built = build_graph(campaign.log)
    values = solve_built(built).values
    a = adjust(built, values)
    partnered, largest = 0, []
    for k, c in enumerate(a.components):
        if c.redundancy <= 1e-6:
            continue
        rho = np.abs(w_correlations(built, values, k))
        rho[k] = 0.0
        largest.append(float(np.nanmax(rho)))
        partnered += largest[-1] >= SEPARABLE_RHO
    return {
        "dof_per_stop": a.dof / n_stops,
        "components_with_redundancy": len(largest),
        "median_largest_abs_rho": float(np.median(largest)),
        "min_largest_abs_rho": float(np.min(largest)),
        "share_with_inseparable_partner": partnered / len(largest),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--trials", type=int, default=400)
    parser.add_argument("--part", choices=("all", "false_alarm", "blunders", "mdb", "two_children"), default="all")
    parser.add_argument("--robust-trials", type=int, default=ROBUST_TRIALS, help="blunder trials with --robust runs")
    parser.add_argument("--kinds", default=",".join(BLUNDER_KINDS), help="blunder kinds, comma-separated")
    parser.add_argument("--sizes", default="1,1.5,2,3,4,5", help="biases in MDB for the mdb part, comma-separated")
    parser.add_argument("--no-baseline", action="store_true", help="skip one-component-at-a-time snooping")
    parser.add_argument("--ties", action="store_true", help="mdb part: logs with ties, biases on tie parts")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")  # one JSON line per trial on stderr
    for noisy in ("cpsgraph.estimation", "cpsgraph.sim"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    parts = {
        "false_alarm": lambda: false_alarm_study(args.trials),
        "blunders": lambda: blunder_study(
            args.trials // 2,
            robust_trials=args.robust_trials,
            kinds=tuple(args.kinds.split(",")),
            baseline=not args.no_baseline,
        ),
        "mdb": lambda: mdb_study(
            args.trials // 2, sizes=tuple(float(x) for x in args.sizes.split(",")), ties=args.ties
        ),
        "two_children": two_children_correlation,
    }
    chosen = parts if args.part == "all" else {args.part: parts[args.part]}
    print(json.dumps({name: run() for name, run in chosen.items()}, indent=2))


if __name__ == "__main__":
    main()
