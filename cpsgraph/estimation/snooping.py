"""Acting on the quality control: Baarda's data snooping (remove, re-adjust, repeat) and robust
down-weighting of the shot components with GTSAM's M-estimators.

Both replace a shot's factor by per-shot ``CustomFactor``s built on the same shot model as the
quality control (:data:`cpsgraph.estimation.quality.SHOT_MODELS`), so a removed component is
exactly one row less in the adjustment, whatever factor the graph used for the full shot.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from functools import partial
from typing import Literal

import gtsam
import numpy as np

from cpsgraph.errors import CpsError, GraphError
from cpsgraph.estimation import kinds
from cpsgraph.estimation.build import BuiltGraph, build_graph
from cpsgraph.estimation.factors import void_factor
from cpsgraph.estimation.gnc import gnc_tls
from cpsgraph.estimation.quality import (
    DEFAULT_ALPHA,
    DEFAULT_ALPHA_W,
    POWER_BETA,
    SHOT_MODELS,
    Adjustment,
    Component,
    Key,
    Observation,
    ShotModel,
    _height_to_add,
    adjust,
    b_method_critical,
    shot_factor_ids,
    shot_frame,
    shot_keys,
    shot_rows,
    target_heights,
)
from cpsgraph.estimation.quantiles import chi2_ppf, norm_ppf
from cpsgraph.estimation.shot_sets import shot_set_factor, void_set_factor
from cpsgraph.estimation.solve import NotConvergedError, Solution, lm_params, solve_built
from cpsgraph.estimation.ties import tie_set_factor, void_tie_factor
from cpsgraph.geometry import FloatArray
from cpsgraph.progress import check_stop, progress_bar

logger = logging.getLogger(__name__)

Robust = Literal["huber", "cauchy", "gnc"]
# Tuning constants on the whitened residual for 95 % efficiency under Gaussian noise
# (Huber 1981; Holland & Welsch 1977): Huber 1.345, Cauchy 2.3849.  "gnc": graduated non-convexity
# with the truncated-least-squares loss (Yang et al. 2020; GTSAM's loop, cpsgraph/estimation/gnc.py),
# whole observations (a shot, its horizontal distance, a tie set) as factors, inlier threshold the
# χ²(dim) quantile at GNC_INLIER_PROBABILITY.
ROBUST_K = {"huber": 1.345, "cauchy": 2.3849, "gnc": float("nan")}
GNC_INLIER_PROBABILITY = 0.999  # measured on 20 range/azimuth blunders: 0.9 and 0.99 reject more good shots
# Measured (docs/quality_control.md): a Huber solve from a blunder-corrupted start needs 100-500 LM
# iterations (IRLS converges linearly); the least-squares default of 100 stopped it half-way.
ROBUST_MAX_ITERATIONS = 2000
Hypotheses = tuple[str, ...]
ALL_HYPOTHESES: Hypotheses = ("component", "shot", "swap")
# Two hypotheses whose statistics agree to this (relative) are the same one: equal in the linear
# theory, they differ by the solver's convergence (measured 5e-6 at LM's relative tolerance 1e-10).
INSEPARABLE_REL = 1e-4
MAX_TRIED = 5  # hypotheses tried, best first, when adapting the better ones leaves a rank-deficient network


def _components_callback(
    model: ShotModel,
    measured: FloatArray,
    height_m: float,
    keep: tuple[int, ...],
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list | None,
) -> FloatArray:
    keys = this.keys()
    p = np.asarray(values.atPoint3(keys[1]), float) + np.array([0.0, 0.0, height_m])
    error, H_pose, H_point = model(values.atPose3(keys[0]), p, measured)
    rows = list(keep)
    if not rows:  # every component removed: a row with no information keeps the factor slot
        if H is not None:
            H[0] = np.zeros((1, 6))
            H[1] = np.zeros((1, 3))
        return np.zeros(1)
    if H is not None:
        H[0] = np.ascontiguousarray(H_pose[rows])
        H[1] = np.ascontiguousarray(H_point[rows])
    return np.ascontiguousarray(error[rows])


def component_factor(
    built: BuiltGraph, shot: int, keep: tuple[int, ...], robust: Robust | None = None
) -> gtsam.CustomFactor:
    """A factor on the shot's (station, target) keys for the components ``keep`` (0 range, 1
    azimuth, 2 elevation), optionally with a robust noise model."""
    log = built.log
    keys = shot_keys(built, shot)
    sigmas = np.asarray(log.shot_sigmas_rae[shot], float)[list(keep)] if keep else np.ones(1)
    noise = _robust_noise(robust, sigmas)
    measured = np.nan_to_num(np.asarray(log.shots_rae[shot], float))
    model = SHOT_MODELS[shot_frame(built)]
    height = _height_to_add(built, shot, keys, target_heights(built))
    return gtsam.CustomFactor(noise, keys, partial(_components_callback, model, measured, height, tuple(keep)))


def _robust_noise(robust: Robust | None, sigmas: FloatArray) -> gtsam.noiseModel.Base:
    noise: gtsam.noiseModel.Base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, float))
    if robust is not None:
        estimator = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}[robust]
        noise = gtsam.noiseModel.Robust.Create(estimator.Create(ROBUST_K[robust]), noise)
    return noise


def _copy(built: BuiltGraph, values: gtsam.Values) -> BuiltGraph:
    graph = gtsam.NonlinearFactorGraph()
    for f in range(built.graph.size()):
        graph.add(built.graph.at(f))
    updates = [(list(ids), list(names)) for ids, names in built.updates]
    return dataclasses.replace(built, graph=graph, initial=values, updates=updates)


def measured_components(built: BuiltGraph, shot: int) -> list[int]:
    """The polar-shot components (range, azimuth, elevation) shot ``shot`` measured: the rows of its
    shot factor.  Every kind it measured (the horizontal distance too) is :func:`measured_kinds`."""
    return [k.index for k in kinds.SHOT_RAE if kinds.is_measured(k.values(built.log)[shot])]


def measured_kinds(built: BuiltGraph, shot: int) -> list[int]:
    """Every kind shot ``shot`` measured (registry indices): what removing the whole shot removes."""
    return kinds.measured_kinds(built.log, shot)


def without(built: BuiltGraph, excluded: set[Key], values: gtsam.Values) -> BuiltGraph:
    """A copy of the graph with the components ``excluded`` (their :data:`quality.Key`: (shot,
    component) pairs, tie observations) removed, starting from ``values``; factors are shared, only
    the touched observations' factors are new."""
    out = _copy(built, values)
    ids = shot_factor_ids(built)
    shots = {k for k in excluded if not isinstance(k, Observation)}
    in_set = built.set_of_shot
    _without_set_parts(built, out, {k for k in shots if k[0] in in_set})
    shots = {k for k in shots if k[0] not in in_set}
    for shot in sorted({s for s, _ in shots}):
        keep = tuple(c for c in measured_components(built, shot) if (shot, c) not in excluded)
        out.graph.replace(ids[shot], component_factor(built, shot, keep))
    _without_parts(built, out, shots)
    ties = {k.index for k in excluded if isinstance(k, Observation)}
    if ties:
        _without_ties(built, out, ties)
    return out


