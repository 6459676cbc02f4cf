"""Campaign log -> GTSAM factor graph + initial values (fast C++ model or the reference model)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.campaign.ties import tie_sets
from cpsgraph.errors import GraphError
from cpsgraph.estimation import factors
from cpsgraph.estimation import kinds as estimation_kinds
from cpsgraph.estimation.initialise import InitialGuess, initialise, level_offsets
from cpsgraph.estimation.shot_sets import shot_set_factor
from cpsgraph.estimation.ties import tie_set_factor

Model = Literal["fast", "reference"]


@dataclass(frozen=True)
class ExtraFactor:
    """A factor beyond the log (e.g. an ICP relative pose): the variables it joins and a maker
    called with their keys.  iSAM2 adds it in the update that brings its last variable."""

    names: tuple[str, ...]
    make: Callable[[list[int]], gtsam.NonlinearFactor]
    label: str = "extra"


def station_key(index: int) -> int:
    """Key of parent stop ``index`` (a body Pose3, or its level pose in the fast model)."""
    return gtsam.symbol("x", index)


def point_key(index: int) -> int:
    """Key of prism position ``index`` (a Point3)."""
    return gtsam.symbol("p", index)


@dataclass
class BuiltGraph:
    log: CampaignLog
    model: Model
    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    keys: dict[str, int]
    guess: InitialGuess
    # iSAM2: one entry per update: (factor indices into ``graph``, names of the new variables)
    updates: list[tuple[list[int], list[str]]] = field(default_factory=list)
    offsets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # level-frame offset of each complete shot
    level_azimuth: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # level-frame azimuth of each shot (NaN: none)
    shots_of_station: dict[str, list[int]] = field(default_factory=dict)
    shots_of_target: dict[str, list[int]] = field(default_factory=dict)
    prisms: dict[str, tuple[str, float]] = field(default_factory=dict)  # prism variable -> (target, height)
    shot_end: list[str] = field(default_factory=list)  # the variable each shot ends on (target or prism)
    shot_factor_index: dict[int, int] = field(default_factory=dict)  # shot -> its factor's index in graph
    # factor index -> (tied variable, point it is tied to): a prism at a target height above its point,
    # or a setup's position above the point it stands on.  Exact constraints held by a tight sigma.
    ties: dict[int, tuple[int, int]] = field(default_factory=dict)
    # (shot, kind index) -> index in graph of the factor of a part kind the shot measured (the
    # horizontal distance...; one factor per part; the first is the shot's own factor if the shot
    # measured no polar-shot component)
    part_factor_index: dict[tuple[int, int], int] = field(default_factory=dict)
    # tie set number -> index in graph of its one factor, and its members (indices into log.ties)
    tie_factor_index: dict[int, int] = field(default_factory=dict)
    tie_members: dict[int, list[int]] = field(default_factory=dict)
    # correlated shot set (index into log.shot_sets) -> index in graph of its one factor; its shots'
    # own slots hold a row with no information (shot_factor_index stays every shot's)
    shot_set_factor_index: dict[int, int] = field(default_factory=dict)
    datum_defect: list[str] = field(default_factory=list)  # the motions the datum factor removes (datum.py)

    @property
    def set_of_shot(self) -> dict[int, int]:
        """Shot -> the correlated set (index into ``log.shot_sets``) it is a member of."""
        return {i: s for s, shot_set in enumerate(self.log.shot_sets) for i in shot_set.shots}

    def is_station(self, name: str) -> bool:
        return name in self.log.station_tilt

    @property
    def shot_factor_ids(self) -> list[int]:
        """Index in ``graph`` of each shot's factor, in shot order."""
        return [self.shot_factor_index[i] for i in range(self.log.n_shots)]


def prism_key(index: int) -> int:
    """Key of the prism of a target carried at a target height (a Point3 tied to the target)."""
    return gtsam.symbol("q", index)


def prism_name(target: str, target_height_m: float) -> str:
    return f"{target}@{target_height_m:g}m"


def uses_level_poses(log: CampaignLog, model: Model) -> bool:
    """The fast model of a levelled log solves on level poses Rz(yaw); everything else on body poses."""
    return model == "fast" and log.shot_frame == "levelled"


def station_initial_pose(log: CampaignLog, model: Model, name: str, xyz: np.ndarray, yaw: float) -> gtsam.Pose3:
    if uses_level_poses(log, model):
        return gtsam.Pose3(gtsam.Rot3.Yaw(yaw), np.asarray(xyz, float))
    roll, pitch = log.station_tilt[name]
    return gtsam.Pose3(gtsam.Rot3.Ypr(yaw, pitch, roll), np.asarray(xyz, float))


