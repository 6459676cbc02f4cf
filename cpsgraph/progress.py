"""The progress of long runs: the bar (rich, on stderr; disabled bars cost nothing), plain lines when
stderr is not a terminal (:class:`LineProgress`, turned on by the CLI) and stop requests.

Stop requests: the CLI's handlers (:func:`stop_on_signals`) record SIGINT and SIGTERM, then raise
``SystemExit(128 + signal)`` (130, 143), which unwinds every writer (scratch folders and
temporary files are removed on the way out).  A library may swallow that exception: a signal during the
import of a compiled module (GTSAM's, Open3D's) comes out as ``ImportError: initialization failed``, and
``try: import x / except ImportError`` fallbacks catch it (measured: SIGTERM once swallowed, the run
finished with exit 0).  So the signal is also recorded: :func:`check_stop` at each stage boundary stops
the run, and the CLI's exit code follows :func:`stop_signal` whatever exception came out.
"""

from __future__ import annotations

import os
import re
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, TextIO

if TYPE_CHECKING:
    from rich.progress import Progress

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_received: list[int] = []  # signals received since stop_on_signals(), in order


_lines_on: list[bool] = [False]  # plain progress lines on stderr when it is not a terminal (the CLI's choice)
LINES_PER_TASK = 10  # a task of known length prints a line at each tenth of it (and at its end)
LINE_INTERVAL_S = 10.0  # ... and whenever this long has passed since its last line (a task of unknown length)


_PROGRESS_LINE = re.compile(r".*: \d+(?:/\d+)? \(\d+ s\)")


def is_progress_line(line: str) -> bool:
    """Whether ``line`` is one of :class:`LineProgress`'s (``stage: done/total (elapsed s)``): an error
    is still one line after them."""
    return _PROGRESS_LINE.fullmatch(line.strip()) is not None


def progress_lines(enabled: bool) -> bool:
    """Whether :func:`progress_bar` writes plain lines to stderr when it is not a terminal (piped, logged,
    run from Jupyter's ``!``: rich's bar is drawn only on a terminal, and ``run indoor_hall`` was silent
    for 30-54 s); off by default (a library never prints unasked).  Returns the previous setting."""
    previous, _lines_on[0] = _lines_on[0], enabled
    return previous


def progress_bar(enabled: bool | None = None) -> Progress | LineProgress:
    """A transient bar on stderr; ``None`` = only when stderr is a terminal (never in tests or CI logs),
    else plain lines to the stream :func:`progress_lines` set (the ``cpsgraph`` program: stderr)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    if enabled is None:
        enabled = os.isatty(2)
        if not enabled and _lines_on[0]:
            return LineProgress()
    return Progress(
        TextColumn("{task.description}", style="bold", markup=False),  # a name may hold "[/]": text, not markup
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
        disable=not enabled,
    )


@dataclass
class _LineTask:
    description: str
    total: float | None
    completed: float = 0.0
    started_s: float = field(default_factory=time.monotonic)
    last_line_s: float = field(default_factory=time.monotonic)
    last_tenth: int = 0


class LineProgress:
    """The part of rich's ``Progress`` the runs use (``add_task``, ``update``, ``advance``), as plain
    lines: one when a task starts or changes its description (a stage), one at each tenth of a task of
    known length (every N scans or trials) or every :data:`LINE_INTERVAL_S`, each flushed at once."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self._stream = stream  # None: sys.stderr at the time of each line (a test's capture included)
        self._tasks: list[_LineTask] = []

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc_info: object) -> None:
        return None

    def add_task(self, description: str, total: float | None = 100.0, **_: Any) -> int:
        self._tasks.append(_LineTask(description, total))
        self._line(self._tasks[-1])
        return len(self._tasks) - 1

    def update(self, task_id: int, description: str | None = None, advance: float | None = None, **_: Any) -> None:
        task = self._tasks[task_id]
        if description is not None and description != task.description:
            task.description = description
            self._line(task)
        if advance:
            self.advance(task_id, advance)

    def advance(self, task_id: int, advance: float = 1.0) -> None:
        task = self._tasks[task_id]
        task.completed += advance
        now = time.monotonic()
        if task.total:
            tenth = int(LINES_PER_TASK * task.completed // task.total)
            if tenth > task.last_tenth:
                task.last_tenth = tenth
                self._line(task)
                return
        if now - task.last_line_s >= LINE_INTERVAL_S:
            self._line(task)

    def _line(self, task: _LineTask) -> None:
        now = time.monotonic()
        task.last_line_s = now
        done = f"{task.completed:g}" + (f"/{task.total:g}" if task.total else "")
        stream = self._stream or sys.stderr
        stream.write(f"{task.description}: {done} ({now - task.started_s:.0f} s)\n")
        stream.flush()


def stop_on_signals(program_only: bool = False) -> dict[int, Any]:
    """Install the stop handlers for SIGINT and SIGTERM (main thread only), forget earlier signals and
    return the handlers they replace (for :func:`restore_signals`).

    A signal the process was started ignoring (``nohup``, a shell's background job, a pytest-xdist
    worker's SIGINT) stays ignored.  ``program_only``: only in the ``cpsgraph`` program itself (the
    console script or ``python -m cpsgraph.cli``), not in a process that merely imports the CLI (pytest).
    """
    if program_only and not _running_as_cpsgraph():
        return {}
    _received.clear()
    previous = {}
    for signum in STOP_SIGNALS:
        if signal.getsignal(signum) is not signal.SIG_IGN:
            previous[signum] = signal.signal(signum, _stop)
    return previous


def restore_signals(previous: dict[int, Any]) -> None:
    """Put back the handlers :func:`stop_on_signals` replaced."""
    for signum, handler in previous.items():
        signal.signal(signum, handler)


def _running_as_cpsgraph() -> bool:
    main_spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return getattr(main_spec, "name", None) == "cpsgraph.cli" or Path(sys.argv[0]).name == "cpsgraph"


def _stop(signum: int, frame: FrameType | None) -> None:
    _received.append(signum)
    raise_stop(signum)


def raise_stop(signum: int) -> None:
    """Unwind with ``SystemExit(128 + n)``, SIGINT included: raised while the CLI's own modules are still
    loading (before ``main()`` runs), a ``KeyboardInterrupt`` reached the top as a traceback; a
    ``SystemExit`` leaves quietly with its code."""
    raise SystemExit(128 + signum)


def stop_signal() -> int | None:
    """The first stop signal received since :func:`stop_on_signals`, or None."""
    return _received[0] if _received else None


def check_stop() -> None:
    """A checkpoint between stages: stop here if a signal arrived and something swallowed its exception."""
    signum = stop_signal()
    if signum is not None:
        raise_stop(signum)
