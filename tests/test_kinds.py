"""Every observation kind of the registry (cpsgraph/campaign/kinds.py, cpsgraph/estimation/kinds.py)
through the same checks: its Jacobians against central differences, the graph's factor linearising
to the registry's whitened error, the log and the Gama round trips, Σr = dof, observations.csv, and
snooping removing exactly one row of it.  A new kind added to the registry is checked here without a
new test; two toy kinds are added by this file alone: a shot kind (a height difference measured with
the shot, ``dz``) and a tie kind (a taped distance, ``tape``)."""

from __future__ import annotations

import dataclasses
import functools
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gama_tools import read_results, run_gama_local

from cpsgraph.campaign import gama_kinds, gama_xml
from cpsgraph.campaign import kinds as campaign_kinds
from cpsgraph.campaign.gama import import_gama
from cpsgraph.campaign.gama_export import export_gama
from cpsgraph.campaign.log import CampaignLog, read_log, write_log
from cpsgraph.campaign.ties import Tie, set_covariance
from cpsgraph.errors import LogFormatError
from cpsgraph.estimation import factors, kinds, quality
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import adjust
from cpsgraph.estimation.screening import screened_gama_import
from cpsgraph.estimation.snooping import without
from cpsgraph.estimation.solve import solve_built
from cpsgraph.estimation.ties import part_error_and_jacobians, set_error_and_jacobians, set_keys
from cpsgraph.geometry import wrap_angle
from cpsgraph.sim.simulate import SimulatedCampaign, simulate
from cpsgraph.studies.quality_control import qc_scenario

from helpers import with_hdist

# -- a shot kind added by this file only: the height difference of the shot (trigonometric levelling) --
#
# dz = z(prism) - z(instrument's axis), as a total station's display gives it (range x sin(elevation)
# reduced by the instrument): a part of the shot that depends on both heights.  Its entry (shots.csv
# columns dz_m, sigma_dz_m, its default sigma and read checks, a Gama codec), its model (error and
# Jacobians) and its factor are all here; nothing of the product is touched.  gama-local 2.03 has no
# height difference inside an <obs> (its schema 0.91 moved <dh> to <height-differences>, the levelling
# tie kind's), so the codec writes an element of its own (<shot-dz>): the Gama round trip checks the
# importer's and exporter's registry loops, not the real gama-local.

# sigma of dz over the tens of metres of the qc scenario: 1 arcsec of elevation at 50 m is 0.24 mm,
# the range's 2 mm x sin(elevation) under 0.5 mm; 1 mm is a cautious figure for both with the heights
DZ_SIGMA_M = 1e-3


def _dz_error_and_jacobians(T: gtsam.Pose3, p: np.ndarray, z: float) -> tuple[np.ndarray, ...]:
    """dz - z: the up component of the offset from the pose's origin to the point; the Pose3 tangent's
    translation is in the body frame (t + R dt), so d(t_z)/d(dt) is R's third row."""
    H_pose = np.zeros((1, 6))
    H_pose[0, 3:] = -T.rotation().matrix()[2]
    return np.array([float(p[2] - T.translation()[2]) - z]), H_pose, np.array([[0.0, 0.0, 1.0]])


def _dz_factor(a: int, b: int, value: float, sigma: float, noise=None) -> gtsam.NonlinearFactor:  # noqa: ANN001
    return factors.part_factor(_dz_error_and_jacobians, a, b, value, sigma, noise)


def _read_dz(reader, element: ET.Element, what: str) -> tuple[float, float, float]:  # noqa: ANN001
    value, stdev = (gama_xml.number(reader.path, element, name, what) for name in ("val", "stdev"))
    if stdev is None or stdev <= 0:
        raise LogFormatError(f"{reader.path}: {what}: needs a positive stdev (mm)")
    return value, 1e-3 * stdev, 1e-3


def _write_dz(value: float, sigma: float, _yaw: float | None) -> tuple[str, dict[str, str], float]:
    return "shot-dz", {"val": repr(float(value)), "stdev": repr(float(sigma * 1e3))}, 1e-3


def _dz_checks(dz: np.ndarray, ts) -> list:  # noqa: ANN001
    with np.errstate(invalid="ignore"):
        return [(np.abs(dz) > ts.max_range_m, lambda i: f"dz_m {dz[i]:g} m is beyond the total station's range")]


def _dz_sigma_checks(given: np.ndarray, ts) -> list:  # noqa: ANN001
    with np.errstate(invalid="ignore"):
        return [(given <= 0, lambda i: f"sigma_dz_m {given[i]} is not a positive sigma")]


