"""A simulated total station speaking Leica GeoCOM (ASCII ``%R1Q`` / ``%R1P``) over TCP, and the
simulated robots driving a live run through the documented event stream (docs/live.md).

The world is ``simulate(scenario, seed, line_of_sight)``: its truth, its measured shots and its dance
(in a scene, e.g. experiments/indoor_hall.yaml's hall, the dance adapts to the scene's occlusion and
ATR sees only the prisms in sight, as ``simulate`` shoots only those).  The robots
walk the dance phase by phase (a phase: the robots that move, then the shots of one parent stop while
they stand); the next phase starts when the live run answers ``released``.  The instrument answers
from the current phase: ``AUT_FineAdjust`` locks onto the standing prism nearest to where the
telescope points (seen from the parent's true pose; none within the window: ``AUT_NO_TARGET``), and
``TMC_GetSimpleMea`` returns that prism's shot as ``simulate`` logged it (Hz = -azimuth, V = 90° -
elevation), so a live run with re-shooting off logs exactly ``cpsgraph simulate``'s shots.  A second
measurement of the same shot in one robot session is a fresh draw of the logged sigmas around the
truth (white noise only; the systematic sources of the first draw are not repeated).  Measuring time
(positioning 1.0 s, ATR 0.5 s, distance 1.5 s: the order of a Leica TS16's) is divided by ``speed``.

Faults (``KIND@N``: at the N-th measurement, counting ``AUT_FineAdjust`` calls from 1): ``no_answer``
(the reply to ``TMC_GetSimpleMea`` never comes), ``garbage`` (bytes that are no reply), ``disconnect``
(half a reply, then the connection closes), ``lock_lost`` (``TMC_GetSimpleMea`` answers
``TMC_DIST_ERROR``), ``wrong_reply`` (a reply with another transaction id), ``no_prism``
(``AUT_FineAdjust`` answers ``AUT_NO_TARGET``); blunders the instrument cannot see: ``range`` (+0.5 m),
``direction`` (+0.01 rad in Hz), ``swap`` (ATR locks onto another standing prism).
"""

from __future__ import annotations

import json
import logging
import math
import re
import socket
import socketserver
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cpsgraph.errors import SimulationError
from cpsgraph.geometry import predict_shot, wrap_angle, yaw_of
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import SimulatedCampaign, simulate

logger = logging.getLogger(__name__)

TRANSPORT_FAULTS = ("no_answer", "garbage", "disconnect", "wrong_reply")
FAULTS = ("no_answer", "garbage", "disconnect", "lock_lost", "wrong_reply", "no_prism", "range", "direction", "swap")
POSITIONING_S, ATR_S, DISTANCE_S = 1.0, 0.5, 1.5
GEOCOM_OK, AUT_NO_TARGET, TMC_DIST_ERROR, IVPARAM = 0, 8710, 1292, 2
BLUNDER_RANGE_M, BLUNDER_DIRECTION_RAD = 0.5, 0.01
_REQUEST = re.compile(r"^%R1Q,(\d+),(\d+)(?:,\d+)?:(.*)$")


def parse_faults(specs: list[str]) -> dict[int, str]:
    out: dict[int, str] = {}
    for spec in specs:
        kind, _, n = spec.partition("@")
        if kind not in FAULTS or not n.isdigit() or int(n) < 1:
            raise SimulationError(f"--fault {spec}: give KIND@N with KIND one of {', '.join(FAULTS)} and N >= 1")
        out[int(n)] = kind
    return out


@dataclass
class Phase:
    station: str
    targets: list[str]
    events: list[dict]  # robot events before the shots (moves, stops)


