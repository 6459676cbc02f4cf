"""Live CPS (issue 20): `cpsgraph live` against `cpsgraph sim-instrument` over loopback GeoCOM.

Independent references: `cpsgraph simulate`'s log for the same seed (the shots the world measured),
the batch solve of the journal (Levenberg-Marquardt on the whole log), simulation ground truth.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpsgraph.campaign.log import read_log
from cpsgraph.config import load_config
from cpsgraph.estimation.solve import solve
from cpsgraph.geometry import predict_shot, wrap_angle, yaw_of
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.scenarios import builtin_scenario_path
from cpsgraph.sim.simulate import simulate

CLI = [sys.executable, "-m", "cpsgraph.cli"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    return env


@pytest.fixture(scope="module")
def reference():
    """`cpsgraph simulate default`'s campaign (the world the simulated instrument measures)."""
    return simulate(load_config(builtin_scenario_path("default"), ScenarioConfig))


class Sim:
    """A `cpsgraph sim-instrument` process (GeoCOM + robots on free loopback ports)."""

    def __init__(self, campaign: Path, *extra: str, scenario: str = "default") -> None:
        args = [*CLI, "sim-instrument", scenario, "--listen", "127.0.0.1:0", "--robots", "127.0.0.1:0"]
        args += ["--campaign", str(campaign), "--speed", "1000", *extra]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
        lines = [self.proc.stdout.readline().split() for _ in range(2)]
        self.geocom, self.robots = lines[0][1], lines[1][1]

    def live(self, campaign: Path, *extra: str, wait: bool = True):
        args = [*CLI, "live", str(campaign), "--instrument", f"geocom+tcp://{self.geocom}"]
        args += ["--events", f"tcp://{self.robots}", "--timeout", "1", *extra]
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
        if not wait:
            return proc
        out, err = proc.communicate(timeout=120)
        return proc.returncode, [json.loads(line) for line in out.splitlines() if line.strip()], err

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.proc.communicate(timeout=30)


def _same_shots(log, ref, tol: float = 1e-12) -> None:
    assert log.shot_station == ref.shot_station and log.shot_target == ref.shot_target
    np.testing.assert_allclose(log.shots_rae, ref.shots_rae, rtol=0, atol=tol)
    # sigmas to 1 ulp: numpy's vectorised cos/tan over simulate's whole array and over one shot differ there
    np.testing.assert_allclose(log.shot_sigmas_rae, ref.shot_sigmas_rae, rtol=1e-15, atol=0)
    assert log.station_tilt == ref.station_tilt


def _live_equals_reference_and_batch(camp: Path, ref, **sim_options):  # noqa: ANN001, ANN003
    """Run the campaign live (re-shooting off), check its log holds ``ref``'s shots and its batch solve
    equals the live estimate to 0.1 mm; returns the log, the answers, the snapshot and the batch solve."""
    sim = Sim(camp, **sim_options)
    try:
        code, answers, err = sim.live(camp, "--no-reshoot")
    finally:
        sim.close()
    assert code == 0, err
    log = read_log(camp / "log")
    _same_shots(log, ref)
    snapshot = json.loads((camp / "live.json").read_text())
    batch = solve(log, method="batch")
    worst = max(np.linalg.norm(batch.position(n) - snapshot["stops"][n]["xyz_m"]) for n in log.stations)
    assert worst < 1e-4
    return log, answers, snapshot, batch


def test_live_default_equals_simulate_and_batch(tmp_path, reference):
    """Driven live end to end: the journal holds simulate's shots in simulate's order (re-shooting off),
    its batch solve equals the live estimate to 0.1 mm, and the answers carry every shot."""
    log, answers, snapshot, batch = _live_equals_reference_and_batch(tmp_path / "camp", reference.log)
    assert [a["answer"] for a in answers].count("shot") == reference.log.n_shots
    assert answers[-1]["answer"] == "end"
    assert snapshot["final"]
    last = log.stations[-1]
    truth = reference.T_world_station[last].translation()
    sigma = np.sqrt(np.diag(batch.covariance(last))[:3])
    assert np.all(np.abs(batch.position(last) - truth) < 5 * sigma)  # and both near the truth
    shot = next(a for a in answers if a["answer"] == "shot" and a["innovation"]["testable"])
    cov = np.array(shot["estimate"][shot["station"]]["covariance"])
    assert cov.shape == (4, 4) and np.all(np.linalg.eigvalsh(cov) > 0)
    _check_recording(tmp_path / "camp" / "live" / "recording.rrd", batch, log, answers)