DZ = campaign_kinds.Kind(
    "dz",
    len(campaign_kinds.KINDS),
    "m",
    True,
    True,
    "dz_m",
    "sigma_dz_m",
    "1 mm (the toy's own)",
    gama_kinds.ShotGama(("shot-dz",), _read_dz, _write_dz, 4),
    None,
    default_sigma_of=lambda ts, v: np.full(len(v), DZ_SIGMA_M),
    value_checks=_dz_checks,
    sigma_checks=_dz_sigma_checks,
)
DZ_MODEL = kinds.PartModel(_dz_error_and_jacobians, _dz_factor)  # no bulk form: per shot in the QC


@pytest.fixture(scope="module", autouse=True)
def shot_registry():
    """The registry with the toy shot kind added, for this module only."""
    campaign_kinds.register(DZ)
    kinds.register_model(DZ.name, DZ_MODEL)
    yield campaign_kinds.KINDS
    kinds.unregister_model(DZ.name)
    campaign_kinds.unregister(DZ)


KINDS = [*kinds.KINDS, DZ]
IDS = [k.name for k in KINDS]
FRAMES = ("levelled", "instrument")
GAMA = Path(__file__).parent / "data" / "gama"
# the network holding each kind: zoltan's slope distances, directions and zenith angles; gama-local's
# horizontal distances (and directions); the toy's: the simulated log with every kind, exported
GAMA_NETWORK = {"range": "zoltan-test_3d_dms.gkf", "elevation": "zoltan-test_3d_dms.gkf"}


@pytest.fixture(scope="module")
def campaign() -> SimulatedCampaign:
    return simulate(qc_scenario(11, n_stops=6))


@pytest.fixture(scope="module")
def every_kind(campaign, shot_registry) -> CampaignLog:
    """The simulated log with every kind: its polar shots, horizontal distances and the toy's dz (from
    the simulation's truth plus DZ_SIGMA_M noise)."""
    log = with_hdist(campaign)
    rng = np.random.default_rng(8)
    heights = np.asarray(log.shot_target_height_m, float)
    true = [
        float(campaign.p_world_point[t][2] + h - campaign.T_world_station[s].translation()[2])
        for s, t, h in zip(log.shot_station, log.shot_target, heights, strict=True)
    ]
    dz = np.asarray(true) + rng.normal(size=log.n_shots) * DZ_SIGMA_M
    return DZ.with_values(log, dz, np.full(log.n_shots, DZ_SIGMA_M))


def _pose_and_point(rng: np.random.Generator) -> tuple[gtsam.Pose3, np.ndarray]:
    T = gtsam.Pose3(
        gtsam.Rot3.Ypr(rng.uniform(-math.pi, math.pi), rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)),
        rng.uniform(-20, 20, 3),
    )
    return T, T.translation() + rng.uniform(5, 60, 3) * rng.choice([-1, 1], 3)


def test_registry_facts_are_consistent() -> None:
    assert [k.index for k in KINDS] == list(range(len(KINDS)))
    assert quality.COMPONENTS == campaign_kinds.NAMES == list(IDS)
    assert campaign_kinds.KINDS == KINDS and [k.name for k in campaign_kinds.parts()] == ["hdistance", "dz"]
    assert {k.name for k in KINDS if k.is_length} == {"range", "hdistance", "dz"}
    assert {k.name for k in KINDS if k.depends_on_heights} == {"range", "elevation", "dz"}
    assert all(k.unit == ("m" if k.is_length else "rad") for k in KINDS)
    assert all(k.log_column.endswith("_" + k.unit) and k.sigma_column == "sigma_" + k.log_column for k in KINDS)


def test_no_module_outside_the_entries_names_a_shot_kind_constant() -> None:
    """The product reads a shot kind through the registry: no module names the horizontal distance's
    entry (the ``HDISTANCE`` constant the log, the graph and the quality control once used) or its
    arrays (``shot_hdist_m``); the log holds every part in ``shot_parts``."""
    root = Path(__file__).parent.parent / "cpsgraph"
    named = [
        f"{path.relative_to(root.parent)}:{n}"
        for path in sorted(root.rglob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), start=1)
        if "HDISTANCE" in line or "shot_hdist_m" in line or "hdist_factor_index" in line
    ]
    assert named == []


def test_one_instrument_shot_model() -> None:
    """The quality control's instrument-frame model is the graph's (one function), and on a level
    pose it equals the levelled model in the error and in every column but roll and pitch (which the
    levelled model does not see: the instrument levels itself)."""
    assert quality.instrument_shot_error_and_jacobians is factors.body_shot_error_and_jacobians
    rng = np.random.default_rng(4)
    for _ in range(20):
        _, p = _pose_and_point(rng)
        T = gtsam.Pose3(gtsam.Rot3.Yaw(rng.uniform(-3, 3)), rng.uniform(-9, 9, 3))
        z = rng.normal(size=3) * 0.1
        e_body, H_body, Hp_body = factors.body_shot_error_and_jacobians(T, p, z)
        e_level, H_level, Hp_level = factors.shot_error_and_jacobians(T, p, z)
        np.testing.assert_allclose(e_body, e_level, atol=1e-12)
        np.testing.assert_allclose(H_body[:, 2:], H_level[:, 2:], atol=1e-12)
        np.testing.assert_allclose(Hp_body, Hp_level, atol=1e-12)


