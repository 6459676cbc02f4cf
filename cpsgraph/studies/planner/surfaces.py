"""The target surfaces of a scene (what a campaign must capture): every primitive but the ground.

For a scene parameter file the primitives are known: the terrain ground mesh and the hall's floor
are ground; boxes, cylinders and the hall's walls and ceiling are targets (or only the ones named);
of a scene's mesh file, every triangle that is not ground (``sim.scene.mesh_ground_mask``).
Parts of a target below the terrain (buildings are sunk 0.5 m into the slope) are not surfaces
anyone can scan and are left out.  For a bare mesh (PLY/OBJ) ground is recognised geometrically:
an up-facing triangle (slope within the robots' limit) with nothing below it.
"""

from __future__ import annotations

import numpy as np

from cpsgraph.errors import ConfigError
from cpsgraph.geometry import FloatArray
from cpsgraph.mapping.coverage import sample_surfaces
from cpsgraph.sim.scene import (
    SceneConfig,
    box_vertices_triangles,
    cylinder_vertices_triangles,
    ground_vertices_triangles,
    hall_vertices_triangles,
    mesh_ground_mask,
    mesh_target_corners,
)
from cpsgraph.sim.terrain import TerrainConfig

HALL = "hall"  # the name that selects the hall's walls and ceiling
MESH = "mesh"  # ... and a mesh file's triangles that are not ground
BURIED_MARGIN_M = 0.05  # a sample this close above the terrain still counts as buried (mesh facets)
SAMPLE_SPACING_M = 0.1  # coverage integration grid: 1 sample per 0.01 m^2 (area error << 1 %)


def _corners(vertices: FloatArray, triangles: np.ndarray) -> FloatArray:
    return np.asarray(vertices, float)[np.asarray(triangles)]


def scene_target_corners(scene: SceneConfig, terrain: TerrainConfig, names: list[str] | None = None) -> FloatArray:
    """Corners (F, 3, 3) of the target triangles; ``names`` selects boxes/cylinders by name and 'hall'."""
    parts: dict[str, FloatArray] = {}
    if scene.hall is not None:
        parts[HALL] = _corners(*hall_vertices_triangles(scene.hall))[2:]  # the first two are the floor
    for i, box in enumerate(scene.boxes):
        parts[box.name or f"box_{i}"] = _corners(*box_vertices_triangles(box))
    for i, cyl in enumerate(scene.cylinders):
        parts[cyl.name or f"cylinder_{i}"] = _corners(*cylinder_vertices_triangles(cyl))
    if scene.mesh is not None:
        parts[MESH] = mesh_target_corners(scene, terrain)
    if names is not None:
        unknown = sorted(set(names) - set(parts))
        if unknown:
            raise ConfigError(f"surfaces: unknown surface name(s) {unknown} (the scene has {sorted(parts)})")
        parts = {n: parts[n] for n in names}
    if not parts:
        raise ConfigError("surfaces: the scene has nothing but ground to capture")
    return np.concatenate(list(parts.values()))


def scene_ground_corners(scene: SceneConfig, terrain: TerrainConfig) -> FloatArray:
    out = []
    if scene.ground is not None:
        out.append(_corners(*ground_vertices_triangles(scene.ground, terrain)))
    if scene.hall is not None:
        out.append(_corners(*hall_vertices_triangles(scene.hall))[:2])
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def scene_target_samples(
    scene: SceneConfig, terrain: TerrainConfig, names: list[str] | None = None, spacing_m: float = SAMPLE_SPACING_M
) -> tuple[FloatArray, FloatArray]:
    """Area samples (N, 3) and weights (N,) m^2 of the target surfaces above the terrain."""
    points, weights, _ = sample_surfaces(scene_target_corners(scene, terrain, names), spacing_m)
    above = points[:, 2] > np.asarray(terrain.height(points[:, 0], points[:, 1])) + BURIED_MARGIN_M
    return points[above], weights[above]


__all__ = ["HALL", "MESH", "mesh_ground_mask", "scene_ground_corners", "scene_target_corners", "scene_target_samples"]