def _without_set_parts(built: BuiltGraph, out: BuiltGraph, removed: set[tuple[int, int]]) -> None:
    """Each touched correlated shot set's factor rebuilt over its kept parts (their marginal), or a
    row with no information where none is left."""
    for number, f in built.shot_set_factor_index.items():
        shot_set = built.log.shot_sets[number]
        if removed.isdisjoint(shot_set.parts):
            continue
        kept = [p for p in shot_set.parts if p not in removed]
        factor = shot_set_factor(built, shot_set, kept) if kept else void_set_factor(list(built.graph.at(f).keys()))
        out.graph.replace(f, factor)


def _without_ties(built: BuiltGraph, out: BuiltGraph, removed: set[int]) -> None:
    """Each touched tie set's factor rebuilt over its kept parts (their marginal), or a row with no
    information where none is left."""
    log = built.log
    for number, members in built.tie_members.items():
        if removed.isdisjoint(members):
            continue
        f = built.tie_factor_index[number]
        kept = [i for i in members if i not in removed]
        factor = (
            tie_set_factor(log.ties, members, log.tie_covariance, built.keys, keep=kept)
            if kept
            else void_tie_factor(list(built.graph.at(f).keys()))
        )
        out.graph.replace(f, factor)


def _without_parts(built: BuiltGraph, out: BuiltGraph, excluded: set[tuple[int, int]]) -> None:
    """Removed parts (the horizontal distance...: one factor each) leave a row with no information in
    their slot; kept ones of touched shots are put back (a parts-only shot's slot is its first part's)."""
    touched = {s for s, _ in excluded}
    for (shot, k), f in built.part_factor_index.items():
        if shot in touched:
            keys = shot_keys(built, shot)
            out.graph.replace(f, void_factor(*keys) if (shot, k) in excluded else built.graph.at(f))


