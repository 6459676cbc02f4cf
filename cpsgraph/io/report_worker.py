"""report.html's two figures drawn in a worker process while ``cpsgraph solve`` does the rest.

Measured on a 1000-cycle chain (load ~1): matplotlib's import 0.4 s, the plan 0.6 s and the
histogram 0.2 s, all on the command's critical path when drawn in line.  The worker is forked early
(:meth:`FigureWorker.start`, after the log is read): it imports matplotlib while this process solves,
then draws the figures from plain data (:mod:`cpsgraph.io.report_figures`) while this process writes
estimates.csv, observations.csv and the report's text: the histogram as soon as the adjustment is
known, the plan once the marginals give its ellipses.  The machine's second core does it.

The worker forks a second drawer once matplotlib is warm (it inherits the warm-up): the plan is
drawn there while the worker draws the histogram, and the worker answers with both.  After the
quality control the two drawings were the command's critical path one after the other (0.18 + 0.49 s
CPU at 1000 cycles), against 0.45 s of files and report text in this process.

The outputs stay atomic and all-or-nothing: the worker only returns the PNGs; report.html is written
here, inside the command's scratch folder, after them.  A worker that fails or dies is the command's
error, one line (:class:`~cpsgraph.errors.OutputError`).  Where ``fork`` is not available (not Linux)
the figures are drawn in this process, as before: the same bytes (tests/test_report_worker.py).
``CPSGRAPH_FIGURE_WORKER=0`` draws them in this process on Linux too (to compare).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import sys
import threading
from typing import Any

from cpsgraph.errors import OutputError


class FigureWorker:
    """One forked child that draws one report's figures (:meth:`submit`, then :meth:`result`)."""

    def __init__(self, pid: int, to_histogram: Any, to_plan: Any, from_child: Any) -> None:
        self.pid: int | None = pid
        self._to_histogram, self._to_plan, self._from_child = to_histogram, to_plan, from_child
        self._senders: list[threading.Thread] = []
        self._histogram_sent = self._plan_sent = False

    @classmethod
    def start(cls) -> FigureWorker | None:
        """Fork the worker (it imports matplotlib at once); None where ``fork`` is not available."""
        if not sys.platform.startswith("linux") or os.environ.get("CPSGRAPH_FIGURE_WORKER", "1") == "0":
            return None
        histogram_read, histogram_write = os.pipe()
        plan_read, plan_write = os.pipe()
        result_read, result_write = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: never returns
            for fd in (histogram_write, plan_write, result_read):
                os.close(fd)
            _serve(histogram_read, plan_read, result_write)
        for fd in (histogram_read, plan_read, result_write):
            os.close(fd)
        return cls(pid, os.fdopen(histogram_write, "wb"), os.fdopen(plan_write, "wb"), os.fdopen(result_read, "rb"))

    def submit(self, figures: tuple[Any, Any]) -> None:
        """Hand the worker the figures' data (:func:`cpsgraph.io.report.figures_of`): the histogram
        (unless :meth:`submit_histogram` sent it already), then the plan."""
        plan, histogram = figures
        if not self._histogram_sent:
            self.submit_histogram(histogram)
        self.submit_plan(plan)

    def submit_histogram(self, histogram: Any) -> None:
        """The histogram's data (:func:`cpsgraph.io.report.histogram_figure`), which the adjustment
        alone gives: the worker draws it while this process computes the plan's ellipses (the
        marginals, 0.06-1.3 s from 1000 to 20 000 cycles), then the plan."""
        self._histogram_sent = True
        self._send(histogram, self._to_histogram)

    def submit_plan(self, plan: Any) -> None:
        """The plan's data (:func:`cpsgraph.io.report.plan_figure`), after the histogram's."""
        if not self._histogram_sent:
            raise ValueError("the histogram's data go to the worker first")
        self._plan_sent = True
        self._send(plan, self._to_plan)

    def _send(self, figure: Any, stream: Any) -> None:
        """Sent from a thread, then ``stream`` closed: the pipe holds 64 kB and a large network's data
        is megabytes, which a worker still importing would make this process wait for."""
        payload = pickle.dumps(figure, protocol=pickle.HIGHEST_PROTOCOL)

        def send() -> None:
            with contextlib.suppress(OSError):  # a dead worker: result() says so
                stream.write(payload)
                stream.flush()
            with contextlib.suppress(OSError):
                stream.close()

        sender = threading.Thread(target=send, name="report figures", daemon=True)
        self._senders.append(sender)
        sender.start()

    @property
    def submitted(self) -> bool:
        """True once :meth:`submit` (or :meth:`submit_plan`) has handed the figures' data over."""
        return self._plan_sent

    def result(self) -> tuple[str, str]:
        """The plan's and the histogram's base64 PNGs; an OutputError (one line) if the worker failed."""
        try:
            status, value = pickle.load(self._from_child)
        except (EOFError, OSError, pickle.UnpicklingError):
            status, value = "died", self._exit_status()
        else:
            self._exit_status()  # it exits once it has answered: reaped here
        finally:
            self.close()
        if status != "ok":
            raise OutputError(f"report.html: drawing its figures failed in the worker process: {value}")
        return value

    def _exit_status(self) -> str:
        if self.pid is None:
            return "no worker"
        _, status = os.waitpid(self.pid, 0)
        self.pid = None
        if os.WIFSIGNALED(status):
            return f"killed by {signal.Signals(os.WTERMSIG(status)).name}"
        return f"exited with {os.waitstatus_to_exitcode(status)} before answering"

    def close(self) -> None:
        """End the worker (killed if it is still running: the command failed before the report)."""
        for sender in self._senders:
            sender.join(timeout=5.0)
        for stream in (self._to_histogram, self._to_plan, self._from_child):
            with contextlib.suppress(OSError):
                stream.close()
        if self.pid is not None:
            pid, self.pid = self.pid, None
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)

    def __del__(self) -> None:  # a command that failed before its report leaves no worker behind
        self.close()


