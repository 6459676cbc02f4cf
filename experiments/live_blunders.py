"""Blunders at the shot: how often the live innovation test flags a gross error before it is absorbed.

`python experiments/live_blunders.py --trials 200`: per trial a seeded `default` campaign (Fig. 1
dance, 31 stops, 120 shots) is replayed shot by shot through :class:`cpsgraph.live.LiveCampaign`
(attitude, odometry, shots in log order, each stop released when the parent moves on); one shot, drawn
uniformly among the *testable* ones (both ends located before it: 60 of the 120), carries a blunder:

* ``range``: +0.5 m on the slope distance;
* ``direction``: +0.01 rad on the azimuth;
* ``swap``: ATR locked onto the other standing prism: the shot holds the other child's measurement.

Each trial is the whole LiveRun with re-shooting on (an instrument that re-measures with fresh
noise).  *Flagged at the shot*: a re-shoot answered at the blundered shot's own measurement (its
innovation test fails at α, or, at a new stop's first shot, the check measurement disagrees);
*before the robots move*: any re-shoot of it (also implicated by a later shot of the stop); *kept
out*: the log holds another measurement.  Shots to a point never located before (the other 60) have
no redundancy at the shot and are not testable; the per-stop global test sees them later.  The false
re-shoot rate: re-shoot answers of clean runs per clean testable shot (and the share of them re-shot
at least once), with exact binomial 95 % intervals.  *As clean as --snoop would leave it*: `cpsgraph
solve --snoop`'s DIA (its library call, ``solve_adjusted(..., snoop=True)``) adapts in the live run's
final log exactly what it adapts in the clean simulated log, never the blundered shot (and, the
baseline, finds the blunder when the log holds it).  Results split by
the shot's place at its stop: the *first* shot from a new stop is tested against the odometry
prediction only, the *second* against odometry + the first shot.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

from cpsgraph.campaign.log import read_log
from cpsgraph.config import load_config
from cpsgraph.estimation.adjusted import solve_adjusted
from cpsgraph.estimation.solve import NotConvergedError
from cpsgraph.geometry import predict_shot, wrap_angle
from cpsgraph.live import LiveConfig
from cpsgraph.live.instrument import Measurement
from cpsgraph.live.replay import replay_log
from cpsgraph.live.run import LiveRun, RunConfig
from cpsgraph.sim.instrument_server import build_phases, write_control
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.scenarios import builtin_scenario_path
from cpsgraph.sim.simulate import simulate

KINDS = ("range", "direction", "swap")


def replay(log, alpha: float) -> list[tuple[int, bool, bool, int]]:
    """(shot index, testable, passed, place at its stop) of every clean shot (cpsgraph.live.replay)."""
    return [(r.index, r.test.testable, r.test.passed, r.place) for r in replay_log(log, LiveConfig(alpha=alpha))]


def blundered(log, i: int, kind: str) -> np.ndarray | None:
    z = log.shots_rae[i].copy()
    if kind == "range":
        z[0] += 0.5
    elif kind == "direction":
        z[1] += 0.01
    else:
        others = [j for j in range(log.n_shots) if log.shot_station[j] == log.shot_station[i] and j != i]
        if not others:
            return None
        z = log.shots_rae[min(others, key=lambda j: abs(j - i))].copy()
    return z


class _Instrument:
    """Answers what the simulated world measures: the logged shot the first time (the blunder instead
    on the chosen shot), a fresh white-noise draw around the truth on a re-measurement."""

    def __init__(self, campaign, blunder: tuple[str, str, np.ndarray] | None, seed: int) -> None:
        self.campaign, self.blunder = campaign, blunder
        self.rng = np.random.default_rng(seed)
        log = campaign.log
        self.logged = {
            (s, t): (z, sig)
            for s, t, z, sig in zip(log.shot_station, log.shot_target, log.shots_rae, log.shot_sigmas_rae, strict=True)
        }
        self.count: dict[tuple[str, str], int] = {}
        self.run = None

    def _target(self, station: str, hz: float) -> str:
        T = self.campaign.T_world_station[station]
        options = [t for (s, t) in self.logged if s == station]
        return min(
            options,
            key=lambda t: abs(
                wrap_angle(-hz - predict_shot(T.translation(), T.rotation().yaw(), self.campaign.p_world_point[t])[1])
            ),
        )

    def measure(self, hz: float, v: float, window: float) -> Measurement:
        station = self.run.parent_stop
        target = self._target(station, hz)
        key = (station, target)
        n = self.count.get(key, 0)
        self.count[key] = n + 1
        z, sig = self.logged[key]
        if n == 0 and self.blunder is not None and self.blunder[:2] == key:
            z = self.blunder[2]
        elif n > 0:
            T = self.campaign.T_world_station[station]
            z = (
                predict_shot(T.translation(), T.rotation().yaw(), self.campaign.p_world_point[target])
                + self.rng.normal(0, 1, 3) * sig
            )
        return Measurement(float((-z[1]) % (2 * np.pi)), float(np.pi / 2 - z[2]), float(z[0]))

    def inclination(self) -> tuple[float, float]:
        return (0.0, 0.0)

    def close(self) -> None:
        pass


def live_run(campaign, alpha: float, blunder, seed: int) -> tuple[list[dict], str]:
    """The whole live run (events of the simulated robots, re-shooting on) in a scratch folder."""
    events = [e for phase in build_phases(campaign, np.random.default_rng(seed)) for e in phase.events]
    for e in events:  # the attitude as logged (the instrument's inclination is not simulated here)
        if e["event"] == "stop" and e["robot"] == "parent":
            e["roll_rad"], e["pitch_rad"] = campaign.log.station_tilt[e["stop"]]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "camp"
        write_control(campaign, folder)
        answers: list[dict] = []
        instrument = _Instrument(campaign, blunder, seed)
        run = LiveRun(folder, instrument, answers.append, RunConfig(live=LiveConfig(alpha=alpha), fsync=False))
        instrument.run = run
        run.run([json.dumps(e) for e in events] + ['{"event": "end"}'])
        run.close()
        shots = (folder / "log" / "shots.csv").read_text()
        final = read_log(folder / "log")
    return answers, shots, final


def snooped(log, alpha: float) -> list[tuple[str, tuple[str, ...]]] | None:
    """What `cpsgraph solve --snoop` adapts in ``log`` (its library call: the DIA of solve_adjusted):
    (station, targets) of each hypothesis; [] when the global test passes as it stands; None when no
    adapted network converges (the CLI: exit 2, nothing written; met on a blundered log, no live run)."""
    try:
        hypotheses = solve_adjusted(log, "batch", "fast", alpha=alpha, snoop=True).adjustment.hypotheses
    except NotConvergedError:
        return None
    return [(h["station"], tuple(h["targets"])) for h in hypotheses]


def with_shot(log, i: int, z: np.ndarray):
    """``log`` with shot i measured as ``z`` (the blunder, no live run: what --snoop alone meets)."""
    rae = log.shots_rae.copy()
    rae[i] = z
    return dataclasses.replace(log, shots_rae=rae)


def exact_ci(k: int, n: int) -> list[float]:
    """Clopper-Pearson (exact binomial) 95 % interval of k / n."""
    ci = binomtest(k, n).proportion_ci(0.95, method="exact")
    return [float(ci.low), float(ci.high)]


def reshoot_paths(log, clean, answers: list[dict]) -> collections.Counter:
    """Re-shoot answers of a clean run by what raised them and the shot's place among its stop's testable
    shots (first: the odometry predicts it; second: odometry + the first; later): ``check`` (the new
    stop's check measurement disagrees), ``implicated`` (a later failing shot implicated it),
    ``innovation`` (its innovation test failed: ``innovation_again`` on a re-measurement)."""
    places, seen, out = {}, collections.Counter(), collections.Counter()
    for i, testable, _, _ in clean:
        if testable:
            station = log.shot_station[i]
            n = sum(1 for (s, _t) in places if s == station)
            places[(station, log.shot_target[i])] = ("first", "second")[n] if n < 2 else "later"
    for a in answers:
        if a["answer"] != "reshoot":
            continue
        key = (a["station"], a["target"])
        seen[key] += 1
        reason = a.get("reason", "")
        path = "check" if "check" in reason else "implicated" if "implicated" in reason else "innovation"
        if path == "innovation" and seen[key] > 1:
            path = "innovation_again"
        out[f"{path}/{places.get(key, 'untestable')}"] += 1
    return out


def study(trials: int, alpha: float, clean_only: bool = False) -> dict:
    config = load_config(builtin_scenario_path("default"), ScenarioConfig)
    rng = np.random.default_rng(2026)
    result: dict = {"alpha": alpha, "trials": trials}
    clean_reshoots = clean_reshot = clean_testable = 0
    clean_snooped: dict[int, list] = {}  # trial -> what --snoop adapts in the clean simulated log
    clean_paths: collections.Counter = collections.Counter()
    for kind in KINDS:
        counts = {"first": [0, 0, 0, 0], "later": [0, 0, 0, 0]}  # [at the shot, kept out, n, before the move]
        snoop = dict.fromkeys(
            (
                "as_clean_as_snoop",
                "snoop_finds_blunder_in_live_log",
                "snoop_finds_blunder_without_live",
                "snoop_no_answer_without_live",
            ),
            0,
        )
        for trial in range(trials):
            campaign = simulate(config, seed=1000 + trial)
            log = campaign.log
            clean = replay(log, alpha)
            if kind == KINDS[0]:
                answers, _, _ = live_run(campaign, alpha, None, trial)
                clean_testable += sum(r[1] for r in clean)
                clean_reshoots += sum(a["answer"] == "reshoot" for a in answers)
                clean_reshot += len({(a["station"], a["target"]) for a in answers if a["answer"] == "reshoot"})
                clean_paths.update(reshoot_paths(log, clean, answers))
                clean_snooped[trial] = snooped(log, alpha)
            if clean_only:
                continue
            testable = [r for r in clean if r[1]]
            i, _, _, place = testable[int(rng.integers(len(testable)))]
            z = blundered(log, i, kind)
            station, target = log.shot_station[i], log.shot_target[i]
            answers, shots, final = live_run(campaign, alpha, (station, target, z), trial)
            row = next(line for line in shots.splitlines() if line.startswith(f"{station},{target},"))
            kept_out = abs(float(row.split(",")[2]) - z[0]) > 1e-9 or abs(float(row.split(",")[3]) - z[1]) > 1e-12
            at_shot = any(
                a["answer"] == "reshoot" and a["station"] == station and a["target"] == target and "statistic" in a
                for a in answers
            )
            # a re-shoot of it (at its test, or implicated by a later shot of the stop): the robots stand
            before_move = any(
                a["answer"] == "reshoot" and a["station"] == station and a["target"] == target for a in answers
            )
            key = "first" if place == 0 else "later"
            counts[key][0] += int(at_shot)
            counts[key][1] += int(kept_out)
            counts[key][2] += 1
            counts[key][3] += int(before_move)
            # "as clean as --snoop would leave it": snooping the live run's final log adapts exactly what it
            # adapts in the clean simulated log (nothing, unless the global test fails there at α), and
            # never the blundered shot; the baseline: --snoop alone on the log with the blunder finds it
            live_snoop = snooped(final, alpha)
            blamed = [h for h in live_snoop or [] if h[0] == station and target in h[1]]
            same = live_snoop is not None and live_snoop == clean_snooped[trial]
            snoop["as_clean_as_snoop"] += int(same and not blamed)
            snoop["snoop_finds_blunder_in_live_log"] += int(bool(blamed))
            without = snooped(with_shot(log, i, z), alpha)
            found = without is not None and any(h[0] == station and target in h[1] for h in without)
            snoop["snoop_finds_blunder_without_live"] += int(found)
            snoop["snoop_no_answer_without_live"] += int(without is None)
        if clean_only:
            break
        n = sum(c[2] for c in counts.values())
        flagged = sum(c[0] for c in counts.values())
        result[kind] = {
            "flagged_at_the_shot": flagged / n,
            "flagged_at_the_shot_ci95": exact_ci(flagged, n),
            "flagged_before_the_robots_move": sum(c[3] for c in counts.values()) / n,
            "kept_out_of_the_log": sum(c[1] for c in counts.values()) / n,
            **{k: v / trials for k, v in snoop.items()},
            **{
                f"{k}_shot_of_stop": {
                    "n": c[2],
                    "at_the_shot": c[0] / max(c[2], 1),
                    "before_the_move": c[3] / max(c[2], 1),
                    "kept_out": c[1] / max(c[2], 1),
                }
                for k, c in counts.items()
            },
        }
    result["false_reshoot_rate"] = clean_reshoots / clean_testable  # re-shoot answers (a shot re-shot twice: 2)
    result["false_reshoot_rate_ci95"] = exact_ci(clean_reshoots, clean_testable)
    result["clean_reshoot_answers"] = clean_reshoots
    result["clean_shots_reshot"] = clean_reshot / clean_testable  # shots re-shot at least once
    result["clean_shots_reshot_ci95"] = exact_ci(clean_reshot, clean_testable)
    result["clean_testable_shots"] = clean_testable
    result["clean_reshoots_by_path"] = dict(sorted(clean_paths.items()))
    result["clean_logs_snoop_adapts_nothing"] = sum(not h for h in clean_snooped.values()) / trials
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--alpha", type=float, default=0.01)
    parser.add_argument("--clean-only", action="store_true", help="only the clean runs: the false re-shoot rate")
    args = parser.parse_args()
    print(json.dumps(study(args.trials, args.alpha, args.clean_only), indent=2))


if __name__ == "__main__":
    main()
