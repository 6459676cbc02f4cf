"""``cpsgraph live``: robot events in, shots from the instrument, tested, journaled, answered.

One thread, one event at a time: when every robot stands still after a stop event, the parent
shoots every standing child stop it has not shot from its current stop (children in the order they
arrived), each shot tested before it is absorbed (:class:`~cpsgraph.live.campaign.LiveCampaign`),
then answers ``released`` (the robots may move).  Answers are JSON lines (docs/live.md).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pydantic import Field
from scipy.stats import chi2

from cpsgraph.campaign.crs import GridReduction
from cpsgraph.campaign.log import CampaignLog, read_log
from cpsgraph.config import StrictModel
from cpsgraph.errors import CpsError, GraphError
from cpsgraph.geometry import predict_shot, wrap_angle
from cpsgraph.io.atomic import atomic_write_json
from cpsgraph.live.campaign import Innovation, LiveCampaign, LiveConfig
from cpsgraph.live.events import Event, EventRefused, parse_event
from cpsgraph.live.instrument import Instrument, InstrumentError, azimuth_from_hz, hz_from_azimuth
from cpsgraph.live.journal import Journal
from cpsgraph.live.recording import RECORDING, LiveRecording

logger = logging.getLogger(__name__)
PARENT = "parent"
LIVE_JSON = "live.json"
SNAPSHOT_STOPS = 50  # stops in live.json while the campaign runs (the final one: all)


class RunConfig(StrictModel):
    live: LiveConfig = Field(default_factory=LiveConfig)
    search_window_rad: float = Field(0.05, gt=0.0, le=1.0, description="ATR search window around the prediction")
    # A stop placed by odometry alone: 0.002 rad/m heading error and 3 % slip over a 10 m move put a
    # 13 m sight up to ~0.05 rad (2 sigma) off; ATR's search covers a wider window at such stops.
    new_stop_window_rad: float = Field(0.2, gt=0.0, le=1.0, description="ATR search window at a stop odometry placed")
    fsync: bool = True
    recording: bool = Field(True, description="stream CAMPAIGN/live/recording.rrd (rerun) while the campaign runs")
    rerun_url: str | None = Field(None, description="also stream to this rerun viewer (rerun+http://HOST:PORT/proxy)")


SETTINGS = "live.yaml"


def run_config(campaign_dir: Path, path: Path | None = None, live: dict | None = None, **run) -> RunConfig:
    """The live settings: ``path``, else ``CAMPAIGN/live.yaml`` if there is one, else the defaults;
    ``live`` (LiveConfig fields) and ``run`` (RunConfig fields) given on the command line replace the
    file's (None: not given)."""
    from cpsgraph.config import load_config

    if path is None and (Path(campaign_dir) / SETTINGS).is_file():
        path = Path(campaign_dir) / SETTINGS
    config = load_config(path, RunConfig) if path is not None else RunConfig()
    given_live = {k: v for k, v in (live or {}).items() if v is not None}
    given_run = {k: v for k, v in run.items() if v is not None}
    if given_live:
        given_run["live"] = LiveConfig.model_validate({**config.live.model_dump(), **given_live})
    return RunConfig.model_validate({**config.model_dump(), **given_run}) if given_run else config


@dataclass
class _Provisional:
    record: object  # the ShotRecord in LiveCampaign
    test: Innovation
    attempts: int
    start: float


@dataclass
class _Robot:
    moving: bool = False
    stop: str | None = None
    stops: list[str] = field(default_factory=list)