def _check_recording(path: Path, batch, log, answers) -> None:
    """The streamed recording is readable and holds every stop (origin-shifted: stored + origin is the
    world position; the stop as released, within 5 mm of the final batch solve), its 3-sigma ellipsoid
    and one flag line per flagged shot."""
    import rerun as rr

    from cpsgraph.io.recording import read_recording_origin

    origin, _ = read_recording_origin(path)
    columns: dict[str, dict[str, list]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        table = chunk.to_record_batch()
        entity = columns.setdefault(str(chunk.entity_path), {})
        for name in table.schema.names:
            if name in ("log_time", "RecordingInfo:start_time"):  # nanosecond timestamps pyarrow cannot convert
                continue
            entity.setdefault(name, []).extend(table.column(name).to_pylist())
    for name in log.stations:
        stored = np.array(columns[f"/world/stops/{name}"]["Transform3D:translation"][-1][0])
        assert np.linalg.norm(stored + origin - batch.position(name)) < 5e-3
        half = np.array(columns[f"/world/covariance/{name}"]["Ellipsoids3D:half_sizes"][-1][0])
        sigma = np.sqrt(np.linalg.eigvalsh(batch.covariance(name)[:3, :3]))
        assert np.all(half > 0) and 0.5 < np.max(half) / (3 * np.max(sigma)) < 2.0
    flags = {line[0] for line in columns.get("/world/flags", {}).get("TextLog:text", [])}
    flagged = {f"{a['station']} -> {a['target']}" for a in answers if a["answer"] == "shot" and a["flagged"]}
    assert {f.split(":")[0] for f in flags} == flagged


def test_live_indoor_hall_in_its_scene(tmp_path):
    """The indoor hall (experiments/indoor_hall.yaml) live: the simulated instrument sees the hall's
    occlusion, and the journal is the log `cpsgraph run` simulates for the hall (same seed, same scene:
    studies.mapping_run.position_campaign), shots and sigmas (datasheet + pointing + tilt noise, from
    CAMPAIGN/live.yaml the simulated crew writes); its batch solve equals the live estimate to 0.1 mm."""
    from cpsgraph.config import read_yaml
    from cpsgraph.sim.scene import SceneRaycaster, build_scene_mesh
    from cpsgraph.studies.mapping_run import load_mapping_experiment, position_campaign

    path = Path(__file__).resolve().parents[1] / "experiments" / "indoor_hall.yaml"
    config, scene, terrain = load_mapping_experiment(read_yaml(path), path)
    raycaster = SceneRaycaster(build_scene_mesh(scene, terrain))
    reference, _ = position_campaign(config, raycaster)
    log, _, _, _ = _live_equals_reference_and_batch(tmp_path / "camp", reference.log, scenario=str(path))
    assert log.station_tilt_sigma == reference.log.station_tilt_sigma
    # ATR sees through the scene's line of sight: aimed at a prism, it locks; that prism occluded: none
    from cpsgraph.sim.instrument_server import SimWorld

    world = SimWorld(reference, config.effective_seed, line_of_sight=raycaster.line_of_sight)
    target = world.standing()[0]
    _, az, el = world.true_shot(target)
    world.pointing = (-az, math.pi / 2 - el)
    assert world.fine_adjust(0.01, swap=False) == target
    world.line_of_sight = lambda a, b: not np.allclose(b, reference.p_world_point[target])
    assert world.fine_adjust(0.01, swap=False) != target


def test_kill_and_resume_lose_and_double_nothing(tmp_path, reference):
    """kill -9 at three moments, each followed by --resume: the final log is simulate's (what the
    uninterrupted run logs, previous test), and every shot acknowledged before a kill is in it."""
    camp = tmp_path / "camp"
    sim = Sim(camp)
    acknowledged: list[tuple[str, str]] = []
    try:
        for n, after in enumerate((7, 23, 41)):
            proc = sim.live(camp, "--no-reshoot", *(["--resume"] if n else []), wait=False)
            seen = 0
            while seen < after:
                line = proc.stdout.readline()
                if not line:
                    break
                message = json.loads(line)
                seen += 1
                if message["answer"] == "shot":
                    acknowledged.append((message["station"], message["target"]))
            proc.send_signal(signal.SIGKILL)
            proc.communicate(timeout=30)
        code, answers, err = sim.live(camp, "--no-reshoot", "--resume")
    finally:
        sim.close()
    assert code == 0, err
    log = read_log(camp / "log")
    _same_shots(log, reference.log)
    logged = set(zip(log.shot_station, log.shot_target, strict=True))
    assert acknowledged and set(acknowledged) <= logged


def test_instrument_faults_are_retried_and_never_logged(tmp_path, reference):
    """Every transport and instrument fault of the simulated GeoCOM server is retried (reconnecting
    where the stream is out of step): the log is still exactly simulate's."""
    faults = ["no_answer@3", "garbage@5", "disconnect@8", "lock_lost@11", "wrong_reply@14", "no_prism@17"]
    sim = Sim(tmp_path / "camp", *[x for f in faults for x in ("--fault", f)])
    try:
        code, answers, err = sim.live(tmp_path / "camp", "--no-reshoot")
    finally:
        sim.close()
    assert code == 0, err
    assert not [a for a in answers if a["answer"] == "fault"]
    _same_shots(read_log(tmp_path / "camp" / "log"), reference.log)


def _measurement_numbers(log) -> tuple[list[int], set[int]]:
    """The GeoCOM measurement number of each shot of a clean live run with re-shooting on: one per
    shot, plus the check measurement after an odometry-placed stop's first shot to a located point
    (those shots: the second set)."""
    odometry = {b for _, b, *_ in log.odometry}
    located: set[str] = set()
    checked: set[str] = set()
    numbers, checks, n = [], set(), 0
    for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
        n += 1
        numbers.append(n)
        if s in odometry and s not in checked and t in located:
            checked.add(s)
            checks.add(i)
            n += 1
        located.add(t)
    return numbers, checks


def test_blunders_reshot_at_the_shot_and_kept_out(tmp_path, reference):
    """Two blunders in one live run, each flagged at the shot, re-shot, and the log holds the
    re-measurement (near the truth); the blunders are in live/rejected.csv only.  +0.01 rad direction
    on a new stop's first shot to a located point (the odometry's ~0.02 rad yaw cannot test it: the
    check measurement disagrees); +0.5 m range on a later shot of a later stop (its innovation test)."""
    log = reference.log
    numbers, checks = _measurement_numbers(log)
    direction = min(i for i in checks if i > 20)
    ranged = next(  # a later shot of a later stop, to a point located before it
        i
        for i in range(direction + 1, log.n_shots)
        if log.shot_station[i] != log.shot_station[direction]
        and log.shot_station[i] == log.shot_station[i - 1]
        and i not in checks
        and log.shot_target[i] in set(log.shot_target[:i])
    )
    # the direction blunder's disagreement costs one more measurement (the third) before the range one
    faults = ["--fault", f"direction@{numbers[direction]}", "--fault", f"range@{numbers[ranged] + 1}"]
    sim = Sim(tmp_path / "camp", *faults)
    try:
        code, answers, err = sim.live(tmp_path / "camp")
    finally:
        sim.close()
    assert code == 0, err
    live_log = read_log(tmp_path / "camp" / "log")
    assert live_log.shot_station == log.shot_station and live_log.shot_target == log.shot_target
    rejected = (tmp_path / "camp" / "live" / "rejected.csv").read_text().splitlines()
    for index in (direction, ranged):
        station, target = log.shot_station[index], log.shot_target[index]
        at_shot = [a for a in answers if a["answer"] == "reshoot" and "statistic" in a]  # at the shot itself
        assert any(a["station"] == station and a["target"] == target for a in at_shot)
        truth = reference.T_world_station[station]
        p = reference.p_world_point[target]
        r, az, _ = predict_shot(truth.translation(), yaw_of(truth.rotation().matrix()), p)
        assert abs(live_log.shots_rae[index, 0] - r) < 0.05
        assert abs(wrap_angle(live_log.shots_rae[index, 1] - az)) < 1e-3
        assert any(line.startswith(f"{station},{target},") for line in rejected[1:])


def test_innovation_statistic_is_chi2(reference):
    """On clean shots the innovation statistic vᵀS⁻¹v (S = H P Hᵀ + R from iSAM2's joint marginals)
    follows χ²(3) where the prediction rests on shots (a stop's later shots): mean 3 within 4 standard
    errors over 8 seeded campaigns (Monte Carlo).  Against the odometry alone (a stop's first shot) the
    assumed odometry sigmas are wider than the simulated slip: the mean is below 3 (conservative)."""
    from cpsgraph.live.replay import replay_log

    later, first = [], []
    config = load_config(builtin_scenario_path("default"), ScenarioConfig)
    for seed in range(8):
        for shot in replay_log(simulate(config, seed=seed).log):
            if shot.test.testable:
                (first if shot.place == 0 else later).append(shot.test.statistic)
    later, first = np.array(later), np.array(first)
    assert len(later) >= 200 and len(first) >= 200
    assert abs(later.mean() - 3.0) < 4 * math.sqrt(6.0 / len(later))
    assert first.mean() < 3.0


def test_bad_events_refused_in_one_line(tmp_path, reference):
    """Malformed, duplicated and out-of-order events are refused, one answer each; the run goes on."""
    from cpsgraph.live.instrument import Measurement
    from cpsgraph.live.run import LiveRun
    from cpsgraph.sim.instrument_server import write_control

    write_control(reference, tmp_path / "camp")
    log = reference.log
    shots = {(s, t): z for s, t, z in zip(log.shot_station, log.shot_target, log.shots_rae, strict=True)}

    class Fake:  # answers the shot simulate logged for the stop the run is at
        station = "P0000"
        targets: list[str] = []

        def measure(self, hz, v, window):
            z = shots[(self.station, self.targets.pop(0))]
            return Measurement((-z[1]) % (2 * math.pi), math.pi / 2 - z[2], z[0])

        def inclination(self):
            return log.station_tilt[self.station]

        def close(self):
            pass

    fake = Fake()
    answers: list[dict] = []
    run = LiveRun(tmp_path / "camp", fake, answers.append)
    fake.targets = ["child1_0000", "child2_0000"]

    def approx(child: int) -> list[float]:
        return [float(v) for v in reference.p_world_point[f"child{child}_0000"]]

    lines = [
        '{"event": "moving", "robot": "child1", "seq": 1}',
        "not json",
        '{"event": "moving", "robot": "child1", "seq": 1}',  # duplicated (seq)
        '{"event": "stop", "robot": "parent", "stop": "P0000", "seq": 2}',
        '{"event": "stop", "robot": "parent", "stop": "P0000", "seq": 3}',  # duplicated (stands there)
        '{"event": "stop", "robot": "child1", "stop": "child1_0000", "seq": 4, "approx_xyz_m": [1, 2, "x"]}',
        '{"event": "fly", "robot": "child1", "seq": 5}',
        json.dumps({"event": "stop", "robot": "child1", "stop": "child1_0000", "seq": 6, "approx_xyz_m": approx(1)}),
        json.dumps({"event": "stop", "robot": "child2", "stop": "child2_0000", "seq": 7, "approx_xyz_m": approx(2)}),
    ]
    run.run(lines)
    refused = [a for a in answers if a["answer"] == "refused"]
    assert [a["line"] for a in refused] == [2, 3, 5, 6, 7]
    assert all("\n" not in a["reason"] and a["reason"].startswith(f"event line {a['line']}") for a in refused)
    assert [a["target"] for a in answers if a["answer"] == "shot"] == ["child1_0000", "child2_0000"]
    run.close()


def test_first_shot_tests_share_alpha():
    """A new stop's first shot meets two independent tests (innovation, check measurement); each at the
    Šidák level, a clean shot passes both with probability 1 − α (Monte Carlo of two χ²(3) tests)."""
    from scipy.stats import chi2

    from cpsgraph.live.run import sidak_alpha

    alpha = 0.01
    critical = chi2.ppf(1.0 - sidak_alpha(alpha), 3)
    draws = np.random.default_rng(20).chisquare(3, size=(200_000, 2))
    rejected = np.mean((draws > critical).any(axis=1))
    assert abs(rejected - alpha) < 4 * math.sqrt(alpha * (1 - alpha) / len(draws))


class _Scripted:
    """An instrument answering from the simulated world: ``script[(station, target)](n, run)`` gives the
    n-th measurement of a shot (None: the logged one the first time, the true shot after)."""

    def __init__(self, campaign, script: dict) -> None:
        self.campaign, self.script, self.count, self.run = campaign, script, {}, None
        log = campaign.log
        self.logged = dict(zip(zip(log.shot_station, log.shot_target, strict=True), log.shots_rae, strict=True))

    def true_shot(self, station: str, target: str) -> np.ndarray:
        T = self.campaign.T_world_station[station]
        return predict_shot(T.translation(), yaw_of(T.rotation().matrix()), self.campaign.p_world_point[target])

    def measure(self, hz, v, window):
        from cpsgraph.live.instrument import Measurement

        station = self.run.parent_stop
        target = min(  # ATR: the standing target nearest the telescope's direction
            (t for s, t in self.logged if s == station),
            key=lambda t: abs(wrap_angle(-hz - self.true_shot(station, t)[1])),
        )
        n = self.count.get((station, target), 0)
        self.count[(station, target)] = n + 1
        z = self.script.get((station, target), lambda n, run: None)(n, self.run)
        if z is None:
            z = self.logged[(station, target)] if n == 0 else self.true_shot(station, target)
        return Measurement(float((-z[1]) % (2 * math.pi)), float(math.pi / 2 - z[2]), float(z[0]))

    def inclination(self):
        return (0.0, 0.0)

    def close(self):
        pass


def _scripted_run(tmp_path: Path, campaign, script: dict, resume_at: int | None = None, **live):  # noqa: ANN003
    """The whole LiveRun (re-shooting on) of ``campaign``'s dance against a scripted instrument;
    ``resume_at``: the run stops after that many phases (closed, no ``end``: what a kill leaves) and a
    ``--resume`` run continues with the robots' state (the simulated robots' resume events) and the rest."""
    from cpsgraph.live import LiveConfig
    from cpsgraph.live.run import LiveRun, RunConfig
    from cpsgraph.sim.instrument_server import _resume_events, build_phases, write_control

    phases = build_phases(campaign, np.random.default_rng(0))
    for e in (e for phase in phases for e in phase.events):
        if e["event"] == "stop" and e["robot"] == "parent":
            e["roll_rad"], e["pitch_rad"] = campaign.log.station_tilt[e["stop"]]
    cut = len(phases) if resume_at is None else resume_at
    sessions = [[e for phase in phases[:cut] for e in phase.events]]
    if resume_at is not None:
        sessions.append(_resume_events(phases, cut) + [e for phase in phases[cut + 1 :] for e in phase.events])
    write_control(campaign, tmp_path / "camp")
    answers: list[dict] = []
    instrument = _Scripted(campaign, script)
    config = RunConfig(live=LiveConfig(**live), fsync=False, recording=False)
    for n, events in enumerate(sessions):
        run = LiveRun(tmp_path / "camp", instrument, answers.append, config, resume=n > 0)
        instrument.run = run
        run.run([json.dumps(e) for e in events] + (['{"event": "end"}'] if n == len(sessions) - 1 else []))
        run.close()
    rejected = (tmp_path / "camp" / "live" / "rejected.csv").read_text().splitlines()[1:]
    return answers, read_log(tmp_path / "camp" / "log"), rejected, instrument


def _row(log, station: str, target: str) -> int:
    return next(k for k in range(log.n_shots) if (log.shot_station[k], log.shot_target[k]) == (station, target))


def _checked_stop(log) -> tuple[int, int]:
    """(first, second): an odometry-placed stop's first shot to a located point (the checked one) and
    the stop's next shot, also to a point located before it (tested against odometry + the first)."""
    _, checks = _measurement_numbers(log)
    for i in sorted(checks):
        j = i + 1
        if j < log.n_shots and log.shot_station[j] == log.shot_station[i] and log.shot_target[j] in log.shot_target[:i]:
            return i, j
    raise AssertionError("no stop with two testable shots")


def test_false_alarm_on_a_second_shot_is_one_reshoot(tmp_path, reference):
    """Clean shots, a prediction that is off where the first shot cannot see it: the new stop's odometry
    turned by φ about the stop's first target (position and heading together: the shot to it reads the
    same; the smallest φ in 5 mrad steps at which the stop's second shot fails at α while the first
    passes its tests, found by replaying the log).  A heading alone off is no longer such a case: the
    iterated test sees it at the first shot as much as at the second (measured: never the second alone).
    The second shot fails and re-measures failing too (the same clean value: the prediction's error,
    not the shot's); the two shots agree with each other (``LiveCampaign.shots_agree``), so both enter
    as measured: one re-shoot answer, of the second shot, not two (the rule before session 4
    implicated the first shot as well and re-shot it)."""
    import dataclasses

    from scipy.stats import chi2

    from cpsgraph.geometry import rot_z
    from cpsgraph.live.replay import replay_log
    from cpsgraph.live.run import sidak_alpha

    log = reference.log
    first, second = _checked_stop(log)
    station = log.shot_station[first]
    centre = reference.p_world_point[log.shot_target[first]][:2]

    def turned(phi: float):
        odometry = []
        for a, b, f, left, d in log.odometry:
            if b == station:  # the odometry's end point turned by phi about the first target (horizontal)
                T0 = reference.T_world_station[a]
                yaw0 = T0.rotation().yaw()
                end = T0.translation()[:2] + rot_z(yaw0)[:2, :2] @ np.array([f, left])
                moved = centre + rot_z(phi)[:2, :2] @ (end - centre)
                f, left = rot_z(yaw0)[:2, :2].T @ (moved - T0.translation()[:2])
                d += phi
            odometry.append((a, b, float(f), float(left), d))
        return dataclasses.replace(log, odometry=odometry)

    for phi in np.arange(0.005, 0.3, 0.005):
        tests = replay_log(turned(phi))
        if tests[second].test.statistic > chi2.ppf(0.99, 3):
            break
    assert tests[first].test.statistic < chi2.ppf(1 - sidak_alpha(0.01), 3)
    campaign = dataclasses.replace(reference, log=turned(phi))
    again = {(station, log.shot_target[second]): lambda n, run: log.shots_rae[second]}  # re-measured as clean
    answers, live_log, rejected, instrument = _scripted_run(tmp_path, campaign, again)
    reshoots = [a["target"] for a in answers if a["answer"] == "reshoot" and a["station"] == station]
    assert reshoots == [log.shot_target[second]]
    here = [a for a in answers if a.get("station") == station]
    entered = next(a for a in here if a["answer"] == "shot" and a["target"] == log.shot_target[second])
    assert not entered["innovation"]["passed"] and not entered["flagged"]  # failed twice, then vindicated
    assert entered["agreement"]["passed"] and entered["agreement"]["dof"] == 2
    # the stop's first two shots are the campaign's first redundancy: their agreement (scipy least
    # squares, the stop free) is the running global test of the graph iSAM2 then holds (GTSAM's error),
    # which is taken at the estimate the stop's odometry factor still pulls: not below it, 0.1 % above here
    released = next(a for a in here if a["answer"] == "released")["global_test"]
    assert released["dof"] == 2 and released["global_test_passed"]
    assert entered["agreement"]["statistic"] <= released["chi2"] * (1 + 1e-9)
    assert entered["agreement"]["statistic"] == pytest.approx(released["chi2"], rel=3e-3)
    k = _row(live_log, station, log.shot_target[first])
    np.testing.assert_allclose(live_log.shots_rae[k], log.shots_rae[first], rtol=0, atol=1e-12)  # as measured
    assert instrument.count[(station, log.shot_target[first])] == 2  # the shot and its check, no re-shoot
    # the cleared shot's QC is the same after --resume: its test failed, it entered unflagged (before,
    # resume read it back as passed); the run stopped after the stop's phase, then resumed
    from cpsgraph.sim.instrument_server import build_phases

    def qc(run) -> dict:  # noqa: ANN001
        return next(
            v for v in run.live.verdicts()["shots"] if (v["station"], v["target"]) == (station, log.shot_target[second])
        )

    phase = next(i for i, p in enumerate(build_phases(campaign, np.random.default_rng(0))) if p.station == station)
    resumed = _scripted_run(tmp_path / "resumed", campaign, again, resume_at=phase + 1)
    assert [(a["answer"], a.get("target")) for a in resumed[0]].count(("end", None)) == 1
    assert qc(resumed[3].run) == qc(instrument.run)
    assert not qc(resumed[3].run)["passed"] and not qc(resumed[3].run)["flagged"]
    assert qc(resumed[3].run)["statistic"] == entered["innovation"]["statistic"]


def test_blunder_on_a_first_shot_is_implicated_by_the_second(tmp_path, reference):
    """A blunder on a new stop's first shot that repeats on its check (+0.01 rad direction, ATR locked
    twice on a reflection: the odometry's ~0.02 rad yaw cannot see it) shows as a failing second shot
    whose re-measurement is clean and fails too (the prediction is wrong): that confirmed failure
    implicates the first shot, which is rejected and re-shot; the log holds clean shots only."""
    log = reference.log
    first, second = _checked_stop(log)
    station, target = log.shot_station[first], log.shot_target[first]
    blunder = log.shots_rae[first] + np.array([0.0, 0.01, 0.0])

    answers, live_log, rejected, _ = _scripted_run(
        tmp_path, reference, {(station, target): lambda n, run: blunder if n < 2 else None}
    )
    reshoots = [a["target"] for a in answers if a["answer"] == "reshoot" and a["station"] == station]
    assert reshoots == [log.shot_target[second], target]
    assert any(line.startswith(f"{station},{target},") and "implicated" in line for line in rejected)
    truth = reference.T_world_station[station]
    for t in (target, log.shot_target[second]):
        k = _row(live_log, station, t)
        _, az, _ = predict_shot(truth.translation(), yaw_of(truth.rotation().matrix()), reference.p_world_point[t])
        assert abs(wrap_angle(live_log.shots_rae[k, 1] - az)) < 1e-4


@pytest.mark.parametrize("named_in", ["log/log.yaml", "campaign.yaml, resumed"])
def test_live_reduces_a_crs_as_solve_does(tmp_path, reference, named_in):
    """``crs: EPSG:32633`` with the control at E 700 km, N 5500 km (scale factor 1.00009, convergence
    2.1°), named in ``log/log.yaml`` or in ``campaign.yaml`` only (then the run is also stopped halfway,
    without ``end``, and continued by ``--resume``: the replayed journal is reduced as it is read): the
    live run reduces every shot and odometry leg to the grid as it arrives (the control's yaw turned by
    the convergence), so its estimate equals `cpsgraph solve`'s (reduce_to_crs, then the batch solve)
    of the journal to 0.1 mm; the same journal solved unreduced is centimetres away (the reduction is
    seen), and the journal holds simulate's shots as measured.  Re-shooting off, the instrument answering
    simulate's shots."""
    import dataclasses

    import gtsam
    import yaml

    from cpsgraph.campaign.crs import reduce_to_crs
    from cpsgraph.live.run import LIVE_JSON

    east_north = np.array([700_000.0, 5_500_000.0, 0.0])
    log = reference.log
    control = {n: dataclasses.replace(c, xyz_m=c.xyz_m + east_north) for n, c in log.control.items()}
    # the simulated world's x, y are the grid's: a yaw counted from true north (the control's, as the
    # CRS file says) is the world's minus the convergence.  Before, the fixture gave the world's yaw as
    # the true-north one: the live run then aimed 2.1° off and ATR locked onto the wrong child (swaps
    # that solve and live both absorbed alike)
    _, grid = reduce_to_crs(dataclasses.replace(log, control=control), "EPSG:32633")
    control = {
        n: c if c.yaw_rad is None else dataclasses.replace(c, yaw_rad=c.yaw_rad - grid.convergence_rad)
        for n, c in control.items()
    }
    moved = gtsam.Pose3(gtsam.Rot3(), east_north)
    campaign = dataclasses.replace(
        reference,
        log=dataclasses.replace(log, control=control),
        T_world_station={n: moved.compose(T) for n, T in reference.T_world_station.items()},
        p_world_point={n: p + east_north for n, p in reference.p_world_point.items()},
    )
    (tmp_path / "camp" / "log").mkdir(parents=True)
    resume_at = None
    if named_in == "log/log.yaml":
        (tmp_path / "camp" / "log" / "log.yaml").write_text(yaml.safe_dump({"format_version": 1, "crs": "EPSG:32633"}))
    else:
        (tmp_path / "camp" / "campaign.yaml").write_text(yaml.safe_dump({"crs": "EPSG:32633"}))
        resume_at = 12
    answers, journal, _, _ = _scripted_run(tmp_path, campaign, {}, resume_at=resume_at, reshoot=False)
    assert answers[-1]["answer"] == "end"
    measured = dict(zip(zip(log.shot_station, log.shot_target, strict=True), log.shots_rae, strict=True))
    assert journal.n_shots == log.n_shots  # every shot once, as measured (nothing lost or doubled)
    for s, t, z in zip(journal.shot_station, journal.shot_target, journal.shots_rae, strict=True):
        np.testing.assert_allclose(z, measured[(s, t)], rtol=0, atol=1e-12)  # Hz/V round trip: 4e-16 rad
    stops = json.loads((tmp_path / "camp" / LIVE_JSON).read_text())["stops"]
    grid_log, grid = reduce_to_crs(journal, "EPSG:32633" if resume_at else "")
    assert grid is not None and abs(grid.scale_factor - 1.0) > 5e-5 and abs(grid.convergence_rad) > 0.03
    batch, unreduced = solve(grid_log, method="batch"), solve(journal, method="batch")
    worst = max(np.linalg.norm(batch.position(n) - stops[n]["xyz_m"]) for n in journal.stations)
    assert worst < 1e-4
    assert max(np.linalg.norm(unreduced.position(n) - stops[n]["xyz_m"]) for n in journal.stations) > 1e-2


def _live_before(log, n: int):
    """A LiveCampaign fed the log's first n shots as replay_log feeds them (the stop of shot n not released)."""
    from cpsgraph.live import LiveCampaign

    live = LiveCampaign(log.control)
    odometry = {b: (a, f, left, d) for a, b, f, left, d in log.odometry}
    for i in range(n + 1):
        s = log.shot_station[i]
        if i == 0 or s != log.shot_station[i - 1]:
            if i > 0:
                live.release_stop(log.shot_station[i - 1])
            live.add_attitude(s, *log.station_tilt[s])
            if s in odometry:
                live.add_odometry(odometry[s][0], s, *odometry[s][1:])
        if i < n:
            live.add_shot(s, log.shot_target[i], log.shots_rae[i], log.shot_sigmas_rae[i])
    return live


@pytest.mark.parametrize("sigmas_off", [0.0, 1.5, 3.0])
def test_second_shot_statistic_is_the_batch_increment(reference, sigmas_off):
    """A new stop's second shot (odometry + the first shot predict it): its statistic is the shot's χ²
    increment of the whole graph, 2 × (error with the shot − without it), each Levenberg-Marquardt to
    convergence on every factor iSAM2 holds (GTSAM batch: the independent reference), with the stop's
    odometry heading ``sigmas_off`` of its assumed sigma off.  The linear vᵀS⁻¹v of the old rule read
    (measured) 2.90 / 5.53 / 11.25 against the increment's 2.74 / 4.23 / 6.98: the 0.02 rad heading bends
    the stop's posterior about the first target (docs/live.md); over 200 clean campaigns it put 1.43 %
    of second shots above the 1 % critical value."""
    import dataclasses

    import gtsam

    from cpsgraph.estimation import factors

    log = reference.log
    first, second = _checked_stop(log)
    station = log.shot_station[first]
    _, _, forward, left, _ = next(o for o in log.odometry if o[1] == station)
    sigma_yaw = 0.002 * math.hypot(forward, left) / 1.02  # OdometryPredictionConfig: rad per metre, slip removed
    odometry = [(*o[:4], o[4] + sigmas_off * sigma_yaw if o[1] == station else o[4]) for o in log.odometry]
    log = dataclasses.replace(log, odometry=odometry)
    live = _live_before(log, second)
    z, sig = log.shots_rae[second], log.shot_sigmas_rae[second]
    test = live.test_shot(station, log.shot_target[second], z, sig)

    graph = gtsam.NonlinearFactorGraph()
    all_factors = live.isam.getFactorsUnsafe()
    for i in range(all_factors.size()):
        if all_factors.at(i) is not None:
            graph.add(all_factors.at(i))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    without = graph.error(gtsam.LevenbergMarquardtOptimizer(graph, live.estimate_values, params).optimize())
    graph.add(factors.level_shot_factor(live.keys[station], live.keys[log.shot_target[second]], z, sig))
    with_shot = graph.error(gtsam.LevenbergMarquardtOptimizer(graph, live.estimate_values, params).optimize())
    assert test.testable and live.placed_by_odometry(station)
    # the local problem holds the previous stop and the targets by iSAM2's marginal: 0.3 % (measured)
    assert test.statistic == pytest.approx(2.0 * (with_shot - without), rel=5e-3)


def test_shots_agree_jacobian_is_the_numerical_derivative(reference):
    """``shots_agree``'s hand-written Jacobian (scipy least_squares' ``jac``) equals central differences
    of its residual at perturbed states of a real stop (two shots, correlated target priors)."""
    from cpsgraph.live.campaign import agreement_residuals

    log = reference.log
    first, second = _checked_stop(log)
    live = _live_before(log, first)
    station = log.shot_station[first]
    live.station_pose(station)
    targets = [log.shot_target[first], log.shot_target[second]]
    z = [log.shots_rae[first], log.shots_rae[second]]
    sig = [log.shot_sigmas_rae[first], log.shot_sigmas_rae[second]]
    p_hat = np.concatenate([live.position(t) for t in targets])
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6)) * 1e-3
    L = np.linalg.cholesky(A @ A.T + 1e-6 * np.eye(6))
    residual, jacobian = agreement_residuals(z, sig, L, p_hat)
    xyz, yaw = live.station_pose(station)
    for _ in range(3):
        u = np.concatenate([xyz, [yaw], p_hat]) + rng.normal(size=10) * np.r_[[0.1] * 3, 0.02, [0.01] * 6]
        numerical = np.empty((len(residual(u)), len(u)))
        for j in range(len(u)):
            h = np.zeros(len(u))
            h[j] = 1e-6 if j != 3 else 1e-8
            numerical[:, j] = (residual(u + h) - residual(u - h)) / (2 * h[j])
        scale = np.abs(numerical).max(axis=1, keepdims=True)  # per residual row (sigmas differ by 1e5)
        assert np.all(np.abs(jacobian(u) - numerical) <= 1e-5 * np.abs(numerical) + 1e-6 * scale)
