"""map.laz and map.e57 written by a child process (:mod:`cpsgraph.mapping.writer_process`).

The child must give the same files as the writer threads, bring its failures back as one line with
no file left, and leave nothing behind when the caller is stopped by Ctrl-C or the child dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import laspy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cpsgraph.campaign.rig import RigConfig
from cpsgraph.campaign.scans import Scan
from cpsgraph.errors import MappingError
from cpsgraph.io.e57 import read_e57_crs, read_e57_scans
from cpsgraph.io.scan_files import write_scan
from cpsgraph.mapping import writer_process
from cpsgraph.mapping.stream import stream_campaign_map

REPO = Path(__file__).resolve().parents[1]
WKT = 'LOCAL_CS["test frame",LOCAL_DATUM["none",0],UNIT["metre",1],AXIS["x",EAST],AXIS["y",NORTH]]'


def _pose(yaw_rad: float, xyz: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [yaw_rad, 0.02, -0.01]).as_matrix()
    T[:3, 3] = xyz
    return T


def _colour_laz(path: Path, n: int, seed: int) -> None:
    """A scanner's LAZ (format 7): colour, intensity, GPS time and 1-3 returns per pulse."""
    rng = np.random.default_rng(seed)
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales, header.offsets = np.full(3, 1e-4), np.zeros(3)
    las = laspy.LasData(header)
    points = rng.uniform(-6.0, 6.0, (n, 3))
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = rng.integers(0, 65535, n, dtype=np.uint16)
    las.gps_time = np.sort(rng.uniform(0.0, 40.0, n))
    returns = rng.integers(1, 4, n).astype(np.uint8)
    las.number_of_returns = returns
    las.return_number = np.minimum(rng.integers(1, 4, n), returns).astype(np.uint8)
    las.red, las.green, las.blue = (rng.integers(0, 65535, n, dtype=np.uint16) for _ in range(3))
    las.write(str(path), do_compress=True)


def _campaign(folder: Path) -> tuple[list, dict]:
    """Five scans of growing size (the child's blocks must grow), two with colour, one PLY, one E57."""
    folder.mkdir()
    rng = np.random.default_rng(3)
    stops, poses = [], {}
    for i, (suffix, n) in enumerate([(".laz", 3000), (".ply", 5000), (".laz", 9000), (".e57", 2000), (".laz", 20000)]):
        path = folder / f"S{i}{suffix}"
        if suffix == ".laz" and i != 2:
            _colour_laz(path, n, seed=i)
        else:
            points = rng.uniform(-6.0, 6.0, (n, 3))
            write_scan(path, Scan(points, rng.uniform(0.0, 1.0, n).astype(np.float32), np.linspace(0.0, 9.0, n)))
        stops.append((f"S{i}", path))
        poses[f"S{i}"] = _pose(0.4 * i, (3.0 * i, 1.0, 0.2))
    return stops, poses


