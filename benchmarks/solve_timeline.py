"""Where one ``cpsgraph solve LOG --out DIR`` spends its time: a timeline of its stages (issue 23).

Runs the command in this process with its main stages wrapped (the wrappers only read the clocks),
and prints each stage's start and end (seconds since this process started), its wall and its CPU
time, in the command's process (P) and in its figure worker (W).  Under load compare the CPU
columns: the wall clock is the neighbours'.  The worker's stages are written by the child itself
(it is forked, so it inherits the wrappers).  The stages' modules are imported before the command
starts (to wrap them), so the command's own imports are the gap printed before its first stage.

    python benchmarks/solve_timeline.py LOG OUT [solve options...]

The bench's 1000-cycle log (``bench_cli.py``'s campaign), made once beforehand:

    python -c "import sys; sys.path.insert(0, 'benchmarks'); from bench_solve import campaign_for; \
from cpsgraph import write_log; write_log(campaign_for(1000).log, 'log1000')"
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

START = time.perf_counter()

# (module, function or Class.method): the stages, outermost first
STAGES = [
    ("cpsgraph.campaign.log", "read_log"),
    ("cpsgraph.estimation.adjusted", "solve_adjusted"),
    ("cpsgraph.estimation.snooping", "solve_built"),
    ("cpsgraph.estimation.snooping", "adjust"),
    ("cpsgraph.estimation.quality", "design"),
    ("cpsgraph.estimation.quality", "_Normal"),
    ("cpsgraph.estimation.quality", "check_rank"),
    ("cpsgraph.estimation.quality", "_redundancy_blocks"),
    ("cpsgraph.estimation.quality", "_set_redundancies"),
    ("cpsgraph.estimation.quality", "_shot_tests"),
    ("cpsgraph.estimation.quality", "_external_reliability"),
    ("cpsgraph.cli", "_marginals_and_figures"),
    ("cpsgraph.estimation.adjusted", "AdjustedSolution.keep_marginals"),
    ("cpsgraph.io.report", "plan_of"),
    ("cpsgraph.estimation.adjusted", "AdjustedSolution.relative_precision"),
    ("cpsgraph.cli", "_solve_summary"),
    ("cpsgraph.io.estimates", "write_solution"),
    ("cpsgraph.io.estimates", "write_estimates"),
    ("cpsgraph.io.report", "write_observations"),
    ("cpsgraph.io.formats", "write_tum"),
    ("cpsgraph.io.report", "write_report"),
    ("cpsgraph.io.report_worker", "FigureWorker.result"),
    ("cpsgraph.io.report_figures", "warm_up"),
    ("cpsgraph.io.report_figures", "draw"),
]


def _wrapped(function, label: str, marks: list, child_file: str):  # noqa: ANN001, ANN202
    parent = os.getpid()

    def timed(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            return function(*args, **kwargs)
        finally:
            mark = [label, wall - START, time.perf_counter() - START, time.process_time() - cpu]
            if os.getpid() == parent:
                marks.append(["P", *mark])
            else:  # the forked worker: its own file, read back at the end
                with open(child_file, "a", encoding="utf-8") as out:
                    out.write(json.dumps(["W", *mark]) + "\n")

    return timed


def install(marks: list, child_file: str) -> None:
    """Wrap every stage of :data:`STAGES` (a function is looked up where its caller finds it)."""
    for module_name, name in STAGES:
        owner = importlib.import_module(module_name)
        *classes, attribute = name.split(".")
        for cls in classes:
            owner = getattr(owner, cls)
        setattr(owner, attribute, _wrapped(getattr(owner, attribute), name, marks, child_file))


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit("usage: python benchmarks/solve_timeline.py LOG OUT [solve options...]")
    import cpsgraph.cli as cli

    imported = time.perf_counter() - START
    marks: list = []
    with tempfile.TemporaryDirectory() as tmp:
        child_file = str(Path(tmp) / "worker.jsonl")
        install(marks, child_file)
        sys.argv = ["cpsgraph", "solve", sys.argv[1], "--out", sys.argv[2], *sys.argv[3:]]
        begun, code = time.perf_counter() - START, 0
        try:
            cli.main()
        except SystemExit as exit_:
            code = exit_.code
        ended = time.perf_counter() - START
        worker = (
            [json.loads(line) for line in Path(child_file).read_text().splitlines()]
            if os.path.exists(child_file)
            else []
        )
    usage = os.times()
    print(
        f"exit {code}; cpsgraph.cli imported at {imported:.3f} s, stage wrappers' imports until {begun:.3f} s, "
        f"end {ended:.3f} s; process CPU {usage.user + usage.system:.3f} s, its reaped worker "
        f"{usage.children_user + usage.children_system:.3f} s; load {os.getloadavg()[0]:.2f}",
        file=sys.stderr,
    )
    print(f"{'':2} {'stage':36} {'start':>7} {'end':>7} {'wall':>7} {'CPU':>7}", file=sys.stderr)
    for who, label, start, end, cpu in sorted(marks + worker, key=lambda m: m[2]):
        print(f"{who:2} {label:36} {start:7.3f} {end:7.3f} {end - start:7.3f} {cpu:7.3f}", file=sys.stderr)


if __name__ == "__main__":
    main()
