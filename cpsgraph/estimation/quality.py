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

Observation kinds (what each is, its unit, whether it depends on heights) and their measurement
functions come from the registry, :mod:`cpsgraph.estimation.kinds`; :data:`SHOT_MODELS` is its
polar-shot model per frame.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
import scipy.sparse as sp

from cpsgraph.errors import GraphError
from cpsgraph.estimation import kinds
from cpsgraph.estimation.build import BuiltGraph
from cpsgraph.estimation.factors import body_shot_error_and_jacobians
from cpsgraph.estimation.levels import DEFAULT_ALPHA, DEFAULT_ALPHA_W
from cpsgraph.estimation.quantiles import chi2_ppf, ncx2_ppf, norm_ppf
from cpsgraph.estimation.shot_sets import shot_set_factor
from cpsgraph.estimation.ties import tie_set_factor
from cpsgraph.geometry import FloatArray

COMPONENTS = kinds.NAMES  # the registry's kinds (the list itself: a kind registered later is in it)
POWER_BETA = 0.8  # Baarda's usual power of the w-test (the β = 0.8)
# An unknown counts as under-determined when, given the unknowns nearer the datum (far end of the
# network eliminated first), some direction of it is known to less than this fraction of what one
# observation tells of it (:func:`_reference_information`; measured pivots in :func:`_typical_information`).
RANK_PIVOT = 1e-4
# Eigenvalues of a reference information below this fraction of its largest: a direction it does
# not reach (an exact zero comes out of the sums at ~1e-16 of the largest).
_NULL_REL = 1e-12
# External reliability (a column of N⁻¹ per component) for every component up to this many, beyond
# it for the flagged ones only: its cost grows with components x unknowns, the rest of the quality
# control with the components.
EXTERNAL_ALL_MAX = 3000
# A non-shot row whose whitened coefficient exceeds this is a constraint (sigma below 1e-5 m or rad:
# ties, level pins, fixed control at 1e-6 m / 1e-7 rad); shots are observations whatever their sigma.
TIGHT_WHITENED = 1e5
# A non-shot row whose whitened coefficients all stay below this is no equation: a prior of sigma
# above 1 km stands for "free" (the Gama importer's weak prior on a coordinate Gama adjusts).
VOID_WHITENED = 1e-3
_CHUNK = 256  # right-hand sides per sparse solve batch (external reliability)
# ... and at most this many bytes of dense right-hand sides at once: a batch is n x chunk doubles, three
# times over (B, R⁻ᵀB, the result); 256 of them on a 20 000-cycle chain (240 000 unknowns) were 1.5 GB,
# the quality control's memory growing as unknowns x flagged components (measured 3.2 GB peak there).
_SOLVE_BYTES = 64 * 2**20