def _station_factors(log: CampaignLog, model: Model, name: str, key: int) -> list[gtsam.NonlinearFactor]:
    """Attitude and control factors of one stop."""
    out: list[gtsam.NonlinearFactor] = []
    control = log.control.get(name)
    has_yaw_control = control is not None and control.yaw_rad is not None
    if uses_level_poses(log, model):
        if has_yaw_control:
            out.append(factors.level_yaw_prior_factor(key, control.yaw_rad, control.sigma_yaw_rad))
        else:
            out.append(factors.level_pin_factor(key))
    else:
        roll, pitch = log.station_tilt[name]
        sigma_roll, sigma_pitch = log.station_tilt_sigma[name]
        out.append(factors.attitude_factor(key, roll, pitch, float(np.sqrt(sigma_roll * sigma_pitch))))
        if has_yaw_control:
            out.append(factors.yaw_prior_factor(key, control.yaw_rad, control.sigma_yaw_rad))
    if control is not None:
        out.append(factors.position_prior_factor(key, control.xyz_m, control.sigma_xyz_m))
    return out


def _assign_keys(log: CampaignLog) -> tuple[dict[str, int], dict[str, tuple[str, float]], list[str]]:
    """Keys of stops, points and prisms; the name of the variable each shot ends on."""
    keys: dict[str, int] = {}
    for i, name in enumerate(log.stations):
        keys[name] = station_key(i)
    for i, name in enumerate(log.points):
        keys[name] = point_key(i)
    prisms: dict[str, tuple[str, float]] = {}
    shot_end: list[str] = []
    for target, height in zip(log.shot_target, log.shot_target_height_m.tolist(), strict=True):
        if height == 0.0:
            shot_end.append(target)
            continue
        name = prism_name(target, height)
        if name not in prisms:
            prisms[name] = (target, height)
            keys[name] = prism_key(len(prisms) - 1)
        shot_end.append(name)
    return keys, prisms, shot_end


def _shot_factor_list(
    log: CampaignLog, model: Model, keys: dict[str, int], shot_end: list[str], order: list[int]
) -> dict[int, gtsam.NonlinearFactor]:
    shots, sigmas = log.shots_rae, log.shot_sigmas_rae
    station_keys = [keys[log.shot_station[i]] for i in order]
    end_keys = [keys[shot_end[i]] for i in order]
    if model == "reference":
        frame = log.shot_frame
        return {
            i: factors.reference_shot_factor(a, b, shots[i], sigmas[i], frame)
            for i, a, b in zip(order, station_keys, end_keys, strict=True)
        }
    # fast: every shot is measured in the frame of its pose variable (level pose or body pose)
    measured_all = kinds.measured(shots).all(axis=1)  # one vector pass, not a numpy call per shot
    complete = [n for n, i in enumerate(order) if measured_all[i]]
    out: dict[int, gtsam.NonlinearFactor] = {}
    made = (
        factors.level_shot_factors(
            [station_keys[n] for n in complete],
            [end_keys[n] for n in complete],
            shots[[order[n] for n in complete]],
            sigmas[[order[n] for n in complete]],
        )
        if complete
        else []
    )
    out.update({order[n]: f for n, f in zip(complete, made, strict=True)})
    for n, i in enumerate(order):
        if i not in out:
            out[i] = factors.fast_partial_shot_factor(station_keys[n], end_keys[n], shots[i], sigmas[i])
    return out


class _Adder:
    """Adds each variable once, with its own factors (attitude, control, ties), in update order."""

    def __init__(self, built: BuiltGraph, prisms: dict[str, tuple[str, float]]) -> None:
        self.built, self.prisms, self.added = built, prisms, set()

    def _factor(self, factor: gtsam.NonlinearFactor, factor_ids: list[int]) -> None:
        factor_ids.append(self.built.graph.size())
        self.built.graph.add(factor)

    def add(self, name: str, new_names: list[str], factor_ids: list[int]) -> None:
        if name in self.added:
            return
        self.added.add(name)
        built, log, keys = self.built, self.built.log, self.built.keys
        guess = built.guess
        key = keys[name]
        if name in self.prisms:
            target, height = self.prisms[name]
            self.add(target, new_names, factor_ids)
            new_names.append(name)
            built.initial.insert(key, np.asarray(guess.point_xyz[target], float) + np.array([0.0, 0.0, height]))
            built.ties[built.graph.size()] = (key, keys[target])
            self._factor(factors.prism_tie_factor(keys[target], key, height), factor_ids)
            return
        new_names.append(name)
        if name in log.station_tilt:
            xyz, yaw = guess.station_xyz_yaw[name]
            built.initial.insert(key, station_initial_pose(log, built.model, name, xyz, yaw))
            for f in _station_factors(log, built.model, name, key):
                self._factor(f, factor_ids)
            mark = log.station_point.get(name)
            if mark is not None:
                self.add(mark, new_names, factor_ids)
                built.ties[built.graph.size()] = (key, keys[mark])
                self._factor(factors.setup_tie_factor(key, keys[mark], log.instrument_height_m(name)), factor_ids)
            return
        built.initial.insert(key, np.asarray(guess.point_xyz[name], float))
        control = log.control.get(name)
        if control is not None:
            self._factor(factors.point_prior_factor(key, control.xyz_m, control.sigma_xyz_m), factor_ids)


