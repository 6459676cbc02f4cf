"""kill -9 of `cpsgraph live` at random moments, each followed by `--resume`.

`python experiments/live_kills.py --kills 20`: the `default` scenario lengthened to 76 parent stops
(300 shots), driven over loopback GeoCOM by `cpsgraph sim-instrument`; `cpsgraph live` is killed
(SIGKILL) 20 times at moments drawn uniformly over the whole run (its answers counted over all
sessions, then 0-10 ms more), and resumed each time.  Checks: the final log
equals an uninterrupted run's (same shots, same order, same numbers), and every shot acknowledged
(answered ``shot``) before a kill is in it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from cpsgraph.campaign.log import read_log
from cpsgraph.sim.scenarios import builtin_scenario_path

CLI = [sys.executable, "-m", "cpsgraph.cli"]


def scenario_file(folder: Path, stops: int) -> Path:
    data = yaml.safe_load(Path(builtin_scenario_path("default")).read_text())
    data["route"]["n_stops"] = stops
    path = folder / "scenario.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def start_sim(scenario: Path, campaign: Path) -> tuple[subprocess.Popen, str, str]:
    args = [*CLI, "sim-instrument", str(scenario), "--listen", "127.0.0.1:0", "--robots", "127.0.0.1:0"]
    proc = subprocess.Popen(
        [*args, "--campaign", str(campaign), "--speed", "1000"], stdout=subprocess.PIPE, text=True, env=os.environ
    )
    geocom, robots = (proc.stdout.readline().split()[1] for _ in range(2))
    return proc, geocom, robots


def live(geocom: str, robots: str, campaign: Path, resume: bool) -> subprocess.Popen:
    args = [*CLI, "live", str(campaign), "--instrument", f"geocom+tcp://{geocom}", "--events", f"tcp://{robots}"]
    args += ["--no-reshoot", "--timeout", "2"] + (["--resume"] if resume else [])
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=os.environ)


def run(folder: Path, scenario: Path, moments: list[int], rng: np.random.Generator) -> tuple[Path, list, list]:
    """The campaign live; killed when its answers, counted over all sessions, reach each of ``moments``
    (then 0-10 ms later: a kill may land within the next shot), resumed each time.  Returns the
    campaign, the acknowledged shots and, per kill, (answers so far, acknowledged shots so far)."""
    campaign = folder / "camp"
    sim, geocom, robots = start_sim(scenario, campaign)
    acknowledged: list[tuple[str, str]] = []
    where: list[tuple[int, int]] = []
    answers = 0
    for n, moment in enumerate(moments):
        proc = live(geocom, robots, campaign, resume=n > 0)
        while answers < moment:
            line = proc.stdout.readline()
            if not line:
                break
            answers += 1
            message = json.loads(line)
            if message["answer"] == "shot":
                acknowledged.append((message["station"], message["target"]))
        time.sleep(float(rng.uniform(0.0, 0.01)))
        proc.kill()
        proc.communicate()
        where.append((answers, len(acknowledged)))
    proc = live(geocom, robots, campaign, resume=bool(moments))
    out, _ = proc.communicate()
    sim.wait(timeout=60)
    where.append((answers + len(out.splitlines()), len(acknowledged)))  # the last: the whole run's answers
    return campaign, acknowledged, where


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--stops", type=int, default=76)
    parser.add_argument("--seed", type=int, default=11)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        scenario = scenario_file(folder, args.stops)
        (folder / "a").mkdir()
        (folder / "b").mkdir()
        reference, _, ends = run(folder / "a", scenario, [], rng)
        total = ends[-1][0]  # answers of the uninterrupted run
        # the kill moments uniform over the whole run (before: 3-23 answers into each session, so the
        # 20 kills fell within the first 174 of the 300 shots)
        moments = sorted(int(x) for x in rng.choice(np.arange(1, total), size=args.kills, replace=False))
        killed, acknowledged, where = run(folder / "b", scenario, moments, rng)
        a, b = read_log(reference / "log"), read_log(killed / "log")
        same = a.shot_station == b.shot_station and a.shot_target == b.shot_target
        same = same and np.array_equal(a.shots_rae, b.shots_rae) and a.station_tilt == b.station_tilt
        logged = set(zip(b.shot_station, b.shot_target, strict=True))
        lost = [x for x in acknowledged if x not in logged]
        print(
            f"{args.kills} kills of a run of {total} answers, {b.n_shots} shots, at answers "
            f"{[w[0] for w in where[:-1]]} (acknowledged shots then: {[w[1] for w in where[:-1]]}); "
            f"identical to the uninterrupted run: {same}; acknowledged {len(acknowledged)}, lost {len(lost)}"
        )
        sys.exit(0 if same and not lost else 1)


if __name__ == "__main__":
    main()