class LiveRun:
    """The live run's state machine (events -> shots -> answers)."""

    def __init__(
        self,
        campaign_dir: Path,
        instrument: Instrument,
        answer: Callable[[dict], None],
        config: RunConfig | None = None,
        resume: bool = False,
        plan: dict[str, list[str]] | None = None,
    ) -> None:
        self.dir = Path(campaign_dir)
        self.instrument, self.answer = instrument, answer
        self.config = config or RunConfig()
        self.plan = plan or {}
        self.journal = Journal(self.dir, fsync=self.config.fsync)
        control, grid = campaign_grid(self.dir, _read_control(self.dir))
        self.live = LiveCampaign(control, self.config.live, grid)
        self.robots: dict[str, _Robot] = {}
        self.arrival: list[str] = []  # children in the order they stopped
        self.parent_stop: str | None = None
        self.shot_pairs: set[tuple[str, str]] = set()
        self.journaled_stations: set[str] = set()
        self.pending_odometry: dict[str, tuple[str, float, float, float]] = {}  # stop -> its odometry event
        self.logged_shots: dict[str, int] = {}  # stop -> its shots in the journal
        self.approx: dict[str, np.ndarray] = {}
        self.last_seq: int | None = None
        self.latencies_s: list[float] = []
        # The first shot of a stop that odometry placed: absorbed, journaled once a later shot of the stop
        # passes (or at release); a later shot that fails and is confirmed may implicate it.
        self.provisional: _Provisional | None = None
        self.n_events = 0
        self.refused = 0
        self.ended = False
        if resume:
            self.recording = self._open_recording(control)
            self._replay()
        else:
            self.journal.create()
            self.recording = self._open_recording(control)

    def _open_recording(self, control) -> LiveRecording | None:
        """A fresh recording (a resumed run logs the replayed stops again: the file is whole after it)."""
        if not self.config.recording:
            return None
        path = self.journal.live_dir / RECORDING
        return LiveRecording(path, [c.xyz_m for c in control.values()], self.config.rerun_url)

    # ------------------------------------------------------------------ resume

    def _replay(self) -> None:
        content = self.journal.resume()
        tilt = {s: (r, p, sr) for s, r, p, sr, _ in content.stations}
        odometry = {b: (a, f, left, d) for a, b, f, left, d in content.odometry}
        current = None
        for i, (s, t, z, sig) in enumerate(content.shots):
            if s != current:
                if current is not None:
                    self.live.release_stop(current)
                    self._record(current)
                current = s
                roll, pitch, sigma = tilt[s]
                self.live.add_attitude(s, roll, pitch, sigma)
                if s in odometry:
                    self.live.add_odometry(odometry[s][0], s, *odometry[s][1:])
                self.journaled_stations.add(s)
                self.robots.setdefault(PARENT, _Robot()).stops.append(s)
            self.logged_shots[s] = self.logged_shots.get(s, 0) + 1
            qc = content.qc[i] if i < len(content.qc) else None
            flagged = bool(qc and qc[8] == "True")
            self.live.add_shot(s, t, z, sig, flagged=flagged, innovation=_innovation_from_qc(qc))
            self.shot_pairs.add((s, t))
        if current is not None:
            self.parent_stop = current
            self.robots[PARENT].stop = current
        logger.info("resumed: %d shots, %d stops from %s", len(content.shots), len(tilt), self.journal.log_dir)

    # ------------------------------------------------------------------ events

    def run(self, lines: Iterable[str]) -> None:
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            self.handle_line(line, number)
            if self.ended:
                break

    def handle_line(self, line: str, number: int) -> None:
        self.n_events += 1
        try:
            event = parse_event(line, number)
            self._check_order(event, number)
            self._apply(event, number)
        except EventRefused as exc:
            self.refused += 1
            self.answer({"answer": "refused", "line": number, "reason": str(exc)})

    def _check_order(self, event: Event, number: int) -> None:
        if event.seq is not None:
            if self.last_seq is not None and event.seq <= self.last_seq:
                raise EventRefused(
                    f"event line {number}: seq {event.seq} after {self.last_seq} (duplicated or out of order)"
                )
            self.last_seq = event.seq

    def _apply(self, event: Event, number: int) -> None:
        if event.kind == "end":
            self._end()
            return
        robot = self.robots.setdefault(event.robot, _Robot())
        if event.kind == "moving":
            if robot.moving:
                raise EventRefused(f"event line {number}: {event.robot} is already moving (duplicated event)")
            robot.moving = True
            return
        self._stop(event, robot, number)
        if all(not r.moving for r in self.robots.values()) and self.parent_stop is not None:
            self._shoot_round()

    def _stop(self, event: Event, robot: _Robot, number: int) -> None:
        where = f"event line {number}"
        if not robot.moving and robot.stop == event.stop:
            raise EventRefused(f"{where}: {event.robot} already stands at {event.stop} (duplicated event)")
        owner = next((n for n, r in self.robots.items() if n != event.robot and event.stop in r.stops), None)
        if owner is not None:
            raise EventRefused(f"{where}: stop {event.stop} belongs to {owner}")
        if event.stop in robot.stops and event.stop != robot.stops[-1]:
            raise EventRefused(
                f"{where}: {event.robot} was at {event.stop} before (out of order: a new stop needs a new name)"
            )
        if event.robot == PARENT:
            self._parent_stop(event, where)
        else:
            if event.stop in self.live.tilt:
                raise EventRefused(f"{where}: {event.stop} is a parent stop")
            if event.approx_xyz_m is not None:
                self.approx[event.stop] = np.array(event.approx_xyz_m)
            if event.robot in self.arrival:
                self.arrival.remove(event.robot)
            self.arrival.append(event.robot)
        robot.moving = False
        robot.stop = event.stop
        if event.stop not in robot.stops:
            robot.stops.append(event.stop)

    def _parent_stop(self, event: Event, where: str) -> None:
        if event.stop in self.live.points:
            raise EventRefused(f"{where}: {event.stop} is a child stop (a shot target)")
        if event.stop == self.parent_stop:  # the stop a resumed run continues at
            return
        if event.odometry is not None and event.odometry[0] != self.parent_stop:
            raise EventRefused(
                f"{where}: odometry from {event.odometry[0]}, but the parent stands at {self.parent_stop}"
            )
        if self.parent_stop is not None:
            self._release_estimate(self.parent_stop)
        if event.roll_pitch is not None:
            roll, pitch = event.roll_pitch
        else:
            roll, pitch = self.instrument.inclination()
        self.live.add_attitude(event.stop, roll, pitch, event.sigma_tilt_rad)
        if event.odometry is not None:
            a, f, left, d = event.odometry
            self.live.add_odometry(a, event.stop, f, left, d)
            self.pending_odometry[event.stop] = event.odometry
        self.parent_stop = event.stop
        self._journal_stop(event.stop)

    def _journal_stop(self, station: str) -> None:
        """The stop's stations.csv row (its attitude) and odometry.csv row, fsynced when the stop event
        arrives, so a shot's span holds one fsync, its own (measured 3-4 ms each on this machine's
        shared disk).  Until the stop's first shot is acknowledged they are a tail without shots that
        ``--resume`` removes; a stop released without any shot has them taken back (_drop_unshot)."""
        if station in self.journaled_stations:
            return
        roll, pitch = self.live.tilt[station]
        sr, sp = self.live.tilt_sigma[station]
        self.journal.station(station, roll, pitch, sr, sp)
        if station in self.pending_odometry:
            a, f, left, d = self.pending_odometry[station]
            self.journal.odometry(a, station, f, left, d)
        self.journaled_stations.add(station)

    def _drop_unshot(self, station: str) -> None:
        """A released stop none of whose shots entered: its rows leave the journal (a log stop needs shots)."""
        if station in self.journaled_stations and self.logged_shots.get(station, 0) == 0:
            self.journal.drop_stop(station, station in self.pending_odometry)
            self.journaled_stations.discard(station)

    def _release_estimate(self, station: str) -> None:
        if station in self.journaled_stations and station in self.live.keys:
            try:
                self.live.release_stop(station)
            except GraphError as exc:
                self.answer({"answer": "warning", "station": station, "reason": str(exc)})

    # ------------------------------------------------------------------ shots

    def _standing(self) -> list[str]:
        return [self.robots[c].stop for c in self.arrival if self.robots[c].stop is not None]

    def _shoot_round(self) -> None:
        station = self.parent_stop
        for target in self._standing():
            if (station, target) not in self.shot_pairs:
                self._shoot(station, target)
        self._flush_provisional()  # the robots move next: nothing later at this stop can implicate it
        self._drop_unshot(station)
        verdict = self.live._global_test(station) if station in self.live.keys else None
        released = {"answer": "released", "station": station}
        if verdict is not None:
            released["global_test"] = verdict.as_dict()
        nxt = self._next_stops()
        if nxt:
            released["next"] = nxt
        self.journal.sync_sidecars()
        self._snapshot(station)
        self._record(station)
        self.answer(released)

    def _next_stops(self) -> dict[str, str]:
        out = {}
        for robot, stops in self.plan.items():
            current = self.robots.get(robot)
            here = current.stop if current else None
            if here in stops and stops.index(here) + 1 < len(stops):
                out[robot] = stops[stops.index(here) + 1]
            elif here is None and stops:
                out[robot] = stops[0]
        return out

    def _aim(self, station: str, target: str) -> tuple[float, float] | None:
        predicted = self.live.predicted_shot(station, target)
        if predicted is None:
            pose = self.live.station_pose(station)
            if pose is None or target not in self.approx:
                return None
            predicted = predict_shot(pose[0], pose[1], self.approx[target])
        return hz_from_azimuth(predicted[1]), math.pi / 2 - predicted[2]

    def _window(self, station: str) -> float:
        if self.live.placed_by_odometry(station):
            return self.config.new_stop_window_rad
        return self.config.search_window_rad

    def _fault(self, station: str, target: str, reason: str) -> None:
        self.answer({"answer": "fault", "station": station, "target": target, "reason": reason})

    def _measure(self, station: str, target: str, aim: tuple[float, float]) -> np.ndarray | None:
        """One measurement (r, az, el) towards ``aim``, or None after answering a fault (the instrument's,
        or a range outside the instrument's, which is not logged)."""
        try:
            m = self.instrument.measure(aim[0], aim[1], self._window(station))
        except InstrumentError as exc:
            self._fault(station, target, str(exc))
            return None
        z = np.array([m.slope_m, azimuth_from_hz(m.hz_rad), math.pi / 2 - m.v_rad])
        if not self.config.live.total_station.in_range(z[0]):
            self._fault(station, target, f"measured range {z[0]:.3f} m outside the instrument's range (not logged)")
            return None
        return z

    def _shoot(self, station: str, target: str) -> None:
        aim = self._aim(station, target)
        if aim is None:
            self._fault(station, target, "cannot aim: no estimate of the target and no approx_xyz_m in its stop event")
            return
        failing: list[np.ndarray] = []
        cfg = self.config.live
        for attempt in range(1, cfg.max_reshoots + 2):
            z = self._measure(station, target, aim)
            if z is None:
                return
            start = time.perf_counter()
            test = self.live.test_shot(station, target, z)
            checked = attempt == 1 and cfg.reshoot and cfg.check_first_shot and self._first_of_new_stop(station, target)
            if checked and test.testable:
                # two tests of one clean shot (innovation, then the check): each at the Šidák level so that
                # the shot is re-shot with probability α in all
                test = replace(test, passed=bool(test.statistic <= chi2.ppf(1.0 - sidak_alpha(cfg.alpha), 3)))
            if checked and test.passed:
                check = self._check_measurement(station, target, aim, z)
                if check is None:
                    return
                if check:
                    failing.extend(check)
                    continue
                start = time.perf_counter()
            if self._settled(station, target, z, test, failing, attempt, start):
                return
            failing.append(z)
            self._reshoot(station, target, z, test, attempt)
        reason = f"{cfg.max_reshoots + 1} measurements failed the innovation test and none confirmed another"
        self.answer({"answer": "given_up", "station": station, "target": target, "reason": reason})

    def _settled(
        self,
        station: str,
        target: str,
        z: np.ndarray,
        test: Innovation,
        failing: list[np.ndarray],
        attempt: int,
        start: float,
    ) -> bool:
        """Accept the measurement, or let a confirmed failure implicate the stop's provisional first shot:
        True when the shot is done with (no re-shoot)."""
        cfg = self.config.live
        confirmed = any(_agree(z, f, self.live, cfg.alpha) for f in failing)
        # Only a confirmed failure (the re-measurement agrees with the failing one and fails too) may
        # implicate the stop's provisional first shot: a false alarm re-measures passing and is one
        # α-level event, one re-shoot.  Before, any agreeing re-measurement implicated it, passing or
        # not: 7 of 22 re-shoots in 25 clean runs were such implicated first shots (docs/live.md).
        if confirmed and not test.passed and self._implicates_provisional(station, target, z, test, attempt, start):
            return True
        if test.passed or not cfg.reshoot or confirmed:
            self._accept(station, target, z, test, flagged=bool(not test.passed), attempts=attempt, start=start)
            return True
        return False

    def _reshoot(self, station: str, target: str, z: np.ndarray, test: Innovation, attempt: int) -> None:
        """Journal the failing measurement and, while re-shoots are left, ask for another."""
        self.journal.rejected(station, target, z, test.statistic, f"innovation test failed (attempt {attempt})")
        if attempt <= self.config.live.max_reshoots:
            self.answer(
                {
                    "answer": "reshoot",
                    "station": station,
                    "target": target,
                    "statistic": test.statistic,
                    "p_value": test.p_value,
                    "w": list(test.w),
                }
            )

    def _first_of_new_stop(self, station: str, target: str) -> bool:
        """The stop's first shot to a located point while only odometry places the stop: its test sees
        the range but hardly the direction (the odometry's yaw is good to ~0.02 rad)."""
        return self.live.placed_by_odometry(station) and self.live.tied_shots(station) == 0 and target in self.live.keys

    def _check_measurement(
        self, station: str, target: str, aim: tuple[float, float], z: np.ndarray
    ) -> list[np.ndarray] | None:
        """A second measurement of a new stop's first shot (the crew's check at a new setup): agreeing
        with the first (their difference within χ²(3) of 2R at α): [] (the first enters as it is);
        disagreeing: both kept out, "re-shoot" answered, and a third measurement decides ([z, z2]);
        an instrument fault: None (answered)."""
        cfg = self.config.live
        try:
            m = self.instrument.measure(aim[0], aim[1], self._window(station))
        except InstrumentError as exc:
            self.answer({"answer": "fault", "station": station, "target": target, "reason": str(exc)})
            return None
        z2 = np.array([m.slope_m, azimuth_from_hz(m.hz_rad), math.pi / 2 - m.v_rad])
        statistic = _disagreement(z, z2, self.live)
        if statistic <= chi2.ppf(1.0 - sidak_alpha(cfg.alpha), 3):
            return []
        for x in (z, z2):
            self.journal.rejected(station, target, x, statistic, "check measurement at a new stop disagrees")
        self.answer(
            {
                "answer": "reshoot",
                "station": station,
                "target": target,
                "statistic": statistic,
                "p_value": float(chi2.sf(statistic, 3)),
                "reason": "the check measurement at a new stop disagrees with the first",
            }
        )
        return [z, z2]

    def _implicates_provisional(
        self, station: str, target: str, z: np.ndarray, test: Innovation, attempt: int, start: float
    ) -> bool:
        """A failing shot confirmed by its re-measurement, while the stop's first shot is provisional.
        Do the two shots agree with each other, the stop free (``LiveCampaign.shots_agree``)?  Then the
        prediction was off (the odometry), not a shot: both enter as measured, one α-level event.  If
        they do not and this one passes without the first, the first was the blunder: this one enters,
        the first is rejected and re-shot.  Measured: a clean stop's second shot is predicted to
        S_ii ≥ 14 R_ii (the odometry's yaw), so its false alarm is the prediction's and re-measures
        failing too; implicating the first shot on that alone answered it twice (5 of 21 re-shoots in
        25 clean runs)."""
        prov = self.provisional
        if prov is None or prov.record.station != station or prov.record.target == target:
            return False
        first = prov.record
        self.live.remove_shot(first)
        sig = self.live._sigmas(z, None)
        agree = self.live.shots_agree(station, [(first.target, first.measured_rae, first.sigmas_rae), (target, z, sig)])
        agreed = agree.testable and agree.passed
        retest = self.live.test_shot(station, target, z)
        if agreed or not retest.passed:
            self.live.add_shot(
                station,
                prov.record.target,
                prov.record.measured_rae,
                prov.record.sigmas_rae,
                flagged=prov.record.flagged,
                innovation=prov.test,
            )
            self.provisional = _Provisional(self.live.shots[-1], prov.test, prov.attempts, prov.start)
            if not agreed:
                return False
            self._accept(station, target, z, test, flagged=False, attempts=attempt, start=start, agreement=agree)
            return True
        self.provisional = None
        self.journal.rejected(
            station,
            first.target,
            first.measured_rae,
            prov.test.statistic,
            f"implicated by the failing shot to {target}",
        )
        self._accept(station, target, z, retest, flagged=False, attempts=attempt, start=start, may_wait=False)
        self.answer(
            {
                "answer": "reshoot",
                "station": station,
                "target": first.target,
                "reason": f"implicated by the failing shot to {target}",
            }
        )
        self._shoot(station, first.target)
        return True

    def _flush_provisional(self) -> None:
        prov, self.provisional = self.provisional, None
        if prov is not None:
            r = prov.record
            self._journal_and_answer(
                r.station, r.target, r.measured_rae, prov.test, r.flagged, prov.attempts, prov.start
            )

    def _accept(
        self,
        station: str,
        target: str,
        z: np.ndarray,
        test: Innovation,
        flagged: bool,
        attempts: int,
        start: float,
        may_wait: bool = True,
        agreement: Innovation | None = None,
    ) -> None:
        provisional = may_wait and self.config.live.reshoot and self._first_of_new_stop(station, target)
        if self.provisional is not None and self.provisional.record.station == station:
            self._flush_provisional()
        sig = self.live._sigmas(z, None)
        record = self.live.add_shot(station, target, z, sig, flagged=flagged, innovation=test)
        self.shot_pairs.add((station, target))
        if provisional:
            self.provisional = _Provisional(record, test, attempts, start)
            return
        self._journal_and_answer(station, target, z, test, flagged, attempts, start, agreement)

    def _journal_and_answer(
        self,
        station: str,
        target: str,
        z: np.ndarray,
        test: Innovation,
        flagged: bool,
        attempts: int,
        start: float,
        agreement: Innovation | None = None,
    ) -> None:
        self._journal_stop(station)
        self.logged_shots[station] = self.logged_shots.get(station, 0) + 1
        sig = self.live._sigmas(z, None)
        qc = [test.testable, _fmt(test.statistic), _fmt(test.p_value), *(_fmt(w) for w in test.w), flagged, attempts]
        qc.append(test.passed)  # not `not flagged`: a shot the agreement cleared failed its test, unflagged
        self.journal.shot(station, target, z, sig, qc)
        message = {
            "answer": "shot",
            "station": station,
            "target": target,
            "attempts": attempts,
            "flagged": flagged,
            "measured_rae": [float(v) for v in z],
            "innovation": test.as_dict(),
        }
        if agreement is not None:  # failed its innovation test, but agrees with the stop's other shot
            message["agreement"] = agreement.as_dict()
        message["estimate"] = {n: _estimate(self.live, n) for n in (station, target) if n in self.live.keys}
        self.answer(message)
        self.latencies_s.append(time.perf_counter() - start)

    # ------------------------------------------------------------------ end

    def _end(self) -> None:
        if self.parent_stop is not None:
            self._release_estimate(self.parent_stop)
        if self.live.keys:
            self.live.finish()
        self._snapshot(self.parent_stop, final=True)
        if self.recording is not None:
            self.recording.trajectory(np.array([self.live.position(n) for n in self.live.stations]).reshape(-1, 3))
        self.answer(
            {
                "answer": "end",
                "shots": len(self.live.shots),
                "stops": len(self.live.stations),
                "flagged": self.live.n_flagged,
                "refused_events": self.refused,
            }
        )
        self.ended = True

    def _snapshot(self, station: str | None, final: bool = False) -> None:
        """``live.json``: what a dashboard polls, of a size independent of the campaign's while it runs
        (counts, the current stop's estimate and covariance, the last verdict, the last
        ``SNAPSHOT_STOPS`` stops: where iSAM2 still moves the estimate); the final one holds every stop.
        Measured: rewriting every stop at every release made a 1000-stop run O(n²) (114 s)."""
        names = self.live.stations if final else self.live.stations[-SNAPSHOT_STOPS:]
        stops = {}
        for name in names:
            xyz, yaw = self.live.station_pose(name)
            stops[name] = {"xyz_m": [float(v) for v in xyz], "yaw_rad": yaw}
        last = self.live.last_verdict()
        data = {
            "final": final,
            "station": station,
            "n_stops": len(self.live.stations),
            "n_shots": len(self.live.shots),
            "n_flagged": self.live.n_flagged,
            "stops": stops,
            "current": _estimate(self.live, station) if station in self.live.keys else None,
            "last_verdict": last.as_dict() if last is not None else None,
        }
        atomic_write_json(self.dir / LIVE_JSON, data)

    def _record(self, station: str | None) -> None:
        """The stop into the streamed recording: pose, 3-sigma ellipsoid, its shots and their flags."""
        if self.recording is None or station not in self.live.keys:
            return
        xyz, yaw, cov = self.live.estimate(station)
        shots = []
        for record in reversed(self.live.shots):  # the stop's shots are the last ones
            if record.station != station:
                break
            shots.append((record.target, record.flagged))
        shots.reverse()
        targets = {t: self.live.position(t) for t, _ in shots if t in self.live.keys}
        self.recording.stop(station, xyz, yaw, cov[:3, :3], targets, shots)

    def close(self) -> None:
        self.journal.close()
        self.instrument.close()
        if self.recording is not None:
            self.recording.close()
            self.recording = None


