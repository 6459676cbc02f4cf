"""Relative precision between pairs of stops or points: the 95 % relative error ellipse and the
Actual/Allowed check of a survey standard (ALTA/NSPS 2021: the Relative Positional Precision is the
semi-major axis of the 95 % relative error ellipse, allowed 2 cm + 50 ppm of the distance).

The relative covariance of the horizontal positions of A and B is
``Σ_AA + Σ_BB - Σ_AB - Σ_BA``; the joint blocks come from the quality control's normal equations
(:class:`cpsgraph.estimation.quality._Normal`, eliminated once by GTSAM's multifrontal QR):

* two variables of one clique of the Bayes tree (consecutive stops usually are): a block of that
  clique's covariance (``_Normal.joint``: the selected inversion, linear in the network's size);
* any other pair: the cross covariance from one sparse solve N⁻¹E for the columns E of one of the
  two, by two triangular solves with the Bayes tree's R (N = RᵀR; the LU of N in
  ``_Normal.solve`` was 12x slower at 1000 cycles); pairs are grouped so one solve serves every
  pair of that variable ("every stop to the first" is one solve of the first stop's six columns).
  On the CPS chain consecutive stops share no clique (measured: 0 of 1000), so each consecutive
  pair is linked by a zero row before the elimination (:func:`_with_links`): N is unchanged, the
  two share a clique, and every consecutive pair comes from the selected inversion.

Covariances are a priori (the logged sigmas, as estimates.csv): after ``--vce`` the sigmas are
the re-estimated ones.  Tangent blocks go to world positions as the marginals do
(T·Exp(ξ): the world translation moves by R v).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from cpsgraph.errors import ConfigError, GraphError
from cpsgraph.estimation.build import BuiltGraph
from cpsgraph.estimation.levels import DEFAULT_PROBABILITY
from cpsgraph.estimation.quality import Linearised, _Design, _Group, _Normal, design, rhs_chunk
from cpsgraph.estimation.quantiles import chi2_ppf
from cpsgraph.geometry import FloatArray

ALTA_NSPS_A_M = 0.02  # ALTA/NSPS 2021 Minimum Standard Detail Requirements, section 3.E
ALTA_NSPS_B_PPM = 50.0

PAIR_COLUMNS = [
    "from",
    "to",
    "kind",
    "distance_m",
    "a95_m",
    "b95_m",
    "theta_rad",
    "sigma_dz_m",
    "allowed_m",
    "ratio",
    "passed",
]


@dataclass(frozen=True)
class Tolerance:
    """Allowed relative precision a + b·ppm of the horizontal distance."""

    a_m: float = ALTA_NSPS_A_M
    b_ppm: float = ALTA_NSPS_B_PPM

    def allowed_m(self, distance_m: FloatArray | float) -> FloatArray | float:
        return self.a_m + self.b_ppm * 1e-6 * np.asarray(distance_m, float)

    @classmethod
    def parse(cls, text: str) -> Tolerance:
        """``"A,B"``: a in metres, b in ppm (``"0.02,50"`` is ALTA/NSPS)."""
        parts = [p.strip() for p in str(text).split(",")]
        try:
            if len(parts) != 2:
                raise ValueError
            a, b = float(parts[0]), float(parts[1])
        except ValueError:
            raise ConfigError(f"--tolerance {text!r}: give A,B (metres, ppm), e.g. 0.02,50") from None
        if not (math.isfinite(a) and math.isfinite(b) and a >= 0.0 and b >= 0.0 and a + b > 0.0):
            raise ConfigError(f"--tolerance {text!r}: A and B must be finite, >= 0 and not both 0")
        return cls(a, b)


@dataclass
class RelativePrecisions:
    """The pairs' relative ellipses (arrays, one entry per pair) and the tolerance they are checked against."""

    start: list[str]
    end: list[str]
    kind: list[str]  # consecutive | first | named (joined by '+' when a pair is several)
    distance_m: FloatArray  # horizontal distance between the adjusted positions
    a95_m: FloatArray  # semi-major axis of the relative ellipse (the ALTA/NSPS "Actual")
    b95_m: FloatArray
    theta_rad: FloatArray  # direction of the semi-major axis, counter-clockwise from east
    sigma_dz_m: FloatArray  # standard deviation of the height difference (1 sigma)
    covariance_xyz: FloatArray  # (n, 3, 3) world relative covariance, m²
    tolerance: Tolerance
    probability: float = DEFAULT_PROBABILITY

    def __len__(self) -> int:
        return len(self.start)

    @property
    def allowed_m(self) -> FloatArray:
        return np.asarray(self.tolerance.allowed_m(self.distance_m), float)

    @property
    def ratio(self) -> FloatArray:
        """Actual / Allowed; above 1 the pair fails the standard."""
        return self.a95_m / self.allowed_m

    @property
    def passed(self) -> FloatArray:
        return self.a95_m <= self.allowed_m

    def row(self, i: int) -> dict[str, object]:
        return self._rows([i])[0]

    def _rows(self, indices: Sequence[int]) -> list[dict[str, object]]:
        """The pairs ``indices`` as dicts (the derived columns computed once for all: per row they
        made the CSV quadratic, 0.45 s at 2000 pairs)."""
        allowed, ratio, passed = self.allowed_m, self.ratio, self.passed
        return [
            {
                "from": self.start[i],
                "to": self.end[i],
                "kind": self.kind[i],
                "distance_m": float(self.distance_m[i]),
                "a95_m": float(self.a95_m[i]),
                "b95_m": float(self.b95_m[i]),
                "theta_rad": float(self.theta_rad[i]),
                "sigma_dz_m": float(self.sigma_dz_m[i]),
                "allowed_m": float(allowed[i]),
                "ratio": float(ratio[i]),
                "passed": bool(passed[i]),
            }
            for i in indices
        ]

    def rows(self) -> list[list[object]]:
        """relative_precision.csv's rows (PAIR_COLUMNS)."""
        return [[row[c] for c in PAIR_COLUMNS] for row in self._rows(range(len(self)))]

    def order_for_listing(self, limit: int) -> list[int]:
        """The named pairs, then the others by Actual/Allowed largest first, at most ``limit``."""
        named = [i for i, k in enumerate(self.kind) if "named" in k]
        rest = [int(i) for i in np.argsort(-self.ratio, kind="stable") if "named" not in self.kind[i]]
        return (named + rest)[: max(limit, len(named))]

    def summary(self, limit: int = 1000) -> dict[str, object]:
        """The ``"relative_precision"`` block of summary.json: counts, the worst pair, and the pairs
        (every pair up to ``limit``; beyond, the named ones and the worst, the rest in the CSV)."""
        n = len(self)
        listed = self.order_for_listing(limit)
        worst = int(np.argmax(self.ratio)) if n else None
        return {
            "probability": self.probability,
            "tolerance": {"a_m": self.tolerance.a_m, "b_ppm": self.tolerance.b_ppm},
            "n_pairs": n,
            "n_exceeding": int(n - int(self.passed.sum())),
            "passed": bool(self.passed.all()) if n else None,
            "worst": self.row(worst) if worst is not None else None,
            "listed": "all" if len(listed) == n else f"named and the {len(listed)} of largest ratio",
            "pairs": self._rows(listed),
        }