def robustified(built: BuiltGraph, robust: Robust) -> BuiltGraph:
    """A copy whose every shot component is its own factor with a robust noise model (so a blunder
    in one component does not down-weight the other two)."""
    if robust not in ROBUST_K:
        raise GraphError(f"--robust must be one of {', '.join(ROBUST_K)}, not {robust!r}")
    out = _copy(built, built.initial)
    update_of = {f: k for k, (ids, _) in enumerate(out.updates) for f in ids}
    in_set = built.set_of_shot  # a correlated set stays one factor under its covariance (not robust)
    for shot, f in enumerate(shot_factor_ids(built)):
        if shot in in_set:
            continue
        components = measured_components(built, shot)
        out.graph.replace(f, component_factor(built, shot, tuple(components[:1]), robust))
        for c in components[1:]:
            out.updates[update_of[f]][0].append(out.graph.size())
            out.graph.add(component_factor(built, shot, (c,), robust))
    for (shot, k), f in built.part_factor_index.items():  # each part its own factor, robust
        entry = kinds.KINDS[k]
        value, sigma = built.log.shot_parts[entry.name][shot]
        noise = _robust_noise(robust, np.array([sigma]))
        factor = kinds.part_model(entry).factor(*shot_keys(built, shot), float(value), 1.0, noise)
        out.graph.replace(f, factor)
    return out


@dataclasses.dataclass
class QualityControlled:
    """A solution with its adjustment statistics (after snooping or robust down-weighting)."""

    solution: Solution
    adjustment: Adjustment
    robust: Robust | None = None


def robust_solve(built: BuiltGraph, robust: Robust, least_squares: Solution) -> Solution:
    """The robust solution: Huber/Cauchy from the least-squares solution and from the sequential
    start (which carries a blunder unaveraged down the chain), the lower robust cost kept; GNC from
    the least-squares solution."""
    start = time.perf_counter()
    if robust == "gnc":
        return _gnc_solve(built, least_squares.values, start)
    solving = robustified(built, robust)
    params = lm_params()
    params.setMaxIterations(ROBUST_MAX_ITERATIONS)
    # Both starts, the lower robust cost kept: the start picks a non-convex loss's basin (measured:
    # Cauchy better from least squares for range blunders, from the sequential start for azimuths),
    # and LM can stall at the least-squares optimum (a Gama network: 0 iterations, cost 380 vs 151).
    best: tuple[float, gtsam.Values, int] | None = None
    for initial in (least_squares.values, solving.initial):
        optimizer = gtsam.LevenbergMarquardtOptimizer(solving.graph, initial, params)
        try:
            values = optimizer.optimize()
        except RuntimeError as exc:
            raise GraphError(f"robust ({robust}) solve failed: {exc}") from None
        cost = solving.graph.error(values)
        if best is None or cost < best[0]:
            best = (cost, values, optimizer.iterations())
    assert best is not None
    return Solution(solving, "batch", best[1], time.perf_counter() - start, best[2])


def observation_factor_ids(built: BuiltGraph) -> set[int]:
    """Index in ``built.graph`` of every factor that carries observations: each shot's own factor, its
    separate horizontal-distance factor, each tie set's and correlated shot set's factor (every other factor is a prior,
    a pin, or a prism or setup tie held by a tight sigma)."""
    ids = set(shot_factor_ids(built)) | set(built.part_factor_index.values()) | set(built.tie_factor_index.values())
    return ids | set(built.shot_set_factor_index.values())