def _serve(histogram_fd: int, plan_fd: int, result_fd: int) -> None:
    """The child: import and warm matplotlib, fork the plan's drawer, draw the histogram, answer
    with both, exit (never returns; ``os._exit``: none of the parent's exit handlers or buffered
    output run twice)."""
    for signum in (signal.SIGINT, signal.SIGTERM):  # ends with the command, whose handlers report it
        signal.signal(signum, signal.SIG_DFL)
    _close_other_descriptors(histogram_fd, plan_fd, result_fd)
    answer: tuple[str, object]
    drawer: list[int] = []  # the plan's drawer until it is reaped
    try:
        from cpsgraph.io import report_figures

        report_figures.warm_up()
        pid, from_drawer = _fork_drawer(plan_fd, histogram_fd, result_fd)
        drawer.append(pid)
        with os.fdopen(histogram_fd, "rb") as tasks:
            histogram = report_figures.draw(pickle.load(tasks))  # drawn while the plan's data are computed
        answer = _with_plan(drawer, from_drawer, histogram)
    except EOFError:  # the command ended (an error) before asking
        _end(drawer)
        os._exit(0)
    except BaseException as exc:  # noqa: BLE001 (any failure is the command's, in one line)
        _end(drawer)
        answer = ("error", _one_line(exc))
    _answer_and_exit(result_fd, answer)


def _answer_and_exit(fd: int, answer: tuple[str, object]) -> None:
    """Write ``answer`` on the pipe ``fd`` and end this forked process (``os._exit``: none of the
    parent's exit handlers or buffered output run twice)."""
    try:
        with os.fdopen(fd, "wb") as out:
            pickle.dump(answer, out, protocol=pickle.HIGHEST_PROTOCOL)
    finally:
        os._exit(0)


def _one_line(exc: BaseException) -> str:
    first = (str(exc).strip().splitlines() or [""])[0]
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def _fork_drawer(plan_fd: int, *close: int) -> tuple[int, int]:
    """The plan's drawer, a fork of this warm worker: it reads the plan's data, draws it and answers
    on a pipe of its own (closing ``close``: the command's answer pipe must end with this worker).
    Returns its pid and the read end of its answer."""
    answer_read, answer_write = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(answer_read)
        for fd in close:
            os.close(fd)
        answer: tuple[str, object]
        try:
            from cpsgraph.io import report_figures

            with os.fdopen(plan_fd, "rb") as tasks:
                answer = ("ok", report_figures.draw(pickle.load(tasks)))
        except EOFError:  # the command ended before sending the plan
            os._exit(0)
        except BaseException as exc:  # noqa: BLE001 (reported by the worker, in one line)
            answer = ("error", _one_line(exc))
        _answer_and_exit(answer_write, answer)
    os.close(answer_write)
    os.close(plan_fd)
    return pid, answer_read


def _with_plan(drawer: list[int], from_drawer: int, histogram: str) -> tuple[str, object]:
    """The worker's answer: both PNGs once the drawer has answered, or its failure in one line
    (the drawer reaped either way)."""
    try:
        with os.fdopen(from_drawer, "rb") as answers:
            status, value = pickle.load(answers)
    except (EOFError, OSError, pickle.UnpicklingError):
        _, exit_status = os.waitpid(drawer.pop(), 0)
        if os.WIFSIGNALED(exit_status):
            return "error", f"killed by {signal.Signals(os.WTERMSIG(exit_status)).name}"
        raise EOFError from None  # it saw the command end before the plan: so does this worker
    os.waitpid(drawer.pop(), 0)
    return ("ok", (value, histogram)) if status == "ok" else (status, value)


def _end(drawer: list[int]) -> None:
    """The drawer killed and reaped, if it is still there (the worker itself failed or was left)."""
    for pid in drawer:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(ChildProcessError):
            os.waitpid(pid, 0)
    drawer.clear()


def _close_other_descriptors(*keep: int) -> None:
    """Close what the child inherited beyond stdio and its two pipes: another worker's pipe end held
    here would keep that worker from ever seeing its command end."""
    with contextlib.suppress(OSError):
        for name in os.listdir("/proc/self/fd"):
            fd = int(name)
            if fd > 2 and fd not in keep:
                with contextlib.suppress(OSError):
                    os.close(fd)
