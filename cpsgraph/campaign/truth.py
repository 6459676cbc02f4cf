"""The ``truth/`` folder of a simulated campaign (``docs/campaign.md``): true poses and the scene mesh.

Evaluation only (:mod:`cpsgraph.evaluation`); the estimator never reads it.

* ``truth/poses.csv``: ``name,kind,x_m,y_m,z_m,roll_rad,pitch_rad,yaw_rad``; ``kind`` is ``station``
  (a parent stop: the true body pose ``T_world_body``, ZYX angles) or ``point`` (a prism: position
  only, empty angles); floats as ``repr``, so they read back bit for bit;
* ``truth/scene.ply``: the scene mesh (world frame), for the map accuracy.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from cpsgraph.config import read_text
from cpsgraph.errors import LogFormatError
from cpsgraph.geometry import FloatArray
from cpsgraph.io.atomic import restore_cell

TRUTH_COLUMNS = ["name", "kind", "x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad"]
POSES_FILE = "poses.csv"
SCENE_FILE = "scene.ply"


def truth_pose_rows(T_world_station: dict[str, Any], p_world_point: dict[str, FloatArray]) -> list[list[object]]:
    """Rows of ``truth/poses.csv`` (floats as ``repr``: they read back bit for bit)."""
    rows: list[list[object]] = []
    for name, T in T_world_station.items():
        pose = T if isinstance(T, gtsam.Pose3) else gtsam.Pose3(np.asarray(T, dtype=np.float64))
        ypr = pose.rotation().ypr()
        rows.append(
            [
                name,
                "station",
                *map(repr, map(float, pose.translation())),
                repr(float(ypr[2])),
                repr(float(ypr[1])),
                repr(float(ypr[0])),
            ]
        )
    for name, p in p_world_point.items():
        rows.append([name, "point", *map(repr, map(float, p)), "", "", ""])
    return rows


def _float(path: Path, row: int, column: str, text: str | None) -> float:
    try:
        value = float(text or "")
    except ValueError:
        raise LogFormatError(f"{path}: row {row}: {column} is not a number: {text!r}") from None
    if not math.isfinite(value):
        raise LogFormatError(f"{path}: row {row}: {column} is not finite: {text!r}")
    return value


def read_truth_poses(path: str | Path) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
    """``truth/poses.csv`` (or a log's legacy ``truth.csv``) -> (T_world_station 4x4, p_world_point)."""
    path = Path(path)
    handle = io.StringIO(read_text(path, LogFormatError), newline="")  # UTF-8 whatever the locale, or one line
    stations: dict[str, FloatArray] = {}
    points: dict[str, FloatArray] = {}
    with handle:
        reader = csv.DictReader(handle)
        missing = [c for c in TRUTH_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise LogFormatError(f"{path}: missing column(s) {', '.join(missing)}")
        for row_number, row in enumerate(reader, start=2):
            name, kind = restore_cell(row["name"]), row["kind"]  # written behind a ' if formula-like
            xyz = np.array([_float(path, row_number, c, row[c]) for c in ("x_m", "y_m", "z_m")])
            if kind == "station":
                roll, pitch, yaw = (_float(path, row_number, c, row[c]) for c in ("roll_rad", "pitch_rad", "yaw_rad"))
                stations[name] = gtsam.Pose3(gtsam.Rot3.Ypr(yaw, pitch, roll), xyz).matrix()
            elif kind == "point":
                points[name] = xyz
            else:
                raise LogFormatError(f"{path}: row {row_number}: kind must be station or point, not {kind!r}")
    return stations, points