def build_graph(
    log: CampaignLog,
    model: Model = "fast",
    guess: InitialGuess | None = None,
    extra_factors: list[ExtraFactor] | None = None,
) -> BuiltGraph:
    """All factors of the log, initial values, and the grouping into per-step iSAM2 updates."""
    if log.n_shots == 0 and not log.ties:
        raise GraphError(f"{log.source}: no shots and no ties, nothing to solve")
    guess = guess or initialise(log)
    keys, prisms, shot_end = _assign_keys(log)
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    offsets, azimuth = (
        (guess.level_offsets, guess.level_azimuth) if guess.level_offsets is not None else level_offsets(log)
    )
    built = BuiltGraph(
        log,
        model,
        graph,
        initial,
        keys,
        guess,
        offsets=offsets,
        level_azimuth=azimuth,
        prisms=prisms,
        shot_end=shot_end,
    )
    for i, (station, target) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
        built.shots_of_station.setdefault(station, []).append(i)
        built.shots_of_target.setdefault(target, []).append(i)
    order = [i for run in guess.update_order for i in run.shot_indices]
    has_rae = kinds.measured(log.shots_rae).any(axis=1)  # else the shot measured parts only (hdistance...)
    in_set = built.set_of_shot  # a set's shots are its factor's (estimation/shot_sets.py)
    shot_factors = _shot_factor_list(log, model, keys, shot_end, [i for i in order if has_rae[i] and i not in in_set])
    if not _add_common_case(built, shot_factors):
        _add_general(built, shot_factors)
    # Stops with attitude and control but no shots were rejected by initialise(); nothing is left out.
    if extra_factors:
        _add_extra_factors(built, extra_factors)
    if log.datum_axes:  # a free network: its datum by minimum constraints on the datum points (last factor)
        from cpsgraph.estimation.datum import add_datum

        add_datum(built)
    return built


def _is_common_case(built: BuiltGraph) -> bool:
    """C++ factors, complete shots, no prisms, no setups: the log most campaigns write (either frame).
    The straight-line path adds one factor per shot, its polar shot: every shot measured exactly the
    registry's polar-shot kinds (range, azimuth, elevation) and no other kind, whatever kinds exist."""
    log = built.log
    if built.model != "fast" or built.prisms or log.station_point or log.ties or log.shot_sets:
        return False
    measured = log.measured_by_kind
    polar = [k.index for k in kinds.SHOT_RAE]
    others = [k.index for k in kinds.KINDS if k not in kinds.SHOT_RAE]
    return bool(measured[:, polar].all() and not measured[:, others].any())


def _add_common_case(built: BuiltGraph, shot_factors: dict[int, gtsam.NonlinearFactor]) -> bool:
    """The variables and factors of the common log, straight-line in update order: the same graph,
    values and updates as :func:`_add_general` (tests/test_fast_path.py), without its per-variable
    method calls and branches.  Measured: build_graph (guess given) 57 -> 53 ms CPU at 1000 cycles.  False if the log
    needs the general adder."""
    if not _is_common_case(built):
        return False
    log, model, graph, initial, keys = built.log, built.model, built.graph, built.initial, built.keys
    stations, points, control = built.guess.station_xyz_yaw, built.guess.point_xyz, log.control
    targets, shot_index = log.shot_target, built.shot_factor_index
    added: set[str] = set()
    n = graph.size()
    for run in built.guess.update_order:
        new_names: list[str] = []
        factor_ids: list[int] = []
        if run.station not in added:
            added.add(run.station)
            new_names.append(run.station)
            key = keys[run.station]
            xyz, yaw = stations[run.station]
            initial.insert(key, station_initial_pose(log, model, run.station, xyz, yaw))
            for f in _station_factors(log, model, run.station, key):
                factor_ids.append(n)
                graph.add(f)
                n += 1
        for i in run.shot_indices:
            target = targets[i]
            if target not in added:
                added.add(target)
                new_names.append(target)
                initial.insert(keys[target], np.asarray(points[target], float))
                entry = control.get(target)
                if entry is not None:
                    factor_ids.append(n)
                    graph.add(factors.point_prior_factor(keys[target], entry.xyz_m, entry.sigma_xyz_m))
                    n += 1
            shot_index[i] = n
            factor_ids.append(n)
            graph.add(shot_factors[i])
            n += 1
        built.updates.append((factor_ids, new_names))
    return True


