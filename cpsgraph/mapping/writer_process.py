"""``map.laz`` and ``map.e57`` written by a child process of their own, fed scan by scan through shared memory.

Why a process and not the threads of :mod:`cpsgraph.mapping.stream`: each stage, run in a thread beside
a pure-Python spinner on the 2-core machine (the benchmark's rooms, 6 scans of 250 k points), left the
spinner 10 % of its speed beside the read (laspy + lazrs' decompression), 15 % beside the LAZ append
(lazrs' compression), 21 % beside the E57 append (pye57) and 38 % beside the voxeliser: every stage
holds the GIL most of its time, so the writer threads ran one after the other (300 stops: wall 56.3 s
for 55.9 s of CPU, 2.51x the read floor).  The child has a GIL of its own: the caller reads,
transforms and voxelises while the child compresses and writes.

Protocol (a socket pair, :class:`multiprocessing.connection.Connection` messages):

* the caller copies a scan's arrays (world points, scanner points, intensity, time, colour, returns)
  into one of :data:`N_SLOTS` shared-memory blocks (:mod:`multiprocessing.shared_memory`, grown when a
  scan needs more) and sends ``("scan", slot, block name, layout, scan id, station, T_world_scanner)``;
  the child answers ``("done", slot)`` once both files hold the scan, so the caller reuses a block only
  after that and is never more than :data:`N_SLOTS` scans ahead (memory stays flat);
* ``("close",)``: the child closes both files (each renamed into place by
  :func:`cpsgraph.io.atomic.atomic_path`) and answers ``("closed", wall seconds, CPU seconds)`` per stage;
* ``("abort",)`` (the caller failed, or was stopped by Ctrl-C), or the socket closing (the caller died):
  the child leaves its ``with`` blocks by an exception, so neither file appears;
* a failure in the child comes back as ``("error", exception)`` (the project's one-line errors are
  pickled as they are) and is raised in the caller at its next scan or at the close.

The child runs in a process group of its own: a terminal's Ctrl-C reaches only the caller, which stops
the child through the protocol (no second traceback, no file left behind).  It writes with the same
functions as the threads (:func:`cpsgraph.mapping.stream.laz_scan_writer`, ``e57_scan_writer``) on the
same arrays, so the files are the same bytes (tested in ``tests/test_map_stream_process.py``).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path
from typing import Any

import numpy as np

from cpsgraph.errors import MappingError

N_SLOTS = 2  # scans in flight between the caller and the child (each a shared-memory block)
_ALIGN = 64  # bytes: each array of a block starts on a cache line
_FIELDS = ("points_world", "points_scanner_xyz", "intensity", "time_s", "rgb", "return_number", "number_of_returns")
_CLOSE_TIMEOUT_S = 30.0  # an aborted child exits within this (it only leaves its with-blocks), else killed


@dataclass
class _Slot:
    block: SharedMemory | None = None
    busy: bool = False


@dataclass
class WriterProcess:
    """``with WriterProcess(laz, e57) as writers: writers.submit(item)`` (``item`` as the threads get it).

    ``laz``: keyword arguments of :func:`cpsgraph.io.laz.open_laz_writer` (``path`` included) or None;
    ``e57``: those of :func:`cpsgraph.io.e57.open_e57_writer` plus ``horizontal_scale``, or None."""

    laz: dict[str, Any] | None
    e57: dict[str, Any] | None
    stage_seconds: dict[str, float] = field(default_factory=dict)  # the child's wall per stage (laz, e57)
    stage_cpu_seconds: dict[str, float] = field(default_factory=dict)  # the child's CPU per stage

    def __enter__(self) -> WriterProcess:
        ours, theirs = socket.socketpair()
        self._started_s = time.time()
        self._slots = [_Slot() for _ in range(N_SLOTS)]
        self._error: BaseException | None = None
        with ours, theirs:
            self._process = subprocess.Popen(
                [sys.executable, "-c", f"from {__name__} import child_main; child_main({theirs.fileno()})"],
                pass_fds=(theirs.fileno(),),
                env=_child_environment(),
                stdin=subprocess.DEVNULL,
                process_group=0,  # Ctrl-C reaches the caller only; the caller stops the child
            )
            self._conn = Connection(os.dup(ours.fileno()))
        try:
            self._conn.send((self.laz, self.e57))
        except OSError:
            self._raise_child_failure()
        return self

    def submit(self, item: tuple) -> None:
        """Hand one scan to the child: copied into a free block (waiting for one if both are in flight)."""
        self._receive(block=False)
        slot_index = self._free_slot()
        scan_id, station, scan, points_world, T_world_scanner = item
        arrays = {name: getattr(scan, name, None) for name in _FIELDS}
        arrays["points_world"] = points_world
        slot = self._slots[slot_index]
        layout = _layout(arrays)
        size = max(_ALIGN, sum(_nbytes(spec) for spec in layout.values()) + _ALIGN * len(layout))
        if slot.block is None or slot.block.size < size:
            _release(slot.block)
            slot.block = SharedMemory(create=True, size=int(size * 1.25))  # room for a somewhat larger scan
        for name, (dtype, shape, offset) in layout.items():
            np.ndarray(shape, dtype, buffer=slot.block.buf, offset=offset)[...] = arrays[name]
        slot.busy = True
        self._send(("scan", slot_index, slot.block.name, layout, scan_id, station, np.asarray(T_world_scanner)))

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        try:
            if exc_type is None:
                self._send(("close",))
                while self._receive(block=True) != "closed":
                    pass
            else:
                with contextlib.suppress(OSError):
                    self._conn.send(("abort",))
        finally:
            self._stop_child()
            for slot in self._slots:
                _release(slot.block)

    def _free_slot(self) -> int:
        while True:
            for index, slot in enumerate(self._slots):
                if not slot.busy:
                    return index
            self._receive(block=True)

    def _send(self, message: tuple) -> None:
        try:
            self._conn.send(message)
        except OSError:  # the child is gone: its error message may still be waiting
            self._receive(block=True)
            self._raise_child_failure()

    def _receive(self, block: bool) -> str | None:
        """Handle the child's messages (one when ``block``, else those waiting); raise its error."""
        kind = None
        while block or self._conn.poll():
            try:
                message = self._conn.recv()
            except (EOFError, OSError):
                self._raise_child_failure()
            kind = message[0]
            if kind == "done":
                self._slots[message[1]].busy = False
            elif kind == "closed":  # the child's last message (it exits: the socket then reads as closed)
                self.stage_seconds, self.stage_cpu_seconds = message[1], message[2]
                return kind
            elif kind == "error":
                self._error = message[1]
                raise self._error
            block = False
        return kind

    def _raise_child_failure(self) -> None:
        if self._error is not None:
            raise self._error
        code = self._process.wait(timeout=_CLOSE_TIMEOUT_S)
        how = f"signal {-code}" if code < 0 else f"exit code {code}"
        raise MappingError(f"the process writing map.laz and map.e57 stopped unexpectedly ({how})")

    def _stop_child(self) -> None:
        self._conn.close()  # an aborted child that did not read "abort" sees the socket close
        try:
            self._process.wait(timeout=_CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        if self._process.returncode != 0:  # killed: its scratch files (atomic_path's) are still there
            for options in (self.laz, self.e57):
                if options is not None:
                    _remove_scratch(Path(options["path"]), self._started_s)


def _remove_scratch(target: Path, since_s: float) -> None:
    """The temporary files :func:`cpsgraph.io.atomic.atomic_path` made for ``target`` since ``since_s``."""
    for path in target.parent.glob(f".{target.name}.*.tmp{target.suffix}"):
        with contextlib.suppress(OSError):
            if path.stat().st_mtime >= since_s - 1.0:
                path.unlink()


def _child_environment() -> dict[str, str]:
    """The caller's environment with this cpsgraph first on the path (a caller that put it on
    ``sys.path`` itself, like the benchmark, imports the same code in the child)."""
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("RAYON_NUM_THREADS", "1")  # lazrs compresses on one thread: the caller has the other core
    return env


def _layout(arrays: dict[str, Any]) -> dict[str, tuple[str, tuple[int, ...], int]]:
    """name -> (dtype, shape, byte offset) of each present array in a block."""
    layout, offset = {}, 0
    for name in _FIELDS:
        if arrays.get(name) is None:
            continue
        values = np.asarray(arrays[name])
        layout[name] = (values.dtype.str, values.shape, offset)
        offset += -(-values.nbytes // _ALIGN) * _ALIGN
    return layout


def _nbytes(spec: tuple[str, tuple[int, ...], int]) -> int:
    dtype, shape, _ = spec
    return int(np.dtype(dtype).itemsize * np.prod(shape, dtype=np.int64))


def _release(block: SharedMemory | None) -> None:
    if block is not None:
        with contextlib.suppress(OSError):
            block.close()
            block.unlink()


class _Abort(Exception):
    """The caller asked the child to stop (or went away): leave the writers' with-blocks, no file."""


def child_main(fd: int) -> None:
    """The child's body (``python -c``): open the writers, append each scan sent, answer, close."""
    conn = Connection(fd)
    try:
        laz_options, e57_options = conn.recv()
        _serve(conn, laz_options, e57_options)
    except (_Abort, EOFError, ConnectionError):
        pass  # the caller stopped (its own error or Ctrl-C is the one reported) or is gone
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the caller as it is
        with contextlib.suppress(Exception):
            conn.send(("error", _picklable(exc)))
    finally:
        with contextlib.suppress(Exception):
            conn.close()


def _serve(conn: Connection, laz_options: dict | None, e57_options: dict | None) -> None:
    from cpsgraph.mapping.stream import open_scan_writers

    seconds: dict[str, float] = {}
    cpu_seconds: dict[str, float] = {}
    with contextlib.ExitStack() as stack:
        writes = open_scan_writers(stack, laz_options, e57_options)
        attached: dict[int, SharedMemory] = {}  # slot -> the caller's block, attached once
        idle_since = time.perf_counter()
        while (message := conn.recv())[0] == "scan":
            seconds["idle"] = seconds.get("idle", 0.0) + time.perf_counter() - idle_since  # waiting for scans
            _, slot, name, layout, scan_id, station, T_world_scanner = message
            scan = _scan_view(attached, slot, name, layout)
            item = (scan_id, station, scan, _view(attached[slot], layout, "points_world"), T_world_scanner)
            for stage, write in writes:
                start, start_cpu = time.perf_counter(), time.thread_time()
                write(item)
                seconds[stage] = seconds.get(stage, 0.0) + time.perf_counter() - start
                cpu_seconds[stage] = cpu_seconds.get(stage, 0.0) + time.thread_time() - start_cpu
            del item, scan
            conn.send(("done", slot))
            idle_since = time.perf_counter()
        for block in attached.values():
            _detach(block)
        if message[0] != "close":
            raise _Abort
        closing = time.perf_counter()
    seconds["files_close"] = time.perf_counter() - closing  # the files finished and renamed into place
    conn.send(("closed", seconds, cpu_seconds))


def _scan_view(attached: dict[int, SharedMemory], slot: int, name: str, layout: dict) -> Any:
    """The scan as :class:`~cpsgraph.campaign.scans.Scan` over the slot's block (no copy)."""
    from multiprocessing import resource_tracker

    from cpsgraph.campaign.scans import Scan

    if slot not in attached or attached[slot].name != name:  # first use, or the caller grew the block
        if slot in attached:
            _detach(attached.pop(slot))
        attached[slot] = SharedMemory(name=name)
        resource_tracker.unregister(attached[slot]._name, "shared_memory")  # the caller owns and unlinks it
    return Scan(**{key: _view(attached[slot], layout, key) for key in _FIELDS[1:]})


def _detach(block: SharedMemory) -> None:
    with contextlib.suppress(BufferError, OSError):  # a view still alive: the mapping goes with the process
        block.close()


def _view(block: SharedMemory, layout: dict, name: str) -> np.ndarray | None:
    if name not in layout:
        return None
    dtype, shape, offset = layout[name]
    return np.ndarray(shape, dtype, buffer=block.buf, offset=offset)


def _picklable(exc: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        return MappingError(f"writing map.laz / map.e57: {type(exc).__name__}: {exc}")
