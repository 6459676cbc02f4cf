"""The campaign folder: how a whole campaign (log, scans, rig) enters cpsgraph (``docs/campaign.md``).

::

    CAMPAIGN/
      log/                 the campaign log (docs/campaign_log.md)
      scans/<stop>.<ext>   one 3-D scan per parent stop that scanned, points in the SCANNER frame
                           (or a project E57 holding several setups, each named after its stop;
                           campaign.yaml ``scans_frame: project`` for scans in a project frame)
      rig.yaml             the scanner's mounting T_body_scanner, model and noise (campaign/rig.py)
      campaign.yaml        optional: name, landmark names, the CRS, the map's default settings
      truth/               optional, simulation only: poses.csv, scene.ply (evaluation.py); never
                           read by the estimator

:func:`read_campaign` validates the folder once (every problem one line naming the file);
:class:`cpsgraph.io.campaign.CampaignWriter` writes one (the simulator writes exactly what a real
campaign holds, plus ``truth/``).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from cpsgraph.campaign.crs import GridReduction, reduce_to_crs
from cpsgraph.campaign.log import CampaignLog, read_log
from cpsgraph.campaign.rig import RIG_FILE, RigConfig, read_rig
from cpsgraph.campaign.scans import SCAN_SUFFIXES, ScanSource, find_scans, scan_suffix
from cpsgraph.config import StrictModel, read_yaml, validate_config
from cpsgraph.errors import LogFormatError

logger = logging.getLogger(__name__)

LOG_DIR = "log"
SCANS_DIR = "scans"
TRUTH_DIR = "truth"
CAMPAIGN_FILE = "campaign.yaml"
ICP_FILE = "icp.yaml"  # optional: ICP settings + calibrated noise (cpsgraph.registration.calibration_file)
SIMULATED_SCAN_SUFFIX = ".ply"  # float64 xyz: the simulated points read back bit for bit


class MapDefaults(StrictModel):
    """``campaign.yaml`` ``map:``: what ``cpsgraph map`` does when its options are not given."""

    method: Literal["batch", "isam2"] = "batch"
    landmarks: bool = Field(False, description="use the shots to the landmarks (back-projection)")
    refine: Literal["none", "icp"] = "none"
    voxel_m: float = Field(0.05, gt=0.0, description="voxel size of map.ply / map.laz, m")
    recording_max_points_per_scan: int = Field(
        30_000, ge=1, description="scans are strided to this many points in recording.rrd"
    )
    recording_max_map_points: int = Field(400_000, ge=1)


class ProjectToLocal(StrictModel):
    """``campaign.yaml`` ``project_to_local:``: the project frame in the local (adjustment) frame,
    ``p_local = R p_project + t`` with ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""

    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_deg: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="roll, pitch, yaw, degrees")

    def matrix(self) -> np.ndarray:
        """``T_local_project`` (4x4)."""
        from scipy.spatial.transform import Rotation

        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("ZYX", self.rotation_deg[::-1], degrees=True).as_matrix()
        T[:3, 3] = self.translation_m
        return T


class CampaignInfo(StrictModel):
    """``campaign.yaml`` (optional; every field has a default)."""

    name: str = Field("", description="empty: the folder's name")
    description: str = ""
    landmarks: list[str] = Field(
        default_factory=list, description="shot targets that are fixed landmarks, not child stops"
    )
    map: MapDefaults = Field(default_factory=MapDefaults)
    crs: str = Field(
        "",
        description="the control's projected coordinate reference system (EPSG:32633, a PROJ string, WKT); "
        "empty: a local ENU frame (cpsgraph.campaign.crs)",
    )
    control_yaw: Literal["true_north", "grid_north"] = Field(
        "true_north",
        description="with a crs: control yaws counted from true east (true_north: turned by the convergence) "
        "or from grid east (grid_north: kept)",
    )
    scans_frame: Literal["scanner", "project"] = Field(
        "scanner",
        description="scanner: each scan in its own scanner frame; project: scans exported in a project frame, "
        "placed by project_to_local",
    )
    project_to_local: ProjectToLocal | None = Field(
        None,
        description="the project frame in the local frame (the scans' with scans_frame: project; and the "
        "frame in which a project E57's stored setup poses are checked against the solved ones)",
    )
    setups: dict[str, str] = Field(
        default_factory=dict, description="a project E57's setup name -> stop (default: the setup's own name)"
    )