def _gnc_solve(built: BuiltGraph, initial: gtsam.Values, start: float) -> Solution:
    """GNC-TLS (cpsgraph/estimation/gnc.py: GTSAM's loop over the product's own factors, since
    GTSAM's GncOptimizer cannot clone a Python CustomFactor) from the least-squares solution; the
    observation factors may be rejected, the rest are known inliers."""
    observations = sorted(observation_factor_ids(built))  # GNC may reject these; the rest are known inliers
    dims = {key: 6 if built.is_station(name) else 3 for name, key in built.keys.items()}
    try:
        found = gnc_tls(built.graph, initial, observations, dims, lm_params(), GNC_INLIER_PROBABILITY)
    except RuntimeError as exc:
        raise GraphError(f"--robust gnc failed: {str(exc).strip().splitlines()[0]}") from None
    logger.info(
        "GNC: %d of %d observation factors rejected (weight < 0.5) in %d iterations",
        int((found.weights[observations] < 0.5).sum()),
        len(observations),
        found.iterations,
    )
    return Solution(built, "batch", found.values, time.perf_counter() - start, found.iterations)


@dataclasses.dataclass
class _State:
    """Where the DIA stands: the log as adapted (swaps applied), its graph, the removed components."""

    built: BuiltGraph
    excluded: set[Key]
    solution: Solution
    adjustment: Adjustment


def _adapt(
    state: _State,
    built: BuiltGraph,
    excluded: set[Key],
    start: gtsam.Values | None,
    method: str,
    alpha: float,
    alpha_w: float,
) -> _State:
    graph = (
        without(built, excluded, start if start is not None else built.initial)
        if excluded
        else (built if start is None else dataclasses.replace(built, initial=start))
    )
    solution = solve_built(graph, method)  # type: ignore[arg-type]
    adjustment = adjust(built, solution.values, alpha=alpha, alpha_w=alpha_w, excluded=frozenset(excluded))
    return _State(built, excluded, solution, adjustment)


def _linear_candidates(adjustment: Adjustment, hypotheses: Hypotheses) -> list[tuple[str, list[int], float, float]]:
    """Linear hypotheses whose test statistic exceeds its B-method critical value, largest ratio
    first: one component (w², q = 1) and whole shots (T_q, q = measured components, q > 1)."""
    out: list[tuple[str, list[int], float, float]] = []
    if "component" in hypotheses:
        for k, c in enumerate(adjustment.components):
            if c.flagged:
                out.append(("component", [k], c.w * c.w, (c.w / adjustment.critical_w) ** 2))
    if "shot" in hypotheses:
        out.extend(
            ("shot", list(t.components), t.statistic, t.ratio) for t in adjustment.shots if t.q > 1 and t.ratio > 1
        )
    return sorted(out, key=lambda h: -h[3])


def _first_adaptable(
    state: _State, candidates: list[tuple[str, list[int], float, float]], method: str, alpha: float, alpha_w: float
) -> tuple[str, list[Component], float, _State] | None:
    """Adapt the best candidate whose removal leaves the network determined (up to MAX_TRIED)."""
    for kind, indices, statistic, _ in candidates[:MAX_TRIED]:
        components = [state.adjustment.components[k] for k in indices]
        trial = state.excluded | {c.key for c in components}
        try:
            return (
                kind,
                components,
                statistic,
                _adapt(state, state.built, trial, state.solution.values, method, alpha, alpha_w),
            )
        except GraphError as exc:  # the next hypothesis, as a surveyor would
            logger.info("DIA: removing %s leaves %s", components[0].identity(), exc)
            reason = "rank-deficient" if "rank-deficient" in str(exc) else "without a converging solve"
            state.adjustment.notes.append(
                f"not removed (the network would be {reason}): row {components[0].row} "
                + ", ".join(c.component for c in components)
            )
    return None


def _swapped(built: BuiltGraph, i: int, j: int) -> BuiltGraph:
    log = built.log
    targets = list(log.shot_target)
    targets[i], targets[j] = targets[j], targets[i]
    return build_graph(dataclasses.replace(log, shot_target=targets), built.model)


