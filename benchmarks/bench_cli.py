"""The whole ``cpsgraph solve LOG --out DIR`` at any size, beside the core solve, in one run.

Whole command: the installed ``cpsgraph`` in a fresh process (imports, reading, quality control,
estimates.csv, observations.csv, report.html), wall clock from start to exit.  Core: ``read_log`` +
``solve`` + the last stop's covariance in a fresh process, as ``bench_solve.py`` times it (imports not
timed): what issue 23 calls the solver core (its "0.81x an all-C++ graph" is bench_solve's ratio;
benchmarks/README.md, "Issue 23's core").  Printed beside it: the whole command over the core's own
process (python, imports, read, solve, covariance).  Floor: the interpreter alone, and with the
imports the core needs, each in a fresh process:
what no whole command can go below (printed beside "5 x core").  ``--repeats N``: each timed N times,
the fastest kept (the machine is shared; the spread is the neighbours').  Each run's peak RSS comes
from ``wait4``; each runs under an address-space limit so that a size the quality control cannot hold
fails with MemoryError (reported, and the next size runs) instead of the kernel's OOM killer taking a
neighbour's process.  Campaigns: ``bench_solve.campaign_for``.

    python benchmarks/bench_cli.py [--sizes 250 1000 5000 20000] [--quick] [--memory-gb 8] [--timeout 1800]
                                   [--repeats 1] [--no-browser] [--json out.json]

With Chromium on the PATH the report is also opened headless and timed (less a blank page's time:
the browser's own start-up, 1-2 s on this machine).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_solve import campaign_for

DEFAULT_SIZES = [250, 1000, 5000, 20000]
QUICK_SIZES = [50, 200]
LOAD_BEFORE = "?"
CORE_IMPORTS = "from cpsgraph import read_log, solve; read_log, solve"  # what core() imports (cpsgraph loads lazily)


def _limited(memory_gb: float):
    """preexec_fn: the child's address space capped at ``memory_gb``."""

    def limit() -> None:
        cap = int(memory_gb * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    return limit


def timed_run(command: list[str], memory_gb: float, timeout_s: float) -> dict:
    """Wall time, exit code, peak RSS (MB) and the last stderr line of one child process."""
    with tempfile.TemporaryFile() as stdout, tempfile.TemporaryFile() as stderr:
        start = time.perf_counter()
        child = subprocess.Popen(command, stdout=stdout, stderr=stderr, preexec_fn=_limited(memory_gb))
        deadline = start + timeout_s
        while True:
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                child.kill()
                pid, status, usage = os.wait4(child.pid, 0)
                break
            time.sleep(0.05)
        wall_s = time.perf_counter() - start
        child.returncode = os.waitstatus_to_exitcode(status)
        stdout.seek(0)
        stderr.seek(0)
        out, err = stdout.read().decode(errors="replace"), stderr.read().decode(errors="replace")
    timed_out = wall_s > timeout_s
    lines = [line.strip() for line in err.splitlines() if line.strip()]
    return {
        "wall_s": wall_s,
        "code": child.returncode,
        "peak_rss_mb": usage.ru_maxrss / 1024.0,
        "cpu_s": usage.ru_utime + usage.ru_stime,  # the child's own CPU: what a loaded machine cannot inflate much
        "stdout": out,
        "error": f"timed out after {timeout_s:g} s" if timed_out else (lines[-1] if lines else ""),
    }


def core(log_dir: Path, last: str) -> None:
    """(child) read_log + solve + covariance(last), as bench_solve.py times it; prints the seconds."""
    from cpsgraph import read_log, solve

    start = time.perf_counter()
    solve(read_log(log_dir), "batch").covariance(last)
    print(json.dumps({"core_s": time.perf_counter() - start}))


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def browser_s(page: Path, scratch: Path) -> float:
    """Seconds headless Chromium takes to load and screenshot ``page``."""
    command = [
        _chromium(),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--no-first-run",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={scratch / 'profile'}",
        "--window-size=1200,1600",
        f"--screenshot={scratch / 'shot.png'}",
        page.resolve().as_uri(),
    ]
    start = time.perf_counter()
    subprocess.run(command, capture_output=True, timeout=600, check=False)
    return time.perf_counter() - start


def cli_command() -> list[str]:
    entry = Path(sys.executable).parent / "cpsgraph"
    return [str(entry)] if entry.is_file() else [sys.executable, "-m", "cpsgraph.cli"]


def bench(cycles: int, args: argparse.Namespace, scratch: Path) -> dict:
    """One size: the core and the whole command, each in a fresh process; the report's size and load time."""
    from cpsgraph import write_log

    campaign = campaign_for(cycles)
    log_dir = write_log(campaign.log, scratch / f"log{cycles}")
    last = campaign.parent_stops[-1]
    row: dict = {"cycles": cycles, "shots": campaign.log.n_shots}
    core_runs = [
        timed_run([sys.executable, __file__, "--core", str(log_dir), last], args.memory_gb, args.timeout)
        for _ in range(args.repeats)
    ]
    core_run = min(core_runs, key=lambda run: (run["code"] != 0, _core_s(run)))
    row["core"] = _outcome(core_run, ok_codes=(0,))
    if row["core"]["ok"]:
        row["core"]["solve_s"] = _core_s(core_run)
    # The floor under any whole command: the interpreter and the imports the core itself needs (the
    # core's figure excludes them), each in a fresh process.
    row["floor"] = {
        "python_s": _fastest([sys.executable, "-c", "pass"], args),
        "core_imports_s": _fastest([sys.executable, "-c", CORE_IMPORTS], args),
    }
    out = scratch / f"out{cycles}"
    cli_runs = []
    for _ in range(args.repeats):
        shutil.rmtree(out, ignore_errors=True)
        cli_runs.append(
            timed_run([*cli_command(), "solve", str(log_dir), "--out", str(out)], args.memory_gb, args.timeout)
        )
    cli_run = min(cli_runs, key=lambda run: (run["code"] not in (0, 3), run["wall_s"]))
    row["cli"] = _outcome(cli_run, ok_codes=(0, 3))  # 3: the global test failed, everything written
    report = out / "report.html"
    if row["cli"]["ok"] and report.is_file():
        row["report_mb"] = report.stat().st_size / 2**20
        if args.browser and _chromium():
            blank = scratch / "blank.html"
            blank.write_text("<!DOCTYPE html><html><body><p>blank</p></body></html>")
            # best of 2 each: one start-up of the browser swung 0.9-2.1 s for the blank page (load 4-5)
            row["browser_s"] = min(browser_s(report, scratch) for _ in range(2)) - min(
                browser_s(blank, scratch) for _ in range(2)
            )
    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(log_dir, ignore_errors=True)
    return row


def _core_s(run: dict) -> float:
    """The core's own seconds, as its child printed them (infinite if it failed)."""
    try:
        return float(json.loads(run["stdout"].strip().splitlines()[-1])["core_s"])
    except (IndexError, KeyError, ValueError):
        return math.inf


def _fastest(command: list[str], args: argparse.Namespace) -> float:
    return min(timed_run(command, args.memory_gb, args.timeout)["wall_s"] for _ in range(args.repeats))


def _outcome(run: dict, ok_codes: tuple[int, ...]) -> dict:
    ok = run["code"] in ok_codes and not run["error"].startswith("timed out")
    outcome = {
        "ok": ok,
        "wall_s": run["wall_s"],
        "cpu_s": run["cpu_s"],
        "peak_rss_mb": run["peak_rss_mb"],
        "code": run["code"],
    }
    if not ok:
        outcome["error"] = run["error"] or f"exit {run['code']}"
    return outcome


def slopes(rows: list[dict], part: str, key: str) -> list[str]:
    """Time (or memory) per cycle at each size and the log-log slope between successive sizes that
    ran (1 = linear)."""
    done = [(r["cycles"], r[part][key]) for r in rows if r[part]["ok"]]
    what, per = ("", "ms/cycle") if key.endswith("_s") else (" peak RSS", "kB/cycle")
    lines = [f"{part}{what}: {c} cycles {t / c * 1000:.2f} {per}" for c, t in done]
    for (c0, t0), (c1, t1) in zip(done, done[1:], strict=False):
        lines.append(f"{part}{what}: log-log slope {c0}->{c1} cycles {math.log(t1 / t0) / math.log(c1 / c0):.2f}")
    return lines


def _cell(outcome: dict, key: str) -> str:
    if not outcome["ok"]:
        return f"FAILED ({outcome['error'][:60]})"
    return f"{outcome[key]:8.2f} s {outcome['peak_rss_mb'] / 1024:6.2f} GB"


def print_table(rows: list[dict]) -> None:
    print(f"{'cycles':>7} {'shots':>6} | {'core: read+solve+cov':>26} | {'cpsgraph solve (whole)':>26} | report")
    for r in rows:
        report = f"{r['report_mb']:.2f} MB" if "report_mb" in r else "-"
        if "browser_s" in r:
            report += f", opens in {r['browser_s']:.2f} s"
        core_cell, cli_cell = _cell(r["core"], "solve_s"), _cell(r["cli"], "wall_s")
        print(f"{r['cycles']:7d} {r['shots']:6d} | {core_cell:>26} | {cli_cell:>26} | {report}")
        if r["core"]["ok"] and r["cli"]["ok"]:
            print(
                f"{'':15}whole / core = {r['cli']['wall_s'] / r['core']['solve_s']:.1f}x (issue 23's definition); "
                f"whole / core process = {r['cli']['wall_s'] / r['core']['wall_s']:.1f}x (its fresh process, "
                f"{r['core']['wall_s']:.2f} s: python, imports, read, solve, covariance)"
            )
            print(
                f"{'':15}"
                f"CPU: whole {r['cli']['cpu_s']:.2f} s (its figure worker included), "
                f"core process {r['core']['cpu_s']:.2f} s (imports included)"
            )
        if "floor" in r and r["core"]["ok"]:
            floor = r["floor"]
            print(
                f"{'':15}floor: python {floor['python_s']:.2f} s, python + the core's imports "
                f"{floor['core_imports_s']:.2f} s; 5 x core = {5 * r['core']['solve_s']:.2f} s"
            )
    lines = slopes(rows, "core", "solve_s") + slopes(rows, "cli", "wall_s") + slopes(rows, "cli", "peak_rss_mb")
    lines += [line.replace("cli:", "cli CPU:") for line in slopes(rows, "cli", "cpu_s")]
    for line in lines:
        print(line)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help=f"cycles (default {DEFAULT_SIZES})")
    parser.add_argument("--quick", action="store_true", help=f"sizes {QUICK_SIZES}")
    parser.add_argument("--memory-gb", type=float, default=8.0, help="address-space limit of each run")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds allowed to each run")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each, the fastest kept")
    parser.add_argument("--no-browser", dest="browser", action="store_false", help="do not time the report")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--core", nargs=2, metavar=("LOG", "LAST"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.core:
        core(Path(args.core[0]), args.core[1])
        return
    sizes = args.sizes or (QUICK_SIZES if args.quick else DEFAULT_SIZES)
    global LOAD_BEFORE
    LOAD_BEFORE = f"{os.getloadavg()[0]:.2f}"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for cycles in sizes:
            rows.append(bench(cycles, args, Path(tmp)))
            print(json.dumps(rows[-1]), flush=True)
    print(f"load average before the runs: {LOAD_BEFORE}, after: {os.getloadavg()[0]:.2f} (1 min)")
    print_table(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
