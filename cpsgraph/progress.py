"""The progress of long runs: the bar (rich, on stderr; disabled bars cost nothing) and stop requests.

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
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.progress import Progress

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_received: list[int] = []  # signals received since stop_on_signals(), in order


def progress_bar(enabled: bool | None = None) -> Progress:
    """A transient bar on stderr; ``None`` = only when stderr is a terminal (never in tests or CI logs)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    if enabled is None:
        enabled = os.isatty(2)
    return Progress(
        TextColumn("{task.description}", style="bold", markup=False),  # a name may hold "[/]": text, not markup
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
        disable=not enabled,
    )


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