@dataclass
class SimWorld:
    """The simulated world shared by the instrument and the robots (one lock)."""

    campaign: SimulatedCampaign
    seed: int
    speed: float = 1.0
    faults: dict[int, str] = field(default_factory=dict)
    phases: list[Phase] = field(default_factory=list)
    phase: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)
    measurements: int = 0
    attempts: dict[tuple[str, str], int] = field(default_factory=dict)
    pointing: tuple[float, float] = (0.0, math.pi / 2)
    locked: str | None = None
    pending_fault: str | None = None
    distance_ready: bool = False
    # The scene's occlusion (``SceneRaycaster.line_of_sight``, the one simulate used): ATR sees only the
    # prisms in sight of the instrument; None: an open field.
    line_of_sight: Callable[[np.ndarray, np.ndarray], bool] | None = None

    def __post_init__(self) -> None:
        self.logged = {}
        log = self.campaign.log
        for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
            self.logged.setdefault((s, t), (log.shots_rae[i], log.shot_sigmas_rae[i]))
        self.phases = build_phases(self.campaign, np.random.default_rng(np.random.SeedSequence([self.seed, 30])))

    @property
    def station(self) -> str:
        return self.phases[min(self.phase, len(self.phases) - 1)].station

    def standing(self) -> list[str]:
        return list(self.phases[min(self.phase, len(self.phases) - 1)].targets)

    def sleep(self, seconds: float) -> None:
        if self.speed > 0 and math.isfinite(self.speed):
            time.sleep(seconds / self.speed)

    # ------------------------------------------------------------------ the instrument's physics

    def true_shot(self, target: str) -> np.ndarray:
        T = self.campaign.T_world_station[self.station]
        return predict_shot(T.translation(), yaw_of(T.rotation().matrix()), self.campaign.p_world_point[target])

    def fine_adjust(self, window_rad: float, swap: bool) -> str | None:
        hz, v = self.pointing
        candidates = []
        origin = self.campaign.T_world_station[self.station].translation()
        for target in self.standing():
            if self.line_of_sight is not None and not self.line_of_sight(origin, self.campaign.p_world_point[target]):
                continue
            _, az, el = self.true_shot(target)
            d_az = wrap_angle(-hz - az)
            d_el = (math.pi / 2 - v) - el
            candidates.append((math.hypot(d_az * math.cos(el), d_el), target))
        candidates.sort()
        if swap and len(candidates) > 1:
            return candidates[1][1]
        if not candidates or candidates[0][0] > max(window_rad, 1e-4):
            return None
        return candidates[0][1]

    def measured(self, target: str, blunder: str | None) -> np.ndarray:
        key = (self.station, target)
        n = self.attempts.get(key, 0)
        self.attempts[key] = n + 1
        if n == 0 and key in self.logged:
            z = np.array(self.logged[key][0], float)
        else:  # a re-measurement: fresh white noise around the truth, its own seeded stream
            truth = self.true_shot(target)
            sigmas = self.logged[key][1] if key in self.logged else np.array([0.003, 2.4e-5, 2.4e-5])
            words = [ord(c) for c in f"{self.station}/{target}"]
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, 31, n, *words]))
            z = truth + rng.normal(0.0, 1.0, 3) * sigmas
        if blunder == "range":
            z[0] += BLUNDER_RANGE_M
        elif blunder == "direction":
            z[1] -= BLUNDER_DIRECTION_RAD  # + in Hz (clockwise) is - in azimuth
        z[1] = wrap_angle(z[1])
        return z

    def inclination(self) -> tuple[float, float]:
        return self.campaign.log.station_tilt[self.station]


def build_phases(campaign: SimulatedCampaign, rng: np.random.Generator) -> list[Phase]:
    """The dance as robot events: a phase is the robots that move (all ``moving`` events, then all
    ``stop`` events) and the shots of one parent stop while they stand.  A move starts a new phase when
    the current one has shot a robot that did not move in it, or the moving child itself."""
    log = campaign.log
    odometry = {b: (a, f, left, d) for a, b, f, left, d in log.odometry}
    child_of = {name: name.rsplit("_", 1)[0] for name in log.points}
    phases: list[Phase] = []
    moved: list[set[str]] = []
    standing: dict[str, str] = {}
    station = None
    for s, t in zip(log.shot_station, log.shot_target, strict=True):
        child = child_of[t]
        movers = (["parent"] if s != station else []) + ([child] if standing.get(child) != t else [])
        if movers:
            shot_robots = {child_of[x] for x in phases[-1].targets} if phases else set()
            if not phases or "parent" in movers or child in shot_robots or not shot_robots <= moved[-1]:
                phases.append(Phase(s, [], []))
                moved.append(set())
            phase = phases[-1]
            for robot in movers:
                moved[-1].add(robot)
                phase.events.insert(
                    sum(e["event"] == "moving" for e in phase.events), {"event": "moving", "robot": robot}
                )
                if robot == "parent":
                    event: dict = {"event": "stop", "robot": "parent", "stop": s}
                    if s in odometry:
                        a, f, left, d = odometry[s]
                        event["odometry"] = {"from": a, "forward_m": f, "left_m": left, "dyaw_rad": d}
                    station = s
                else:
                    standing[child] = t
                    approx = campaign.p_world_point[t] + rng.normal(0.0, 0.05, 3)
                    event = {"event": "stop", "robot": child, "stop": t, "approx_xyz_m": [float(x) for x in approx]}
                phase.events.append(event)
        if t not in phases[-1].targets:
            phases[-1].targets.append(t)
    return phases


# ---------------------------------------------------------------------- GeoCOM server


