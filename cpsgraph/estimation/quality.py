"""Quality control of a solved network: the least-squares statistics a survey adjuster reports.

At the optimum the graph is linearised into one whitened design matrix ``A`` (m x n, every row
divided by its a-priori sigma) and whitened residuals ``e``.  Every *shot* contributes one row per
measured component (range, azimuth, elevation), predicted by the shot model of its frame, so each
row is one observation a surveyor can name; every other factor (control priors, attitude, level
pins, odometry, ICP) contributes the rows GTSAM's own linearisation gives.  From these:

* ``vᵀPv = eᵀe`` and ``dof = m - n``; σ0 = √(vᵀPv / dof); the two-sided global test of vᵀPv
  against χ²(dof);
* per component: the redundancy number ``r_i = 1 - a_i N⁻¹ a_iᵀ`` (N = AᵀA), Baarda's
  standardized residual ``w_i = e_i / √r_i``, the minimal detectable bias
  ``MDB_i = σ_i √(λ0 / r_i)`` with ``λ0 = (z_{1-α0/2} + z_β)²`` (Baarda 1968, "A testing procedure
  for use in geodetic networks"), and its external reliability: the largest coordinate shift an
  undetected bias of one MDB causes, ``Δx = N⁻¹ a_iᵀ MDB_i / σ_i``;
* rank deficiency: eliminating the unknowns from the far end of the network towards the datum,
  an unknown whose pivot falls below ``RANK_PIVOT`` (its precision given the unknowns nearer the
  datum, relative to its precision with all others known) is named as under-determined.

New observation kinds plug in through :data:`SHOT_MODELS`: a function that, given the station
pose, the target point and the measured (range, azimuth, elevation), returns the error
(predicted - measured, azimuth wrapped) and its Jacobians wrt the two tangent spaces.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.sparse as sp
from scipy import stats
from scipy.linalg import cho_solve_banded, cholesky_banded

from cpsgraph.errors import GraphError
from cpsgraph.estimation.build import BuiltGraph
from cpsgraph.estimation.factors import hdist_error_and_jacobians, shot_error_and_jacobians
from cpsgraph.geometry import FloatArray, shot_jacobians, wrap_angle

COMPONENTS = ("range", "azimuth", "elevation", "hdistance")  # hdistance: the horizontal distance (format 2)
HDISTANCE = 3
POWER_BETA = 0.8  # Baarda's usual power of the w-test (the β = 0.8)
DEFAULT_ALPHA = 0.05  # global test
DEFAULT_ALPHA_W = 0.001  # per-component w-test (Baarda's B-method value: critical |w| 3.29)
# Pivot (on the unit-diagonal normal matrix, far end of the network eliminated first) below which
# an unknown counts as under-determined.  Measured: RANK_PIVOT_MEASURED
RANK_PIVOT = 1e-4
# A non-shot row whose whitened coefficient exceeds this is a constraint (sigma below 1e-5 m or rad:
# ties, level pins, fixed control at 1e-6 m / 1e-7 rad); shots are observations whatever their sigma.
TIGHT_WHITENED = 1e5
# A non-shot row whose whitened coefficients all stay below this is no equation: a prior of sigma
# above 1 km stands for "free" (the Gama importer's weak prior on a coordinate Gama adjusts).
VOID_WHITENED = 1e-3
_RIDGE = 1e-12  # keeps LU defined on an exact null space (its pivot is then ~1e-12)
_CHUNK = 256  # right-hand sides per triangular solve batch

ShotModel = Callable[[gtsam.Pose3, FloatArray, FloatArray], tuple[FloatArray, FloatArray, FloatArray]]


def instrument_shot_error_and_jacobians(
    T_world_body: gtsam.Pose3, p_world_target: FloatArray, measured_rae: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A shot measured in the stop's tilted body frame: h = shot of R^T (p - t).

    Tangent [ω, v] of T·Exp(ξ): d_body' ≈ d_body + [d_body]× ω - v, so ∂d/∂ω = [d]×, ∂d/∂v = -I."""
    R = T_world_body.rotation().matrix()
    d = R.T @ (np.asarray(p_world_target, float) - T_world_body.translation())
    r = float(np.linalg.norm(d))
    predicted = np.array([r, math.atan2(d[1], d[0]), math.atan2(d[2], math.hypot(d[0], d[1]))])
    error = predicted - np.asarray(measured_rae, float)
    error[1] = wrap_angle(error[1])
    _, _, H_d = shot_jacobians(np.zeros(3), d)
    skew = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    H_pose = np.hstack([H_d @ skew, -H_d])
    return error, H_pose, H_d @ R.T


