"""Replanning mid-campaign (``cpsgraph plan SCENE --from CAMPAIGN``): the rest of a campaign from what was measured.

The campaign folder (``log/`` + ``scans/``, as ``cpsgraph simulate``/``run``/``live`` write it; or a bare
log folder, then no scans are known) is solved with the product's solver; its last parent stop is
the rest's first stop (start xy and yaw), the scans already taken count as covered (their solved
poses, the scene's surfaces), and the restart's own error enters every candidate's consider sigma
as one more term: the restart stop's position error plus its heading error lever-armed to the
rest's last stop, ``J C Jᵀ`` with ``J = [I₂ | 0 | perp(lever)]`` over (x, y, z, yaw) - the same first
order as the cycle objective (``objective.cycle_score``).  The rest is planned from zero
covariance by the simulator, so the two add (independent: the rest's shots are new).

That is the white part only.  The measured part's systematic errors (corner-cube geometry, EDM and prism
constants: the same instruments and prisms in both parts) do not add in quadrature: a deterministic or
shared error moves the restart stop and the rest's last stop the same way (measured on the small hall:
the quadrature sum 11.5 mm against 25.4 mm for the completed campaign).  So when the log is a CPS dance
(every child point shot from two consecutive parent stops, as ``plan`` and ``simulate`` dance) its
stops are read back as a dance (``Restart.done_stops_xy_m`` / ``done_children_xy_m``, solved xy) and a
candidate's consider sigma is that of the completed campaign, the measured dance followed by the
candidate's (``completed_experiment``), one consider analysis of the whole.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cpsgraph.errors import ConfigError
from cpsgraph.geometry import FloatArray

logger = logging.getLogger(__name__)

RESTART = "restart_state"  # the consider budget's term for the restart stop's own error


@dataclass
class Restart:
    source: Path
    stop: str  # the campaign's last parent stop
    xy_m: FloatArray
    yaw_rad: float
    cov_xyz_yaw: FloatArray  # 4x4 world-frame marginal of the last stop (the solver's)
    T_world_scans: list[FloatArray]  # solved body poses of the stops that scanned
    done_stops_xy_m: FloatArray | None = None  # (K + 1, 2) the measured parent stops, solved; None: not a CPS dance
    done_children_xy_m: list[FloatArray] | None = None  # per measured cycle: (n_children, 2), solved
    crs_name: str = ""  # the CRS the log was reduced to (campaign/crs.py), "" for a local frame

    def check_on_site(self, extent_xy_m: FloatArray, scene: Path) -> None:
        """One ConfigError line when the restart stop is off the scene (``extent_xy_m``: (2, 2) min, max): a log in
        a CRS solves in its grid coordinates, which a scene in a local frame does not share."""
        lo, hi = np.asarray(extent_xy_m, float)
        if np.all(self.xy_m >= lo) and np.all(self.xy_m <= hi):
            return
        frame = (
            f"; the log is reduced to its CRS ({self.crs_name}) and solved in its coordinates, which the scene must "
            "share"
            if self.crs_name
            else ""
        )
        raise ConfigError(
            f"plan: --from {self.source}: its last stop {self.stop} solves at ({self.xy_m[0]:.3f}, "
            f"{self.xy_m[1]:.3f}) m, off the scene {scene} (x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f} m)"
            f"{frame}"
        )

    def cov_xy_at(self, final_xy_m: FloatArray) -> FloatArray:
        """2x2: what the restart's error does to a stop at ``final_xy_m`` (first order)."""
        lx, ly = np.asarray(final_xy_m, float) - self.xy_m
        J = np.array([[1.0, 0.0, 0.0, -ly], [0.0, 1.0, 0.0, lx]])
        return J @ self.cov_xyz_yaw @ J.T


def read_restart(path: Path, method: str = "batch") -> Restart:
    """Solve the campaign measured so far; its last parent stop and the scans taken."""
    from cpsgraph.campaign.crs import reduce_to_crs
    from cpsgraph.campaign.folder import LOG_DIR, read_campaign
    from cpsgraph.campaign.log import read_log
    from cpsgraph.estimation.solve import solve

    path = Path(path)
    if (path / LOG_DIR).is_dir():  # read_campaign reduces to the CRS campaign.yaml or log.yaml names
        folder = read_campaign(path)
        log, scans, grid = folder.log, folder.scan_stations, folder.grid
    elif path.is_dir():  # a bare log: as ``cpsgraph solve LOG`` reads it, reduced to the CRS log.yaml names
        (log, grid), scans = reduce_to_crs(read_log(path)), []
    else:
        raise ConfigError(f"{path}: --from: campaign folder not found")
    solution = solve(log, method=method)
    stations = solution.stations
    if not stations:
        raise ConfigError(f"{path}: --from: the campaign has no parent stop")
    last = stations[-1]
    p = solution.position(last)
    cycles = dance_cycles(log, stations)
    if cycles is None:
        logger.warning(
            "%s: the log is not a CPS dance of children shot from two consecutive stops: the measured part's "
            "systematic errors enter the rest's consider sigma through the restart stop's white marginal only",
            path,
        )
    return Restart(
        path,
        last,
        np.asarray(p[:2], float),
        float(solution.yaw(last)),
        np.asarray(solution.covariance(last), float),
        [solution.pose(s).matrix() for s in scans if s in set(stations)],
        np.array([solution.position(s)[:2] for s in stations]),
        None if cycles is None else [np.array([solution.position(c)[:2] for c in cycle]) for cycle in cycles],
        "" if grid is None else grid.crs_name,
    )