@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_jacobians_match_central_differences(entry, frame) -> None:
    rng = np.random.default_rng(entry.index + 10)
    for _ in range(10):
        T, p = _pose_and_point(rng)
        measured = np.full(len(KINDS), np.nan)
        measured[entry.index] = rng.uniform(0.1, 1.0)
        rows = [entry.index]

        def err(T_: gtsam.Pose3, p_: np.ndarray, z: np.ndarray = measured, rows: list[int] = rows) -> np.ndarray:
            return kinds.error_and_jacobians(frame, T_, p_, p_, z, rows)[0]

        e, H_pose, H_point = kinds.error_and_jacobians(frame, T, p, p, measured, rows)
        numeric_pose = np.column_stack(
            [wrap_angle(err(T.retract(d), p) - err(T.retract(-d), p)) / 2e-6 for d in np.eye(6) * 1e-6]
        )
        numeric_point = np.column_stack([wrap_angle(err(T, p + d) - err(T, p - d)) / 2e-6 for d in np.eye(3) * 1e-6])
        np.testing.assert_allclose(H_pose, numeric_pose, atol=1e-6)
        np.testing.assert_allclose(H_point, numeric_point, atol=1e-6)


def _only(log: CampaignLog, shot: int, entry: campaign_kinds.Kind) -> CampaignLog:
    """The log with shot ``shot`` measuring ``entry`` alone (its other kinds NaN)."""
    for other in KINDS:
        if other is not entry:
            log = other.with_value(log, shot, np.nan)
    return log


@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_graph_factor_linearises_to_the_whitened_registry_error(every_kind, campaign, entry) -> None:
    """The factor build_graph makes for a shot measuring this kind alone, linearised by GTSAM at the
    truth: A = H / sigma and b = -e / sigma of the registry's model, in every column but the level
    pose's roll and pitch (held by its pin; a partial shot's factor is the instrument-frame one)."""
    shots = (4, 9)
    log = every_kind
    for i in shots:
        log = _only(log, i, entry)
    built = build_graph(log)
    values = gtsam.Values()
    for name in log.stations:
        T = campaign.T_world_station[name]
        values.insert(built.keys[name], gtsam.Pose3(gtsam.Rot3.Yaw(T.rotation().yaw()), T.translation()))
    for name in log.points:
        values.insert(built.keys[name], campaign.p_world_point[name])
    measured, sigmas = campaign_kinds.measured_values(log), campaign_kinds.measured_sigmas(log)
    for i in shots:
        f = built.shot_factor_index[i]
        linear = built.graph.at(f).linearize(values)
        A, b = linear.jacobian()
        keys = list(built.graph.at(f).keys())
        T, p = values.atPose3(keys[0]), np.asarray(values.atPoint3(keys[1]))
        e, H_pose, H_point = kinds.error_and_jacobians(log.shot_frame, T, p, p, measured[i], [entry.index])
        s = sigmas[i, entry.index]
        expected = np.hstack([H_pose, H_point]) / s
        np.testing.assert_allclose(A[:, 2:], expected[:, 2:], rtol=1e-6, atol=1e-6 * np.abs(A).max())
        np.testing.assert_allclose(b, -e / s, atol=1e-9)


@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_log_round_trip(every_kind, tmp_path, entry) -> None:
    again = read_log(write_log(every_kind, tmp_path / "log"))
    np.testing.assert_array_equal(entry.values(again), entry.values(every_kind))
    np.testing.assert_array_equal(entry.sigmas(again), entry.sigmas(every_kind))
    partial = entry.with_value(every_kind, 2, np.nan)  # one shot without it: an empty cell, read as NaN
    if not np.isnan(campaign_kinds.measured_values(partial)[2]).all():
        back = read_log(write_log(partial, tmp_path / "partial"))
        assert np.isnan(entry.values(back)[2]) and back.n_observations == every_kind.n_observations - 1


@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_gama_round_trip(tmp_path, entry) -> None:
    """import -> export -> import of the Gama network that holds the kind: the same values."""
    network = GAMA / GAMA_NETWORK.get(entry.name, "gama-local.gkf")
    if entry is DZ:  # no Gama network has it: zoltan's with each shot's range x sin(elevation), exported
        log = import_gama(GAMA / "zoltan-test_3d_dms.gkf").log
        r, el = log.shots_rae[:, 0], log.shots_rae[:, 2]
        network = tmp_path / "with-dz.gkf"
        log = DZ.with_values(log, r * np.sin(el), np.full(log.n_shots, DZ_SIGMA_M))
        ET.ElementTree(export_gama(log, network).getroot()).write(network)
    first = import_gama(network)
    values = entry.values(first.log)
    assert np.isfinite(values).sum() > 10
    path = tmp_path / "again.gkf"
    ET.ElementTree(export_gama(first.log, path).getroot()).write(path)
    again = import_gama(path)
    assert again.log.n_shots == first.log.n_shots
    delta = entry.values(again.log) - values
    if entry.unit == "rad":
        delta = wrap_angle(delta)
    np.testing.assert_array_equal(np.isnan(delta), np.isnan(values))
    assert np.nanmax(np.abs(delta)) < 1e-12
    np.testing.assert_allclose(entry.sigmas(again.log)[~np.isnan(values)], entry.sigmas(first.log)[~np.isnan(values)])