def rhs_chunk(n_unknowns: int) -> int:
    """Right-hand sides per sparse solve batch: _CHUNK, fewer on a large network (_SOLVE_BYTES)."""
    return max(1, min(_CHUNK, _SOLVE_BYTES // (8 * max(n_unknowns, 1))))


ShotModel = kinds.ShotModel


# The one instrument-frame shot model (the graph's factors use it too); kept under this name.
instrument_shot_error_and_jacobians = body_shot_error_and_jacobians

SHOT_MODELS: dict[str, ShotModel] = kinds.RAE_MODELS  # levelled: position and yaw only; instrument: body pose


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


@dataclass(frozen=True)
class Observation:
    """The observation of the log a component is a part of: shot ``index`` (the log's per-shot
    arrays, a shots.csv row) or tie ``index`` (``log.ties``, a ties.csv row, of tie set ``set``).
    Code that reads the log for a component reads it through this, never through a shot number."""

    source: Literal["shot", "tie"]
    index: int
    set: int | None = field(default=None, compare=False)

    @property
    def is_tie(self) -> bool:
        return self.source == "tie"

    @property
    def file(self) -> str:
        """The log file its ``Component.row`` counts rows of."""
        return "ties.csv" if self.is_tie else "shots.csv"


# What ``excluded`` holds to leave one component out of an adjustment: (shot, kind index) for a
# shot's component, the Observation itself for a tie (one scalar: the observation is the component).
Key = tuple[int, int] | Observation


@dataclass
class Component:
    """One measured component of one observation (a shot's kind, a tie's part), with its statistics
    after the adjustment."""

    observation: Observation
    row: int  # the row of ``observation.file`` (header = row 1)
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

    @property
    def shot(self) -> int | None:
        """The shot's index in the log's per-shot arrays; None for a tie's part."""
        return None if self.observation.is_tie else self.observation.index

    @property
    def key(self) -> Key:
        """What ``excluded`` holds to leave this component out (:data:`Key`)."""
        o = self.observation
        return o if o.is_tie else (o.index, kinds.index_of(self.component))

    def identity(self) -> dict[str, object]:
        return {
            "file": self.observation.file,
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
    """The two-sided χ² test of vᵀPv; ``passed`` is None when no test is possible (dof 0: no
    redundancy, nothing can be checked), never True then."""

    statistic: float
    lower: float
    upper: float
    alpha: float
    passed: bool | None

    @property
    def verdict(self) -> str:
        """'passed', 'FAILED' or 'not possible (dof 0)', for a message."""
        return {True: "passed", False: "FAILED", None: "not possible (dof 0)"}[self.passed]


@dataclass
class Linearised:
    """The design and its elimination an adjustment was computed from, at ``values`` with
    ``excluded`` removed: the relative precision reuses them (nothing linearised or eliminated
    twice) when it is asked for the same graph, values and exclusions."""

    built: BuiltGraph
    values: gtsam.Values
    excluded: frozenset[Key]
    D: _Design
    normal: _Normal

    def serves(self, built: BuiltGraph, values: gtsam.Values, excluded: frozenset[Key]) -> bool:
        return built is self.built and values is self.values and frozenset(excluded) == self.excluded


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
    # Removals the adapted network could not have detected (DIA's external check): not verified.
    unverifiable: list[dict[str, object]] = field(default_factory=list)
    # The first adjustment's test when the DIA adapted anything (test_block of it), else None.
    before_snooping: dict[str, object] | None = None
    # What it was computed from (kept for the relative precision; dropped when pickled).
    linear: Linearised | None = field(default=None, repr=False, compare=False)

    def __getstate__(self) -> dict[str, object]:
        return {**self.__dict__, "linear": None}

    @property
    def status(self) -> str:
        """'passed', 'failed', 'no test' (dof 0: nothing can be checked) or 'unverifiable' (the
        test passes only after removals the adapted network could not have detected)."""
        passed = self.global_test.passed
        if passed is None:
            return "no test"
        if not passed:
            return "failed"
        return "unverifiable" if self.unverifiable else "passed"

    @property
    def suspected(self) -> list[Component]:
        """Flagged components, largest |w| first."""
        return sorted((c for c in self.components if c.flagged), key=lambda c: -abs(c.w))

    def test_block(self) -> dict[str, object]:
        """dof, vᵀPv, σ0 and the global test: what summary.json says of this adjustment's test."""
        t = self.global_test
        return {
            "dof": self.dof,
            "vtpv": self.vtpv,
            "sigma0": _finite_or_none(self.sigma0),
            "global_test": {
                "statistic": t.statistic,
                "lower": _finite_or_none(t.lower),
                "upper": _finite_or_none(t.upper),
                "alpha": t.alpha,
                "passed": t.passed if self.status != "unverifiable" else None,
            },
        }

    def summary(self) -> dict[str, object]:
        """The ``"adjustment"`` block of summary.json."""
        block = self.test_block()
        del block["vtpv"]
        return {
            **block,
            "before_snooping": self.before_snooping,
            "status": self.status,
            "suspected": [c.identity() for c in self.suspected],
            "removed": list(self.removed),
            "hypotheses": list(self.hypotheses),
            "unverifiable": list(self.unverifiable),
            "notes": list(self.notes),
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
    groups: list[_Group] = field(default_factory=list)  # the rows factor by factor, for the elimination


@dataclass
class _Group:
    """Consecutive rows of one factor (a shot's components, or another factor's whitened rows): its
    variables' keys and the dense whitened blocks, ``A[lo:hi]`` restricted to each key's columns."""

    lo: int
    hi: int
    keys: list[int]
    blocks: list[FloatArray]


def _variable_order(built: BuiltGraph, values: gtsam.Values) -> list[str]:
    """Variables in reverse order of their arrival (the iSAM2 update order): eliminating the far
    end of a chain first makes every pivot the precision of a variable *given the ones nearer the
    datum*, which a sound chain keeps near 1 however long it is and a null direction drives to 0."""
    arrival = [name for _, new_names in built.updates for name in new_names]
    arrived = set(arrival)
    arrival += [name for name in built.keys if name not in arrived]
    return [name for name in reversed(arrival) if values.exists(built.keys[name])]


def _tied_first(D: _Design) -> _Design:
    """Move every unknown with a coordinate no observation reaches (a mark under its setups, a point
    under its prisms, a height only directions see) just before the first unknown it is tied to:
    eliminated first, its ties pass the information on, so the last member of a rigid cluster
    carries the cluster's pivot (measured: the Gama network's smallest pivot 1e-6 -> 0.3)."""
    A = D.A.tocsr()
    names = D.names
    partners: dict[str, set[str]] = {}
    tight_rows = A[D.tight].tocsr()
    for r in range(tight_rows.shape[0]):
        in_row = {names[j] for j in tight_rows.indices[tight_rows.indptr[r] : tight_rows.indptr[r + 1]]}
        for name in in_row:
            partners.setdefault(name, set()).update(in_row - {name})
    if not any(partners.values()):  # no constraint joins two unknowns: nothing is tied
        return D
    observed = A[~D.tight]  # once (it was taken twice: 0.01 s of 14 000 rows at 1000 cycles)
    loose = np.asarray(observed.multiply(observed).sum(axis=0)).ravel()
    variables = list(dict.fromkeys(names))
    columns: dict[str, list[int]] = {}
    for j, name in enumerate(names):
        columns.setdefault(name, []).append(j)
    tied = [v for v in variables if partners.get(v) and (loose[columns[v]] <= 0).any()]
    if not tied:
        return D
    tied_set = set(tied)
    rest = [v for v in variables if v not in tied_set]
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


def design(built: BuiltGraph, values: gtsam.Values, excluded: frozenset[Key] = frozenset()) -> _Design:
    """Linearise every factor at ``values``: shot components first (one row each), then the rest."""
    start, names, dims, translation = _columns(built, values)
    rows = _Rows(start, {key: (6 if built.is_station(name) else 3) for name, key in built.keys.items()})
    components = _shot_rows(built, values, excluded, rows)
    components += _tie_rows(built, values, excluded, rows)
    components += _shot_set_rows(built, values, excluded, rows)
    shot_set = set(shot_factor_ids(built)) | set(built.part_factor_index.values())
    shot_set |= set(built.tie_factor_index.values()) | set(built.shot_set_factor_index.values())
    for f in range(built.graph.size()):
        if f in shot_set:
            continue
        factor = built.graph.at(f)
        if factor is None:
            continue
        linear = factor.linearize(values)
        A_f, b_f = linear.jacobian()
        largest = np.abs(A_f).max(axis=1)
        keep = largest >= VOID_WHITENED
        if not keep.any():
            continue
        tight = largest[keep] > TIGHT_WHITENED
        rows.add_factor(list(linear.keys()), A_f[keep], -b_f[keep], tight)  # GTSAM's b is minus the error
    A = rows.matrix(len(names))
    return _tied_first(_Design(A, rows.e, components, names, dims, np.asarray(translation), rows.tight, rows.groups))


class _Rows:
    """The whitened rows as they are made: CSR arrays for ``A`` (in chunks, joined once) and the
    factor groups beside them."""

    def __init__(self, start: dict[int, int], width: dict[int, int]) -> None:
        self.start, self.width = start, width
        self.n = 0
        self._data: list[FloatArray] = []
        self._cols: list[FloatArray] = []
        self._nnz: list[FloatArray] = []
        self._e: list[FloatArray] = []
        self._tight: list[FloatArray] = []
        self.groups: list[_Group] = []

    def add_factor(self, keys: list[int], A: FloatArray, e: FloatArray, tight: FloatArray) -> None:
        """One factor's whitened rows ``A`` over all its ``keys`` (its columns, block by key), errors ``e``,
        and its group.  Taken whole, not split per key first: a tenth of the NumPy calls (the per-key
        add of the 1000 attitude factors of a 1000-cycle chain was 0.09 s of its 0.16 s design)."""
        lo = self.n
        edges = [0, *itertools.accumulate(self.width[k] for k in keys)]
        cols = np.array([j for k in keys for j in range(self.start[k], self.start[k] + self.width[k])], np.int64)
        self._append(np.asarray(A, float), np.broadcast_to(cols, (len(e), len(cols))), e, tight)
        blocks = [np.ascontiguousarray(A[:, a:b], float) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        self.groups.append(_Group(lo, self.n, list(keys), blocks))

    def _append(self, data: FloatArray, cols: FloatArray, e: FloatArray, tight: FloatArray) -> None:
        """Dense rows ``data`` (m x k) at columns ``cols`` (m x k), every entry stored (zeros too)."""
        m, k = data.shape
        self._data.append(np.asarray(data, float).ravel())
        self._cols.append(np.asarray(cols, np.int64).ravel())
        self._nnz.append(np.full(m, k, np.int64))
        self._e.append(np.asarray(e, float).ravel())
        self._tight.append(np.asarray(tight, bool).ravel())
        self.n += m

    def add_pose_point_rows(
        self,
        factor: FloatArray,
        pose_key: FloatArray,
        point_key: FloatArray,
        H_pose: FloatArray,
        H_point: FloatArray,
        e: FloatArray,
    ) -> None:
        """Observation rows of many (pose, point) factors at once, ordered factor by factor: row j
        of factor ``factor[j]`` over pose ``pose_key[j]`` (6 columns) and point ``point_key[j]``
        (3); one group per factor (one shot's components)."""
        m = len(e)
        if not m:
            return
        lo = self.n
        pose_start = np.array([self.start[int(k)] for k in pose_key], np.int64)
        point_start = np.array([self.start[int(k)] for k in point_key], np.int64)
        cols = np.hstack([pose_start[:, None] + np.arange(6), point_start[:, None] + np.arange(3)])
        self._append(np.hstack([H_pose, H_point]), cols, e, np.zeros(m, bool))
        new = np.flatnonzero(np.diff(factor) != 0) + 1
        bounds = np.concatenate([[0], new, [m]]).tolist()
        for a, b in zip(bounds[:-1], bounds[1:], strict=False):
            keys = [int(pose_key[a]), int(point_key[a])]
            self.groups.append(_Group(lo + a, lo + b, keys, [H_pose[a:b], H_point[a:b]]))

    def matrix(self, n_columns: int) -> sp.csr_matrix:
        nnz = np.concatenate(self._nnz) if self._nnz else np.zeros(0, np.int64)
        indptr = np.concatenate([[0], np.cumsum(nnz)]).astype(np.int64)
        data = np.concatenate(self._data) if self._data else np.zeros(0)
        cols = np.concatenate(self._cols) if self._cols else np.zeros(0, np.int64)
        return sp.csr_matrix((data, cols, indptr), shape=(self.n, n_columns))

    @property
    def e(self) -> FloatArray:
        return np.concatenate(self._e) if self._e else np.zeros(0)

    @property
    def tight(self) -> FloatArray:
        return np.concatenate(self._tight) if self._tight else np.zeros(0, bool)


def _stack_poses(values: gtsam.Values, keys: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rotation matrices (n, 3, 3) and translations (n, 3) of the Pose3 at each key (each distinct key read once)."""
    unique, inverse = np.unique(keys, return_inverse=True)
    R = np.empty((len(unique), 3, 3))
    t = np.empty((len(unique), 3))
    for j, k in enumerate(unique.tolist()):
        pose = values.atPose3(k)
        R[j], t[j] = pose.rotation().matrix(), pose.translation()
    return R[inverse], t[inverse]


def _stack_points(values: gtsam.Values, keys: FloatArray) -> FloatArray:
    unique, inverse = np.unique(keys, return_inverse=True)
    return np.array([values.atPoint3(k) for k in unique.tolist()], float).reshape(-1, 3)[inverse]


def _refuse_undefined_directions(measured: FloatArray, H_point: FloatArray) -> None:
    """A measured polar part whose Jacobian is not finite (the target on the stop's vertical: no azimuth
    to linearise) is refused by name; before, its NaN rows went on into the quality control."""
    bad = measured & ~np.isfinite(H_point).all(axis=2)
    if bad.any():
        shot, part = np.argwhere(bad)[0]
        raise GraphError(
            f"shot {int(shot)}: the target lies on the stop's vertical; its {kinds.SHOT_RAE[int(part)].name} has no "
            "direction to linearise along"
        )


def _target_jacobians(d: FloatArray) -> FloatArray:
    """d(r, az, el)/d(target) of offsets ``d`` (n, 3), as :func:`cpsgraph.geometry.shot_jacobians`."""
    rho2 = d[:, 0] ** 2 + d[:, 1] ** 2
    rho = np.sqrt(rho2)
    r2 = rho2 + d[:, 2] ** 2
    r = np.sqrt(r2)
    H = np.zeros((len(d), 3, 3))
    H[:, 0] = d / r[:, None]
    H[:, 1, 0], H[:, 1, 1] = -d[:, 1] / rho2, d[:, 0] / rho2
    H[:, 2, 0], H[:, 2, 1], H[:, 2, 2] = -d[:, 2] * d[:, 0] / (rho * r2), -d[:, 2] * d[:, 1] / (rho * r2), rho / r2
    return H


def _rae_all(frame: str, R: FloatArray, t: FloatArray, p: FloatArray, z: FloatArray) -> tuple[FloatArray, ...]:
    """Errors (n, 3) and Jacobians (n, 3, 6), (n, 3, 3) of n shots at once: the formulas of
    :data:`SHOT_MODELS` (levelled: ``factors.shot_error_and_jacobians``, instrument:
    ``factors.body_shot_error_and_jacobians``) over stacked poses (tests/test_quality_rows.py)."""
    from cpsgraph.geometry import shot_from_offset, wrap_angle

    H_pose = np.zeros((len(z), 3, 6))
    if frame == "levelled":
        d = p - t
        yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
        c, s = np.cos(yaw), np.sin(yaw)
        level = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
        error = shot_from_offset(level) - z
        H_point = _target_jacobians(d)
        denom = R[:, 0, 0] ** 2 + R[:, 1, 0] ** 2
        H_pose[:, 1, 1] = (R[:, 0, 0] * R[:, 1, 2] - R[:, 1, 0] * R[:, 0, 2]) / denom  # -1 x d yaw / d omega
        H_pose[:, 1, 2] = -(R[:, 0, 0] * R[:, 1, 1] - R[:, 1, 0] * R[:, 0, 1]) / denom
        H_pose[:, :, 3:6] = np.einsum("nij,njk->nik", -H_point, R)
    elif frame == "instrument":
        v = np.einsum("nji,nj->ni", R, p - t)  # R^T (p - t)
        error = shot_from_offset(v) - z
        H_v = _target_jacobians(v)
        skew = np.zeros((len(z), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
        H_pose[:, :, 0:3] = np.einsum("nij,njk->nik", H_v, skew)
        H_pose[:, :, 3:6] = -H_v
        H_point = np.einsum("nij,nkj->nik", H_v, R)  # H_v R^T
    else:
        kinds.rae_model(frame)  # raises naming the frame
        raise AssertionError(frame)
    error[:, 1] = wrap_angle(error[:, 1])
    return error, H_pose, H_point


def _shot_rows(built: BuiltGraph, values: gtsam.Values, excluded: frozenset[Key], rows: _Rows) -> list[Component]:
    """One row per measured shot component (range, azimuth, elevation and every part kind), a
    group per shot, from the shot model of the log's frame, all shots at once (numpy over stacked
    poses: 60x faster than shot by shot at 1000 cycles)."""
    log = built.log
    n = log.n_shots
    if not n:
        return []
    keys = np.array([list(built.graph.at(f).keys()) for f in shot_factor_ids(built)], np.int64).reshape(n, 2)
    target_key = np.array([built.keys[t] for t in log.shot_target], np.int64)
    R, t = _stack_poses(values, keys[:, 0])
    p_target = _stack_points(values, keys[:, 1])
    lift = np.where(keys[:, 1] == target_key, target_heights(built), 0.0)  # a prism variable holds its height
    p_prism = p_target + np.column_stack([np.zeros((n, 2)), lift])
    value, sigma = kinds.measured_values(log), kinds.measured_sigmas(log)  # (n, kinds), registry order
    n_kinds = value.shape[1]
    error = np.zeros((n, n_kinds))
    H_pose = np.zeros((n, n_kinds, 6))
    H_point = np.zeros((n, n_kinds, 3))
    polar = np.ascontiguousarray(np.nan_to_num(value[:, : len(kinds.SHOT_RAE)]))
    with np.errstate(divide="ignore", invalid="ignore"):  # a target plumb above its stop: checked below
        error[:, :3], H_pose[:, :3], H_point[:, :3] = _rae_all(shot_frame(built), R, t, p_prism, polar)
    measured = kinds.measured(value)
    for key in excluded:
        if not isinstance(key, Observation) and 0 <= key[0] < n and 0 <= key[1] < n_kinds:
            measured[key] = False
    measured[list(built.set_of_shot)] = False  # rows of their set's factor (_shot_set_rows)
    for entry in kinds.parts():  # each part kind over the shots that measured it, by its model
        h = np.flatnonzero(measured[:, entry.index])
        if h.size:
            seen = p_prism if entry.depends_on_heights else p_target
            e, Hp, Hq = kinds.part_errors_and_jacobians(entry, R[h], t[h], seen[h], value[h, entry.index])
            error[h, entry.index], H_pose[h, entry.index], H_point[h, entry.index] = e, Hp, Hq
    _refuse_undefined_directions(measured[:, :3], H_point[:, :3])  # after the parts: their own messages first
    shot, comp = np.nonzero(measured)
    s = sigma[shot, comp]
    rows.add_pose_point_rows(
        shot,
        keys[shot, 0],
        keys[shot, 1],
        H_pose[shot, comp] / s[:, None],
        H_point[shot, comp] / s[:, None],
        error[shot, comp] / s,
    )
    csv_rows = shot_rows(built)
    stations, targets = log.shot_station, log.shot_target
    return [
        Component(Observation("shot", i), csv_rows[i], stations[i], targets[i], COMPONENTS[c], z, sd, r)
        for i, c, z, sd, r in zip(
            shot.tolist(),
            comp.tolist(),
            value[shot, comp].tolist(),
            s.tolist(),
            error[shot, comp].tolist(),
            strict=True,
        )
    ]


def component_index(name: str) -> int:
    """The index of a shot kind's name in the (shot, component) keys of ``excluded`` (its registry index)."""
    return kinds.index_of(name)


def tie_observation(built: BuiltGraph, i: int) -> Observation:
    """Tie ``i`` of ``log.ties`` as the observation its component is (its :data:`Key` too)."""
    return Observation("tie", i, built.log.ties[i].set)


def log_keys(built: BuiltGraph) -> set[Key]:
    """The key of every measured component of the log (shots' kinds and ties), what ``excluded`` can hold."""
    shot, kind = np.nonzero(built.log.measured_by_kind)
    return {
        *zip(shot.tolist(), kind.tolist(), strict=True),
        *(tie_observation(built, i) for i in range(len(built.log.ties))),
    }


def _tie_rows(built: BuiltGraph, values: gtsam.Values, excluded: frozenset[Key], rows: _Rows) -> list[Component]:
    """One row per tie part, a group per set, from GTSAM's linearisation of the set's factor (whitened
    by its noise model).  A correlated set's rows are its decorrelated components (the Cholesky rows
    of its information, each labelled by the part it starts at): their w, r and MDB are of those, and
    the residual is the whitened one times the part's sigma.  An excluded part leaves the marginal of
    the others (the set's factor rebuilt without its row and column)."""
    log = built.log
    components: list[Component] = []
    for number, members in built.tie_members.items():
        kept = [i for i in members if tie_observation(built, i) not in excluded]
        if not kept:
            continue
        factor = (
            built.graph.at(built.tie_factor_index[number])
            if kept == members
            else tie_set_factor(log.ties, members, log.tie_covariance, built.keys, keep=kept)
        )
        linear = factor.linearize(values)
        A_f, b_f = linear.jacobian()
        keys = list(linear.keys())
        e = -np.asarray(b_f, float)  # GTSAM's b is minus the whitened error
        for r, i in enumerate(kept):
            t = log.ties[i]
            residual = float(e[r] * t.sigma)
            components.append(
                Component(
                    tie_observation(built, i), t.row, t.point_from, t.point_to, t.component, t.value, t.sigma, residual
                )
            )
        rows.add_factor(keys, A_f, e, np.zeros(len(e), bool))
    return components


def _shot_set_rows(built: BuiltGraph, values: gtsam.Values, excluded: frozenset[Key], rows: _Rows) -> list[Component]:
    """One row per part of each correlated shot set, a group per set, from GTSAM's linearisation of
    its factor: the decorrelated components (as a correlated tie set's, :func:`_tie_rows`), each
    labelled by the part it starts at.  An excluded part leaves the marginal of the others."""
    log = built.log
    csv_rows = shot_rows(built)
    observed = kinds.measured_values(log)
    sigmas = kinds.measured_sigmas(log)
    components: list[Component] = []
    for number, f in built.shot_set_factor_index.items():
        shot_set = log.shot_sets[number]
        kept = [p for p in shot_set.parts if p not in excluded]
        if not kept:
            continue
        factor = built.graph.at(f) if len(kept) == len(shot_set.parts) else shot_set_factor(built, shot_set, kept)
        linear = factor.linearize(values)
        A_f, b_f = linear.jacobian()
        keys = list(linear.keys())
        e = -np.asarray(b_f, float)  # GTSAM's b is minus the whitened error
        for r, (i, k) in enumerate(kept):
            sigma = float(sigmas[i, k])
            components.append(
                Component(
                    Observation("shot", i, number),
                    csv_rows[i],
                    log.shot_station[i],
                    log.shot_target[i],
                    COMPONENTS[k],
                    float(observed[i, k]),
                    sigma,
                    float(e[r] * sigma),
                )
            )
        rows.add_factor(keys, A_f, e, np.zeros(len(e), bool))
    return components


def _tie_notes(built: BuiltGraph) -> list[str]:
    correlated = [s for s in built.tie_members if s in built.log.tie_covariance]
    out = []
    if correlated:
        out.append(
            f"{len(correlated)} correlated tie set(s): w, redundancy and MDB of their parts are of the decorrelated "
            "(whitened) components, each named by the part it starts at"
        )
    if built.shot_set_factor_index:
        out.append(
            f"{len(built.shot_set_factor_index)} correlated shot set(s): w, redundancy and MDB of their parts are "
            "of the decorrelated (whitened) components, each named by the part it starts at"
        )
    return out


@dataclass
class _Clique:
    """One clique of the Bayes tree: keys (frontals first), their tangent widths, the conditional's
    blocks R (frontal) and S (separator), and, once computed, the joint covariance over all keys."""

    keys: list[int]
    widths: list[int]
    n_frontal: int
    R: FloatArray
    S: FloatArray
    covariance: FloatArray | None = None
    _offsets: dict[int, tuple[int, int]] | None = None
    _ranges: dict[int, FloatArray] | None = None

    def ranges(self) -> dict[int, FloatArray]:
        """Each key's indices in the clique's covariance (computed once)."""
        if self._ranges is None:
            self._ranges = {k: np.arange(lo, hi) for k, (lo, hi) in self.offsets().items()}
        return self._ranges

    def offsets(self) -> dict[int, tuple[int, int]]:
        """Each key's (start, end) in the clique's covariance (computed once)."""
        if self._offsets is None:
            ends = np.cumsum(self.widths)
            self._offsets = {k: (int(e - w), int(e)) for k, w, e in zip(self.keys, self.widths, ends, strict=True)}
        return self._offsets


def _top_down(cliques: list[_Clique], position: dict[int, int]) -> list[_Clique]:
    """Cliques root first, each after its parent: the parent owns (as a frontal) the separator
    variable eliminated first.  Not by frontal position alone: GTSAM merges a child into its parent,
    so a root can hold a variable eliminated first (GNU Gama's alex-2015-05-17)."""
    owner = {k: i for i, c in enumerate(cliques) for k in c.keys[: c.n_frontal]}
    children: dict[int, list[int]] = {}
    roots: list[int] = []
    for i, c in enumerate(cliques):
        separator = c.keys[c.n_frontal :]
        if separator:
            children.setdefault(owner[min(separator, key=lambda k: position[k])], []).append(i)
        else:
            roots.append(i)
    ordered: list[_Clique] = []
    stack = list(reversed(roots))
    while stack:
        i = stack.pop()
        ordered.append(cliques[i])
        stack.extend(children.get(i, []))
    if len(ordered) != len(cliques):
        raise GraphError("internal: the Bayes tree's cliques do not form a tree")
    return ordered


def _block_of(owner: dict[int, _Clique], keys: list[int], position: dict[int, int]) -> FloatArray:
    """The joint covariance of ``keys`` from the clique that eliminates the first of them (which
    holds all of them when they share a factor, or form a separator)."""
    clique = owner[min(keys, key=position.__getitem__)]
    assert clique.covariance is not None
    ranges = clique.ranges()
    missing = [k for k in keys if k not in ranges]
    if missing:
        raise GraphError(f"internal: variables {missing} are not in the clique of {clique.keys[0]}")
    index = ranges[keys[0]] if len(keys) == 1 else np.concatenate([ranges[k] for k in keys])
    return clique.covariance.take(index, axis=0).take(index, axis=1)


class _Normal:
    """The normal equations N = AᵀA of a design, eliminated once by GTSAM (multifrontal QR of the
    whitened rows, factor by factor, in the design's column order: the far end of the network first,
    see :func:`_variable_order`).  From the Bayes tree: the joint marginal covariance of any factor's
    variables (redundancy numbers and shot tests in O(m), however the network closes loops) and each
    variable's conditional information (the rank test).  ``solve`` (N⁻¹B, the external reliability)
    uses the Bayes tree's square-root information R.  ``links``: pairs of keys joined by a zero
    row in the elimination only (N unchanged): each pair shares a clique, so the selected inversion
    holds their joint covariance (the relative precision of consecutive stops)."""

    def __init__(self, D: _Design, keys: dict[str, int], links: list[tuple[int, int]] = ()) -> None:  # type: ignore[assignment]
        self.D = D
        self.variables = list(dict.fromkeys(D.names))
        self.key_of = {name: keys[name] for name in self.variables}
        self.columns: dict[int, list[int]] = {}
        for j, name in enumerate(D.names):
            self.columns.setdefault(keys[name], []).append(j)
        graph = gtsam.GaussianFactorGraph()
        for g in D.groups:
            graph.add(_jacobian_factor(g, D.e))
        for a, b in links:
            if a in self.columns and b in self.columns and a != b:
                zero = [np.zeros((1, len(self.columns[k]))) for k in (a, b)]
                graph.add(gtsam.JacobianFactor(a, zero[0], b, zero[1], np.zeros(1), gtsam.noiseModel.Unit.Create(1)))
        ordering = gtsam.Ordering()
        for name in self.variables:
            ordering.push_back(self.key_of[name])
        try:
            self.tree = graph.eliminateMultifrontal(ordering, gtsam.EliminateQR)
        except RuntimeError as exc:
            named = _dense_rank_message(D)
            raise GraphError(named or f"rank-deficient network: {str(exc).strip().splitlines()[0]}") from None
        self.position = {self.key_of[name]: i for i, name in enumerate(self.variables)}
        self._R: sp.csr_matrix | None = None
        self._clique_list: list[_Clique] | None = None
        self._owner: dict[int, _Clique] | None = None

    def _cliques(self) -> list[_Clique]:
        """The Bayes tree's cliques, each with its conditional's blocks, parents before children."""
        if self._clique_list is None:
            seen: set[int] = set()
            cliques: list[_Clique] = []
            for name in self.variables:
                key = self.key_of[name]
                if key in seen:
                    continue
                conditional = self.tree[key].conditional()
                R, S = np.array(conditional.R()), np.array(conditional.S())
                keys = list(conditional.keys())
                widths = [len(self.columns[k]) for k in keys]
                n_frontal = int(np.searchsorted(np.cumsum(widths), R.shape[0]) + 1)
                seen.update(keys[:n_frontal])
                cliques.append(_Clique(keys, widths, n_frontal, R, S))
            self._clique_list = _top_down(cliques, self.position)
        return self._clique_list

    def _clique_covariances(self) -> None:
        """Selected inversion down the tree: each clique's joint covariance over its frontal and
        separator variables, from its conditional R x_F + S x_sep = d and its separator's covariance
        (a block of its parent's): Σ_FF = R⁻¹R⁻ᵀ + K Σ_ss Kᵀ, Σ_Fs = -K Σ_ss, K = R⁻¹S.  Each clique
        costs its own size cubed, so the whole is linear in a chain and under loop closures (GTSAM's
        jointMarginalCovariance recomputes the separator marginals to the root for every query:
        62 s at 5000 cycles)."""
        owner: dict[int, _Clique] = {}
        for clique in self._cliques():
            n_f = sum(clique.widths[: clique.n_frontal])
            R_inv = np.linalg.inv(clique.R)  # upper triangular, small
            separator = clique.keys[clique.n_frontal :]
            if separator:
                Sigma_ss = _block_of(owner, separator, self.position)
                K = R_inv @ clique.S
                cross = -K @ Sigma_ss
                cov = np.empty((n_f + len(Sigma_ss),) * 2)  # filled block by block (not 3 stacks: 0.01 s)
                cov[:n_f, :n_f] = R_inv @ R_inv.T - cross @ K.T
                cov[:n_f, n_f:] = cross
                cov[n_f:, :n_f] = cross.T
                cov[n_f:, n_f:] = Sigma_ss
            else:
                cov = R_inv @ R_inv.T
            clique.covariance = cov
            assert cov.shape[0] == n_f + sum(clique.widths[clique.n_frontal :])
            for key in clique.keys[: clique.n_frontal]:
                owner[key] = clique
        self._owner = owner

    def joint(self, keys: list[int]) -> FloatArray:
        """Joint marginal covariance of ``keys`` (their tangent blocks in that order): a block of the
        covariance of the clique where the first of them is eliminated, which holds every variable
        of a factor (:meth:`_clique_covariances`)."""
        if self._owner is None:
            self._clique_covariances()
        assert self._owner is not None
        return _block_of(self._owner, keys, self.position)

    def joints(self, key_lists: list[list[int]], widths: tuple[int, ...]) -> FloatArray:
        """:meth:`joint` of many key lists whose variables have the same ``widths``, stacked
        (n, W, W): one gather from the cliques' covariances (one block at a time was 1.0 s of the
        5000-cycle quality control)."""
        if self._owner is None:
            self._clique_covariances()
        assert self._owner is not None
        if not key_lists:
            return np.zeros((0, sum(widths), sum(widths)))
        owner, position = self._owner, self.position
        cliques = list({id(c): c for c in owner.values()}.values())
        number = {id(c): i for i, c in enumerate(cliques)}
        size = np.array([len(c.covariance) for c in cliques], np.int64)  # type: ignore[arg-type]
        base = np.concatenate([[0], np.cumsum(size**2)[:-1]])
        which = np.empty(len(key_lists), np.int64)
        starts = np.empty((len(key_lists), len(widths)), np.int64)
        for i, keys in enumerate(key_lists):
            clique = owner[min(keys, key=position.__getitem__)]
            offsets = clique.offsets()
            try:
                starts[i] = [offsets[k][0] for k in keys]
            except KeyError:
                _block_of(owner, keys, position)  # raises naming the variables
            which[i] = number[id(clique)]
        index = np.hstack([starts[:, j : j + 1] + np.arange(w) for j, w in enumerate(widths)])  # (n, W)
        flat = np.concatenate([c.covariance.ravel() for c in cliques])  # type: ignore[union-attr]
        n = size[which][:, None, None]
        return flat[base[which][:, None, None] + index[:, :, None] * n + index[:, None, :]]

    def conditional_information(self) -> dict[int, FloatArray]:
        """Each variable's information given the variables eliminated after it (R_vvᵀ R_vv of its
        frontal block in the Bayes tree): zero in a direction the observations do not determine."""
        out: dict[int, FloatArray] = {}
        for clique in self._cliques():
            offset = 0
            for key, width in zip(clique.keys[: clique.n_frontal], clique.widths, strict=False):
                block = clique.R[offset : offset + width, offset : offset + width]
                out[key] = block.T @ block
                offset += width
        return out

    def solve(self, B: FloatArray) -> FloatArray:
        """N⁻¹ B = R⁻¹ R⁻ᵀ B for a dense block of right-hand sides, with the Bayes tree's square-root
        information R (QR: its condition is the square root of N's).  Measured on a 1000-cycle chain,
        256 right-hand sides: 0.85 s against 10.3 s for a sparse LU of N, the two agreeing to 3e-8 of
        the largest entry (at 300 cycles both agree with a dense QR of A to 4e-10 of it)."""
        from scipy.sparse.linalg import spsolve_triangular

        if self._R is None:
            self._R = self._square_root_information()
            self._R_T = self._R.T.tocsr()
        B = np.asarray(B, float)
        Y = spsolve_triangular(self._R_T, B.reshape(B.shape[0], -1), lower=True)
        return np.asarray(spsolve_triangular(self._R, Y, lower=False)).reshape(B.shape)

    def _square_root_information(self) -> sp.csr_matrix:
        """R, upper triangular in the elimination order (the design's column order): each clique's
        conditional R (frontal rows and columns) and S (its separator's columns)."""
        rows: list[FloatArray] = []
        cols: list[FloatArray] = []
        data: list[FloatArray] = []
        for clique in self._cliques():
            index = np.concatenate([np.asarray(self.columns[k]) for k in clique.keys])
            n_f = sum(clique.widths[: clique.n_frontal])
            block = np.hstack([clique.R, clique.S]) if clique.S.size else clique.R
            r, c = np.nonzero(block)
            rows.append(index[:n_f][r])
            cols.append(index[c])
            data.append(block[r, c])
        n = self.D.A.shape[1]
        return sp.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _jacobian_factor(g: _Group, e: FloatArray) -> gtsam.JacobianFactor:
    """A group's whitened rows as one GTSAM JacobianFactor (unit noise: the rows are whitened)."""
    noise = gtsam.noiseModel.Unit.Create(g.hi - g.lo)
    b = -np.asarray(e[g.lo : g.hi], float)
    if len(g.keys) > 3:  # GTSAM's Python JacobianFactor constructors stop at three keys
        return _many_key_factor(g, b, noise)
    args: list[object] = []
    for key, block in zip(g.keys, g.blocks, strict=True):
        args += [key, block]
    return gtsam.JacobianFactor(*args, b, noise)


def _many_key_factor(g: _Group, b: FloatArray, noise: gtsam.noiseModel.Base) -> gtsam.GaussianFactor:
    """The rows of a factor on more than three variables (a free network's datum factor spans its
    datum points): the linearisation of a CustomFactor whose Jacobians are the given blocks, at zero
    vectors of the blocks' widths (GTSAM's C++ builds the JacobianFactor over any number of keys)."""
    values = gtsam.Values()
    for key, block in zip(g.keys, g.blocks, strict=True):
        values.insert(key, np.zeros(block.shape[1]))

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> FloatArray:
        if H is not None:
            for j, block in enumerate(g.blocks):
                H[j] = block
        return -b  # the error at zero: the factor reads A x = b

    return gtsam.CustomFactor(noise, list(g.keys), error).linearize(values)


def _reference_information(D: _Design, columns: dict[int, list[int]]) -> dict[int, tuple[FloatArray, FloatArray]]:
    """What one observation tells of each variable: the information of the observation groups
    (rows that are not constraints) on it, averaged over those groups; in directions no
    observation reaches (a mark under its setup, the pinned roll and pitch of a level pose), the
    constraints' average.  Dividing by it makes the rank test blind to units, to how strongly
    one observation sees a variable (a near-vertical shot's azimuth) and to how often it is
    repeated (one shot taken 2000 times).  Returned with the directions nothing reaches (columns
    of an orthonormal basis; the reference there is set to the identity).
    All variables of one width at once (stacked eigen-decompositions: 0.75 s -> 0.1 s at 1000
    cycles); equal to the definition variable by variable (tests/test_quality_rows.py)."""
    loose, tight = _group_informations(D)
    out: dict[int, tuple[FloatArray, FloatArray]] = {}
    by_width: dict[int, list[int]] = {}
    for key, cols in columns.items():
        by_width.setdefault(len(cols), []).append(key)
    for w, keys in by_width.items():
        B = _typical_informations(keys, loose.get(w), w)
        _, V, count = _null_bases(B)
        T_mean = _mean_by_key(keys, tight.get(w), w)
        null = [V[i, :, : count[i]] if count[i] < w else np.eye(w) for i in range(len(keys))]  # eye: B = 0
        reached = [i for i in range(len(keys)) if count[i] and T_mean[1][i]]
        for c in sorted({int(count[i]) for i in reached}):
            same = [i for i in reached if count[i] == c]
            N_ = np.stack([null[i] for i in same])
            T = np.einsum("nji,njk,nkl->nil", N_, T_mean[0][same], N_)  # nullᵀ mean(tight) null
            _, V_T, count_T = _null_bases(T)
            for j, i in enumerate(same):
                B[i] = B[i] + N_[j] @ T[j] @ N_[j].T
                null[i] = N_[j] @ (V_T[j, :, : count_T[j]] if count_T[j] < c else np.eye(c))
        for i, key in enumerate(keys):
            out[key] = (B[i] + null[i] @ null[i].T, null[i])
    return out


def _group_informations(D: _Design) -> tuple[dict[int, tuple[FloatArray, FloatArray]], ...]:
    """Per variable width: (keys, informations ``bᵀb``) of every group's block on a variable, over
    its observation rows (``loose``) and over its constraint rows (``tight``); blocks of one shape
    multiplied together."""
    shapes: dict[tuple[bool, tuple[int, int]], tuple[list[int], list[FloatArray]]] = {}
    counted = np.concatenate([[0], np.cumsum(D.tight)])
    lo = np.array([g.lo for g in D.groups], np.int64)
    hi = np.array([g.hi for g in D.groups], np.int64)
    n_tight = (counted[np.minimum(hi, len(D.tight))] - counted[np.minimum(lo, len(D.tight))]).tolist()
    for g, t in zip(D.groups, n_tight, strict=True):
        if t == 0 or t == g.hi - g.lo:  # all observations or all constraints (nearly every group)
            for key, block in zip(g.keys, g.blocks, strict=True):
                entry = shapes.setdefault((t > 0, block.shape), ([], []))
                entry[0].append(key)
                entry[1].append(block)
            continue
        rows_tight = D.tight[g.lo : g.hi]
        for key, block in zip(g.keys, g.blocks, strict=True):
            for is_tight, mask in ((False, ~rows_tight), (True, rows_tight)):
                rows = block[mask]
                entry = shapes.setdefault((is_tight, rows.shape), ([], []))
                entry[0].append(key)
                entry[1].append(rows)
    loose: dict[int, tuple[list, list]] = {}
    tight: dict[int, tuple[list, list]] = {}
    for (is_tight, (_, w)), (keys, blocks) in shapes.items():
        stack = np.asarray(blocks)
        target = (tight if is_tight else loose).setdefault(w, ([], []))
        target[0].append(np.asarray(keys, np.int64))
        target[1].append(np.einsum("nri,nrj->nij", stack, stack))
    joined = [{w: (np.concatenate(k), np.concatenate(m)) for w, (k, m) in d.items()} for d in (loose, tight)]
    return joined[0], joined[1]


def _by_key(keys: list[int], found: tuple[FloatArray, FloatArray] | None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The informations of ``found`` sorted by variable (in the order of ``keys``), then by trace;
    with each variable's first index and count (0: none)."""
    if found is None:
        return np.zeros((0, 1, 1)), np.zeros(len(keys), np.int64), np.zeros(len(keys), np.int64)
    position = {k: i for i, k in enumerate(keys)}
    where = np.array([position.get(int(k), -1) for k in found[0]], np.int64)
    keep = where >= 0
    where, infos = where[keep], found[1][keep]
    order = np.lexsort((np.trace(infos, axis1=1, axis2=2), where))
    counts = np.bincount(where, minlength=len(keys))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return infos[order], starts, counts


def _mean_by_key(keys: list[int], found: tuple[FloatArray, FloatArray] | None, w: int) -> tuple[FloatArray, list[bool]]:
    """Each variable's mean information (zeros where none) and whether it has any."""
    infos, starts, counts = _by_key(keys, found)
    mean = np.zeros((len(keys), w, w))
    has = counts > 0
    if has.any():
        mean[has] = np.add.reduceat(infos, starts[has], axis=0) / counts[has, None, None]
    return mean, has.tolist()


def _typical_informations(keys: list[int], found: tuple[FloatArray, FloatArray] | None, w: int) -> FloatArray:
    """:func:`_typical_information` of every variable of width ``w`` at once: the mean of the
    weaker half by trace where it reaches what all reach (nearly always), else the one-variable
    widening (zeros where no observation reaches the variable)."""
    infos, starts, counts = _by_key(keys, found)
    B = np.zeros((len(keys), w, w))
    has = np.flatnonzero(counts > 0)
    if not has.size:
        return B
    half = np.maximum(1, (counts + 1) // 2)
    rank = np.arange(len(infos)) - np.repeat(starts, counts)
    weaker = rank < np.repeat(half, counts)
    sub_starts = np.concatenate([[0], np.cumsum(half[has])[:-1]])
    B[has] = np.add.reduceat(infos[weaker], sub_starts, axis=0) / half[has, None, None]
    total = np.add.reduceat(infos, starts[has], axis=0)
    reach = _null_bases(total)[2]
    short = _null_bases(B[has])[2] > reach
    for i in has[short & (half[has] < counts[has])]:
        B[i] = _typical_information(list(infos[starts[i] : starts[i] + counts[i]]))
    return B


def _null_bases(M: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`_null_basis` of a stack (n, w, w) at once: eigenvalues (ascending), vectors, and how
    many leading vectors span what each matrix does not reach (w where it is zero)."""
    if not len(M):
        return np.zeros((0, M.shape[1])), np.zeros_like(M), np.zeros(0, np.int64)
    lam, V = np.linalg.eigh(0.5 * (M + np.swapaxes(M, 1, 2)))
    top = lam[:, -1]
    count = (lam <= _NULL_REL * top[:, None]).sum(axis=1)
    count[~(top > 0)] = M.shape[1]
    return lam, V, count


def _typical_information(blocks: list[FloatArray]) -> FloatArray:
    """The mean information of the weaker half of the groups (by trace), widened by the next
    stronger ones until it reaches every direction the groups reach together: a dominant group
    (a near-vertical shot's azimuth, 1e5 times the others, that its own point absorbs) does not
    set the scale.  Measured smallest pivots with this reference: a sound 150-stop chain 1.0,
    `simulate default` plus a shot at 89.9993 degrees 0.023 (0.98e-9 against the plain mean of the
    groups), two children at one spot 1.5e-8 (rank-deficient)."""
    stack = np.asarray(blocks)
    order = np.argsort(np.trace(stack, axis1=1, axis2=2))
    reach = _null_basis(stack.sum(axis=0)).shape[1]
    k = max(1, (len(order) + 1) // 2)
    while True:
        B = stack[order[:k]].mean(axis=0)
        if k == len(order) or _null_basis(B).shape[1] <= reach:
            return B
        k += 1


def _null_basis(M: FloatArray) -> FloatArray:
    """Orthonormal basis of the directions a symmetric PSD matrix does not reach (relative to its largest)."""
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    top = float(lam.max()) if lam.size else 0.0
    return V[:, lam <= _NULL_REL * top] if top > 0 else np.eye(len(M))


def _loose_directions(C: FloatArray, B: FloatArray, null: FloatArray) -> list[FloatArray]:
    """Directions (unit vectors in the variable's tangent) whose conditional information ``C``
    falls below RANK_PIVOT of the reference ``B`` (generalized eigenvalues of (C, B)), and the
    directions nothing reaches (``null``)."""
    from scipy.linalg import eigh

    out = [null[:, j] for j in range(null.shape[1])]
    mu, Y = eigh(0.5 * (C + C.T), 0.5 * (B + B.T))
    for j in np.flatnonzero(mu < RANK_PIVOT):
        u = Y[:, j]
        if null.shape[1] and np.linalg.norm(null.T @ u) > 0.5 * np.linalg.norm(u):
            continue  # already listed
        out.append(u / np.linalg.norm(u))
    return out


def _possibly_loose(
    conditional: dict[int, FloatArray], reference: dict[int, tuple[FloatArray, FloatArray]]
) -> set[int]:
    """The variables :func:`_loose_directions` could find a direction in: those with a direction
    nothing reaches, or whose smallest generalized eigenvalue of (C, B), from stacked Cholesky
    factors of B, is within 10x of RANK_PIVOT (the rest pass; 3000 scipy calls took 0.3 s at
    1000 cycles).  Every variable when B is not numerically positive definite."""
    out = {key for key, (_, null) in reference.items() if null.shape[1]}
    by_width: dict[int, list[int]] = {}
    for key, (B, null) in reference.items():
        if not null.shape[1] and key in conditional:
            by_width.setdefault(len(B), []).append(key)
    for keys in by_width.values():
        B = np.stack([reference[k][0] for k in keys])
        C = np.stack([conditional[k] for k in keys])
        try:
            L = np.linalg.cholesky(0.5 * (B + np.swapaxes(B, 1, 2)))
        except np.linalg.LinAlgError:
            out.update(keys)
            continue
        X = np.linalg.solve(L, 0.5 * (C + np.swapaxes(C, 1, 2)))  # L⁻¹ C
        M = np.linalg.solve(L, np.swapaxes(X, 1, 2))  # L⁻¹ C L⁻ᵀ (C symmetric)
        mu = np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, 1, 2)))[:, 0]
        out.update(k for k, m in zip(keys, mu.tolist(), strict=True) if not m > 10.0 * RANK_PIVOT)
    return out


def underdetermined(D: _Design, normal: _Normal, is_station: Callable[[str], bool]) -> dict[str, list[str]]:
    """Variables with a direction the observations do not determine (RANK_PIVOT), with which of
    position / orientation is loose."""
    conditional = normal.conditional_information()
    reference = _reference_information(D, normal.columns)
    candidates = _possibly_loose(conditional, reference)
    out: dict[str, list[str]] = {}
    for name in normal.variables:
        key = normal.key_of[name]
        if key not in candidates:
            continue
        translation = D.translation[normal.columns[key]]
        for u in _loose_directions(conditional[key], *reference[key]):
            moved = float(np.sum(u[translation] ** 2))
            what = "position" if moved >= 0.5 or not is_station(name) else "orientation"
            parts = out.setdefault(name, [])
            if what not in parts:
                parts.append(what)
    return out


def rank_check(built: BuiltGraph, values: gtsam.Values) -> None:
    """Raise GraphError naming the unknowns the observations do not determine, if any."""
    D = design(built, values)
    check_rank(D, _Normal(D, built.keys), built.is_station)


# Dense naming of an exactly singular network (GTSAM's QR stops at the first zero pivot without
# saying which unknowns): up to this many unknowns, an SVD of the column-scaled design.
DENSE_RANK_MAX = 3000
# Singular values below this, relative to the largest, span the null space (column-scaled, whitened:
# measured 1e-17 for a point seen by one direction in a free Gama network, 1e-3 for its weakest sound unknown).
DENSE_NULL_REL = 1e-10


def _dense_rank_message(D: _Design) -> str | None:
    """The rank-deficiency message naming the unknowns in the null space of the design (their share of
    a null vector at least 1 %), for networks up to DENSE_RANK_MAX unknowns; None beyond."""
    n = D.A.shape[1]
    if n > DENSE_RANK_MAX:
        return None
    A = D.A.toarray()
    scale = np.sqrt((A**2).sum(axis=0))
    scale[scale == 0] = 1.0
    _, s, Vt = np.linalg.svd(A / scale, full_matrices=True)
    s = np.concatenate([s, np.zeros(n - len(s))])
    null = Vt[s <= DENSE_NULL_REL * s.max()]
    if not len(null):
        return None
    width = {name: D.names.count(name) for name in dict.fromkeys(D.names)}
    loose: dict[str, list[str]] = {}
    for v in null:
        for j in np.flatnonzero(v**2 >= 0.01):
            name = D.names[j]
            what = "position" if D.translation[j] or width[name] != 6 else "orientation"
            if what not in loose.setdefault(name, []):
                loose[name].append(what)
    listed = [f"{name} ({', '.join(parts)})" for name, parts in loose.items()]
    more = f" and {len(listed) - 12} more" if len(listed) > 12 else ""
    return (
        f"rank-deficient network: {len(loose)} unknown(s) not determined by the observations: "
        f"{', '.join(listed[:12])}{more}"
    )


def check_rank(D: _Design, normal: _Normal, is_station: Callable[[str], bool]) -> None:
    loose = underdetermined(D, normal, is_station)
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
        return GlobalTest(float(vtpv), float("nan"), float("nan"), float(alpha), None)
    lower = chi2_ppf(alpha / 2, dof)
    upper = chi2_ppf(1 - alpha / 2, dof)
    return GlobalTest(float(vtpv), lower, upper, float(alpha), bool(lower <= vtpv <= upper))


def adjust(
    built: BuiltGraph,
    values: gtsam.Values,
    *,
    alpha: float = DEFAULT_ALPHA,
    alpha_w: float = DEFAULT_ALPHA_W,
    excluded: frozenset[Key] = frozenset(),
    external: bool | None = None,
) -> Adjustment:
    """The adjustment statistics of a solved graph; raises GraphError on a rank-deficient network.

    ``external``: compute every component's external reliability (True), only the flagged ones'
    (False), or every one up to :data:`EXTERNAL_ALL_MAX` components (None).  With no redundancy
    (dof 0) no test is possible: w, MDB and the external reliability stay undefined (NaN) and the
    global test's ``passed`` is None."""
    if not (0.0 < alpha < 1.0 and 0.0 < alpha_w < 1.0):
        raise GraphError(f"significance levels must be in (0, 1): alpha={alpha}, alpha_w={alpha_w}")
    D = design(built, values, excluded)
    normal = _Normal(D, built.keys, consecutive_links(built))
    check_rank(D, normal, built.is_station)
    m, n = D.A.shape
    dof = m - n
    vtpv = float(D.e @ D.e)
    sigma0 = math.sqrt(vtpv / dof) if dof > 0 else float("nan")
    critical = norm_ppf(1 - alpha_w / 2)
    lambda0 = (critical + norm_ppf(POWER_BETA)) ** 2
    groups = _component_groups(D)
    blocks = _redundancy_blocks(normal, groups)
    _set_redundancies(D.components, groups, blocks, dof, critical, lambda0)
    tests = _shot_tests(D.components, groups, blocks, alpha_w) if dof > 0 else []
    # a tie set is no shot, nor a correlated set over several shots
    shots = [t for t in tests if t is not None and t.shot is not None and _one_observation(D.components, t)]
    every = len(D.components) <= EXTERNAL_ALL_MAX if external is None else external
    _external_reliability(D, normal, [k for k, c in enumerate(D.components) if every or c.flagged])
    notes = [] if every else ["external reliability (MDB effect) computed for the flagged components only"]
    notes += _tie_notes(built)
    test = global_test(vtpv, dof, alpha)
    adjustment = Adjustment(dof, vtpv, sigma0, test, D.components, critical, alpha_w, m, n, notes=notes, shots=shots)
    adjustment.linear = Linearised(built, values, excluded, D, normal)
    return adjustment


def _set_redundancies(
    components: list[Component],
    groups: list[_Group],
    blocks: list[FloatArray],
    dof: int,
    critical: float,
    lambda0: float,
) -> None:
    """Each component's redundancy number (the diagonal of its group's block, clipped to [0, 1]) and,
    with redundancy, its w, MDB and flag.  The diagonals clipped in one call (np.clip a component at
    a time was 0.05 of the 0.66 s quality control at 1000 cycles: 12 000 calls); the same numbers."""
    if not groups:
        return
    index = np.concatenate([np.arange(g.lo, g.hi) for g in groups]).tolist()
    diagonal = np.concatenate([np.diagonal(R) for R in blocks])
    for k, r in zip(index, np.clip(diagonal, 0.0, 1.0).tolist(), strict=True):
        c = components[k]
        c.redundancy = r
        if dof > 0 and r > 1e-9:
            c.w = (c.residual / c.sigma) / math.sqrt(r)
            c.mdb = c.sigma * math.sqrt(lambda0 / r)
            c.flagged = abs(c.w) > critical


def _one_observation(components: list[Component], test: ShotTest) -> bool:
    first = components[test.components[0]].observation
    return all(components[r].observation == first for r in test.components)


def consecutive_links(built: BuiltGraph) -> list[tuple[int, int]]:
    """Keys of consecutive stops: joined in the elimination (:class:`_Normal`'s ``links``) so that
    the relative precision of consecutive stops is a block of one clique's covariance."""
    keys = [built.keys[name] for name in built.log.stations if name in built.keys]
    return list(zip(keys[:-1], keys[1:], strict=True))


def _component_groups(D: _Design) -> list[_Group]:
    """The groups of shot components (rows 0..len(components)-1, one group per shot)."""
    n_comp = len(D.components)
    return [g for g in D.groups if g.lo < n_comp]


def _redundancy_block(normal: _Normal, g: _Group) -> FloatArray:
    """(Q_v)_gg = I - A_g N⁻¹ A_gᵀ (whitened) of one group, from the joint marginal of its variables."""
    A_g = np.hstack(g.blocks)
    S = normal.joint(g.keys)
    return np.eye(g.hi - g.lo) - A_g @ S @ A_g.T


def _by_shape(groups: list[_Group], width: Callable[[_Group], int]) -> dict[tuple[int, int], list[int]]:
    """Indices of the groups by (rows, width): each set stacks into one array."""
    out: dict[tuple[int, int], list[int]] = {}
    for i, g in enumerate(groups):
        out.setdefault((g.hi - g.lo, width(g)), []).append(i)
    return out


def _redundancy_blocks(normal: _Normal, groups: list[_Group]) -> list[FloatArray]:
    """:func:`_redundancy_block` of every group, groups of one shape stacked (one gather of their
    joint covariances and one einsum each)."""
    out: list[FloatArray] = [np.zeros((0, 0))] * len(groups)
    by_widths: dict[tuple[int, ...], list[int]] = {}
    for i, g in enumerate(groups):
        by_widths.setdefault(tuple(b.shape[1] for b in g.blocks), []).append(i)
    S: list[FloatArray] = [np.zeros((0, 0))] * len(groups)
    for widths, index in by_widths.items():
        for i, block in zip(index, normal.joints([groups[i].keys for i in index], widths), strict=True):
            S[i] = block
    for (m, _), index in _by_shape(groups, lambda g: sum(b.shape[1] for b in g.blocks)).items():
        A = _stacked_rows([groups[i] for i in index])
        R = np.eye(m) - np.einsum("nij,njk,nlk->nil", A, np.stack([S[i] for i in index]), A)
        for j, i in enumerate(index):
            out[i] = R[j]
    return out


def _stacked_rows(groups: list[_Group]) -> FloatArray:
    """The groups' rows (one shape: rows x all their columns) stacked (n, rows, width): block by
    block where they have the same block widths (a shot's pose and point: one stack each instead of
    an hstack per group, 0.03 s of 4000 at 1000 cycles), the same array."""
    widths = {tuple(b.shape[1] for b in g.blocks) for g in groups}
    if len(widths) != 1:
        return np.stack([np.hstack(g.blocks) for g in groups])
    n_blocks = len(groups[0].blocks)
    return np.concatenate([np.stack([g.blocks[j] for g in groups]) for j in range(n_blocks)], axis=2)


def _shot_tests(
    components: list[Component], groups: list[_Group], blocks: list[FloatArray], alpha_w: float
) -> list[ShotTest | None]:
    """:func:`_shot_test` of every group, groups of one size stacked (one batched eigh each)."""
    out: list[ShotTest | None] = [None] * len(groups)
    for index in _by_shape(groups, lambda g: 0).values():
        R = np.stack([blocks[i] for i in index])
        e = np.array(
            [[components[r].residual / components[r].sigma for r in range(groups[i].lo, groups[i].hi)] for i in index]
        )
        eigenvalues, vectors = np.linalg.eigh(0.5 * (R + np.swapaxes(R, 1, 2)))
        keep = eigenvalues > 1e-9
        projected = np.einsum("nji,nj->ni", vectors, e)
        T = np.where(keep, projected**2 / np.where(keep, eigenvalues, 1.0), 0.0).sum(axis=1)
        for j, i in enumerate(index):
            q = int(keep[j].sum())
            if q:
                g = groups[i]
                rows = list(range(g.lo, g.hi))
                out[i] = ShotTest(components[g.lo].shot, rows, q, float(T[j]), b_method_critical(q, alpha_w))
    return out


def _external_reliability(D: _Design, normal: _Normal, indices: list[int]) -> None:
    """Largest position shift one undetected MDB of component i causes: N⁻¹ a_iᵀ MDB_i / σ_i."""
    indices = [k for k in indices if math.isfinite(D.components[k].mdb)]
    step = rhs_chunk(D.A.shape[1])
    for lo in range(0, len(indices), step):
        chunk = indices[lo : lo + step]
        X = normal.solve(D.A[chunk].toarray().T)
        for j, k in enumerate(chunk):
            c = D.components[k]
            c.external_m = _largest_position_shift(X[:, j] * (c.mdb / c.sigma), D)


@functools.lru_cache(maxsize=256)
def b_method_critical(q: int, alpha_w: float = DEFAULT_ALPHA_W, beta: float = POWER_BETA) -> float:
    """Baarda's B-method: the critical value of a q-dimensional test with the same power β for the
    same non-centrality λ0 as the one-dimensional w-test at α_w (q = 1 gives z²_{1-α_w/2})."""
    lambda0 = (norm_ppf(1 - alpha_w / 2) + norm_ppf(beta)) ** 2
    return ncx2_ppf(1.0 - beta, q, lambda0)


def _shot_test(components: list[Component], g: _Group, R: FloatArray, alpha_w: float) -> ShotTest | None:
    """The whole-shot test of a shot: T_q = e_sᵀ (Q_v)_ss⁻¹ e_s over its measured components
    (whitened; (Q_v)_ss = I - A_s N⁻¹ A_sᵀ), q = rank of (Q_v)_ss; None when q = 0."""
    rows = list(range(g.lo, g.hi))
    e = np.array([components[r].residual / components[r].sigma for r in rows])
    eigenvalues, vectors = np.linalg.eigh(0.5 * (R + R.T))
    keep = eigenvalues > 1e-9
    q = int(keep.sum())
    if not q:
        return None
    projected = vectors[:, keep].T @ e
    T = float(projected @ (projected / eigenvalues[keep]))
    return ShotTest(components[g.lo].shot, rows, q, T, b_method_critical(q, alpha_w))


def w_correlations(
    built: BuiltGraph, values: gtsam.Values, index: int, excluded: frozenset[Key] = frozenset()
) -> FloatArray:
    """Correlation of the w of component ``index`` with every component's w:
    ρ_ij = R_ij / √(r_i r_j), R = I - A N⁻¹ Aᵀ.  |ρ| near 1: the two cannot be told apart (the
    separability of Baarda's tests); NaN where r = 0."""
    D = design(built, values, excluded)
    normal = _Normal(D, built.keys)
    n_comp = len(D.components)
    x = normal.solve(D.A[index].toarray().T)[:, 0]
    R_row = -(D.A[:n_comp] @ x)
    R_row[index] += 1.0
    r = np.zeros(n_comp)
    for g in _component_groups(D):
        r[g.lo : g.hi] = np.diag(_redundancy_block(normal, g))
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
    k = chi2_ppf(probability, 2)
    a = math.sqrt(max(eigenvalues[1], 0.0) * k)
    b = math.sqrt(max(eigenvalues[0], 0.0) * k)
    angle = math.atan2(vectors[1, 1], vectors[0, 1])
    if angle <= -math.pi / 2:
        angle += math.pi
    elif angle > math.pi / 2:
        angle -= math.pi
    return a, b, angle
