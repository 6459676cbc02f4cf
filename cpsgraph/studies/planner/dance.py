"""The order of moves as data: the planned dance, and the experiment config that runs it.

One cycle per parent move (paper Fig. 1, any number of children): every child moves to its
planned stop, the parent shoots them, moves, shoots them again and scans if the stop is a scan
station.  The dance is written out step by step for the whole campaign (``scenario.dance``), the
stops explicitly (``route.stops_xy_m``, ``formation.children[].stops_xy_m``), so ``cpsgraph run``
replays exactly the plan and checks every shot's sight and range again on the mesh.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cpsgraph.geometry import FloatArray
from cpsgraph.sim.scenario import PARENT
from cpsgraph.studies.planner.config import PlanConfig


def child_names(n: int) -> list[str]:
    return [f"child{i + 1}" for i in range(n)]


def planned_dance(
    n_cycles: int, children: list[str], scan_stops: set[int], while_scanning: bool = False
) -> list[dict[str, Any]]:
    """``while_scanning``: the children's move of a cycle starting at a scan station (and the first, beside the
    first stop's scan) starts with that scan (``duration.py``)."""
    steps: list[dict[str, Any]] = []
    for k in range(n_cycles):
        arrive: dict[str, Any] = {"shoot": list(children)}
        if k + 1 in scan_stops:
            arrive["scan"] = True
        steps += [children_move(children, while_scanning and (k == 0 or k in scan_stops))]
        steps += [{"shoot": list(children)}, {"move": [PARENT]}, arrive]
    return steps


def children_move(children: list[str], while_scanning: bool) -> dict[str, Any]:
    """A children's move step (a new list each: the YAML written has no anchors)."""
    return {"move": list(children), "while_scanning": True} if while_scanning else {"move": list(children)}


def _xy_list(xy: FloatArray) -> list[list[float]]:
    return [[round(float(x), 3), round(float(y), 3)] for x, y in np.asarray(xy)]


def experiment_config(
    config: PlanConfig, scene_file: str, stops_xy: FloatArray, children_xy: list[FloatArray], scan_stops: set[int]
) -> dict[str, Any]:
    """A ``kind: mapping`` experiment config (plain data, ready for YAML) that carries out the plan."""
    names = child_names(config.robots.n_children)
    per_child = np.asarray(children_xy)  # (cycles, n, 2)
    return {
        "kind": "mapping",
        "name": config.name,
        "description": f"planned by cpsgraph plan: {len(stops_xy)} parent stops, {len(scan_stops)} scans, "
        f"{len(names)} children moving every cycle",
        "scene_file": scene_file,
        "seed": config.seed,
        "method": config.method,
        "map_voxel_m": config.map_voxel_m,
        "scanner": config.scanner.model_dump(mode="json"),
        "scenario": {
            "name": config.name,
            "route": {"stops_xy_m": _xy_list(stops_xy)},
            "formation": {
                "children": [{"name": c, "stops_xy_m": _xy_list(per_child[:, i])} for i, c in enumerate(names)]
            },
            "dance": planned_dance(len(stops_xy) - 1, names, scan_stops, config.robots.children_move_while_scanning),
            "instruments": config.instruments.model_dump(mode="json"),
            "errors": config.errors.model_dump(mode="json"),
            "parent_instrument_height_m": config.robots.parent_instrument_height_m,
            "prism_height_m": config.robots.prism_height_m,
        },
    }