@pytest.fixture(scope="module")
def adjusted(every_kind):
    built = build_graph(every_kind)
    values = solve_built(built).values
    return built, values, adjust(built, values)


def test_redundancy_numbers_sum_to_dof(adjusted) -> None:
    """Σ r over every component of every kind = dof (the constraints, ties and fixed priors have r ≈ 0)."""
    _, _, a = adjusted
    assert {c.component for c in a.components} == set(IDS)
    assert sum(c.redundancy for c in a.components) == pytest.approx(a.dof, abs=1e-4)


@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_snooping_removes_one_row_of_the_kind(adjusted, every_kind, entry) -> None:
    """Removing (shot, kind) from the graph is one row and one dof less, and the same vᵀPv as the log
    that never measured it (an independent graph)."""
    built, values, a = adjusted
    shot = 4
    excluded = {(shot, entry.index)}
    reduced = solve_built(without(built, excluded, values)).values
    b = adjust(built, reduced, excluded=frozenset(excluded))
    assert (a.n_rows - b.n_rows, a.dof - b.dof) == (1, 1)
    assert not any(c.shot == shot and c.component == entry.name for c in b.components)
    never = build_graph(entry.with_value(every_kind, shot, np.nan))
    c = adjust(never, solve_built(never).values)
    assert c.dof == b.dof
    assert b.vtpv == pytest.approx(c.vtpv, rel=1e-6)


@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_observations_csv_names_every_kind(adjusted, entry, tmp_path) -> None:
    """observations.csv: one row per component, this kind's rows named by it, one per shot that measured it."""
    from cpsgraph.io.report import write_observations

    built, _, a = adjusted
    write_observations(a, tmp_path / "observations.csv")
    rows = [line.split(",") for line in (tmp_path / "observations.csv").read_text().splitlines()[1:]]
    assert len(rows) == len(a.components)
    measured = int(campaign_kinds.measured(entry.values(built.log)).sum())
    assert measured > 0 and sum(r[3] == entry.name for r in rows) == measured


def test_a_new_shot_kinds_columns_are_read_and_checked(every_kind, tmp_path) -> None:
    """The toy's shots.csv columns are read by the log's loop over the registry: written, read back, its
    empty sigma takes its entry's default, and a bad cell is refused naming the row and the column."""
    folder = write_log(every_kind, tmp_path / "log")
    header, *lines = (folder / "shots.csv").read_text().splitlines()
    assert header.split(",")[-4:] == ["hdist_m", "sigma_hdist_m", "dz_m", "sigma_dz_m"]
    cells = [line.split(",") for line in lines]
    cells[3][-1] = ""  # empty sigma: the entry's default
    (folder / "shots.csv").write_text("\n".join([header, *(",".join(c) for c in cells)]) + "\n")
    assert DZ.sigmas(read_log(folder))[3] == DZ_SIGMA_M
    cells[5][-1] = "-1"
    (folder / "shots.csv").write_text("\n".join([header, *(",".join(c) for c in cells)]) + "\n")
    with pytest.raises(LogFormatError, match=r"shots.csv: row 7: sigma_dz_m -1.0 is not a positive sigma"):
        read_log(folder)


# -- a kind added through the registry only: a taped distance between marks -------------------------
#
# Its entry (with its gama-local codec), its model: nothing else of the product is touched; the checks
# above run over it as over every other kind.  gama-local has no element for a taped distance, so its
# codec writes one of its own (<tape-distances>): the Gama round trip checks the codec through the
# importer's and the exporter's registry loops, not against the real gama-local.

TAPE_SIGMA_M = 0.002  # a steel tape over tens of metres, pulled and read by hand


def _read_tapes(reader, element: ET.Element, _place) -> None:  # noqa: ANN001 (the importer's reader)
    for n, tape in enumerate(e for e in element if gama_xml.tag(e) == "tape"):
        a, b = tape.get("from"), tape.get("to")
        what = f"tape {a} -> {b} (element {n + 1})"
        value, stdev = (gama_xml.number(reader.path, tape, name, what) for name in ("val", "stdev"))
        if not a or not b or value is None or stdev is None or stdev <= 0:
            raise LogFormatError(f"{reader.path}: {what}: needs from, to, val and a positive stdev (mm)")
        reader.add_ties([("tape_distance", a, b, value)], [(1e-3 * stdev) ** 2], what)


