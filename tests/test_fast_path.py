"""The vectorised / straight-line paths give what the general, row-by-row paths give.

Each fast path (column-wise number check, plain CSV rows, column-wise attitude and odometry rows,
the float sequential initialisation, the straight-line graph assembly) is compared with the general
code it shortcuts, on the same input: equal values, equal graphs (factor by factor: keys, errors at
the initial and at perturbed values), equal optimum and marginals.  And the fast paths step aside
for what they do not handle (setups, target heights, partial shots, bad cells)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import gtsam
import numpy as np
import pytest

from cpsgraph import LogFormatError, read_log, solve, write_log
from cpsgraph.campaign import csvtable
from cpsgraph.campaign import log as log_module
from cpsgraph.campaign.log import CampaignLog, ControlEntry
from cpsgraph.estimation import build as build_module
from cpsgraph.estimation.build import BuiltGraph, build_graph
from cpsgraph.estimation.initialise import _common_case_initialise, _general_initialise, level_offsets
from cpsgraph.estimation.solve import solve_built
from cpsgraph.sim.instrument_frame import instrument_frame_log
from cpsgraph.sim.simulate import SimulatedCampaign, simulate

from helpers import scenario

# ------------------------------------------------------------------------------------------- numbers

EDGE_CELLS = (
    "1|-1.5|+.5|1.|.|1e5|1.e-3|1.5E+07|e5|1e|1e+|+|-|--1|+-1|1_0|nan|-nan|inf|-Infinity|1e999|-1e999|1e-999"
    "|\uff11|\u0661| 1|1 |0x10|1.2.3|1e5e5|00012|-0.0|1\n2||3.14159265358979323846|1E-5|.e1"
).split("|")


def _per_cell(text: str, allow_empty: bool) -> float | None | str:
    try:
        value = csvtable.number(Path("t.csv"), 2, "c", text, allow_empty=allow_empty)
    except LogFormatError:
        return "bad"
    return math.nan if value is None else value


@pytest.mark.parametrize("allow_empty", [False, True])
def test_column_check_accepts_exactly_what_the_per_cell_grammar_accepts(allow_empty: bool) -> None:
    rng = np.random.default_rng(7)
    alphabet = list("0123456789.eE+-_ ni")
    fuzz = ["".join(rng.choice(alphabet, size=rng.integers(1, 7))) for _ in range(3000)]
    for text in EDGE_CELLS + fuzz:
        expected = _per_cell(text, allow_empty)
        got = csvtable.bulk_floats([(2, [text])], 0, allow_empty)
        if expected == "bad":
            assert got is None, text
        else:
            assert got is not None and (got[0] == expected or (math.isnan(got[0]) and math.isnan(expected))), text


def test_one_bad_cell_in_a_column_is_named_by_its_row() -> None:
    cells = [repr(v) for v in np.linspace(-1, 1, 500).tolist()]
    cells[321] = "1_000"
    body = [(row, [text]) for row, text in enumerate(cells, 2)]
    assert csvtable.bulk_floats(body, 0) is None
    with pytest.raises(LogFormatError, match=r"t.csv: row 323: c is not a number: '1_000'"):
        csvtable.float_column(Path("t.csv"), body, 0, "c")


# ---------------------------------------------------------------------------------------- csv rows

CSV_TEXTS = [
    "a,b\n1,2\n3,4\n",
    "a,b\r\n1,2\r\n\r\n3,4",
    "a,b\n\n,\n1,2\n,,\n5,6\n",
    "a,b\n 1 ,2\n",  # stripped cells: not plain
    'a,b\n"1\n",2\n',  # a quoted line break: not plain
    "a,b\n1\t,2\n",
    "a,b\n\u00e91,2\n",  # non-ASCII: the general loop
    "a,b\r1,2\r\r3,4\r",  # old Mac line ends
    "a,b\n1,\n,2\n1,2,3\n",  # empty cells, a long row (read_table refuses it)
    "a,b\n1\x002,3\n",  # NUL: a csv error in the general reader
    "a\n" + "x" * 200_000 + "\n",  # beyond csv's field limit: the general reader's error
]


@pytest.mark.parametrize("text", CSV_TEXTS)
def test_plain_csv_rows_equal_the_general_reader(text: str) -> None:
    try:
        general = csvtable._general_csv_rows(Path("t.csv"), text)
    except LogFormatError as error:
        assert csvtable._plain_csv_rows(text) is None
        with pytest.raises(LogFormatError, match=re.escape(str(error))):
            csvtable._csv_rows(Path("t.csv"), text)
        return
    plain = csvtable._plain_csv_rows(text)
    if plain is not None:
        assert plain == general
    assert csvtable._csv_rows(Path("t.csv"), text) == general


# ------------------------------------------------------------------------- whole logs, fast vs general


@pytest.fixture(scope="module")
def campaign() -> SimulatedCampaign:
    return simulate(scenario(n_stops=12, children=((5.0, 10.0), (5.0, -10.0), (-4.0, 12.0)), slope=(0.12, 0.05)))


@pytest.fixture(scope="module")
def common_log(campaign: SimulatedCampaign) -> CampaignLog:
    return campaign.log


@pytest.fixture(scope="module")
def instrument_log(campaign: SimulatedCampaign) -> CampaignLog:
    """Shots in the stops' tilted body frames, tilt a state per stop."""
    return instrument_frame_log(campaign, np.random.default_rng(1))


