"""``make bench``'s experiment benchmark runs to its report (it once crashed on the nested stage timings).

Smoke test on the embedded demo experiment; the benchmark's own < 60 s goal is not asserted here (timing
belongs to ``make bench``, not to the test suite)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_bench_experiments_reports_every_stage_on_the_demo() -> None:
    config = REPO / "cpsgraph" / "sim" / "scenarios" / "demo_building.yaml"
    run = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "bench_experiments.py"), "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "Traceback" not in run.stderr, run.stderr
    assert run.returncode in (0, 1), run.stderr  # 1 = over the time goal (not judged here)
    out = run.stdout
    for stage in ("simulate_and_scan_s", "solve_s", "scans_to_world_s", "scans_to_world_stages_s", "wall time"):
        assert stage in out, out
    assert "on_scan" in out and "peak RSS" in out