def _write_tapes(source: str, po: ET.Element, ties: list[Tie], _C: np.ndarray, correlated: bool) -> None:
    if correlated:
        raise LogFormatError(f"{source}: tie set {ties[0].set}: correlated tapes are not exported")
    block = ET.SubElement(po, "tape-distances")
    for t in ties:
        attributes = {"val": repr(float(t.value)), "stdev": repr(float(t.sigma * 1e3))}
        ET.SubElement(block, "tape", {"from": t.point_from, "to": t.point_to, **attributes})


TAPE = campaign_kinds.TieKind(
    "tape", ("tape_distance",), "m", 2, gama_kinds.TieGama("tape-distances", False, _read_tapes, _write_tapes)
)


def _tape(p: list[np.ndarray], z: float, axis: int) -> tuple[float, list[np.ndarray]]:
    d = np.asarray(p[1], float) - np.asarray(p[0], float)
    u = d / np.linalg.norm(d)
    return float(np.linalg.norm(d) - z), [-u, u]


@functools.cache
def _tape_log() -> CampaignLog:
    """zoltan-test_3d_dms (reduced to the marks) with taped distances between consecutive targets, from
    Gama's adjusted coordinates plus the tape's noise."""
    log = screened_gama_import(GAMA / "zoltan-test_3d_dms.gkf", heights="gama").log
    gama = read_results(GAMA / "zoltan-test_3d_dms.xml")["points"]
    where = {n: np.array([*g["xy"], g["z"]]) for n, g in gama.items() if g["xy"] is not None and g["z"] is not None}
    where |= {n: np.asarray(e.xyz_m, float) for n, e in log.control.items() if not np.any(e.sigma_xyz_m)}
    points = [t for t in dict.fromkeys(log.shot_target) if t in where][:9]
    rng = np.random.default_rng(5)
    ties = [
        Tie(
            n,
            "tape_distance",
            a,
            b,
            float(np.linalg.norm(where[b] - where[a]) + rng.normal(0, TAPE_SIGMA_M)),
            TAPE_SIGMA_M,
        )
        for n, (a, b) in enumerate(zip(points[:-1], points[1:], strict=True))
    ]
    return dataclasses.replace(log, ties=ties)


# -- the tie kinds (observations beside the shots: campaign/ties.py, estimation/ties.py) ------------
#
# Every check below runs over TIE_KINDS and the toy kind ``tape`` (a taped distance between marks, at
# the end of this file), which is added to the registry by this file alone: adding a kind touches its
# entry, its model, its Gama codec and this suite.

SUITE = GAMA / "suite" / "inputs"
# the Gama network holding each tie kind, and one it agrees with Gama on (tests/test_gama_suite.py);
# the toy kind's log is zoltan-test_3d_dms with taped distances added (_tape_log)
TIE_NETWORK = {
    "height_difference": "mikhail-7.4.gkf",
    "azimuth": "fixed-azimuth.gkf",
    "vector": "tst-tetrahedron-1.gkf",
    "coordinate": "seq-dsuloha-d.gkf",
}


def _tie_of(entry: campaign_kinds.TieKind, axis: int, value: float) -> Tie:
    return Tie(0, entry.parts[axis], "A", "" if entry.n_points == 1 else "B", value, 0.01)


@pytest.fixture(scope="module")
def registry():
    """The registry with the toy kind added (its entry, its part, its model): for this module only."""
    from cpsgraph.estimation import ties as estimation_ties

    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(campaign_kinds.TIE_KIND_BY_NAME, "tape", TAPE)
        patch.setitem(campaign_kinds.TIE_PARTS, "tape_distance", (TAPE, 0))
        patch.setitem(estimation_ties.TIE_MODELS, "tape", _tape)
        yield campaign_kinds.TIE_KIND_BY_NAME


def _tie_kinds(skip: tuple[str, ...] = ()) -> list:
    return [pytest.param(k, id=k.name) for k in (*campaign_kinds.TIE_KINDS, TAPE) if k.name not in skip]


def _kind_log(entry: campaign_kinds.TieKind, heights: str = "gama", screened: bool = True) -> CampaignLog:
    """The log holding the tie kind: its Gama network imported (screened: as ``solve`` reads it)."""
    if entry is TAPE:
        return _tape_log()
    path = SUITE / TIE_NETWORK[entry.name]
    return screened_gama_import(path, heights=heights).log if screened else import_gama(path, heights=heights).log


@pytest.fixture(scope="module")
def tie_networks(registry) -> dict[str, tuple]:
    """Each tie kind's log, built and adjusted (the Gama agreement is the suite's)."""
    out = {}
    for entry in registry.values():
        if entry.name == "vector":
            continue  # tst-tetrahedron-*: a free datum (the datum helper's part); its vectors are read below
        log = _kind_log(entry)
        built = build_graph(log)
        values = solve_built(built).values
        out[entry.name] = (log, built, values, adjust(built, values))
    return out