@dataclass
class CampaignFolder:
    """A validated campaign folder: log read, rig read, one scan file per scanning stop."""

    root: Path
    info: CampaignInfo
    log: CampaignLog
    rig: RigConfig
    scan_files: dict[str, Path | ScanSource]  # stop -> file (or a project E57's setup), in the log's stop order
    truth_dir: Path | None
    grid: GridReduction | None = None  # campaign.yaml/log.yaml crs: the log above is reduced to it (campaign/crs.py)

    @property
    def name(self) -> str:
        return self.info.name or self.root.resolve().name

    @property
    def scan_stations(self) -> list[str]:
        return list(self.scan_files)


def read_campaign(root: str | os.PathLike[str]) -> CampaignFolder:
    """Read and validate a campaign folder (``LogFormatError`` / ``ConfigError``: one line naming the file)."""
    root = Path(root)
    if not root.is_dir():
        raise LogFormatError(f"{root}: campaign folder not found")
    info = read_campaign_info(root / CAMPAIGN_FILE)
    log = read_log(root / LOG_DIR)
    control_yaw = info.control_yaw if "control_yaw" in info.model_fields_set else None
    log, grid = reduce_to_crs(log, info.crs, control_yaw, str(root / CAMPAIGN_FILE))
    if not (root / RIG_FILE).is_file():
        raise LogFormatError(
            f"{root / RIG_FILE}: not found (the scanner's mounting T_body_scanner and model; docs/campaign.md)"
        )
    rig = read_rig(root / RIG_FILE)
    unknown = [name for name in info.landmarks if name not in set(log.shot_target)]
    if unknown:
        logger.info("%s: landmark(s) never shot: %s", root / CAMPAIGN_FILE, ", ".join(unknown))
    scan_files = _scan_files(root / SCANS_DIR, log, info.setups)
    truth_dir = root / TRUTH_DIR
    return CampaignFolder(root, info, log, rig, scan_files, truth_dir if truth_dir.is_dir() else None, grid)


def read_campaign_info(path: Path) -> CampaignInfo:
    return validate_config(read_yaml(path), CampaignInfo, str(path)) if path.is_file() else CampaignInfo()


def _scan_files(scans_dir: Path, log: CampaignLog, setups: dict[str, str]) -> dict[str, Path | ScanSource]:
    """``scans/<stop>.<ext>`` -> {stop: path} in the log's stop order; unknown files and stops refused.

    (:func:`cpsgraph.campaign.scans.find_scans` pairs files and stops and refuses two scans of a stop.)"""
    if not scans_dir.is_dir():
        raise LogFormatError(f"{scans_dir}: not found (one scan per scanning stop: scans/<stop>.<ext>)")
    for path in sorted(scans_dir.iterdir()):
        if not path.name.startswith(".") and path.is_file() and scan_suffix(path) is None:
            raise LogFormatError(f"{path}: not a scan format cpsgraph reads ({', '.join(SCAN_SUFFIXES)})")
    found = find_scans(scans_dir, setups)
    named = {source.setup_name for source in found.values() if isinstance(source, ScanSource)}
    unknown = sorted(set(setups) - named)
    if unknown:
        raise LogFormatError(
            f"{scans_dir.parent / CAMPAIGN_FILE}: setups: {', '.join(map(repr, unknown[:5]))} is no setup of a "
            f"project E57 in {SCANS_DIR}/ (its setups: {', '.join(map(repr, sorted(named)[:10])) or 'none'})"
        )
    known = set(log.stations)
    for stop, path in found.items():
        if stop not in known:
            hint = " (campaign.yaml setups: maps a setup's name to its stop)" if isinstance(path, ScanSource) else ""
            raise LogFormatError(f"{path}: {stop} is not a parent stop of {LOG_DIR}/stations.csv{hint}")
    if not found:
        raise LogFormatError(f"{scans_dir}: no scans (scans/<stop>.<ext>, {', '.join(SCAN_SUFFIXES)})")
    return {stop: found[stop] for stop in log.stations if stop in found}