def _vtpv(graph: BuiltGraph, method: str) -> tuple[float, Solution]:
    solution = solve_built(graph, method)  # type: ignore[arg-type]
    return 2.0 * graph.graph.error(solution.values), solution


def _best_swaps(state: _State, shot: int, method: str) -> list[tuple[float, int, int]]:
    """Exchange the target names of every pair of shots of the stations that shoot the suspected
    shot's target (its whole-shot test cannot tell it from the target's other shots), re-adjust from
    the sequential start of the exchanged log; the pair of least vᵀPv first, then those that fit
    as well (the same two names exchanged at the other stop that shoots both: the same network up
    to the two points' labels)."""
    log = state.built.log
    target = log.shot_target[shot]
    stations = {log.shot_station[k] for k in range(log.n_shots) if log.shot_target[k] == target}
    found: list[tuple[float, int, int]] = []
    for station in sorted(stations):
        shots = [k for k in range(log.n_shots) if log.shot_station[k] == station]
        for a, i in enumerate(shots):
            for j in shots[a + 1 :]:
                if log.shot_target[i] == log.shot_target[j]:
                    continue
                try:
                    swapped = _swapped(state.built, i, j)
                    graph = without(swapped, state.excluded, swapped.initial) if state.excluded else swapped
                    vtpv, _ = _vtpv(graph, method)
                except CpsError:
                    continue
                if math.isfinite(vtpv):
                    found.append((vtpv, i, j))
    found.sort()
    return [f for f in found if found and f[0] <= found[0][0] * (1 + INSEPARABLE_REL) + INSEPARABLE_REL]


def _describe_tie(c: Component, statistic: float, critical: float) -> dict[str, object]:
    """A removed tie part as a hypothesis (its ties.csv row; ``station`` / ``targets``: its points)."""
    return {
        "kind": "component",
        "file": c.observation.file,
        "rows": [c.row],
        "station": c.station,
        "targets": [c.target],
        "statistic": float(statistic),
        "q": 1,
        "critical": float(critical),
    }


def _describe(
    state: _State, kind: str, shots: list[int], statistic: float, q: int, critical: float
) -> dict[str, object]:
    log = state.built.log
    rows = shot_rows(state.built)
    out: dict[str, object] = {
        "kind": kind,
        "file": "shots.csv",
        "rows": [rows[s] for s in shots],
        "station": log.shot_station[shots[0]],
        "targets": [log.shot_target[s] for s in shots],
        "statistic": float(statistic),
        "q": int(q),
        "critical": float(critical),
    }
    if kind == "shot":  # the other shots of the same target: exactly the same test when shot twice
        target = log.shot_target[shots[0]]
        tests = {t.shot: t.statistic for t in state.adjustment.shots}
        out["inseparable_rows"] = [
            rows[k]
            for k in range(log.n_shots)
            if k != shots[0]
            and log.shot_target[k] == target
            and k in tests
            and abs(tests[k] - statistic) <= INSEPARABLE_REL * max(1.0, statistic)
        ]
    return out