@pytest.mark.parametrize("entry", _tie_kinds())
def test_tie_jacobians_match_central_differences(registry, entry) -> None:
    rng = np.random.default_rng(len(entry.name))
    for _ in range(10):
        for axis in range(len(entry.parts)):
            tie = _tie_of(entry, axis, float(rng.uniform(-1, 1)))
            p = [rng.uniform(-50, 50, 3) for _ in range(entry.n_points)]
            _, H = part_error_and_jacobians(tie, p)
            for n in range(entry.n_points):
                numeric = []
                for d in np.eye(3) * 1e-6:
                    plus, minus = list(p), list(p)
                    plus[n], minus[n] = p[n] + d, p[n] - d
                    diff = part_error_and_jacobians(tie, plus)[0] - part_error_and_jacobians(tie, minus)[0]
                    numeric.append(wrap_angle(diff) / 2e-6)
                np.testing.assert_allclose(H[n], numeric, atol=1e-7)


@pytest.mark.parametrize("entry", _tie_kinds(skip=("vector",)))
def test_tie_factor_linearises_to_the_whitened_error(tie_networks, entry) -> None:
    """GTSAM's linearisation of each set's factor at the solution: b = -L^-1-whitened stacked errors of
    the registry's model, A the whitened stacked Jacobians (L: Cholesky of the set's covariance)."""
    log, built, values, _ = tie_networks[entry.name]
    assert built.tie_members
    for number, members in built.tie_members.items():
        ties = [log.ties[i] for i in members]
        linear = built.graph.at(built.tie_factor_index[number]).linearize(values)
        A, b = linear.jacobian()
        keys = list(linear.keys())
        positions = {k: np.asarray(values.atPoint3(k)) for k in keys}
        e, H = set_error_and_jacobians(ties, built.keys, positions)
        C = set_covariance(log.ties, members, log.tie_covariance)
        # GTSAM whitens with R, R^T R = C^-1: any square root gives the same A^T A and A^T b
        W = np.linalg.inv(C)
        H_all = np.hstack([H[set_keys(ties, built.keys).index(k)] for k in keys])
        np.testing.assert_allclose(A.T @ A, H_all.T @ W @ H_all, rtol=1e-8, atol=1e-8 * np.abs(A.T @ A).max())
        np.testing.assert_allclose(A.T @ b, -H_all.T @ W @ e, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(b @ b, e @ W @ e, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("entry", _tie_kinds(skip=("vector",)))
def test_tie_redundancy_numbers_sum_to_dof(tie_networks, entry) -> None:
    log, _, _, a = tie_networks[entry.name]
    parts = [c for c in a.components if c.observation.is_tie]
    assert all(c.shot is None and log.ties[c.observation.index].component == c.component for c in parts)
    assert {c.component for c in parts} <= {p for t in log.ties for p in t.kind.parts} and len(parts) == len(log.ties)
    assert any(c.component in entry.parts for c in parts)
    excess = sum(c.redundancy for c in a.components) - a.dof
    if entry is TAPE:  # zoltan's own excess is -2.0e-5 (measured, without the tapes; -2.3e-5 with them)
        built = build_graph(dataclasses.replace(log, ties=[]))
        plain = adjust(built, solve_built(built).values)
        assert excess == pytest.approx(sum(c.redundancy for c in plain.components) - plain.dof, abs=1e-5)
    else:
        assert excess == pytest.approx(0.0, abs=1e-5)


@pytest.mark.parametrize("entry", _tie_kinds(skip=("vector", "azimuth")))
def test_snooping_removes_one_part_of_a_tie(tie_networks, entry, tmp_path) -> None:
    """Removing one tie part: one row and one dof less, and the vᵀPv of the log that never had it
    (the set's factor rebuilt over the others' marginal; an independent graph read from disk).
    fixed-azimuth's one azimuth holds the orientation: removing it leaves a rank defect."""
    log, built, values, a = tie_networks[entry.name]
    j = next(i for i, t in enumerate(log.ties) if t.kind is entry and i > 0)
    excluded = {quality.Observation("tie", j)}
    reduced = solve_built(without(built, excluded, values)).values
    b = adjust(built, reduced, excluded=frozenset(excluded))
    assert (a.n_rows - b.n_rows, a.dof - b.dof) == (1, 1)
    kept = [t for i, t in enumerate(log.ties) if i != j]
    members = [i for i, t in enumerate(log.ties) if t.set == log.ties[j].set]
    C = log.tie_covariance.get(log.ties[j].set)
    covariance = dict(log.tie_covariance)
    if C is not None:
        keep = [k for k, i in enumerate(members) if i != j]
        covariance[log.ties[j].set] = C[np.ix_(keep, keep)]
    never = read_log(write_log(dataclasses.replace(log, ties=kept, tie_covariance=covariance), tmp_path / "log"))
    c = adjust(build_graph(never), solve_built(build_graph(never)).values)
    assert c.dof == b.dof
    assert b.vtpv == pytest.approx(c.vtpv, rel=1e-6)


@pytest.mark.parametrize("entry", _tie_kinds())
def test_tie_log_round_trip(registry, entry, tmp_path) -> None:
    """The kind's log -> write_log -> read_log: the same ties, values and covariances, to the bit."""
    log = _kind_log(entry, screened=False)
    assert any(t.kind is entry for t in log.ties)
    again = read_log(write_log(log, tmp_path / "log"))
    assert again.ties == [dataclasses.replace(t, row=r) for r, t in enumerate(log.ties, start=2)]
    assert again.tie_covariance.keys() == log.tie_covariance.keys()
    for s, C in log.tie_covariance.items():
        np.testing.assert_array_equal(again.tie_covariance[s], C)
    assert again.n_observations == log.n_observations


@pytest.mark.parametrize("entry", _tie_kinds())
def test_observations_csv_names_every_part(tie_networks, entry, tmp_path) -> None:
    """observations.csv has one row per component, the tie parts named by their component (the vectors:
    their log adjusted here; an azimuth tie shares its name with the shots' azimuths)."""
    from cpsgraph.io.report import write_observations

    if entry.name == "vector":
        log = _kind_log(entry)
        built = build_graph(log)
        a = adjust(built, solve_built(built).values)
    else:
        log, _, _, a = tie_networks[entry.name]
    write_observations(a, tmp_path / "observations.csv")
    rows = [line.split(",") for line in (tmp_path / "observations.csv").read_text().splitlines()[1:]]
    assert len(rows) == len(a.components)
    for part in entry.parts:
        ties = sum(c.component == part for c in a.components if c.observation.is_tie)
        assert ties == sum(t.component == part for t in log.ties)
        assert sum(r[3] == part for r in rows) == sum(c.component == part for c in a.components)
    assert sum(t.kind is entry for t in log.ties) > 0


def _sets_of(ties: list[Tie]) -> list[list[int]]:
    """The partition of the ties into sets, as lists of positions (set numbers themselves may differ)."""
    groups: dict[int, list[int]] = {}
    for k, t in enumerate(ties):
        groups.setdefault(t.set, []).append(k)
    return sorted(groups.values())


@pytest.mark.parametrize("entry", _tie_kinds())
def test_tie_gama_round_trip(registry, entry, tmp_path) -> None:
    """The kind's log -> export -> import (the kind's codec both ways): the same ties of the kind (values
    to 1e-9, sigmas, their sets) and covariances."""
    first = _kind_log(entry, heights="exact", screened=entry is TAPE)
    path = tmp_path / "again.gkf"
    ET.ElementTree(export_gama(first, path).getroot()).write(path)
    again = import_gama(path).log
    ours, theirs = [t for t in first.ties if t.kind is entry], [t for t in again.ties if t.kind is entry]
    assert ours and [(t.component, t.points) for t in theirs] == [(t.component, t.points) for t in ours]
    delta = np.array([a.value - b.value for a, b in zip(theirs, ours, strict=True)])
    if entry.unit == "rad":
        delta = wrap_angle(delta)
    assert np.abs(delta).max() < 1e-9
    np.testing.assert_allclose([t.sigma for t in theirs], [t.sigma for t in ours], rtol=1e-12)
    assert _sets_of(theirs) == _sets_of(ours)
    covariances = [
        (first.tie_covariance.get(ours[g[0]].set), again.tie_covariance.get(theirs[g[0]].set)) for g in _sets_of(ours)
    ]
    for C, D in covariances:
        assert (C is None) == (D is None)
        if C is not None:
            np.testing.assert_allclose(D, C, rtol=1e-12)


def test_real_gama_adjusts_an_exported_levelling_network_as_cpsgraph_does(
    tmp_path,
) -> None:
    """mikhail-7.4 imported, exported and adjusted by the real gama-local: the heights and dof of
    cpsgraph's own solve of the imported log (the outside peer)."""
    log = screened_gama_import(SUITE / "mikhail-7.4.gkf").log
    path = tmp_path / "mikhail.gkf"
    ET.ElementTree(export_gama(log, path).getroot()).write(path)
    gama = run_gama_local(path, tmp_path / "mikhail.xml")
    solution = solve_built(build_graph(log))
    assert gama["dof"] == 4
    for name, g in gama["points"].items():
        assert abs(float(solution.values.atPoint3(solution.built.keys[name])[2]) - g["z"]) < 1e-6


# Gama's output element of each tie kind -> the tie component (vectors, coordinates: by axes-xy)
_GAMA_OUT = {"height-diff": "height_difference", "azimuth": "azimuth"}


def _gama_adjusted_observations(
    path: Path,
) -> tuple[str, list[tuple[str, tuple[str, ...], float, float]]]:
    """axes-xy and (element, points, obs, adj) of Gama's adjusted observations of the tie kinds."""
    ns = "{http://www.gnu.org/software/gama/gama-local-adjustment}"
    root = ET.parse(path).getroot()
    out = []
    for e in root.find(f"{ns}observations"):
        tag = e.tag.replace(ns, "")
        points = tuple(c.text for c in e if c.tag.replace(ns, "") in ("from", "to", "id"))
        if tag in _GAMA_OUT or tag in ("dx", "dy", "dz") or tag.startswith("coordinate-"):
            out.append(
                (
                    tag,
                    points,
                    float(e.find(f"{ns}obs").text),
                    float(e.find(f"{ns}adj").text),
                )
            )
    return root.find(f"{ns}network-general-parameters").get("axes-xy"), out


def _component_and_sign(tag: str, axes: str) -> tuple[str, float]:
    """The tie component a Gama output element is, and the sign from Gama's axes to the world's."""
    if tag in _GAMA_OUT:  # left-handed networks: Gama's azimuth is the clockwise one of the log
        return _GAMA_OUT[tag], 1.0
    gama_axis = tag[-1]
    kind = "vector" if tag.startswith("d") else "coordinate"
    if gama_axis == "z":
        return f"{kind}_z", 1.0
    letter = axes["xy".index(gama_axis)]  # n, s, e or w
    return f"{kind}_{'x' if letter in 'ew' else 'y'}", (1.0 if letter in "ne" else -1.0)


@pytest.mark.parametrize("network", ["tst-tetrahedron-1", "azimuth-azimuth", "seq-dsuloha-d", "mikhail-7.4"])
def test_tie_residuals_at_gamas_adjustment_are_gamas(network) -> None:
    """The registry's model of every imported tie, evaluated at Gama's adjusted coordinates, gives Gama's
    own residual (adj - obs) of that observation, sign included, in the importer's axes and angle
    convention: an independent check of every convention the importer takes (vectors and coordinates
    in axes-xy "ne" and "sw", azimuths from north, the sense of a height difference)."""
    log = import_gama(SUITE / f"{network}.gkf").log
    gama = read_results(GAMA / "suite" / "results" / f"{network}.xml")["points"]
    position = {n: np.array(e.xyz_m, float) for n, e in log.control.items()}
    for n, g in gama.items():
        p = position.setdefault(n, np.zeros(3))
        p[:2] = g["xy"] if g["xy"] is not None else p[:2]
        p[2] = g["z"] if g["z"] is not None else p[2]
    axes, observed = _gama_adjusted_observations(GAMA / "suite" / "results" / f"{network}.xml")
    assert len(observed) >= 3
    for tag, points, obs, adj in observed:
        component, sign = _component_and_sign(tag, axes)
        scale = math.pi / 200.0 if tag == "azimuth" else 1.0
        candidates = [t for t in log.ties if t.points == points and t.component == component]
        tie = min(candidates, key=lambda t: abs(t.value - sign * obs * scale))  # a repeated dh: the nearer
        e, _ = part_error_and_jacobians(tie, [position[p] for p in tie.points])
        assert e == pytest.approx(sign * (adj - obs) * scale, abs=1e-7), (tag, points)


def test_observations_with_their_own_from_are_the_same_network(tmp_path) -> None:
    """gama-local with set 2's distances moved into set 1 with from="2" (Gama's manual: distances in a
    set need not share its standpoint), and set 403 written without a set from (each element its own):
    the same equations, so the same adjustment as the original network (was refused before)."""
    text = (GAMA / "gama-local.gkf").read_text()
    lines = text.splitlines()
    start = lines.index('<obs from="2">')
    moved = [i for i in range(start, lines.index("</obs>", start)) if "<distance" in lines[i]]
    distances = [lines[i].replace("<distance", '<distance from="2"') for i in moved]
    kept = [line for i, line in enumerate(lines) if i not in moved]
    first = kept.index('<obs from="1">')
    kept[first + 1 : first + 1] = distances
    own = kept.index('<obs from="403">')
    kept[own] = "<obs>"
    end = kept.index("</obs>", own)
    kept[own + 1 : end] = [
        line.replace("<direction", '<direction from="403"').replace("<distance", '<distance from="403"')
        for line in kept[own + 1 : end]
    ]
    variant = tmp_path / "own-from.gkf"
    variant.write_text("\n".join(kept) + "\n")
    a = solve_built(build_graph(screened_gama_import(GAMA / "gama-local.gkf").log))
    b = solve_built(build_graph(screened_gama_import(variant).log))
    assert b.built.graph.size() == a.built.graph.size()
    assert 2 * b.built.graph.error(b.values) == pytest.approx(2 * a.built.graph.error(a.values), rel=1e-9)
    for name in ("403", "407", "424"):
        np.testing.assert_allclose(b.position(name), a.position(name), atol=1e-7)