_CHILD_STOP = re.compile(r"^(.+)_\d+$")  # a child's stops are CHILD_NNNN (the simulator's and the planner's names)


def dance_cycles(log: Any, stations: list[str]) -> list[list[str]] | None:
    """The child points of every cycle, children in first-shot order, when every child point is shot from
    exactly the two consecutive parent stops of its cycle (the planned dance, paper Fig. 1); else None."""
    shooters: dict[str, list[int]] = {}
    index = {s: k for k, s in enumerate(stations)}
    for station, target in zip(log.shot_station, log.shot_target, strict=True):
        if station in index and target not in index:
            k = shooters.setdefault(target, [])
            if index[station] not in k:
                k.append(index[station])
    children = list(dict.fromkeys(m.group(1) for t in shooters if (m := _CHILD_STOP.match(t))))
    cycles: list[list[str]] = [[] for _ in range(len(stations) - 1)]
    if not cycles:
        return None
    for target, ks in shooters.items():
        if sorted(ks) != [min(ks), min(ks) + 1] or _CHILD_STOP.match(target) is None:
            return None
        cycles[min(ks)].append(target)
    order = {c: i for i, c in enumerate(children)}
    for cycle in cycles:
        cycle.sort(key=lambda t: order[_child(t)])
        if [_child(t) for t in cycle] != children:  # every child once in every cycle
            return None
    return cycles


def _child(point: str) -> str:
    match = _CHILD_STOP.match(point)
    return "" if match is None else match.group(1)


def stopped_experiment(experiment: dict, n_cycles: int) -> dict:
    """A planned experiment (plan.yaml) stopped after ``n_cycles`` cycles: its stops, children's stops, dance."""
    scenario = experiment["scenario"]
    children = [dict(c, stops_xy_m=c["stops_xy_m"][:n_cycles]) for c in scenario["formation"]["children"]]
    stopped = dict(
        scenario,
        route={"stops_xy_m": scenario["route"]["stops_xy_m"][: n_cycles + 1]},
        formation=dict(scenario["formation"], children=children),
        dance=scenario["dance"][: 4 * n_cycles],  # planned_dance: four steps a cycle
    )
    return dict(experiment, scenario=stopped)


def completed_experiment(done: dict, rest: dict) -> dict:
    """One experiment config of a campaign stopped and planned on: ``done``'s stops, children's stops and dance
    (a plan.yaml cut after a cycle), then ``rest``'s (``plan --from``'s plan.yaml) after its first stop, which is
    ``done``'s last (the rest's first stop is where the parent stands, its solved xy within the restart's
    sigma of the planned one)."""
    a, b = done["scenario"], rest["scenario"]
    names_a = [c["name"] for c in a["formation"]["children"]]
    names_b = [c["name"] for c in b["formation"]["children"]]
    if names_a != names_b:
        raise ConfigError(f"completed campaign: the rest's children {names_b} are not the campaign's {names_a}")
    children = [
        dict(ca, stops_xy_m=[*ca["stops_xy_m"], *cb["stops_xy_m"]])
        for ca, cb in zip(a["formation"]["children"], b["formation"]["children"], strict=True)
    ]
    scenario = dict(
        a,
        route={"stops_xy_m": [*a["route"]["stops_xy_m"], *b["route"]["stops_xy_m"][1:]]},
        formation=dict(a["formation"], children=children),
        dance=[*a["dance"], *b["dance"]],
    )
    return dict(done, scenario=scenario)


def completed_campaign_errors(
    done: dict, rest: dict, base: Path, seeds: int, first_seed: int = 100
) -> tuple[FloatArray, float]:
    """The completed campaign - ``done`` (a plan.yaml stopped after a cycle), then ``rest`` (``plan --from``'s
    plan.yaml) - run with ``seeds`` seeds (white noise and every systematic draw) on its scene (relative to
    ``base``), each log solved whole: (seeds, 2) errors of the last stop's solved xy, and the solver's sigma_xy
    of it (the same for every seed to first order)."""
    from cpsgraph.estimation.solve import solve
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.studies.mapping_run import load_mapping_experiment

    config, scene, terrain = load_mapping_experiment(completed_experiment(done, rest), base)
    sight = SceneRaycaster.from_scene(scene, terrain).line_of_sight
    errors, sigma = [], float("nan")
    for seed in range(first_seed, first_seed + seeds):
        campaign = simulate(config.scenario, line_of_sight=sight, seed=seed)
        solution = solve(campaign.log, method=config.method)
        last = campaign.parent_stops[-1]
        errors.append(solution.position(last)[:2] - campaign.T_world_station[last].translation()[:2])
        sigma = solution.sigma_xy_m(last)
    return np.array(errors), sigma