def _estimate(live: LiveCampaign, name: str) -> dict:
    xyz, yaw, cov = live.estimate(name)
    return {"xyz_m": [float(v) for v in xyz], "yaw_rad": yaw, "covariance": np.asarray(cov).tolist()}


def sidak_alpha(alpha: float) -> float:
    """The level of each of two independent tests whose joint false-alarm probability is ``alpha``."""
    return 1.0 - math.sqrt(1.0 - alpha)


def _disagreement(z: np.ndarray, previous: np.ndarray, live: LiveCampaign) -> float:
    """χ²(3) statistic of two measurements of one shot: their difference against its covariance 2R."""
    d = z - previous
    d[1] = wrap_angle(d[1])
    sig = live._sigmas(z, None)
    return float(np.sum(d**2 / (2.0 * sig**2)))


def _agree(z: np.ndarray, previous: np.ndarray, live: LiveCampaign, alpha: float) -> bool:
    """Two measurements of one shot agree: their difference within χ²(3) of its covariance 2R."""
    return bool(_disagreement(z, previous, live) <= chi2.ppf(1.0 - alpha, 3))


def _fmt(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ""


def _innovation_from_qc(qc: list[str] | None) -> Innovation:
    if not qc:
        return Innovation(testable=False)

    def num(s: str) -> float:
        return float(s) if s else math.nan

    # the test's own verdict (column passed); a journal from before it: a failed test was flagged, except
    # a shot the stop's agreement cleared (read back as passed then)
    passed = qc[10] == "True" if len(qc) > 10 and qc[10] else not (qc[2] == "True" and qc[8] == "True")
    return Innovation(
        testable=qc[2] == "True",
        statistic=num(qc[3]),
        p_value=num(qc[4]),
        passed=passed,
        w=(num(qc[5]), num(qc[6]), num(qc[7])),
    )


def _read_control(campaign_dir: Path):
    """control.csv of the campaign's log (read with the log reader's checks, names not yet known)."""
    from cpsgraph.campaign.csvtable import fail, name_cell, number, read_table, sigma_cell
    from cpsgraph.campaign.log import CONTROL_COLUMNS, CONTROL_SIGMA_COLUMNS, ControlEntry

    path = campaign_dir / "log" / "control.csv"
    if not path.exists():
        raise CpsError(f"{path}: missing (a live campaign starts from its control: the first parent stop at least)")
    header, body = read_table(path, CONTROL_COLUMNS, CONTROL_SIGMA_COLUMNS)
    if not body:
        raise fail(path, "no control: at least the first parent stop must be known")
    col = {name: header.index(name) for name in header}
    control = {}
    for row, cells in body:
        name = name_cell(path, row, "name", cells[col["name"]])
        xyz = np.array([number(path, row, c, cells[col[c]]) for c in ("x_m", "y_m", "z_m")])
        yaw = number(path, row, "yaw_rad", cells[col["yaw_rad"]], allow_empty=True)
        sig = [(sigma_cell(path, row, c, cells[col[c]]) if c in col else None) for c in CONTROL_SIGMA_COLUMNS]
        sig = [0.0 if s is None else s for s in sig]
        control[name] = ControlEntry(name, xyz, None if yaw is None else float(yaw), np.array(sig[:3]), float(sig[3]))
    return control


def campaign_grid(campaign_dir: Path, control: dict) -> tuple[dict, GridReduction | None]:
    """The CRS that ``CAMPAIGN/campaign.yaml`` or ``CAMPAIGN/log/log.yaml`` names (``crs:``), through the
    one function ``cpsgraph solve`` and ``map`` reduce a log with (``reduce_to_crs``: two files naming
    different CRSs are one error): the control reduced (its yaws turned by the convergence) and the
    reduction the shots get as they arrive; ``(control, None)`` when neither names a CRS.  Before, the
    live run solved such a campaign unreduced, without a word (400 ppm at a UTM zone's edge)."""
    from cpsgraph.campaign.crs import reduce_to_crs
    from cpsgraph.campaign.folder import CAMPAIGN_FILE, read_campaign_info
    from cpsgraph.campaign.settings import read_settings

    log_dir = campaign_dir / "log"
    no_shots, settings = np.zeros((0, 3)), read_settings(log_dir)
    empty = CampaignLog([], [], no_shots, no_shots, {}, {}, control, source=str(log_dir), settings=settings)
    info = read_campaign_info(campaign_dir / CAMPAIGN_FILE)
    control_yaw = info.control_yaw if "control_yaw" in info.model_fields_set else None
    reduced, grid = reduce_to_crs(empty, info.crs, control_yaw, str(campaign_dir / CAMPAIGN_FILE))
    return reduced.control, grid


def read_plan(path: Path) -> dict[str, list[str]]:
    """plan.yaml: ``robots: {parent: [P0000, P0001, ...], child1: [...]}`` (the stops in order)."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise CpsError(f"{path}: cannot read the plan ({exc})") from None
    robots = data.get("robots") if isinstance(data, dict) else None
    if not isinstance(robots, dict) or not all(
        isinstance(k, str) and isinstance(v, list) and all(isinstance(s, str) for s in v) for k, v in robots.items()
    ):
        raise CpsError(f"{path}: robots must map each robot to a list of stop names")
    return robots


def batch_check(campaign_dir: Path) -> CampaignLog:
    """The journal read back as a log (the check that it is one)."""
    return read_log(campaign_dir / "log")
