"""The durable journal: every accepted measurement appended to the campaign's ``log/`` and fsynced
before it is acknowledged (docs/campaign_log.md format: shots.csv, stations.csv, odometry.csv beside
the campaign's control.csv), so the folder is a log ``cpsgraph solve`` reads after every
acknowledged shot.

Order on the first shot of a stop: its stations.csv row, its odometry.csv row, then the shot; each
written with one ``write`` and fsynced.  A kill between them leaves a stop row without a shot (or a
torn last line): :meth:`Journal.open` with ``resume`` removes exactly that unacknowledged tail, so
nothing acknowledged is lost and nothing is doubled.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cpsgraph.campaign.log import (
    ODOMETRY_COLUMNS,
    SHOT_COLUMNS,
    SHOT_SIGMA_COLUMNS,
    STATION_COLUMNS,
    STATION_SIGMA_COLUMNS,
)
from cpsgraph.errors import LogFormatError, OutputError
from cpsgraph.io.atomic import neutralise_cell, restore_cell

SHOTS = "shots.csv"
STATIONS = "stations.csv"
ODOMETRY = "odometry.csv"
REJECTED = "rejected.csv"  # in live/: measurements the innovation test kept out of the log (never read by solve)
REJECTED_COLUMNS = ["station", "target", "range_m", "azimuth_rad", "elevation_rad", "statistic", "reason"]
QC = "shots_qc.csv"  # in live/: the innovation test of every logged shot, row for row with shots.csv
QC_COLUMNS = [
    "station",
    "target",
    "testable",
    "statistic",
    "p_value",
    "w_range",
    "w_azimuth",
    "w_elevation",
    "flagged",
    "attempts",
    "passed",  # the innovation test's verdict: a shot the stop's agreement cleared failed it, unflagged
]

HEADERS = {
    SHOTS: SHOT_COLUMNS + SHOT_SIGMA_COLUMNS,
    STATIONS: STATION_COLUMNS + STATION_SIGMA_COLUMNS,
    ODOMETRY: ODOMETRY_COLUMNS,
}


def _fmt(value: float | None) -> str:
    """As write_log writes numbers (repr: every float round-trips exactly)."""
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else repr(float(value))


def _line(cells: list[object]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow([neutralise_cell(c) if isinstance(c, str) else c for c in cells])
    return buffer.getvalue()


@dataclass
class JournalContent:
    """What a journal holds (read back on resume)."""

    stations: list[tuple[str, float, float, float, float]] = field(default_factory=list)
    odometry: list[tuple[str, str, float, float, float]] = field(default_factory=list)
    shots: list[tuple[str, str, np.ndarray, np.ndarray]] = field(default_factory=list)
    qc: list[list[str]] = field(default_factory=list)


class Journal:
    """Append-only CSV files with fsync per row."""

    def __init__(self, campaign: Path, fsync: bool = True) -> None:
        self.campaign = Path(campaign)
        self.log_dir = self.campaign / "log"
        self.live_dir = self.campaign / "live"
        self.fsync = fsync
        self._files: dict[Path, io.TextIOWrapper] = {}

    # ------------------------------------------------------------------ open

    def create(self) -> None:
        """A fresh journal: refuses a log that already holds shots (that is --resume's job)."""
        for name in (SHOTS, STATIONS, ODOMETRY):
            path = self.log_dir / name
            if path.exists() and _data_rows(path):
                raise OutputError(f"{path}: the campaign already holds a log (continue it with --resume)")
        self.live_dir.mkdir(parents=True, exist_ok=True)
        for name, header in HEADERS.items():
            self._start(self.log_dir / name, header)
        self._start(self.live_dir / REJECTED, REJECTED_COLUMNS)
        self._start(self.live_dir / QC, QC_COLUMNS)
        _fsync_dir(self.log_dir)

    def resume(self) -> JournalContent:
        """Read what was acknowledged, dropping an unacknowledged tail (torn line, stop without shot)."""
        content = JournalContent()
        self.live_dir.mkdir(parents=True, exist_ok=True)
        for name, header in HEADERS.items():
            path = self.log_dir / name
            if not path.exists():
                self._start(path, header)
            _drop_torn_line(path)
        for name, header in ((REJECTED, REJECTED_COLUMNS), (QC, QC_COLUMNS)):
            path = self.live_dir / name
            if not path.exists():
                self._start(path, header)
            _drop_torn_line(path)
        shots = _rows(self.log_dir / SHOTS, HEADERS[SHOTS])
        stations = _rows(self.log_dir / STATIONS, HEADERS[STATIONS])
        odometry = _rows(self.log_dir / ODOMETRY, HEADERS[ODOMETRY])
        shot_stations = {row[0] for row in shots}
        while stations and stations[-1][0] not in shot_stations:  # written before its first shot, never acknowledged
            orphan = stations.pop()[0]
            _drop_last_line(self.log_dir / STATIONS)
            if odometry and odometry[-1][1] == orphan:
                odometry.pop()
                _drop_last_line(self.log_dir / ODOMETRY)
        qc = _rows(self.live_dir / QC, QC_COLUMNS[:-1])  # a journal from before the passed column reads too
        while len(qc) > len(shots):
            qc.pop()
            _drop_last_line(self.live_dir / QC)
        try:
            content.stations = [(r[0], *(float(x) for x in r[1:5])) for r in stations]  # type: ignore[misc]
            content.odometry = [(r[0], r[1], *(float(x) for x in r[2:5])) for r in odometry]  # type: ignore[misc]
            content.shots = [
                (r[0], r[1], np.array([float(x) for x in r[2:5]]), np.array([float(x) for x in r[5:8]])) for r in shots
            ]
        except ValueError as exc:
            raise LogFormatError(f"{self.log_dir}: the journal holds a row that is not a number ({exc})") from None
        content.qc = qc
        return content

    # ------------------------------------------------------------------ append

    def station(self, name: str, roll: float, pitch: float, sigma_roll: float, sigma_pitch: float) -> None:
        self._append(self.log_dir / STATIONS, [name, _fmt(roll), _fmt(pitch), _fmt(sigma_roll), _fmt(sigma_pitch)])

    def odometry(self, a: str, b: str, forward: float, left: float, dyaw: float) -> None:
        self._append(self.log_dir / ODOMETRY, [a, b, _fmt(forward), _fmt(left), _fmt(dyaw)])

    def shot(self, station: str, target: str, z: np.ndarray, sig: np.ndarray, qc: list[object]) -> None:
        self._append(self.log_dir / SHOTS, [station, target, *(_fmt(v) for v in z), *(_fmt(v) for v in sig)])
        self._append(self.live_dir / QC, [station, target, *qc], sync=False)

    def rejected(self, station: str, target: str, z: np.ndarray, statistic: float, reason: str) -> None:
        self._append(
            self.live_dir / REJECTED, [station, target, *(_fmt(v) for v in z), _fmt(statistic), reason], sync=False
        )

    def drop_stop(self, name: str, odometry: bool) -> None:
        """Take back the last stop's stations.csv (and odometry.csv) row: it got no shot."""
        for path, column in ((self.log_dir / STATIONS, 0), *(((self.log_dir / ODOMETRY, 1),) if odometry else ())):
            rows = _rows(path, HEADERS[path.name])
            if not rows or rows[-1][column] != name:
                raise OutputError(f"{path}: the last row is not stop {name}'s (cannot take it back)")
            f = self._files.pop(path, None)
            if f is not None:
                f.close()
            _drop_last_line(path)

    def sync_sidecars(self) -> None:
        """fsync live/'s QC and rejected rows (at a stop's release).  They are no part of the log: per
        shot they are written through to the OS only (a kill -9 keeps them; a power cut may lose the
        current stop's, and resume then reads its shots as untested), which saves one of the two
        fsyncs per shot (measured 3-4 ms each on this machine's shared disk)."""
        if not self.fsync:
            return
        for path in (self.live_dir / QC, self.live_dir / REJECTED):
            f = self._files.get(path)
            if f is not None:
                try:
                    os.fsync(f.fileno())
                except OSError as exc:
                    raise OutputError(f"{path}: cannot sync ({exc.strerror or exc})") from None

    def close(self) -> None:
        self.sync_sidecars()
        for f in self._files.values():
            f.close()
        self._files.clear()

    # ------------------------------------------------------------------ internals

    def _start(self, path: Path, header: list[str]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists() or path.stat().st_size == 0:
            with open(path, "w", encoding="utf-8", newline="") as f:
                f.write(_line(list(header)))
                f.flush()
                if self.fsync:
                    os.fsync(f.fileno())

    def _append(self, path: Path, cells: list[object], sync: bool = True) -> None:
        f = self._files.get(path)
        if f is None:
            f = self._files[path] = open(path, "a", encoding="utf-8", newline="")
        try:
            f.write(_line(cells))
            f.flush()
            if self.fsync and sync:
                os.fsync(f.fileno())
        except OSError as exc:
            raise OutputError(f"{path}: cannot append ({exc.strerror or exc})") from None


def _rows(path: Path, header: list[str]) -> list[list[str]]:
    with open(path, encoding="utf-8-sig", newline="") as f:
        rows = list(csv.reader(f))
    if not rows or rows[0][: len(header)] != header:
        raise LogFormatError(f"{path}: row 1: the header is not {','.join(header)}")
    return [[restore_cell(c) for c in row] for row in rows[1:] if row]


def _data_rows(path: Path) -> int:
    with open(path, encoding="utf-8-sig") as f:
        return max(sum(1 for line in f if line.strip()) - 1, 0)


def _drop_torn_line(path: Path) -> None:
    """A last line without its newline was never acknowledged (the write did not finish)."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        _truncate(path, data.rfind(b"\n") + 1)


def _drop_last_line(path: Path) -> None:
    data = path.read_bytes()
    end = data.rstrip(b"\n").rfind(b"\n") + 1
    _truncate(path, end)


def _truncate(path: Path, size: int) -> None:
    with open(path, "r+b") as f:
        f.truncate(size)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