@pytest.mark.parametrize("horizontal_scale", [1.0, 0.9996])
def test_the_child_process_writes_the_same_files_as_the_threads(tmp_path: Path, horizontal_scale: float) -> None:
    stops, poses = _campaign(tmp_path / "scans")
    results = {}
    for in_process in (False, True):
        out = tmp_path / f"out_{in_process}"
        out.mkdir()
        results[in_process] = stream_campaign_map(
            stops, poses, RigConfig(), 0.5, out / "map.laz", out / "map.e57", crs_wkt=WKT,
            horizontal_scale=horizontal_scale, writer_process=in_process,
        )  # fmt: skip
        assert sorted(p.name for p in out.iterdir()) == ["map.e57", "map.laz"]  # no scratch file left
    threads, child = tmp_path / "out_False", tmp_path / "out_True"
    assert (threads / "map.laz").read_bytes() == (child / "map.laz").read_bytes()
    las = laspy.read(str(child / "map.laz"))
    assert las.header.point_format.id == 7 and len(las.points) == 39000
    assert las.return_number.min() >= 1 and np.any(las.red > 0)  # the colour and returns went through
    # E57: libE57 writes a fresh GUID per file, so the bytes differ there; every field read back is equal.
    assert (threads / "map.e57").stat().st_size == (child / "map.e57").stat().st_size
    assert read_e57_crs(child / "map.e57") == WKT
    expected, got = read_e57_scans(threads / "map.e57"), read_e57_scans(child / "map.e57")
    assert [s.name for s in got] == [s.name for s in expected] == [f"S{i}" for i in range(5)]
    for a, b in zip(expected, got, strict=True):
        np.testing.assert_array_equal(a.points_scanner_xyz, b.points_scanner_xyz)
        np.testing.assert_array_equal(a.T_world_scanner, b.T_world_scanner)
        for name in ("intensity", "rgb"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(results[True].voxel_map.points_xyz, results[False].voxel_map.points_xyz)
    assert set(results[True].stage_seconds) >= {"read", "wait", "voxelise", "laz", "e57"}  # the child's clocks


def test_a_failure_in_the_child_is_one_line_and_leaves_no_file(tmp_path: Path) -> None:
    """A scan whose intensity is not a number: the LAZ writer, in the child, refuses it (LAS stores
    0..65535); the caller raises that error and neither output appears."""
    stops, poses = [], {}
    for i in range(4):
        intensity = np.full(800, 0.5, np.float32)
        if i == 2:
            intensity[17] = np.nan
        write_scan(tmp_path / f"S{i}.ply", Scan(np.random.default_rng(i).uniform(-5, 5, (800, 3)), intensity))
        stops.append((f"S{i}", tmp_path / f"S{i}.ply"))
        poses[f"S{i}"] = _pose(0.0, (float(i), 0.0, 0.0))
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(MappingError) as raised:
        stream_campaign_map(stops, poses, RigConfig(), 0.5, out / "map.laz", out / "map.e57", writer_process=True)
    assert str(raised.value) == f"{out / 'map.laz'}: intensity must be finite and within 0..65535 for LAS"
    assert list(out.iterdir()) == []


def test_a_child_that_dies_is_one_line_and_leaves_no_file(tmp_path: Path) -> None:
    stops, poses = _campaign(tmp_path / "scans")
    out = tmp_path / "out"
    out.mkdir()

    def kill_the_child(station: str, scan: Scan, points_world: np.ndarray) -> None:
        if station == "S1":
            os.kill(_child_pid(), signal.SIGKILL)

    died = r"^the process writing map.laz and map.e57 stopped unexpectedly \(signal 9\)$"
    with pytest.raises(MappingError, match=died):
        stream_campaign_map(
            stops, poses, RigConfig(), 0.5, out / "map.laz", out / "map.e57", kill_the_child, writer_process=True
        )
    assert list(out.iterdir()) == []  # the caller removed the killed child's scratch files


def _child_pid() -> int:
    """The writer process of this test process (its one child running child_main)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            command = (entry / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == os.getpid() and b"child_main" in command:
            return int(entry.name)
    raise AssertionError("no writer process")


_STOPPED_BY_CTRL_C = """
import os, signal, sys
sys.path.insert(0, {repo!r})
import numpy as np
from pathlib import Path
from cpsgraph.campaign.rig import RigConfig
from cpsgraph.mapping.stream import stream_campaign_map
from cpsgraph.progress import stop_on_signals
stops = [(p.stem, p) for p in sorted(Path({scans!r}).iterdir())]
poses = {{s: np.eye(4) + np.pad([[0, 0, 0, 3.0 * i]], ((0, 3), (0, 0))) for i, (s, _) in enumerate(stops)}}
out = Path({out!r})

def on_scan(station, scan, points_world):
    if station == "S2":
        os.killpg(0, signal.SIGINT)  # a terminal's Ctrl-C: the whole foreground group

stop_on_signals()
stream_campaign_map(stops, poses, RigConfig(), 0.5, out / "map.laz", out / "map.e57", on_scan, writer_process=True)
"""


def test_ctrl_c_stops_the_child_with_no_traceback_and_no_file(tmp_path: Path) -> None:
    stops, _ = _campaign(tmp_path / "scans")
    out = tmp_path / "out"
    out.mkdir()
    code = _STOPPED_BY_CTRL_C.format(repo=str(REPO), scans=str(tmp_path / "scans"), out=str(out))
    process = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=60,
        start_new_session=True,  # its own process group: the Ctrl-C reaches it (and its child) only
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert process.returncode == 130, process.stderr
    assert "Traceback" not in process.stderr, process.stderr
    assert list(out.iterdir()) == []  # the child removed its scratch files before the caller exited


def test_the_choice_of_the_child_follows_the_scan_files_size(tmp_path: Path, monkeypatch) -> None:
    from cpsgraph.mapping import stream

    stops, _ = _campaign(tmp_path / "scans")
    size = sum(p.stat().st_size for _, p in stops)
    monkeypatch.setattr(stream, "PROCESS_MIN_SCAN_BYTES", size)
    assert stream._use_writer_process(None, stops) == ((os.cpu_count() or 1) >= 2)
    monkeypatch.setattr(stream, "PROCESS_MIN_SCAN_BYTES", size + 1)
    assert not stream._use_writer_process(None, stops)
    assert stream._use_writer_process(True, stops) and not stream._use_writer_process(False, stops)
    assert writer_process.N_SLOTS == 2  # at most two scans between the caller and the child