def solve_with_quality_control(
    built: BuiltGraph,
    method: str = "batch",
    *,
    alpha: float = DEFAULT_ALPHA,
    alpha_w: float = DEFAULT_ALPHA_W,
    snoop: bool = False,
    robust: Robust | None = None,
    max_removals: int | None = None,
    hypotheses: Hypotheses = ALL_HYPOTHESES,
) -> QualityControlled:
    """Solve, adjust; with ``snoop`` run the DIA procedure (Teunissen, "Testing theory"): while the
    global test fails (detection), identify the hypothesis of largest test statistic over its
    B-method critical value -- one component (w², q = 1), a whole shot (T_q, q = its measured
    components), or, when adapting the best of those does not pass the global test, two shots of
    one station whose target names were exchanged -- and adapt (remove the components, or exchange
    the names back), re-adjust, repeat.  Each removed component is in ``removed``, each adapted
    hypothesis in ``hypotheses``.  ``hypotheses=("component",)`` is Baarda's one-at-a-time snooping."""
    try:
        least_squares = solve_built(built, method)  # type: ignore[arg-type]
        unconverged = None
    except NotConvergedError as exc:
        if not snoop or robust:
            raise
        # Gross errors can keep the least squares from converging at all (two names swapped at a stop
        # of a 12-stop network: LM and QR Gauss-Newton find no descent from the sequential start):
        # the DIA screens from where it stopped, and only an adapted network that converges is a result.
        unconverged = exc
        least_squares = Solution(built, method, exc.values, 0.0, 0)  # type: ignore[arg-type]
    solution = robust_solve(built, robust, least_squares) if robust else least_squares
    adjustment = adjust(built, solution.values, alpha=alpha, alpha_w=alpha_w)
    if unconverged is not None:
        adjustment.global_test.passed = False  # a screening, not a test
    state = _State(built, set(), solution, adjustment)
    dia = _Dia(state)
    if snoop and state.adjustment.global_test.passed is False:
        with progress_bar() as bar:  # each step can take long: Gama's zoltan-test_3d_dms (126 flagged) ~50 s
            task = bar.add_task(dia.description(), total=None)
            while dia.state.adjustment.global_test.passed is False and dia.step(
                hypotheses, method, alpha, alpha_w, max_removals
            ):
                bar.update(task, description=dia.description(), advance=1)
    state, removed, adapted, linear_removals = dia.state, dia.removed, dia.adapted, dia.linear_removals
    if unconverged is not None and state.solution is least_squares:
        raise unconverged  # nothing adapted: still no answer
    if state.adjustment.global_test.passed and linear_removals:
        _verify_removals(state, linear_removals, method, alpha, alpha_w)
    state.adjustment.removed = removed
    state.adjustment.hypotheses = adapted
    if adapted:  # the test as it stood before the DIA (a screening when the least squares had not converged)
        state.adjustment.before_snooping = adjustment.test_block() | {"converged": unconverged is None}
    return QualityControlled(state.solution, state.adjustment, robust)


@dataclasses.dataclass
class _Dia:
    """The DIA's state between steps: the adapted network, and what was removed or adapted so far."""

    state: _State
    removed: list[dict[str, object]] = dataclasses.field(default_factory=list)
    adapted: list[dict[str, object]] = dataclasses.field(default_factory=list)
    linear_removals: list[tuple[dict[str, object], set[Key]]] = dataclasses.field(default_factory=list)

    def description(self) -> str:
        return f"data snooping: {len(self.adapted)} adapted, sigma0 {self.state.adjustment.sigma0:.3g}"

    def step(self, hypotheses: Hypotheses, method: str, alpha: float, alpha_w: float, max_removals: int | None) -> bool:
        """Identify the hypothesis of largest statistic and adapt it; False when none is left to adapt."""
        check_stop()
        if max_removals is not None and len(self.adapted) >= max_removals:
            return False
        state = self.state
        tried = _first_adaptable(state, _linear_candidates(state.adjustment, hypotheses), method, alpha, alpha_w)
        if tried is None:
            return False
        kind, components, statistic, linear = tried
        shot = components[0].shot  # None: a tie's part (no swap, no other shots of its target)
        q = len(components)
        critical = state.adjustment.critical_w**2 if kind == "component" else b_method_critical(q, alpha_w)
        described = (
            _describe(state, kind, [shot], statistic, q, critical)
            if shot is not None
            else _describe_tie(components[0], statistic, critical)
        )
        if kind == "component":
            described["component"] = components[0].component
        swap = None
        if "swap" in hypotheses and shot is not None and _swap_possible(state, shot):
            swap = _accepted_swap(state, shot, linear, method, alpha, alpha_w)
        if swap is not None:
            self.state, described = swap
        else:
            self.removed.extend(c.identity() for c in components)
            self.state = linear
            self.linear_removals.append((described, {c.key for c in components}))
        self.adapted.append(described)
        logger.info("DIA adapted %s", described)
        return True