def standard_pairs(stations: Sequence[str]) -> list[tuple[str, str, str]]:
    """Every consecutive pair of stops and every stop to the first, once each (kinds joined)."""
    kinds: dict[tuple[str, str], list[str]] = {}
    for a, b in zip(stations[:-1], stations[1:], strict=True):
        kinds.setdefault((a, b), []).append("consecutive")
    for b in stations[1:]:
        kinds.setdefault((stations[0], b), []).append("first")
    return [(a, b, "+".join(k)) for (a, b), k in kinds.items()]


def with_named(pairs: list[tuple[str, str, str]], named: Sequence[tuple[str, str]]) -> list[tuple[str, str, str]]:
    """``pairs`` with the named ones marked (or added)."""
    index = {(a, b): i for i, (a, b, _) in enumerate(pairs)}
    out = list(pairs)
    for a, b in named:
        i = index.get((a, b))
        if i is None:
            index[(a, b)] = len(out)
            out.append((a, b, "named"))
        elif "named" not in out[i][2]:
            out[i] = (a, b, out[i][2] + "+named")
    return out


def parse_pair(text: str) -> tuple[str, str]:
    """``"A,B"`` -> (A, B) for ``--pair``."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--pair {text!r}: give two names, A,B")
    if parts[0] == parts[1]:
        raise ConfigError(f"--pair {text!r}: a pair of two different names")
    return parts[0], parts[1]


class _WorldBlocks:
    """Joint covariances of variables, mapped to world positions (3 x width Jacobians per key)."""

    def __init__(self, built: BuiltGraph, values: gtsam.Values, D: _Design, normal: _Normal) -> None:
        self.built, self.values, self.D, self.normal = built, values, D, normal
        self._J: dict[int, FloatArray] = {}
        self._marginal: dict[int, FloatArray] = {}

    def J(self, key: int) -> FloatArray:
        """d(world position) / d(tangent): [0 | R] for a pose (T·Exp([ω, v]) moves t by R v), I for a point."""
        if key not in self._J:
            width = len(self.normal.columns[key])
            if width == 6:
                self._J[key] = np.hstack([np.zeros((3, 3)), self.values.atPose3(key).rotation().matrix()])
            else:
                self._J[key] = np.eye(3)
        return self._J[key]

    def marginal(self, key: int) -> FloatArray:
        if key not in self._marginal:
            J = self.J(key)
            self._marginal[key] = J @ self.normal.joint([key]) @ J.T
        return self._marginal[key]

    def cross_in_clique(self, a: int, b: int) -> FloatArray | None:
        """World Σ_ab from the clique holding both, or None when no clique does."""
        first, other = (a, b) if self.normal.position[a] <= self.normal.position[b] else (b, a)
        self.normal.joint([first])  # the selected inversion, once
        owner = self.normal._owner  # noqa: SLF001 (the clique that eliminates each variable)
        assert owner is not None
        if other not in owner[first].keys:
            return None
        S = self.normal.joint([a, b])
        w = len(self.normal.columns[a])
        return self.J(a) @ S[:w, w:] @ self.J(b).T

    def solve(self, E: FloatArray) -> FloatArray:
        """N⁻¹ E (the quality control's triangular solves with the Bayes tree's R)."""
        return self.normal.solve(E)


def relative_precision(
    built: BuiltGraph,
    values: gtsam.Values,
    pairs: Sequence[tuple[str, str, str]],
    tolerance: Tolerance | None = None,
    probability: float = DEFAULT_PROBABILITY,
    excluded: frozenset[tuple[int, int]] = frozenset(),
    linear: Linearised | None = None,
) -> RelativePrecisions:
    """The relative precision of every (from, to, kind) pair at the solution ``values``; a name
    that is neither a stop nor a point is a GraphError naming it.  ``linear``: the adjustment's
    design and elimination (:attr:`Adjustment.linear`), reused when it serves these values."""
    if not 0.0 < probability < 1.0:
        raise ConfigError(f"probability must be in (0, 1), not {probability}")
    tolerance = tolerance or Tolerance()
    for a, b, _ in pairs:
        for name in (a, b):
            if name not in built.keys or not values.exists(built.keys[name]):
                raise GraphError(f"relative precision {a},{b}: unknown station or point {name!r}")
    keys = [(built.keys[a], built.keys[b]) for a, b, _ in pairs]
    if linear is not None and linear.serves(built, values, excluded):
        D, normal = linear.D, linear.normal  # its links: consecutive stops (quality.consecutive_links)
    else:
        D = design(built, values, excluded)
        linked = [k for k, (_, _, kind) in zip(keys, pairs, strict=True) if "consecutive" in kind]
        normal = _Normal(D, built.keys, linked)
    blocks = _WorldBlocks(built, values, D, normal)
    cross: list[FloatArray | None] = [blocks.cross_in_clique(a, b) for a, b in keys]
    missing = [i for i, c in enumerate(cross) if c is None]
    for i, block in _cross_by_solves(blocks, [keys[i] for i in missing]).items():
        cross[missing[i]] = block
    C = np.empty((len(pairs), 3, 3))
    for i, ((a, b), S_ab) in enumerate(zip(keys, cross, strict=True)):
        assert S_ab is not None
        C[i] = blocks.marginal(a) + blocks.marginal(b) - S_ab - S_ab.T
    p = np.array([_position(built, values, name) for a, b, _ in pairs for name in (a, b)]).reshape(len(pairs), 2, 3)
    distance = np.hypot(*(p[:, 1, :2] - p[:, 0, :2]).T) if len(pairs) else np.zeros(0)
    a95, b95, theta = ellipse_axes(C[:, :2, :2], probability)
    return RelativePrecisions(
        [a for a, _, _ in pairs],
        [b for _, b, _ in pairs],
        [k for _, _, k in pairs],
        distance,
        a95,
        b95,
        theta,
        np.sqrt(np.clip(C[:, 2, 2], 0.0, None)),
        C,
        tolerance,
        probability,
    )


def _with_links(D: _Design, links: list[tuple[int, int]], built: BuiltGraph) -> _Design:
    """The design's factor groups plus one zero row on each linked pair: the same normal equations,
    but the elimination keeps the two in one clique, so the selected inversion holds their joint
    covariance (consecutive stops: without it none of 1000 shared a clique, and each took a solve)."""
    if not links:
        return D
    width = {built.keys[name]: n for name, n in Counter(D.names).items()}
    m = len(D.e)
    groups = [
        _Group(m + i, m + i + 1, [a, b], [np.zeros((1, width[a])), np.zeros((1, width[b]))])
        for i, (a, b) in enumerate(links)
    ]
    return dataclasses.replace(D, e=np.concatenate([D.e, np.zeros(len(links))]), groups=D.groups + groups)


def _position(built: BuiltGraph, values: gtsam.Values, name: str) -> FloatArray:
    key = built.keys[name]
    return values.atPose3(key).translation() if built.is_station(name) else np.asarray(values.atPoint3(key), float)


def _cross_by_solves(blocks: _WorldBlocks, pairs: list[tuple[int, int]]) -> dict[int, FloatArray]:
    """World Σ_ab of pairs no clique holds: each pair is served by the solve N⁻¹E of its more
    frequent variable (a hub: the first stop for "every stop to the first"), hubs batched into
    sparse solves of at most ``quality.rhs_chunk`` right-hand sides (fewer on a large network: memory)."""
    if not pairs:
        return {}
    count = Counter(k for pair in pairs for k in pair)
    served: dict[int, list[tuple[int, int, bool]]] = {}  # hub -> (pair index, other key, hub is 'a')
    for i, (a, b) in enumerate(pairs):
        if count[a] >= count[b]:
            served.setdefault(a, []).append((i, b, True))
        else:
            served.setdefault(b, []).append((i, a, False))
    normal = blocks.normal
    n = blocks.D.A.shape[1]
    out: dict[int, FloatArray] = {}
    hubs = list(served)
    batch: list[int] = []
    for h, hub in enumerate(hubs):
        batch.append(hub)
        width = sum(len(normal.columns[k]) for k in batch)
        if h + 1 < len(hubs) and width + len(normal.columns[hubs[h + 1]]) <= max(rhs_chunk(n), 6):
            continue
        columns = [j for k in batch for j in normal.columns[k]]
        E = np.zeros((n, len(columns)))
        E[columns, np.arange(len(columns))] = 1.0
        X = blocks.solve(E)  # column block of N⁻¹ for the batch's variables
        offset = 0
        for k in batch:
            w = len(normal.columns[k])
            for i, other, hub_is_a in served[k]:
                S_other_hub = X[normal.columns[other], offset : offset + w]  # Σ(other, hub), tangent
                world = blocks.J(other) @ S_other_hub @ blocks.J(k).T
                out[i] = world.T if hub_is_a else world  # Σ_ab with a first
            offset += w
        batch = []
    return out


def ellipse_axes(
    C_xy: FloatArray, probability: float = DEFAULT_PROBABILITY
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Semi-axes (m) and the major axis' direction (rad from east, in (-π/2, π/2]) of the 2-D
    confidence ellipses of a stack of 2x2 covariances (closed-form eigenvalues; the same as
    :func:`cpsgraph.estimation.quality.error_ellipse` one at a time)."""
    C = np.asarray(C_xy, float).reshape(-1, 2, 2)
    xx, yy, xy = C[:, 0, 0], C[:, 1, 1], 0.5 * (C[:, 0, 1] + C[:, 1, 0])
    mean = 0.5 * (xx + yy)
    radius = np.hypot(0.5 * (xx - yy), xy)
    k = chi2_ppf(probability, 2)
    a = np.sqrt(np.clip(mean + radius, 0.0, None) * k)
    b = np.sqrt(np.clip(mean - radius, 0.0, None) * k)
    theta = 0.5 * np.arctan2(2.0 * xy, xx - yy)
    theta = np.where(theta <= -math.pi / 2, theta + math.pi, theta)
    return a, b, theta
