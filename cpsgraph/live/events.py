"""The robots' event stream (JSON lines, docs/live.md): parsing and the checks that refuse a bad event.

Events: ``{"event": "moving", "robot": R}``; ``{"event": "stop", "robot": "parent", "stop": S,
["roll_rad", "pitch_rad", "sigma_tilt_rad",] ["odometry": {"from", "forward_m", "left_m",
"dyaw_rad"}]}``; ``{"event": "stop", "robot": CHILD, "stop": S, ["approx_xyz_m": [x, y, z]]}``;
``{"event": "end"}``; any may carry an increasing ``"seq"``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field


class EventRefused(ValueError):
    """One line saying why an event is refused (the run goes on)."""


@dataclass
class Event:
    kind: str  # moving | stop | end
    robot: str = ""
    stop: str = ""
    seq: int | None = None
    roll_pitch: tuple[float, float] | None = None
    sigma_tilt_rad: float | None = None
    odometry: tuple[str, float, float, float] | None = None  # (from, forward_m, left_m, dyaw_rad)
    approx_xyz_m: tuple[float, float, float] | None = None
    raw: dict = field(default_factory=dict)


def _number(data: dict, name: str, where: str) -> float:
    value = data.get(name)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise EventRefused(f"{where}: {name} must be a finite number, got {value!r}")
    return float(value)


def _name(data: dict, name: str, where: str) -> str:
    value = data.get(name)
    if not isinstance(value, str) or not value or value != value.strip() or "," in value or len(value) > 200:
        raise EventRefused(f"{where}: {name} must be a non-empty name without commas, got {value!r}")
    return value


def parse_event(line: str, number: int) -> Event:
    where = f"event line {number}"
    try:
        data = json.loads(line)
    except ValueError as exc:
        raise EventRefused(f"{where}: not JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise EventRefused(f"{where}: not a JSON object")
    kind = data.get("event")
    seq = data.get("seq")
    if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int)):
        raise EventRefused(f"{where}: seq must be an integer, got {seq!r}")
    if kind == "end":
        return Event("end", seq=seq, raw=data)
    if kind not in ("moving", "stop"):
        raise EventRefused(f"{where}: event must be moving, stop or end, got {kind!r}")
    robot = _name(data, "robot", where)
    if kind == "moving":
        return Event("moving", robot, seq=seq, raw=data)
    event = Event("stop", robot, _name(data, "stop", where), seq=seq, raw=data)
    if "roll_rad" in data or "pitch_rad" in data:
        event.roll_pitch = (_number(data, "roll_rad", where), _number(data, "pitch_rad", where))
    if "sigma_tilt_rad" in data:
        event.sigma_tilt_rad = _number(data, "sigma_tilt_rad", where)
        if event.sigma_tilt_rad <= 0:
            raise EventRefused(f"{where}: sigma_tilt_rad must be > 0")
    odo = data.get("odometry")
    if odo is not None:
        if robot != "parent" or not isinstance(odo, dict):
            raise EventRefused(f"{where}: odometry is an object on the parent's stop event")
        event.odometry = (
            _name(odo, "from", where + " odometry"),
            _number(odo, "forward_m", where + " odometry"),
            _number(odo, "left_m", where + " odometry"),
            _number(odo, "dyaw_rad", where + " odometry"),
        )
    approx = data.get("approx_xyz_m")
    if approx is not None:
        if not (isinstance(approx, list) and len(approx) == 3):
            raise EventRefused(f"{where}: approx_xyz_m must be [x, y, z]")
        event.approx_xyz_m = tuple(_number({"v": v}, "v", where + " approx_xyz_m") for v in approx)  # type: ignore[assignment]
    return event


def host_port(text: str, option: str) -> tuple[str, int]:
    """``HOST:PORT`` of a command-line option (``--listen``, ``--robots``, ``--events tcp://...``)."""
    from cpsgraph.errors import CpsError

    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise CpsError(f"{option} {text}: give HOST:PORT")
    return host, int(port)


@dataclass
class EventStream:
    """The robots' events in (lines) and the live run's answers out (JSON lines)."""

    lines: object  # an iterable of str
    answer: object  # Callable[[dict], None]
    close: object  # Callable[[], None]


def open_event_stream(url: str | None, stdin, stdout) -> EventStream:
    """``tcp://HOST:PORT`` (the live run connects; answers go back on the socket and to ``stdout``),
    or None: events on ``stdin``, answers on ``stdout``."""
    import socket

    from cpsgraph.errors import CpsError

    to_stdout = answer_lines(stdout)
    if url is None:
        return EventStream(stdin, to_stdout, lambda: None)
    if not url.startswith("tcp://"):
        raise CpsError(f"--events {url}: give tcp://HOST:PORT")
    try:
        sock = socket.create_connection(host_port(url[len("tcp://") :], "--events"), timeout=None)
    except OSError as exc:
        raise CpsError(f"--events {url}: cannot connect ({exc.strerror or exc})") from None
    to_socket = answer_lines(sock.makefile("w", encoding="utf-8"))

    def answer(message: dict) -> None:  # the robots read them on the socket, the operator on stdout
        to_socket(message)
        to_stdout(message)

    return EventStream(sock.makefile("r", encoding="utf-8"), answer, sock.close)


def answer_lines(stream):
    """An answer callback writing each message as one flushed JSON line."""

    def write(message: dict) -> None:
        stream.write(json.dumps(message) + "\n")
        stream.flush()

    return write