def _verify_removals(
    state: _State,
    removals: list[tuple[dict[str, object], set[Key]]],
    method: str,
    alpha: float,
    alpha_w: float,
) -> None:
    """External check of each removal in the adapted network: put the removed components back
    alone (every other adaptation kept) and ask whether the network could have detected the
    error they carry -- its estimated size at least the MDB, i.e. the re-inserted test statistic
    (w², or the whole-shot T_q) at least λ0, the non-centrality the tests detect with power β.
    A removal that fails it (the others' removal left it unchecked, or no redundancy to see it)
    makes the result unverifiable: recorded in ``adjustment.unverifiable``, never "passed"."""
    lambda0 = (norm_ppf(1 - alpha_w / 2) + norm_ppf(POWER_BETA)) ** 2
    for described, pairs in removals:
        try:
            back = _adapt(state, state.built, state.excluded - pairs, state.solution.values, method, alpha, alpha_w)
            statistic = _reinserted_statistic(back.adjustment, pairs)
        except CpsError as exc:
            statistic = float("nan")
            logger.info("DIA check of %s: %s", described, exc)
        described["reinserted_statistic"] = statistic if math.isfinite(statistic) else None
        described["detectable"] = bool(math.isfinite(statistic) and statistic >= lambda0)
        if not described["detectable"]:
            state.adjustment.unverifiable.append(
                {
                    "rows": described["rows"],
                    "station": described["station"],
                    "reason": "the adapted network could not have detected the removed error "
                    f"(re-inserted statistic {statistic:.3g} < {lambda0:.3g})",
                }
            )


def _reinserted_statistic(adjustment: Adjustment, pairs: set[Key]) -> float:
    """w² of one re-inserted component, or the whole-shot T_q of a re-inserted shot."""
    indices = [k for k, c in enumerate(adjustment.components) if c.key in pairs]
    if len(indices) == 1:
        w = adjustment.components[indices[0]].w
        return w * w if math.isfinite(w) else float("nan")
    shot = adjustment.components[indices[0]].shot if indices else -1
    test = next((t for t in adjustment.shots if t.shot == shot), None)
    return test.statistic if test is not None else float("nan")


def _swap_possible(state: _State, shot: int) -> bool:
    """The suspected shot's station shoots another target too (a name can have been exchanged)."""
    log = state.built.log
    station = log.shot_station[shot]
    return any(
        log.shot_station[k] == station and log.shot_target[k] != log.shot_target[shot] for k in range(log.n_shots)
    )


def _accepted_swap(
    state: _State, shot: int, linear: _State, method: str, alpha: float, alpha_w: float
) -> tuple[_State, dict[str, object]] | None:
    """The best swap, if it explains the data -- it fits better than the linear adaptation, or it
    passes the global test itself (a relabelling spends no observation, where the linear
    adaptation removes some to fit) -- and its exchanged values are consistent with the data:
    vᵀPv(swap) - vᵀPv(both shots removed) within χ²_{1-α}(q_i + q_j) (when the two shots are the only
    ones that place their points, the swap must pass the global test itself).  Tried even when the linear
    adaptation passes the global test: removing the one elevation that shows two exchanged names
    (the paper's two-child formation) passed it with the chain turned by the swap, 313 m off at
    the last stop; with this rule 31 of 31 single swaps of `simulate default` are undone."""
    swaps = _best_swaps(state, shot, method)
    if not swaps:
        return None
    vtpv, i, j = swaps[0]
    both = state.excluded | {(k, c) for k in (i, j) for c in measured_kinds(state.built, k)}
    q = len(both) - len(state.excluded)
    try:
        swapped = _swapped(state.built, i, j)
        adapted = _adapt(state, swapped, set(state.excluded), None, method, alpha, alpha_w)
    except CpsError:
        return None
    limit = chi2_ppf(1.0 - alpha, q)
    try:
        free, _ = _vtpv(without(state.built, both, state.solution.values), method)
    except CpsError:  # without the two shots the network is not determined: no such comparison
        free = None
    if free is not None and vtpv - free > limit:
        return None
    if (vtpv >= linear.adjustment.vtpv or free is None) and adapted.adjustment.global_test.passed is not True:
        return None
    described = _describe(state, "swap", [i, j], state.adjustment.vtpv - vtpv, q, limit)
    described["vtpv_after"] = float(vtpv)
    rows = shot_rows(state.built)
    described["inseparable_rows"] = [[rows[a], rows[b]] for _, a, b in swaps[1:]]
    return adapted, described