SHOT_MODELS: dict[str, ShotModel] = {
    "levelled": shot_error_and_jacobians,  # depends on position and yaw only (level or body pose)
    "instrument": instrument_shot_error_and_jacobians,
}


def shot_frame(built: BuiltGraph) -> str:
    return str(getattr(built.log, "shot_frame", "levelled"))


def log_alpha(log: object) -> float | None:
    """The global test's α of ``log.yaml`` (``tests: {alpha: ...}``), if the log has settings."""
    tests = getattr(getattr(log, "settings", None), "tests", None)
    alpha = getattr(tests, "alpha", None)
    return float(alpha) if alpha is not None else None


def target_heights(built: BuiltGraph) -> FloatArray:
    """Prism height above each shot's target point (format 2 logs; 0 otherwise)."""
    h = getattr(built.log, "shot_target_height_m", None)
    return np.zeros(built.log.n_shots) if h is None else np.asarray(h, float)


def _height_to_add(built: BuiltGraph, shot: int, keys: list[int], heights: FloatArray) -> float:
    """The target height, unless the shot's factor already ends on a prism variable (target + height)."""
    return float(heights[shot]) if keys[1] == built.keys[built.log.shot_target[shot]] else 0.0


def shot_keys(built: BuiltGraph, shot: int) -> list[int]:
    """(station, target or prism) keys of a shot's factor."""
    return list(built.graph.at(shot_factor_ids(built)[shot]).keys())


def shot_rows(built: BuiltGraph) -> list[int]:
    """shots.csv row of each shot (header = row 1) as the reader counts them."""
    rows = getattr(built.log, "shot_rows", None)
    return list(rows) if rows else [i + 2 for i in range(built.log.n_shots)]


def shot_factor_ids(built: BuiltGraph) -> list[int]:
    """Index in ``built.graph`` of each shot's factor: the factors joining exactly the shot's
    station and target keys, matched in order (a repeated shot has several)."""
    explicit = getattr(built, "shot_factor_index", None)  # recorded by build_graph (format 2)
    if explicit:
        return [explicit[i] for i in range(built.log.n_shots)]
    by_pair: dict[tuple[int, int], list[int]] = {}
    for f in range(built.graph.size()):
        factor = built.graph.at(f)
        if factor is not None and factor.size() == 2:
            k = factor.keys()
            by_pair.setdefault((k[0], k[1]), []).append(f)
    log, out = built.log, []
    taken: dict[tuple[int, int], int] = {}
    for station, target in zip(log.shot_station, log.shot_target, strict=True):
        pair = (built.keys[station], built.keys[target])
        n = taken.get(pair, 0)
        candidates = by_pair.get(pair, [])
        if n >= len(candidates):
            raise GraphError(f"shot {station} -> {target}: no factor of its own in the graph")
        out.append(candidates[n])
        taken[pair] = n + 1
    return out


@dataclass
class Component:
    """One measured component of one shot, with its statistics after the adjustment."""

    shot: int
    row: int
    station: str
    target: str
    component: str
    observed: float
    sigma: float
    residual: float  # adjusted - observed (azimuth wrapped), the unit of the component
    redundancy: float = float("nan")
    w: float = float("nan")
    mdb: float = float("nan")
    external_m: float = float("nan")  # largest coordinate shift one undetected MDB causes
    flagged: bool = False

    def identity(self) -> dict[str, object]:
        return {
            "row": self.row,
            "station": self.station,
            "target": self.target,
            "component": self.component,
            "w": _finite_or_none(self.w),
        }