def _with_more_control(log: CampaignLog) -> CampaignLog:
    """Also a known point (a prior in the graph) and a stop known by position only (its yaw from
    the azimuths): the branches of the straight-line path the plain log does not reach."""
    from dataclasses import replace

    guess = _general_initialise(log, *level_offsets(log))
    point, stop = log.shot_target[4], log.stations[5]
    control = dict(log.control)
    control[point] = ControlEntry(point, guess.point_xyz[point] + 0.01, None, np.full(3, 0.02), 0.0)
    control[stop] = ControlEntry(stop, guess.station_xyz_yaw[stop][0] - 0.01, None, np.full(3, 0.005), 0.0)
    return replace(log, control=control)


@pytest.fixture(scope="module", params=["plain", "more control", "instrument frame"])
def any_common_log(request: pytest.FixtureRequest, common_log: CampaignLog, instrument_log: CampaignLog) -> CampaignLog:
    return {
        "plain": common_log,
        "more control": _with_more_control(common_log),
        "instrument frame": instrument_log,
    }[request.param]


def test_attitude_and_odometry_rows_read_as_written(common_log: CampaignLog, tmp_path: Path) -> None:
    again = read_log(write_log(common_log, tmp_path / "log"))
    assert again.station_tilt == common_log.station_tilt
    assert again.station_tilt_sigma == common_log.station_tilt_sigma
    assert again.odometry == common_log.odometry and len(again.odometry) > 0


def test_column_wise_attitude_rows_equal_the_row_loop(common_log: CampaignLog, tmp_path: Path) -> None:
    log_dir = write_log(common_log, tmp_path / "log")
    path = log_dir / "stations.csv"
    lines = path.read_text().splitlines()
    lines[3] = ",".join(cell if k != 3 else "" for k, cell in enumerate(lines[3].split(",")))  # a default sigma
    path.write_text("\n".join(lines) + "\n")
    header, body = csvtable.read_table(path, log_module.STATION_COLUMNS, log_module.STATION_SIGMA_COLUMNS)
    col = {name: header.index(name) for name in header}
    targets = set(common_log.shot_target)
    fast = log_module._bulk_stations(body, col, targets, 1e-3)
    slow = log_module._row_stations(path, body, col, targets, 1e-3)
    assert fast is not None and fast == slow
    assert slow.tilt_sigma[lines[3].split(",")[0]][0] == 1e-3


@pytest.mark.parametrize(
    ("file", "row", "column", "text", "message"),
    [
        ("stations.csv", 4, "roll_rad", "1_0", "stations.csv: row 4: roll_rad is not a number"),
        ("stations.csv", 5, "pitch_rad", "1.6", "stations.csv: row 5: roll/pitch of"),
        ("stations.csv", 3, "sigma_pitch_rad", "-1e-3", "stations.csv: row 3: sigma_pitch_rad is negative"),
        ("stations.csv", 6, "station", "", "stations.csv: row 6: station is empty"),
        ("stations.csv", 4, "station", "c1", "stations.csv: row 4: c1 is a shot target, not a station"),
        ("odometry.csv", 3, "left_m", "nan", "odometry.csv: row 3: left_m is not finite"),
        ("odometry.csv", 4, "to_station", "P9999", "odometry.csv: row 4: P9999 is not a station"),
        ("shots.csv", 7, "target", "", "shots.csv: row 7: target is empty"),
    ],
)
def test_column_wise_readers_still_name_the_bad_row(
    common_log: CampaignLog, tmp_path: Path, file: str, row: int, column: str, text: str, message: str
) -> None:
    log_dir = write_log(common_log, tmp_path / "log")
    path = log_dir / file
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row - 1].split(",")
    if text == "c1":
        text = common_log.shot_target[0]
        message = message.replace("c1", text)
    cells[header.index(column)] = text
    lines[row - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError) as info:
        read_log(log_dir)
    assert message in str(info.value)


