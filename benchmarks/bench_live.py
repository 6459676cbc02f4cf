"""Live run latency per shot: from a measurement's arrival to its estimate and verdict published.

`python benchmarks/bench_live.py --stops 100 1000 5000`: a simulated Fig. 1 campaign of N parent
stops driven through :class:`cpsgraph.live.run.LiveRun` in-process (the robots' events of
``cpsgraph sim-instrument``, an instrument that answers at once with the shot ``simulate`` logged),
so the instrument's measuring time is excluded by construction.  Each shot's latency covers the
innovation test (iSAM2 joint marginal), the journal rows (written and fsynced), the iSAM2 update and
the published answer (estimate and covariance of the stop and the target).  Prints p50, p99 and max
per size, and the ratio of the live estimate to the batch solve of the journal (must be < 0.1 mm).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from cpsgraph.campaign.log import read_log
from cpsgraph.estimation.solve import solve
from cpsgraph.live.campaign import LiveConfig
from cpsgraph.live.instrument import Measurement
from cpsgraph.live.run import LiveRun, RunConfig
from cpsgraph.sim.instrument_server import build_phases, write_control
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import simulate


def campaign_for(stops: int):
    config = ScenarioConfig.model_validate(
        {
            "name": f"live{stops}",
            "seed": 7,
            "terrain": {"slope_x": 0.04, "slope_y": 0.01},
            "route": {"waypoints_xy_m": [[0, 0], [10.0 * stops, 0]], "step_m": 10.0, "n_stops": stops},
            "formation": {
                "children": [
                    {"name": "child1", "forward_m": 5.0, "left_m": 12.0},
                    {"name": "child2", "forward_m": 5.0, "left_m": -12.0},
                ]
            },
        }
    )
    return simulate(config)


class LoggedShots:
    """An instrument that answers, at once, the next shot of the simulated log."""

    def __init__(self, log) -> None:
        self.log, self.i, self.station = log, 0, None

    def measure(self, hz_rad: float, v_rad: float, window_rad: float) -> Measurement:
        r, az, el = self.log.shots_rae[self.i]
        self.station = self.log.shot_station[self.i]
        self.i += 1
        return Measurement((-az) % (2 * math.pi), math.pi / 2 - el, float(r))

    def inclination(self) -> tuple[float, float]:
        return self.log.station_tilt[self.log.shot_station[self.i]]

    def close(self) -> None:
        pass


def run(stops: int, fsync: bool) -> dict:
    campaign = campaign_for(stops)
    events = [e for phase in build_phases(campaign, np.random.default_rng(0)) for e in phase.events]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "camp"
        write_control(campaign, folder)
        answers: list[str] = []
        config = RunConfig(live=LiveConfig(reshoot=False), fsync=fsync)
        # published as the CLI publishes it: one JSON line (inside the measured span)
        live = LiveRun(folder, LoggedShots(campaign.log), lambda m: answers.append(json.dumps(m)), config)
        start = time.perf_counter()
        live.run([json.dumps(e) for e in events] + ['{"event": "end"}'])
        wall = time.perf_counter() - start
        live.close()
        log = read_log(folder / "log")
        assert log.n_shots == campaign.log.n_shots
        batch = solve(log, method="batch")
        snapshot = json.loads((folder / "live.json").read_text())
        worst = max(np.linalg.norm(batch.position(n) - snapshot["stops"][n]["xyz_m"]) for n in log.stations)
    lat = np.array(live.latencies_s) * 1e3
    shots = [json.loads(a) for a in answers if a.startswith('{"answer": "shot"')]
    # a stop's first shot also journals the stop's stations.csv and odometry.csv rows (two more fsyncs)
    first = np.array([i == 0 or s["station"] != shots[i - 1]["station"] for i, s in enumerate(shots)])
    return {
        "stops": stops,
        "shots": len(lat),
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()),
        "later_p50_ms": float(np.percentile(lat[~first], 50)),
        "later_p99_ms": float(np.percentile(lat[~first], 99)),
        "first_p50_ms": float(np.percentile(lat[first], 50)),
        "first_p99_ms": float(np.percentile(lat[first], 99)),
        "wall_s": wall,
        "live_vs_batch_m": float(worst),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stops", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--no-fsync", action="store_true", help="leave out the journal's fsync (its share)")
    args = parser.parse_args()
    for stops in args.stops:
        r = run(stops, fsync=not args.no_fsync)
        print(
            f"{r['stops']:5d} stops {r['shots']:6d} shots: p50 {r['p50_ms']:.2f} ms  p99 {r['p99_ms']:.2f} ms  "
            f"max {r['max_ms']:.1f} ms  (run {r['wall_s']:.1f} s; live vs batch {r['live_vs_batch_m'] * 1e3:.4f} mm)\n"
            f"      a stop's first shot: p50 {r['first_p50_ms']:.2f} ms p99 {r['first_p99_ms']:.2f} ms; "
            f"later shots: p50 {r['later_p50_ms']:.2f} ms p99 {r['later_p99_ms']:.2f} ms",
            flush=True,
        )


if __name__ == "__main__":
    main()
