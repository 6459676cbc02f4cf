"""Issue 16, scans: every scan file is read completely or refused with one line naming it.

The red team's cases: a binary PLY cut to half its header's vertex count was read with the missing
points taken from uninitialised memory; a scan that is a symlink to /dev/zero, a dangling symlink, a
symlink loop or a folder named like a scan was skipped (one scan fewer, exit 0); a truncated LAZ gave a
traceback.  Each runs ``cpsgraph map`` in-process on a small simulated campaign folder (the CLI's own
error handling) and checks the message, the exit code and that no output or scratch folder is left.
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from test_experiments import EXPERIMENTS, reduced_data

from cpsgraph.campaign.scans import Scan, read_scan
from cpsgraph.cli import main
from cpsgraph.errors import MappingError
from cpsgraph.io.formats import read_ply, write_ply
from cpsgraph.io.laz import read_laz
from cpsgraph.io.scan_files import write_scan
from cpsgraph.progress import is_progress_line
from cpsgraph.studies.mapping_run import run_mapping

CAMPAIGN_FILES = ("log", "scans", "rig.yaml", "campaign.yaml")
N_VERTICES = 4140  # points of each scan of the reduced indoor hall (decimation 8)


@pytest.fixture(scope="module")
def source_campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("hardening_scans") / "indoor"
    run_mapping(reduced_data("indoor_hall", 5), EXPERIMENTS / "indoor_hall.yaml", run, progress=False)
    campaign = run.parent / "campaign"  # the inputs only: what a real campaign folder holds
    campaign.mkdir()
    for name in CAMPAIGN_FILES:
        (shutil.copytree if (run / name).is_dir() else shutil.copy)(run / name, campaign / name)
    return campaign


@pytest.fixture
def campaign(source_campaign: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "campaign"
    shutil.copytree(source_campaign, copy, symlinks=True)
    return copy


def cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    argv, sys.argv = sys.argv, ["cpsgraph", *args]
    capsys.readouterr()
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv
    return code, capsys.readouterr().err


def one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip() and not is_progress_line(line)]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert "Traceback" not in err
    return lines[0]


def tree(folder: Path) -> dict[str, bytes | str]:
    """Every entry under ``folder`` (links by target, files by content), to compare before and after."""
    entries: dict[str, bytes | str] = {}
    for path in sorted(folder.rglob("*")):
        key = str(path.relative_to(folder))
        if path.is_symlink():
            entries[key] = "-> " + os.readlink(path)
        elif path.is_file():
            entries[key] = path.read_bytes()
        else:
            entries[key] = "folder"
    return entries


def _truncate_ply(scan: Path) -> None:
    data = scan.read_bytes()
    header_bytes = data.index(b"end_header\n") + len(b"end_header\n")
    scan.write_bytes(data[: header_bytes + (N_VERTICES // 2) * 24])  # half the vertices (3 doubles each)


def _replace_by(make: Callable[[Path], None]) -> Callable[[Path], None]:
    def replace(scan: Path) -> None:
        scan.unlink()
        make(scan)

    return replace


def _truncated_laz(scan: Path) -> None:
    laz = scan.with_suffix(".laz")
    write_scan(laz, read_scan(scan))
    scan.unlink()
    data = laz.read_bytes()
    laz.write_bytes(data[: len(data) // 2])


CASES = {
    "truncated PLY": (
        _truncate_ply,
        f"scans/P0003.ply: truncated: header says {N_VERTICES} vertices, the file holds {N_VERTICES // 2}",
    ),
    "symlink to /dev/zero": (
        _replace_by(lambda p: p.symlink_to("/dev/zero")),
        "scans/P0003.ply: is a character device, not a scan file",
    ),
    "dangling symlink": (
        _replace_by(lambda p: p.symlink_to("/mnt/cpsgraph-unmounted-drive/P0003.ply")),
        "scans/P0003.ply: dangling symlink to /mnt/cpsgraph-unmounted-drive/P0003.ply (a drive not mounted?)",
    ),
    "symlink loop": (_replace_by(lambda p: p.symlink_to(p.name)), "scans/P0003.ply: symlink loop"),
    "folder named like a scan": (_replace_by(lambda p: p.mkdir()), "scans/P0003.ply: is a folder, not a scan file"),
    "fifo named like a scan": (_replace_by(os.mkfifo), "scans/P0003.ply: is a fifo, not a scan file"),  # open() blocks
    "truncated LAZ": (
        _truncated_laz,
        "scans/P0003.laz: cannot read LAZ: truncated or corrupt compressed points "
        "(IoError: failed to fill whole buffer)",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_bad_scan_stops_the_map_in_one_line(
    campaign: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    spoil, message = CASES[case]
    spoil(campaign / "scans" / "P0003.ply")
    before = tree(campaign)
    out = tmp_path / "out" / "map"
    code, err = cli(capsys, "map", str(campaign), "--out", str(out))
    line = one_line_error(err)
    assert code == 2, err
    assert line == f"error: {campaign}/{message}"
    assert not out.exists()
    assert list((tmp_path / "out").iterdir()) == []  # no scratch folder left
    assert tree(campaign) == before  # the inputs untouched


def test_the_intact_campaign_maps_every_scan(campaign: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    # The control: the same campaign unspoilt maps all five scans, so the failures above are the spoil.
    out = tmp_path / "map"
    code, err = cli(capsys, "map", str(campaign), "--out", str(out))
    assert code == 0, err
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_scans"] == 5
    assert summary["n_raw_points"] == 5 * N_VERTICES


# ----------------------------------------------------------------------------- each format, read directly


def _cloud(n: int = 300) -> Scan:
    rng = np.random.default_rng(1)
    return Scan(rng.normal(size=(n, 3)), rng.uniform(0, 1, n).astype(np.float32), np.arange(n, dtype=np.float64))


def _write_open3d(path: Path, scan: Scan, ascii_text: bool = False, compressed: bool = False) -> None:
    from cpsgraph._open3d import import_open3d

    o3d = import_open3d()
    cloud = o3d.t.geometry.PointCloud()
    cloud.point.positions = o3d.core.Tensor(scan.points_scanner_xyz)
    assert o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=ascii_text, compressed=compressed)


def _cut(path: Path, keep: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize(
    ("name", "write", "message"),
    [
        (
            "bin.ply",
            lambda p: write_scan(p, _cloud()),
            r"bin\.ply: truncated: header says 300 vertices, the file holds \d+$",
        ),
        (
            "asc.ply",
            lambda p: _write_open3d(p, _cloud(), ascii_text=True),
            r"asc\.ply: truncated: header says 300 vertices",
        ),
        (
            "bin.pcd",
            lambda p: write_scan(p, _cloud()),
            r"bin\.pcd: truncated: header says 300 points, the file holds \d+$",
        ),
        (
            "asc.pcd",
            lambda p: _write_open3d(p, _cloud(), ascii_text=True),
            r"asc\.pcd: truncated: header says 300 points",
        ),
        (
            "zip.pcd",
            lambda p: _write_open3d(p, _cloud(), compressed=True),
            r"zip\.pcd: truncated: header says 300 points, the file holds \d+ of its \d+ compressed bytes",
        ),
        ("cut.laz", lambda p: write_scan(p, _cloud()), r"cut\.laz: cannot read LAZ: truncated or corrupt"),
        ("cut.e57", lambda p: write_scan(p, _cloud()), r"cut\.e57: cannot read E57 \(size in file header not same"),
    ],
)
def test_a_truncated_scan_is_refused_by_name(
    tmp_path: Path, name: str, write: Callable[[Path], None], message: str
) -> None:
    path = tmp_path / name
    write(path)
    assert len(read_scan(path)) == 300  # whole: read
    _cut(path, 0.6)
    with pytest.raises(MappingError, match=message) as info:
        read_scan(path)
    assert "\n" not in str(info.value)


def test_a_las_cut_at_a_record_boundary_is_refused(tmp_path: Path) -> None:
    # laspy reads the whole records it finds and says nothing: 500 of 1000 points would be a silent loss.
    import laspy

    path = tmp_path / "cut.las"
    points = _cloud(1000).points_scanner_xyz
    las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    las.x, las.y, las.z = points.T
    las.write(str(path))
    header = laspy.read(str(path)).header
    assert len(read_scan(path)) == 1000
    path.write_bytes(path.read_bytes()[: header.offset_to_point_data + 500 * header.point_format.size])
    expected = r"cut\.las: truncated: header says 1000 points, the file holds 500"
    with pytest.raises(MappingError, match=expected):
        read_scan(path)
    with pytest.raises(MappingError, match=expected):
        read_laz(path)


def test_map_ply_is_read_completely_or_refused(tmp_path: Path) -> None:
    path = tmp_path / "map.ply"
    points = _cloud().points_scanner_xyz
    write_ply(path, points)
    np.testing.assert_array_equal(read_ply(path), points)
    _cut(path, 0.5)
    with pytest.raises(MappingError, match=r"map\.ply: truncated: header says 300 vertices, the file holds \d+$"):
        read_ply(path)


def test_a_ply_longer_than_its_header_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "long.ply"
    write_scan(path, Scan(_cloud().points_scanner_xyz))
    path.write_bytes(path.read_bytes() + b"\0" * 48)
    with pytest.raises(MappingError, match=r"long\.ply: 48 bytes after the header's 300 vertices"):
        read_scan(path)


@pytest.mark.parametrize(
    ("suffix", "text", "message"),
    [
        (
            ".pcd",
            b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
            b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2 \xff\n",
            r"data line 1 holds b'\\xff', not a number",
        ),
        (
            ".ply",
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n1 2 3\n4 abc 6\n",
            r"data line 2 holds b'a', not a number",
        ),
    ],
)
def test_an_ascii_body_that_is_not_numbers_is_refused(tmp_path, suffix: str, text: bytes, message: str) -> None:
    """Open3D read "1 2 \\xff" as (1, 2, 0) and a word as 0: a point invented; now one line naming the file."""
    from cpsgraph.campaign.scans import read_scan
    from cpsgraph.errors import MappingError

    path = tmp_path / f"P0003{suffix}"
    path.write_bytes(text)
    with pytest.raises(MappingError, match=rf"P0003\{suffix}: {message}"):
        read_scan(path)