class _GeoComHandler(socketserver.StreamRequestHandler):
    world: SimWorld

    def handle(self) -> None:
        world = self.server.world  # type: ignore[attr-defined]
        while True:
            try:
                raw = self.rfile.readline()
            except OSError:
                return
            if not raw:
                return
            line = raw.decode("ascii", "replace").strip()
            if not line:
                continue
            match = _REQUEST.match(line)
            if not match:
                continue  # a real instrument ignores what is no request
            rpc, trid, params = int(match[1]), int(match[2]), match[3]
            with world.lock:
                reply, fault = answer(world, rpc, params)
            if not self._send(reply, trid, fault):
                return

    def _send(self, reply: str, trid: int, fault: str | None) -> bool:
        text = f"%R1P,0,{trid}:{reply}"
        if fault == "no_answer":
            return True
        if fault == "garbage":
            text = "\x07\xfe#?!".encode("latin-1").decode("latin-1")
        elif fault == "wrong_reply":
            text = f"%R1P,0,{(trid + 7) % 8}:{reply}"
        data = (text + "\r\n").encode("latin-1")
        try:
            if fault == "disconnect":
                self.wfile.write(data[: len(data) // 2])
                self.wfile.flush()
                self.connection.shutdown(socket.SHUT_RDWR)
                return False
            self.wfile.write(data)
            self.wfile.flush()
        except OSError:
            return False
        return True


def answer(world: SimWorld, rpc: int, params: str) -> tuple[str, str | None]:
    """The reply (``RC[,values]``) to one request, and the transport fault to apply to it."""
    args = [a for a in params.split(",") if a != ""]
    simple = {0: "0", 108: "0,15", 5004: '0,"cpsgraph-sim"', 5003: "0,1", 110: "0,1,0,0", 5034: "0,1,0,0"}
    if rpc in simple:
        return simple[rpc], None
    if rpc == 9027:  # AUT_MakePositioning
        world.pointing = (float(args[0]), float(args[1]))
        world.locked, world.distance_ready = None, False
        world.sleep(POSITIONING_S)
        return "0", None
    if rpc == 9037:  # AUT_FineAdjust
        world.measurements += 1
        world.pending_fault = world.faults.get(world.measurements)
        world.sleep(ATR_S)
        if world.pending_fault == "no_prism":
            return f"{AUT_NO_TARGET}", None
        world.locked = world.fine_adjust(float(args[0]) if args else 0.01, world.pending_fault == "swap")
        return ("0" if world.locked else f"{AUT_NO_TARGET}"), None
    if rpc == 2008:  # TMC_DoMeasure
        world.sleep(DISTANCE_S)
        world.distance_ready = world.locked is not None
        return "0", None
    if rpc == 2108:  # TMC_GetSimpleMea
        fault, world.pending_fault = world.pending_fault, None
        if world.locked is None or not world.distance_ready or fault == "lock_lost":
            return f"{TMC_DIST_ERROR},0.0,0.0,0.0", None
        z = world.measured(world.locked, fault if fault in ("range", "direction") else None)
        if fault in TRANSPORT_FAULTS:  # never delivered: the client's repeat gets this draw, not a new one
            world.attempts[(world.station, world.locked)] -= 1
        hz, v, slope = float((-z[1]) % (2 * math.pi)), float(math.pi / 2 - z[2]), float(z[0])
        return f"0,{hz!r},{v!r},{slope!r}", fault if fault in (
            "no_answer",
            "garbage",
            "disconnect",
            "wrong_reply",
        ) else None
    if rpc == 2003:  # TMC_GetAngle: Hz, V, acc, time, cross incl, length incl, acc, time, face
        roll, pitch = (float(x) for x in world.inclination())
        hz, v = (float(x) for x in world.pointing)
        return f"0,{hz!r},{v!r},0.0,0,{roll!r},{pitch!r},0.0,0,0", None
    return f"{IVPARAM}", None


# ---------------------------------------------------------------------- robots


class _RobotHandler(socketserver.StreamRequestHandler):
    """One live run at a time: the current phase's events, then wait for ``released``."""

    def handle(self) -> None:
        world: SimWorld = self.server.world  # type: ignore[attr-defined]
        with world.lock:
            world.attempts.clear()  # a new robot session replays its phase: the same draws
        seq = 0
        first = True
        while True:
            with world.lock:
                index = world.phase
            if index >= len(world.phases):
                self._send({"event": "end", "seq": seq + 1})
                return
            phase = world.phases[index]
            events = phase.events if not first else _resume_events(world.phases, index)
            first = False
            for event in events:
                seq += 1
                if not self._send({**event, "seq": seq}):
                    return
            if not self._wait_released(phase.station):
                return
            with world.lock:
                world.phase += 1

    def _send(self, event: dict) -> bool:
        try:
            self.wfile.write((json.dumps(event) + "\n").encode())
            self.wfile.flush()
            return True
        except OSError:
            return False

    def _wait_released(self, station: str) -> bool:
        while True:
            try:
                raw = self.rfile.readline()
            except OSError:
                return False
            if not raw:
                return False
            try:
                message = json.loads(raw)
            except ValueError:
                continue
            if message.get("answer") == "released" and message.get("station") == station:
                return True


def _resume_events(phases: list[Phase], index: int) -> list[dict]:
    """Where every robot stands at the start of phase ``index`` (a new session sees the whole state)."""
    latest: dict[str, dict] = {}
    for phase in phases[: index + 1]:
        for event in phase.events:
            if event["event"] == "stop":
                latest[event["robot"]] = event
    moving = [{"event": "moving", "robot": robot} for robot in latest]  # nothing is shot before every robot stands
    return moving + [latest["parent"]] + [e for r, e in latest.items() if r != "parent"]


class _Server(socketserver.ThreadingTCPServer):
    allow_reuse_address = True
    daemon_threads = True


def serve(
    scenario: ScenarioConfig,
    listen: tuple[str, int],
    robots: tuple[str, int] | None,
    seed: int | None = None,
    speed: float = 1.0,
    faults: dict[int, str] | None = None,
    ready=None,
    line_of_sight: Callable[[np.ndarray, np.ndarray], bool] | None = None,
) -> None:
    """Run the GeoCOM server (and the robots' event server) until the campaign ends or a signal.
    ``line_of_sight``: the scene's occlusion (a scene's ``SceneRaycaster.line_of_sight``): the dance
    is the one ``simulate`` adapts to it, and ATR locks only onto prisms in sight."""
    campaign = simulate(scenario, line_of_sight=line_of_sight, seed=seed)
    world = SimWorld(
        campaign, scenario.seed if seed is None else seed, speed, faults or {}, line_of_sight=line_of_sight
    )
    geocom = _Server(listen, _GeoComHandler)
    geocom.world = world  # type: ignore[attr-defined]
    servers = [geocom]
    if robots is not None:
        robot_server = _Server(robots, _RobotHandler)
        robot_server.world = world  # type: ignore[attr-defined]
        servers.append(robot_server)
    threads = [threading.Thread(target=s.serve_forever, daemon=True) for s in servers]
    for t in threads:
        t.start()
    if ready is not None:
        ready([s.server_address for s in servers], world)
    try:
        while world.phase < len(world.phases) or robots is None:
            time.sleep(0.05)
        time.sleep(0.5)  # let the last answers arrive
    finally:
        for s in servers:
            s.shutdown()
            s.server_close()


def write_control(campaign: SimulatedCampaign, campaign_dir) -> None:
    """The live campaign's start: ``log/control.csv`` as ``cpsgraph simulate`` writes it."""
    from pathlib import Path

    from cpsgraph.campaign.log import CONTROL_COLUMNS, CONTROL_SIGMA_COLUMNS
    from cpsgraph.io.atomic import atomic_write_rows

    log_dir = Path(campaign_dir) / "log"
    log_dir.mkdir(parents=True, exist_ok=True)

    def fmt(v):
        return "" if v is None else repr(float(v))

    rows = [
        [c.name, *(fmt(v) for v in c.xyz_m), fmt(c.yaw_rad), *(fmt(v) for v in c.sigma_xyz_m), fmt(c.sigma_yaw_rad)]
        for c in campaign.log.control.values()
    ]
    atomic_write_rows(log_dir / "control.csv", CONTROL_COLUMNS + CONTROL_SIGMA_COLUMNS, rows)


LIVE_SETTINGS = "live.yaml"


def write_live_settings(scenario: ScenarioConfig, campaign_dir) -> None:
    """``DIR/live.yaml``: the simulated crew's instrument settings for ``cpsgraph live`` (its RunConfig):
    the datasheet, the inclinometer, and the random sources simulate adds to the logged shot sigmas
    (``errors.logged_sigmas``), so the live journal logs the sigmas ``simulate`` logs."""
    from pathlib import Path

    import yaml

    from cpsgraph.io.atomic import atomic_write_text

    errors = scenario.errors
    random_in_sigmas = errors.logged_sigmas == "datasheet+random" and errors.any_enabled()
    live = {
        "total_station": scenario.instruments.total_station.model_dump(),
        "attitude": scenario.instruments.attitude.model_dump(),
        "shot_sigmas": {
            "pointing_sigma_at_target_m": errors.pointing.sigma_at_target_m if random_in_sigmas else 0.0,
            "tilt_levelled": bool(random_in_sigmas and errors.inclinometer.levels_shots),
        },
    }
    Path(campaign_dir).mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(campaign_dir) / LIVE_SETTINGS, yaml.safe_dump({"live": live}, sort_keys=False))