def test_a_duplicated_attitude_row_is_named(common_log: CampaignLog, tmp_path: Path) -> None:
    log_dir = write_log(common_log, tmp_path / "log")
    path = log_dir / "stations.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([*lines, lines[2]]) + "\n")
    with pytest.raises(LogFormatError, match=rf"stations.csv: row {len(lines) + 1}: station \S+ appears twice"):
        read_log(log_dir)


def test_float_initialisation_equals_the_general_one_to_the_bit(any_common_log: CampaignLog) -> None:
    log = any_common_log
    offsets, azimuth = level_offsets(log)
    fast = _common_case_initialise(log, offsets, azimuth)
    general = _general_initialise(log, offsets, azimuth)
    assert fast is not None
    assert [(r.station, r.shot_indices) for r in fast.update_order] == [
        (r.station, r.shot_indices) for r in general.update_order
    ]
    assert list(fast.station_xyz_yaw) == list(general.station_xyz_yaw)
    assert list(fast.point_xyz) == list(general.point_xyz)
    for name, (xyz, yaw) in general.station_xyz_yaw.items():
        assert np.array_equal(fast.station_xyz_yaw[name][0], xyz) and fast.station_xyz_yaw[name][1] == yaw
    for name, xyz in general.point_xyz.items():
        assert np.array_equal(fast.point_xyz[name], xyz)


def test_fast_paths_step_aside_for_setups_heights_and_partial_shots(
    common_log: CampaignLog, instrument_log: CampaignLog
) -> None:
    heights = common_log.with_shots(list(range(common_log.n_shots)))
    heights.shot_target_height_m[5] = 1.5
    partial = common_log.with_shots(list(range(common_log.n_shots)))
    partial.shots_rae[7, 2] = np.nan
    setup = common_log.with_shots(list(range(common_log.n_shots)), station_point={common_log.stations[3]: "M1"})
    setup.station_instrument_height_m[common_log.stations[3]] = 1.6
    for log in (heights, partial, setup):
        assert _common_case_initialise(log, *level_offsets(log)) is None
        assert not build_module._is_common_case(build_graph(log))
    assert build_module._is_common_case(build_graph(common_log))
    assert build_module._is_common_case(build_graph(instrument_log))
    assert not build_module._is_common_case(build_graph(common_log, "reference"))


def _general_build(log: CampaignLog, monkeypatch: pytest.MonkeyPatch) -> BuiltGraph:
    with monkeypatch.context() as patch:
        patch.setattr(build_module, "_add_common_case", lambda built, shot_factors: False)
        return build_graph(log)


def _perturbed(values: gtsam.Values, rng: np.random.Generator) -> gtsam.Values:
    out = gtsam.Values()
    for key in values.keys():
        if gtsam.Symbol(key).chr() == ord("x"):
            out.insert(key, values.atPose3(key).retract(rng.normal(scale=[1e-3, 1e-3, 1e-2, 0.05, 0.05, 0.05])))
        else:
            out.insert(key, values.atPoint3(key) + rng.normal(scale=0.05, size=3))
    return out


def test_straight_line_graph_equals_the_general_adder(any_common_log: CampaignLog, monkeypatch) -> None:
    fast = build_graph(any_common_log)
    general = _general_build(any_common_log, monkeypatch)
    assert build_module._is_common_case(fast)
    assert fast.graph.size() == general.graph.size() > any_common_log.n_shots
    assert fast.updates == general.updates
    assert fast.shot_factor_index == general.shot_factor_index
    assert list(fast.initial.keys()) == list(general.initial.keys())
    assert fast.initial.equals(general.initial, 0.0)
    rng = np.random.default_rng(2)
    for values in (fast.initial, _perturbed(fast.initial, rng)):
        for i in range(fast.graph.size()):
            a, b = fast.graph.at(i), general.graph.at(i)
            assert type(a) is type(b) and list(a.keys()) == list(b.keys())
            assert a.error(values) == b.error(values), i


@pytest.mark.parametrize("method", ["batch", "isam2"])
def test_straight_line_graph_solves_to_the_same_optimum(
    any_common_log: CampaignLog, monkeypatch, tmp_path: Path, method: str
) -> None:
    fast = solve_built(build_graph(any_common_log), method)
    general = solve_built(_general_build(any_common_log, monkeypatch), method)
    last = any_common_log.stations[-1]
    for name in any_common_log.stations + any_common_log.points:
        assert np.array_equal(fast.position(name), general.position(name)), name
    assert np.array_equal(fast.covariance(last), general.covariance(last))
    # and the public API on the log read back from disk (column-wise readers) gives the same optimum
    again = solve(read_log(write_log(any_common_log, tmp_path / "log")), method)
    assert np.array_equal(again.position(last), fast.position(last))
