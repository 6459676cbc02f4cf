"""The rerun recording streamed while a live campaign runs (``CAMPAIGN/live/recording.rrd``, and a
viewer when a gRPC URL is given): rerun-sdk's own sinks (``rr.FileSink``, ``rr.GrpcSink``), so the
file grows stop by stop and a viewer follows the campaign.

Entity layout (as the product's recording, cpsgraph/io/recording.py; timeline ``cps_step``: the
parent stop's index in the campaign)::

    world/stops/<name>        Transform3D + TransformAxes3D of the parent stop, at its release
    world/covariance/<name>   Ellipsoids3D, 3-sigma of the stop's world xyz covariance, at its release
    world/targets/<name>      Points3D of a child stop (shot target) as located at the release
    world/shots/<stop>        LineStrips3D: the stop's sight lines (flagged ones red, labelled)
    world/flags               TextLog: one line per flagged shot
    world/trajectory/parent   LineStrips3D, static, at the end: every stop's final estimate

Origin-shifted like the product's recording (float32 inside rerun): stored = world − origin, the
origin the centre of the control rounded to 100 m (io.recording.recording_origin), kept in float64 as
the recording property ``world_origin``.  Logged at each release (outside a shot's span: the
robots move next) and only the stop's own data, so a release costs the same at stop 10 and 5000.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from cpsgraph.errors import OutputError
from cpsgraph.geometry import FloatArray
from cpsgraph.io.recording import (
    FLUSH_TIMEOUT_S,
    ORIGIN_ENTITY,
    TIMELINE,
    _ellipsoid,
    _shifted,
    entity_name,
    recording_origin,
)

logger = logging.getLogger(__name__)
RECORDING = "recording.rrd"  # in CAMPAIGN/live/
N_SIGMA = 3.0
CLEAN, FLAGGED = [255, 80, 40], [230, 0, 0]


class LiveRecording:
    """One rerun recording stream with a file sink (and a viewer's gRPC sink if ``url``)."""

    def __init__(self, path: Path, control_xyz_m: list[FloatArray], url: str | None = None) -> None:
        import rerun as rr

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.origin = recording_origin([{"T_world_body": _translation(xyz)} for xyz in control_xyz_m])
        self.rec = rr.RecordingStream("cpsgraph-live")
        sinks: list[Any] = [rr.FileSink(str(self.path))]
        if url:
            sinks.append(rr.GrpcSink(url))
        try:
            self.rec.set_sinks(*sinks)
        except (RuntimeError, ValueError, OSError) as exc:
            raise OutputError(f"{self.path}: cannot stream the rerun recording ({exc})") from None
        self.rec.send_property(
            ORIGIN_ENTITY,
            rr.AnyValues(
                origin_xyz_m=self.origin,
                crs="",
                note="world position = stored position + origin_xyz_m (float64); stored positions are float32",
            ),
        )
        self.step = 0

    def stop(
        self,
        name: str,
        xyz: FloatArray,
        yaw: float,
        covariance_xyz: FloatArray,
        targets: dict[str, FloatArray],
        shots: list[tuple[str, bool]],
    ) -> None:
        """A released stop: its pose and 3-sigma ellipsoid, the targets it shot and its sight lines."""
        import rerun as rr

        rec = self.rec
        rec.set_time(TIMELINE, sequence=self.step)
        entity = entity_name(name)
        position = (np.asarray(xyz, float) - self.origin).astype(np.float32)
        c, s = np.cos(yaw), np.sin(yaw)
        rec.log(
            f"world/stops/{entity}",
            rr.Transform3D(translation=position, mat3x3=[[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
            rr.TransformAxes3D(0.5),
        )
        half_sizes, quat = _ellipsoid(np.asarray(covariance_xyz, float), N_SIGMA)
        rec.log(
            f"world/covariance/{entity}",
            rr.Ellipsoids3D(centers=[position], half_sizes=[half_sizes], quaternions=[quat], labels=[name]),
        )
        for target, p in targets.items():
            rec.log(f"world/targets/{entity_name(target)}", rr.Points3D(_shifted(p, self.origin), radii=0.05))
        strips = [_shifted(np.array([xyz, targets[t]]), self.origin) for t, _ in shots if t in targets]
        if strips:
            colors = [FLAGGED if flagged else CLEAN for t, flagged in shots if t in targets]
            labels = [f"{t} flagged" if flagged else t for t, flagged in shots if t in targets]
            rec.log(f"world/shots/{entity}", rr.LineStrips3D(strips, colors=colors, labels=labels))
        for t, flagged in shots:
            if flagged:
                rec.log("world/flags", rr.TextLog(f"{name} -> {t}: entered flagged (its innovation test failed)"))
        self.step += 1

    def trajectory(self, positions_xyz_m: FloatArray) -> None:
        """Every stop's final estimate as one line (at the end)."""
        import rerun as rr

        if len(positions_xyz_m):
            strip = rr.LineStrips3D([_shifted(positions_xyz_m, self.origin)])
            self.rec.log("world/trajectory/parent", strip, static=True)

    def close(self) -> None:
        """Flush (at most FLUSH_TIMEOUT_S: rerun's file sink once waited for ever on a full disk) and close."""
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except (RuntimeError, TimeoutError) as exc:
            logger.warning("%s: rerun did not finish the recording (%s)", self.path, exc)
        finally:
            self.rec.disconnect()


def _translation(xyz: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, 3] = np.asarray(xyz, float)
    return T