@dataclass
class ShotTest:
    """The whole-shot hypothesis of one shot: all its measured components biased (a moved child, a
    wrong target); ``components`` index :attr:`Adjustment.components`."""

    shot: int
    components: list[int]
    q: int
    statistic: float  # T_q, χ²(q) when the shot is as stated
    critical: float  # B-method critical value (power β for λ0, as the w-test)

    @property
    def ratio(self) -> float:
        return self.statistic / self.critical


@dataclass
class GlobalTest:
    statistic: float
    lower: float
    upper: float
    alpha: float
    passed: bool


@dataclass
class Adjustment:
    dof: int
    vtpv: float
    sigma0: float
    global_test: GlobalTest
    components: list[Component]
    critical_w: float
    alpha_w: float
    n_rows: int
    n_unknowns: int
    removed: list[dict[str, object]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    shots: list[ShotTest] = field(default_factory=list)
    hypotheses: list[dict[str, object]] = field(default_factory=list)  # identified and adapted (DIA)

    @property
    def suspected(self) -> list[Component]:
        """Flagged components, largest |w| first."""
        return sorted((c for c in self.components if c.flagged), key=lambda c: -abs(c.w))

    def summary(self) -> dict[str, object]:
        """The ``"adjustment"`` block of summary.json."""
        t = self.global_test
        return {
            "dof": self.dof,
            "sigma0": _finite_or_none(self.sigma0),
            "global_test": {
                "statistic": t.statistic,
                "lower": t.lower,
                "upper": t.upper,
                "alpha": t.alpha,
                "passed": t.passed,
            },
            "suspected": [c.identity() for c in self.suspected],
            "removed": list(self.removed),
            "hypotheses": list(self.hypotheses),
        }


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass
class _Design:
    """Whitened sparse design matrix, residuals, and which rows are shot components."""

    A: sp.csr_matrix
    e: FloatArray
    components: list[Component]  # rows 0..len-1 of A
    names: list[str]  # variable of each column
    dims: list[int]  # tangent index within the variable of each column
    translation: FloatArray  # bool per column: a position coordinate
    tight: FloatArray  # bool per row: a tie, pin or fixed prior (a constraint, not an observation)


def _variable_order(built: BuiltGraph, values: gtsam.Values) -> list[str]:
    """Variables in reverse order of their arrival (the iSAM2 update order): eliminating the far
    end of a chain first makes every pivot the precision of a variable *given the ones nearer the
    datum*, which a sound chain keeps near 1 however long it is and a null direction drives to 0."""
    arrival = [name for _, new_names in built.updates for name in new_names]
    arrival += [name for name in built.keys if name not in set(arrival)]
    return [name for name in reversed(arrival) if values.exists(built.keys[name])]


def _tied_first(D: _Design) -> _Design:
    """Move every unknown with a coordinate no observation reaches (a mark under its setups, a point
    under its prisms, a height only directions see) just before the first unknown it is tied to:
    eliminated first, its ties pass the information on, so the last member of a rigid cluster
    carries the cluster's pivot (measured: the Gama network's smallest pivot 1e-6 -> 0.3)."""
    A = D.A.tocsr()
    loose = np.asarray(A[~D.tight].multiply(A[~D.tight]).sum(axis=0)).ravel()
    names = D.names
    variables = list(dict.fromkeys(names))
    columns: dict[str, list[int]] = {}
    for j, name in enumerate(names):
        columns.setdefault(name, []).append(j)
    partners: dict[str, set[str]] = {}
    tight_rows = A[D.tight].tocsr()
    for r in range(tight_rows.shape[0]):
        in_row = {names[j] for j in tight_rows.indices[tight_rows.indptr[r] : tight_rows.indptr[r + 1]]}
        for name in in_row:
            partners.setdefault(name, set()).update(in_row - {name})
    tied = [v for v in variables if partners.get(v) and (loose[columns[v]] <= 0).any()]
    if not tied:
        return D
    rest = [v for v in variables if v not in set(tied)]
    position = {v: i for i, v in enumerate(rest)}
    before: dict[int, list[str]] = {}
    for v in tied:
        before.setdefault(min((position[p] for p in partners[v] if p in position), default=len(rest)), []).append(v)
    order: list[str] = []
    for i, v in enumerate(rest):
        order.extend(before.get(i, []))
        order.append(v)
    order.extend(before.get(len(rest), []))
    perm = [j for v in order for j in columns[v]]
    return dataclasses.replace(
        D,
        A=A[:, perm].tocsr(),
        names=[names[j] for j in perm],
        dims=[D.dims[j] for j in perm],
        translation=D.translation[perm],
    )


def _columns(built: BuiltGraph, values: gtsam.Values) -> tuple[dict[int, int], list[str], list[int], list[bool]]:
    start: dict[int, int] = {}
    names: list[str] = []
    dims: list[int] = []
    translation: list[bool] = []
    for name in _variable_order(built, values):
        key = built.keys[name]
        start[key] = len(names)
        station = built.is_station(name)
        for d in range(6 if station else 3):
            names.append(name)
            dims.append(d)
            translation.append(d >= 3 if station else True)
    return start, names, dims, translation


def design(built: BuiltGraph, values: gtsam.Values, excluded: frozenset[tuple[int, int]] = frozenset()) -> _Design:
    """Linearise every factor at ``values``: shot components first (one row each), then the rest."""
    log = built.log
    start, names, dims, translation = _columns(built, values)
    width = {key: (6 if built.is_station(name) else 3) for name, key in built.keys.items()}
    model = SHOT_MODELS[shot_frame(built)]
    rows_of_csv = shot_rows(built)
    shot_ids = shot_factor_ids(built)
    heights = target_heights(built)
    data: list[float] = []
    cols: list[int] = []
    indptr = [0]
    e: list[float] = []
    tight: list[bool] = []
    components: list[Component] = []
    for i, f in enumerate(shot_ids):
        keys = built.graph.at(f).keys()
        observed = log.shots_rae[i]
        sigmas = log.shot_sigmas_rae[i]
        p_prism = np.asarray(values.atPoint3(keys[1]), float) + np.array(
            [0.0, 0.0, _height_to_add(built, i, keys, heights)]
        )
        error, H_pose, H_point = model(values.atPose3(keys[0]), p_prism, np.nan_to_num(observed))
        for c in range(3):
            if (i, c) in excluded or not math.isfinite(observed[c]):
                continue
            s = float(sigmas[c])
            components.append(
                Component(
                    i,
                    rows_of_csv[i],
                    log.shot_station[i],
                    log.shot_target[i],
                    COMPONENTS[c],
                    float(observed[c]),
                    s,
                    float(error[c]),
                )
            )
            for key, H in ((keys[0], H_pose), (keys[1], H_point)):
                cols.extend(range(start[key], start[key] + H.shape[1]))
                data.extend((H[c] / s).tolist())
            indptr.append(len(data))
            e.append(float(error[c]) / s)
            tight.append(False)
        hd = _hdist_row(built, i, keys, values, excluded)
        if hd is not None:
            components.append(hd[0])
            for key, H in ((keys[0], hd[1]), (keys[1], hd[2])):
                cols.extend(range(start[key], start[key] + H.shape[1]))
                data.extend((H[0] / hd[0].sigma).tolist())
            indptr.append(len(data))
            e.append(hd[0].residual / hd[0].sigma)
            tight.append(False)
    shot_set = set(shot_ids) | set(built.hdist_factor_index.values())
    for f in range(built.graph.size()):
        factor = built.graph.at(f)
        if f in shot_set or factor is None:
            continue
        linear = factor.linearize(values)
        A_f, b_f = linear.jacobian()
        offsets = [start[k] for k in linear.keys()]
        widths = [width[k] for k in linear.keys()]
        for row in range(A_f.shape[0]):
            if np.abs(A_f[row]).max() < VOID_WHITENED:
                continue
            col = 0
            for o, w in zip(offsets, widths, strict=True):
                cols.extend(range(o, o + w))
                data.extend(A_f[row, col : col + w].tolist())
                col += w
            indptr.append(len(data))
            e.append(-float(b_f[row]))  # GTSAM's b is minus the whitened error
            tight.append(bool(np.abs(A_f[row]).max() > TIGHT_WHITENED))
    A = sp.csr_matrix(
        (np.asarray(data), np.asarray(cols, dtype=np.int64), np.asarray(indptr, dtype=np.int64)),
        shape=(len(e), len(names)),
    )
    return _tied_first(
        _Design(A, np.asarray(e), components, names, dims, np.asarray(translation), np.asarray(tight, bool))
    )


def _hdist_row(
    built: BuiltGraph, i: int, keys: list[int], values: gtsam.Values, excluded: frozenset[tuple[int, int]]
) -> tuple[Component, FloatArray, FloatArray] | None:
    """The horizontal distance of shot ``i`` as one more component (its row's Jacobians), if measured."""
    log = built.log
    hdist = log.shot_hdist_m  # never None: the log fills it with NaN (not measured)
    if not math.isfinite(hdist[i]) or (i, HDISTANCE) in excluded:
        return None
    error, H_pose, H_point = hdist_error_and_jacobians(values.atPose3(keys[0]), values.atPoint3(keys[1]), hdist[i])
    sigma = float(log.shot_sigma_hdist_m[i])
    row = shot_rows(built)[i]
    component = Component(
        i, row, log.shot_station[i], log.shot_target[i], "hdistance", float(hdist[i]), sigma, float(error[0])
    )
    return component, H_pose, H_point


class _Normal:
    """Banded Cholesky of the column-scaled normal matrix D AᵀA D (unit diagonal, tiny ridge) in the
    design's column order (arrival order reversed keeps a chain's band narrow, ~30; the pivots are
    the rank test, see :func:`_variable_order`).  Measured: 3600 unknowns, 3600 components, 0.3 s."""

    def __init__(self, A: sp.csr_matrix, tight: FloatArray | None = None) -> None:
        N = (A.T @ A).tocoo()
        diag = N.diagonal()
        self.dead = np.flatnonzero(diag <= 0)
        diag = np.where(diag > 0, diag, 1.0)
        if tight is not None and tight.any():
            # Scale by the information of the observations alone: a unknown rigidly tied to another
            # (a setup over its mark, a prism on its point) is judged by what observes it.
            loose = np.asarray(A[~tight].multiply(A[~tight]).sum(axis=0)).ravel()
            diag = np.where(loose > 0, loose, diag)
        self.scale = 1.0 / np.sqrt(diag)
        n = len(diag)
        lower = N.row >= N.col
        bandwidth = int((N.row[lower] - N.col[lower]).max()) if lower.any() else 0
        ab = np.zeros((bandwidth + 1, n))
        r, c = N.row[lower], N.col[lower]
        ab[r - c, c] = N.data[lower] * self.scale[r] * self.scale[c]
        ab[0] += _RIDGE
        ab[0, self.dead] = 1.0
        try:
            self.factor = cholesky_banded(ab, lower=True)
        except np.linalg.LinAlgError:
            raise GraphError("rank-deficient network: the normal matrix is not positive definite") from None

    def solve(self, B: FloatArray) -> FloatArray:
        """N⁻¹ B for a dense block of right-hand sides."""
        return self.scale[:, None] * cho_solve_banded((self.factor, True), self.scale[:, None] * B)

    def pivots(self) -> FloatArray:
        """Pivot of every unknown in column order (1 = as well determined as with all others known)."""
        d = self.factor[0] ** 2
        d[self.dead] = 0.0
        return d


def underdetermined(design_: _Design, pivots: FloatArray, is_station: Callable[[str], bool]) -> dict[str, list[str]]:
    """Variables with a pivot below :data:`RANK_PIVOT`, with which of position / orientation is loose."""
    out: dict[str, list[str]] = {}
    for name, is_t, d in zip(design_.names, design_.translation, pivots, strict=True):
        if d < RANK_PIVOT:
            what = "position" if is_t or not is_station(name) else "orientation"
            parts = out.setdefault(name, [])
            if what not in parts:
                parts.append(what)
    return out


def check_rank(design_: _Design, normal: _Normal, is_station: Callable[[str], bool]) -> None:
    loose = underdetermined(design_, normal.pivots(), is_station)
    if loose:
        listed = [f"{name} ({', '.join(parts)})" for name, parts in loose.items()]
        more = f" and {len(listed) - 12} more" if len(listed) > 12 else ""
        raise GraphError(
            f"rank-deficient network: {len(loose)} unknown(s) not determined by the observations: "
            f"{', '.join(listed[:12])}{more}"
        )


def global_test(vtpv: float, dof: int, alpha: float) -> GlobalTest:
    """Two-sided χ² test of vᵀPv against χ²(dof) at level α."""
    if dof <= 0:
        return GlobalTest(vtpv, 0.0, 0.0, alpha, True)
    lower = float(stats.chi2.ppf(alpha / 2, dof))
    upper = float(stats.chi2.ppf(1 - alpha / 2, dof))
    return GlobalTest(float(vtpv), lower, upper, float(alpha), bool(lower <= vtpv <= upper))


def adjust(
    built: BuiltGraph,
    values: gtsam.Values,
    *,
    alpha: float = DEFAULT_ALPHA,
    alpha_w: float = DEFAULT_ALPHA_W,
    excluded: frozenset[tuple[int, int]] = frozenset(),
) -> Adjustment:
    """The adjustment statistics of a solved graph; raises GraphError on a rank-deficient network."""
    if not (0.0 < alpha < 1.0 and 0.0 < alpha_w < 1.0):
        raise GraphError(f"significance levels must be in (0, 1): alpha={alpha}, alpha_w={alpha_w}")
    D = design(built, values, excluded)
    normal = _Normal(D.A, D.tight)
    check_rank(D, normal, built.is_station)
    m, n = D.A.shape
    dof = m - n
    vtpv = float(D.e @ D.e)
    sigma0 = math.sqrt(vtpv / dof) if dof > 0 else float("nan")
    critical = float(stats.norm.ppf(1 - alpha_w / 2))
    lambda0 = (critical + float(stats.norm.ppf(POWER_BETA))) ** 2
    n_comp = len(D.components)
    A_shot = D.A[:n_comp].toarray() if n_comp else np.zeros((0, n))
    shots: list[ShotTest] = []
    for lo, hi in _shot_aligned_chunks(D.components):
        X = normal.solve(A_shot[lo:hi].T)  # n x chunk: N⁻¹ a_iᵀ
        h = np.einsum("in,ni->i", A_shot[lo:hi], X)
        for j, c in enumerate(D.components[lo:hi]):
            r = float(np.clip(1.0 - h[j], 0.0, 1.0))
            c.redundancy = r
            if r > 1e-9:
                c.w = (c.residual / c.sigma) / math.sqrt(r)
                c.mdb = c.sigma * math.sqrt(lambda0 / r)
                shift = X[:, j] * (c.mdb / c.sigma)
                c.external_m = _largest_position_shift(shift, D)
                c.flagged = abs(c.w) > critical
        shots.extend(_shot_tests(D.components, A_shot, X, lo, hi, alpha_w))
    return Adjustment(
        dof, vtpv, sigma0, global_test(vtpv, dof, alpha), D.components, critical, alpha_w, m, n, shots=shots
    )


def _shot_aligned_chunks(components: list[Component]) -> list[tuple[int, int]]:
    """Ranges of about :data:`_CHUNK` components that never split a shot."""
    out: list[tuple[int, int]] = []
    lo = 0
    for k in range(1, len(components) + 1):
        end = k == len(components) or components[k].shot != components[k - 1].shot
        if end and (k - lo >= _CHUNK or k == len(components)):
            out.append((lo, k))
            lo = k
    return out


def b_method_critical(q: int, alpha_w: float = DEFAULT_ALPHA_W, beta: float = POWER_BETA) -> float:
    """Baarda's B-method: the critical value of a q-dimensional test with the same power β for the
    same non-centrality λ0 as the one-dimensional w-test at α_w (q = 1 gives z²_{1-α_w/2})."""
    lambda0 = (float(stats.norm.ppf(1 - alpha_w / 2)) + float(stats.norm.ppf(beta))) ** 2
    return float(stats.ncx2.ppf(1.0 - beta, q, lambda0))


def _shot_tests(
    components: list[Component], A_shot: FloatArray, X: FloatArray, lo: int, hi: int, alpha_w: float
) -> list[ShotTest]:
    """The whole-shot test of every shot in components[lo:hi]: T_q = e_sᵀ (Q_v)_ss⁻¹ e_s over its q
    measured components (whitened; (Q_v)_ss = I - A_s N⁻¹ A_sᵀ), q = rank of (Q_v)_ss."""
    out: list[ShotTest] = []
    k = lo
    while k < hi:
        end = k
        while end < hi and components[end].shot == components[k].shot:
            end += 1
        rows = list(range(k, end))
        R = np.eye(len(rows)) - A_shot[rows] @ X[:, [r - lo for r in rows]]
        e = np.array([components[r].residual / components[r].sigma for r in rows])
        eigenvalues, vectors = np.linalg.eigh(0.5 * (R + R.T))
        keep = eigenvalues > 1e-9
        q = int(keep.sum())
        if q:
            projected = vectors[:, keep].T @ e
            T = float(projected @ (projected / eigenvalues[keep]))
            critical = b_method_critical(q, alpha_w)
            out.append(ShotTest(components[k].shot, rows, q, T, critical))
        k = end
    return out


def w_correlations(
    built: BuiltGraph, values: gtsam.Values, index: int, excluded: frozenset[tuple[int, int]] = frozenset()
) -> FloatArray:
    """Correlation of the w of component ``index`` with every component's w:
    ρ_ij = R_ij / √(r_i r_j), R = I - A N⁻¹ Aᵀ.  |ρ| near 1: the two cannot be told apart (the
    separability of Baarda's tests); NaN where r = 0."""
    D = design(built, values, excluded)
    normal = _Normal(D.A)
    n_comp = len(D.components)
    A_shot = D.A[:n_comp].toarray()
    x = normal.solve(A_shot[index][:, None])[:, 0]
    R_row = -A_shot @ x
    R_row[index] += 1.0
    r = np.array([1.0 - float(a @ normal.solve(a[:, None])[:, 0]) for a in A_shot]) if n_comp < 2000 else None
    if r is None:
        raise GraphError("w correlations are computed for networks of fewer than 2000 components")
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = R_row / np.sqrt(np.clip(r, 0.0, None) * max(r[index], 0.0))
    rho[r < 1e-9] = np.nan
    return rho


def _largest_position_shift(shift: FloatArray, D: _Design) -> float:
    """Largest 3-D position change over all stops and points (translation columns, 3 per variable)."""
    t = shift[D.translation]
    if t.size == 0:
        return 0.0
    return float(np.sqrt((t.reshape(-1, 3) ** 2).sum(axis=1)).max())


def error_ellipse(covariance_xy: FloatArray, probability: float = 0.95) -> tuple[float, float, float]:
    """Semi-major, semi-minor axis (m) and the major axis' direction (rad, counter-clockwise from
    east) of the 2-D confidence ellipse: axes √(λ χ²₂(p)), χ²₂(0.95) = 5.991."""
    C = np.asarray(covariance_xy, float)[:2, :2]
    eigenvalues, vectors = np.linalg.eigh(C)
    k = float(stats.chi2.ppf(probability, 2))
    a = math.sqrt(max(eigenvalues[1], 0.0) * k)
    b = math.sqrt(max(eigenvalues[0], 0.0) * k)
    angle = math.atan2(vectors[1, 1], vectors[0, 1])
    if angle <= -math.pi / 2:
        angle += math.pi
    elif angle > math.pi / 2:
        angle -= math.pi
    return a, b, angle