def _add_general(built: BuiltGraph, shot_factors: dict[int, gtsam.NonlinearFactor]) -> None:
    """Any log: prisms, setups, partial shots, body poses, the reference model."""
    graph, shot_end = built.graph, built.shot_end
    parts = _measured_parts(built.log)
    adder = _Adder(built, built.prisms)
    in_set = built.set_of_shot
    waiting = {s: len(shot_set.shots) for s, shot_set in enumerate(built.log.shot_sets)}
    for run in built.guess.update_order:
        new_names: list[str] = []
        factor_ids: list[int] = []
        adder.add(run.station, new_names, factor_ids)
        for i in run.shot_indices:
            adder.add(shot_end[i], new_names, factor_ids)
            built.shot_factor_index[i] = graph.size()
            factor_ids.append(graph.size())
            if i in in_set:  # the set's factor carries it, once its last shot's variables are in
                graph.add(factors.void_factor(built.keys[built.log.shot_station[i]], built.keys[shot_end[i]]))
                waiting[in_set[i]] -= 1
                if not waiting[in_set[i]]:
                    _add_shot_set(built, in_set[i], factor_ids)
                continue
            own = parts.get(i, [])
            if i in shot_factors:
                graph.add(shot_factors[i])
            else:  # a shot of parts only: its first part's factor is the shot's
                graph.add(_part_factor(built, i, own[0]))
                own = own[1:]
            for part in own:
                factor_ids.append(graph.size())
                graph.add(_part_factor(built, i, part))
        built.updates.append((factor_ids, new_names))
    if built.log.ties:
        _add_ties(built, adder)


def _add_shot_set(built: BuiltGraph, number: int, factor_ids: list[int]) -> None:
    """Correlated set ``number``'s one factor (its shots' slots hold rows with no information)."""
    built.shot_set_factor_index[number] = built.graph.size()
    factor_ids.append(built.graph.size())
    built.graph.add(shot_set_factor(built, built.log.shot_sets[number]))


def _add_ties(built: BuiltGraph, adder: _Adder) -> None:
    """One factor per tie set (campaign/ties.py), in a last update with the points only ties reach."""
    log, graph = built.log, built.graph
    new_names: list[str] = []
    factor_ids: list[int] = []
    for number, members in tie_sets(log.ties).items():
        for i in members:
            for point in log.ties[i].points:
                adder.add(point, new_names, factor_ids)
        built.tie_factor_index[number] = graph.size()
        built.tie_members[number] = members
        factor_ids.append(graph.size())
        graph.add(tie_set_factor(log.ties, members, log.tie_covariance, built.keys))
    built.updates.append((factor_ids, new_names))


# A part a shot measured: its kind, its model's factor maker, its value and its sigma.
_Part = tuple[kinds.Kind, Callable[..., gtsam.NonlinearFactor], float, float]


def _measured_parts(log: CampaignLog) -> dict[int, list[_Part]]:
    """Shot -> the parts it measured (registry order), for the shots that measured any (the values as
    Python floats, read once: read shot by shot, build_graph took 0.134 s instead of 0.122 s at 6000
    shots with horizontal distances, CPU)."""
    out: dict[int, list[_Part]] = {}
    for entry in kinds.parts():
        if entry.name not in log.shot_parts:
            continue
        make = estimation_kinds.part_model(entry).factor
        values, sigmas = entry.values(log), entry.sigmas(log)
        for i in np.flatnonzero(kinds.measured(values)).tolist():
            out.setdefault(i, []).append((entry, make, float(values[i]), float(sigmas[i])))
    return {i: out[i] for i in sorted(out)}


def _part_factor(built: BuiltGraph, i: int, part: _Part) -> gtsam.NonlinearFactor:
    """Shot ``i``'s part (its model's factor), recorded in ``part_factor_index``."""
    entry, make, value, sigma = part
    built.part_factor_index[(i, entry.index)] = built.graph.size()
    return make(built.keys[built.log.shot_station[i]], built.keys[built.shot_end[i]], value, sigma)


def _add_extra_factors(built: BuiltGraph, extra_factors: list[ExtraFactor]) -> None:
    update_of = {name: k for k, (_, names) in enumerate(built.updates) for name in names}
    for extra in extra_factors:
        missing = [n for n in extra.names if n not in built.keys]
        if missing:
            raise GraphError(f"{extra.label} factor refers to unknown variable(s) {', '.join(missing)}")
        k = max(update_of[n] for n in extra.names)
        built.updates[k][0].append(built.graph.size())
        built.graph.add(extra.make([built.keys[n] for n in extra.names]))
