"""Scene geometry: simple primitives -> one triangle mesh -> an Open3D raycasting scene.

A scene is the *truth* the simulated laser scanner and total station see: boxes (walls, pillars,
clutter, buildings), vertical cylinders (pillars, tree trunks), an optional terrain height-field
ground and an optional closed hall (floor, four walls, ceiling; faces pointing inwards).
All coordinates are in the world frame (ENU, z up), metres and radians.

The YAML layout read by :func:`load_scene` is::

    scene:
      hall: {center_xy_m: [20, 5], size_xyz_m: [50, 20, 8], base_z_m: 0}
      boxes: [{center_xyz_m: [..], size_xyz_m: [..], yaw_rad: 0.0, name: pillar_1}, ...]
      cylinders: [{center_xy_m: [..], radius_m: 0.3, height_m: 6, base_z_m: 0}, ...]
      ground: {min_xy_m: [-50, -50], max_xy_m: [50, 50], step_m: 2}
      mesh: {file: site.ply, ground_max_slope: 0.15}   # a surveyed/modelled site (PLY/OBJ, world frame)
    terrain: {...}            # cpsgraph.sim.terrain.TerrainConfig, optional (flat z = 0 by default)

``mesh.file`` is relative to the scene file's folder (the configs' convention); Open3D reads it.
Its ground (what the robots stand on, not a target surface) is recognised geometrically: an
up-facing triangle no steeper than ``ground_max_slope`` with nothing below it.  The terrain of a
mesh scene is the plane the robots stand on (``cpsgraph plan`` fits it to the mesh's ground).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, Field, field_validator, model_validator

from cpsgraph._open3d import import_open3d
from cpsgraph.config import StrictModel, read_yaml, validate_config
from cpsgraph.errors import ConfigError, MappingError
from cpsgraph.geometry import FloatArray, rot_z
from cpsgraph.mapping.accuracy import MeshDistance
from cpsgraph.sim.terrain import TerrainConfig

logger = logging.getLogger(__name__)

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]

# The 12 triangles of a unit box with corners indexed by bits (x, y, z): counter-clockwise seen
# from outside, so normals point outwards.
_BOX_CORNERS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=float) - 0.5
_BOX_TRIANGLES = np.array(
    [
        [0, 2, 3],
        [0, 3, 1],  # z-
        [4, 5, 7],
        [4, 7, 6],  # z+
        [0, 1, 5],
        [0, 5, 4],  # y-
        [2, 6, 7],
        [2, 7, 3],  # y+
        [0, 4, 6],
        [0, 6, 2],  # x-
        [1, 3, 7],
        [1, 7, 5],  # x+
    ],
    dtype=np.int64,
)


def _check_positive(size_xyz_m: Vec3) -> Vec3:
    if min(size_xyz_m) <= 0.0:
        raise ValueError(f"must be > 0 in every axis, got {list(size_xyz_m)}")
    return size_xyz_m


PositiveSize3 = Annotated[Vec3, AfterValidator(_check_positive)]


class BoxConfig(StrictModel):
    """An oriented box: centre, full size along its own axes, yaw about world z."""

    center_xyz_m: Vec3
    size_xyz_m: PositiveSize3
    yaw_rad: float = 0.0
    name: str = ""


class CylinderConfig(StrictModel):
    """A vertical cylinder standing on ``base_z_m`` (closed with caps)."""

    center_xy_m: Vec2
    radius_m: float = Field(gt=0.0)
    height_m: float = Field(gt=0.0)
    base_z_m: float = 0.0
    segments: int = Field(24, ge=3, description="facets around the circumference")
    name: str = ""


# Ground cells of one scene: 4e6 cells are 8e6 triangles, ~0.4 GB in Open3D's mesh and raycaster
# (estimated, not measured: ~100 bytes per cell for vertices, triangles and the BVH); a 1 km x 1 km site
# at 0.5 m is 4e6.
GROUND_CELLS_MAX = 4_000_000


class GroundConfig(StrictModel):
    """A terrain height-field mesh z = terrain.height(x, y) over [min_xy, max_xy] sampled every ``step_m``."""

    min_xy_m: Vec2
    max_xy_m: Vec2
    step_m: float = Field(1.0, gt=0.0)

    @model_validator(mode="after")
    def _ordered(self) -> GroundConfig:
        if not (self.max_xy_m[0] > self.min_xy_m[0] and self.max_xy_m[1] > self.min_xy_m[1]):
            raise ValueError(f"max_xy_m {list(self.max_xy_m)} must exceed min_xy_m {list(self.min_xy_m)}")
        cells = math.ceil((self.max_xy_m[0] - self.min_xy_m[0]) / self.step_m) * math.ceil(
            (self.max_xy_m[1] - self.min_xy_m[1]) / self.step_m
        )
        if cells > GROUND_CELLS_MAX:
            raise ValueError(
                f"step_m {self.step_m:g} over this extent makes {cells:.3g} ground cells "
                f"(at most {GROUND_CELLS_MAX:.0e}: two triangles each, ~100 bytes per cell in the mesh and "
                "the raycaster); choose a larger step_m"
            )
        return self


class HallConfig(StrictModel):
    """A closed axis-aligned room seen from inside: floor at ``base_z_m``, 4 walls, ceiling."""

    center_xy_m: Vec2
    size_xyz_m: PositiveSize3
    base_z_m: float = 0.0


MESH_SUFFIXES = (".ply", ".obj")


class MeshFileConfig(StrictModel):
    """A triangle mesh file (PLY/OBJ, world frame, metres) as part of the scene."""

    file: str = Field(description="PLY or OBJ, relative to the scene file's folder")
    ground_max_slope: float = Field(
        0.15, gt=0.0, description="an up-facing triangle this flat (dz/dxy) with nothing below it is ground"
    )

    @field_validator("file")
    @classmethod
    def _mesh_suffix(cls, file: str) -> str:
        if Path(file).suffix.lower() not in MESH_SUFFIXES:
            raise ValueError(f"{file!r}: a mesh file is .ply or .obj")
        return file


class SceneConfig(StrictModel):
    """The primitives of one scene; at least one must be present."""

    description: str = ""
    hall: HallConfig | None = None
    boxes: list[BoxConfig] = Field(default_factory=list)
    cylinders: list[CylinderConfig] = Field(default_factory=list)
    ground: GroundConfig | None = None
    mesh: MeshFileConfig | None = None

    @model_validator(mode="after")
    def _not_empty(self) -> SceneConfig:
        if self.hall is None and self.ground is None and self.mesh is None and not self.boxes and not self.cylinders:
            raise ValueError("scene has no geometry (give at least one of hall, boxes, cylinders, ground, mesh)")
        return self


# --------------------------------------------------------------------------- primitive meshes


def box_vertices_triangles(box: BoxConfig) -> tuple[FloatArray, np.ndarray]:
    """Vertices (8, 3) world and outward triangles (12, 3) of an oriented box."""
    vertices_world = (_BOX_CORNERS * np.asarray(box.size_xyz_m)) @ rot_z(box.yaw_rad).T + np.asarray(box.center_xyz_m)
    return vertices_world, _BOX_TRIANGLES.copy()


def hall_vertices_triangles(hall: HallConfig) -> tuple[FloatArray, np.ndarray]:
    """The hall as a box whose triangles are wound inwards (normals face the room's inside)."""
    sx, sy, sz = hall.size_xyz_m
    box = BoxConfig(
        center_xyz_m=(hall.center_xy_m[0], hall.center_xy_m[1], hall.base_z_m + 0.5 * sz), size_xyz_m=(sx, sy, sz)
    )
    vertices_world, triangles = box_vertices_triangles(box)
    return vertices_world, triangles[:, ::-1].copy()


def cylinder_vertices_triangles(cyl: CylinderConfig) -> tuple[FloatArray, np.ndarray]:
    """A closed vertical prism with ``segments`` facets approximating the cylinder, outward normals."""
    n = cyl.segments
    angles_rad = 2.0 * np.pi * np.arange(n) / n
    ring_xy = np.stack([cyl.radius_m * np.cos(angles_rad), cyl.radius_m * np.sin(angles_rad)], axis=1)
    ring_xy += np.asarray(cyl.center_xy_m)
    z0, z1 = cyl.base_z_m, cyl.base_z_m + cyl.height_m
    bottom = np.column_stack([ring_xy, np.full(n, z0)])
    top = np.column_stack([ring_xy, np.full(n, z1)])
    centers = np.array([[*cyl.center_xy_m, z0], [*cyl.center_xy_m, z1]])
    vertices_world = np.vstack([bottom, top, centers])
    i = np.arange(n)
    j = (i + 1) % n
    c_bottom, c_top = 2 * n, 2 * n + 1
    sides = np.vstack([np.stack([i, j, n + j], axis=1), np.stack([i, n + j, n + i], axis=1)])
    caps = np.vstack(
        [np.stack([np.full(n, c_bottom), j, i], axis=1), np.stack([np.full(n, c_top), n + i, n + j], axis=1)]
    )
    return vertices_world, np.vstack([sides, caps]).astype(np.int64)


def ground_vertices_triangles(ground: GroundConfig, terrain: TerrainConfig) -> tuple[FloatArray, np.ndarray]:
    """A regular grid on the terrain, triangles counter-clockwise seen from above (normals up)."""
    nx = max(1, int(np.ceil((ground.max_xy_m[0] - ground.min_xy_m[0]) / ground.step_m)))
    ny = max(1, int(np.ceil((ground.max_xy_m[1] - ground.min_xy_m[1]) / ground.step_m)))
    xs = np.linspace(ground.min_xy_m[0], ground.max_xy_m[0], nx + 1)
    ys = np.linspace(ground.min_xy_m[1], ground.max_xy_m[1], ny + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")  # vertex (ix, iy) -> ix * (ny + 1) + iy
    vertices_world = np.column_stack([gx.ravel(), gy.ravel(), np.asarray(terrain.height(gx, gy)).ravel()])
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    v00 = (ix * (ny + 1) + iy).ravel()
    v10, v01, v11 = v00 + (ny + 1), v00 + 1, v00 + (ny + 1) + 1
    triangles = np.vstack([np.stack([v00, v10, v11], axis=1), np.stack([v00, v11, v01], axis=1)])
    return vertices_world, triangles.astype(np.int64)


def scene_vertices_triangles(scene: SceneConfig, terrain: TerrainConfig) -> tuple[FloatArray, np.ndarray]:
    """All primitives merged into one (vertices (V, 3) world, triangles (F, 3)) pair."""
    parts: list[tuple[FloatArray, np.ndarray]] = []
    if scene.hall is not None:
        parts.append(hall_vertices_triangles(scene.hall))
    if scene.ground is not None:
        parts.append(ground_vertices_triangles(scene.ground, terrain))
    parts.extend(box_vertices_triangles(b) for b in scene.boxes)
    parts.extend(cylinder_vertices_triangles(c) for c in scene.cylinders)
    if scene.mesh is not None:
        parts.append(read_mesh_file(Path(scene.mesh.file)))
    vertices, triangles, offset = [], [], 0
    for v, t in parts:
        vertices.append(v)
        triangles.append(t + offset)
        offset += len(v)
    return np.vstack(vertices), np.vstack(triangles)


def read_mesh_file(path: Path) -> tuple[FloatArray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of a PLY/OBJ file (Open3D); ConfigError naming the file otherwise."""
    if not path.is_file():
        raise ConfigError(f"{path}: mesh file not found")
    mesh = import_open3d().io.read_triangle_mesh(str(path))
    vertices, triangles = np.asarray(mesh.vertices, float), np.asarray(mesh.triangles, np.int64)
    if len(triangles) == 0:
        raise ConfigError(f"{path}: the mesh has no triangles (not a readable PLY/OBJ triangle mesh?)")
    if not np.isfinite(vertices).all():
        raise ConfigError(f"{path}: the mesh has non-finite vertex coordinates")
    return vertices, triangles


def mesh_ground_mask(corners_xyz: FloatArray, raycaster: SceneRaycaster, max_slope: float) -> np.ndarray:
    """(F,) bool: up-facing (slope <= max_slope) triangles with nothing below them."""
    n = np.cross(corners_xyz[:, 1] - corners_xyz[:, 0], corners_xyz[:, 2] - corners_xyz[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    up = np.abs(n[:, 2]) >= 1.0 / np.sqrt(1.0 + max_slope**2)
    centroid = corners_xyz.mean(axis=1)
    below = np.full(len(corners_xyz), np.inf)
    idx = np.flatnonzero(up)
    if len(idx):
        below[idx] = raycaster.cast(centroid[idx] - [0.0, 0.0, 0.01], np.tile([0.0, 0.0, -1.0], (len(idx), 1)))
    return up & ~np.isfinite(below)


def mesh_target_corners(scene: SceneConfig, terrain: TerrainConfig) -> FloatArray:
    """Corners (F, 3, 3) of the mesh file's triangles that are not ground (see :func:`mesh_ground_mask`)."""
    if scene.mesh is None:
        return np.zeros((0, 3, 3))
    vertices, triangles = read_mesh_file(Path(scene.mesh.file))
    corners = vertices[triangles]
    raycaster = SceneRaycaster(build_scene_mesh(scene, terrain))
    return corners[~mesh_ground_mask(corners, raycaster, scene.mesh.ground_max_slope)]


def build_scene_mesh(scene: SceneConfig, terrain: TerrainConfig) -> Any:
    """The scene as one legacy ``open3d.geometry.TriangleMesh`` (world frame) with vertex normals."""
    o3d = import_open3d()
    vertices_world, triangles = scene_vertices_triangles(scene, terrain)
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices_world), o3d.utility.Vector3iVector(triangles.astype(np.int32))
    )
    mesh.compute_triangle_normals()
    mesh.compute_vertex_normals()
    logger.debug("scene mesh: %d vertices, %d triangles", len(vertices_world), len(triangles))
    return mesh


# --------------------------------------------------------------------------- raycasting


_SHARED: dict[str, SceneRaycaster] = {}  # SceneRaycaster.shared: per process


class SceneRaycaster:
    """Ray casts, line-of-sight tests and point-to-surface distances against a scene mesh.

    Wraps ``open3d.t.geometry.RaycastingScene`` (float32 inside: ~3e-5 m resolution at 300 m,
    far below the instruments' noise).  Surfaces are hit from either side.
    """

    def __init__(self, mesh: Any) -> None:
        o3d = import_open3d()
        if len(mesh.triangles) == 0:
            raise MappingError("cannot raycast an empty mesh (0 triangles)")
        self.mesh = mesh
        self._vertices_xyz = np.asarray(mesh.vertices, dtype=np.float64)
        self._triangles = np.asarray(mesh.triangles, dtype=np.int64)
        # Open3D works in float32: cast in a frame centred on the scene to keep the resolution
        # at ~1e-5 m over a few hundred metres.
        self._origin_xyz = 0.5 * (self._vertices_xyz.min(axis=0) + self._vertices_xyz.max(axis=0))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor((self._vertices_xyz - self._origin_xyz).astype(np.float32)),
            o3d.core.Tensor(self._triangles.astype(np.uint32)),
        )
        self._o3c = o3d.core
        self._distance: MeshDistance | None = None

    @classmethod
    def from_scene(cls, scene: SceneConfig, terrain: TerrainConfig) -> SceneRaycaster:
        return cls(build_scene_mesh(scene, terrain))

    @classmethod
    def shared(cls, scene: SceneConfig, terrain: TerrainConfig) -> SceneRaycaster:
        """This process's raycaster of the scene, built once (Open3D objects do not pickle: every worker
        process of a study builds its own, once per scene, not once per trial)."""
        key = scene.model_dump_json() + terrain.model_dump_json()
        if key not in _SHARED:
            if len(_SHARED) >= 8:  # a few scenes per study; never grow without bound
                _SHARED.clear()
            _SHARED[key] = cls.from_scene(scene, terrain)
        return _SHARED[key]

    def cast(self, origins_xyz: FloatArray, directions_xyz: FloatArray) -> FloatArray:
        """Distance (m) along each ray to the first surface, ``inf`` on a miss; shape (N,).

        Directions need not be unit: they are normalised here (Open3D's ``t_hit`` is in units
        of the direction's length).
        """
        return self._cast_raw(origins_xyz, directions_xyz)["t_hit"].numpy().astype(np.float64)

    def _cast_raw(self, origins_xyz: FloatArray, directions_xyz: FloatArray) -> dict[str, Any]:
        origins = np.asarray(origins_xyz, dtype=np.float64).reshape(-1, 3)
        directions = np.asarray(directions_xyz, dtype=np.float64).reshape(-1, 3)
        if origins.shape != directions.shape:
            raise MappingError(f"origins {origins.shape} and directions {directions.shape} differ in shape")
        norms = np.linalg.norm(directions, axis=1, keepdims=True)
        if np.any(norms == 0.0):
            raise MappingError("a ray direction has zero length")
        rays = np.empty((len(origins), 6), dtype=np.float32)
        rays[:, :3] = origins - self._origin_xyz
        rays[:, 3:] = directions / norms
        return self._scene.cast_rays(self._o3c.Tensor(rays))

    @property
    def frame_origin_xyz(self) -> FloatArray:
        """World point the float32 ray frame is centred on (see :meth:`cast_local_rays`)."""
        return self._origin_xyz

    def cast_local_rays(self, rays_local_f32: np.ndarray) -> np.ndarray:
        """Fast path of one scan: (N, 6) float32 rays, origins relative to :attr:`frame_origin_xyz`
        and UNIT directions (not checked, not normalised); returns float32 ``t_hit`` (``inf`` on a miss)."""
        return self._scene.cast_rays(self._o3c.Tensor.from_numpy(rays_local_f32))["t_hit"].numpy().copy()

    def cast_with_normals(self, origins_xyz: FloatArray, directions_xyz: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Like :meth:`cast`, also returning the unit normal (N, 3) of each hit triangle (NaN on a miss)."""
        hits = self._cast_raw(origins_xyz, directions_xyz)
        t_hit = hits["t_hit"].numpy().astype(np.float64)
        normals = hits["primitive_normals"].numpy().astype(np.float64)
        normals[~np.isfinite(t_hit)] = np.nan
        return t_hit, normals

    def line_of_sight_many(self, a_xyz: FloatArray, b_xyz: FloatArray, clearance_m: float = 0.05) -> np.ndarray:
        """(N,) bool: the segment a->b is free of surfaces, ignoring ``clearance_m`` at each end.

        The clearance lets an end point sit on (or just behind) a surface, e.g. an instrument
        standing on the floor or a prism mounted on a wall.
        """
        a = np.asarray(a_xyz, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(b_xyz, dtype=np.float64).reshape(-1, 3)
        d = b - a
        length_m = np.linalg.norm(d, axis=1)
        visible = length_m <= 2.0 * clearance_m
        todo = ~visible
        if np.any(todo):
            u = d[todo] / length_m[todo, None]
            t_hit = self.cast(a[todo] + clearance_m * u, u)
            visible[todo] = t_hit >= length_m[todo] - 2.0 * clearance_m
        return visible

    def line_of_sight(self, a_xyz: FloatArray, b_xyz: FloatArray, clearance_m: float = 0.05) -> bool:
        """True when nothing blocks the segment a->b (see :meth:`line_of_sight_many`)."""
        return bool(self.line_of_sight_many(a_xyz, b_xyz, clearance_m)[0])

    def distance_to_surface(self, points_xyz: FloatArray) -> FloatArray:
        """Unsigned distance (m) of each point to the nearest surface, shape (N,) (see :class:`MeshDistance`)."""
        if self._distance is None:
            self._distance = MeshDistance(self._vertices_xyz, self._triangles)
        return self._distance.distance_to_surface(points_xyz)


# --------------------------------------------------------------------------- loading


def parse_scene(data: Any, source: str = "<scene>") -> tuple[SceneConfig, TerrainConfig]:
    """Validate a mapping ``{scene: ..., terrain: ...}``; ``ConfigError`` names ``source`` and the field."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping with keys 'scene' and optional 'terrain'")
    unknown = sorted(set(data) - {"scene", "terrain"})
    if unknown:
        raise ConfigError(f"{source}: unknown top-level key(s) {unknown} (expected 'scene', 'terrain')")
    if "scene" not in data:
        raise ConfigError(f"{source}: scene: field required")
    scene = validate_config(data.get("scene") or {}, SceneConfig, source, section="scene")
    terrain = validate_config(data.get("terrain") or {}, TerrainConfig, source, section="terrain")
    return scene, terrain


def load_scene(path: str | Path) -> tuple[SceneConfig, TerrainConfig]:
    """Read a scene YAML (top-level ``scene:`` and optional ``terrain:``); a mesh file is resolved from its folder."""
    scene, terrain = parse_scene(read_yaml(path), str(path))
    if scene.mesh is not None:
        mesh_path = (Path(path).parent / scene.mesh.file).resolve()
        if not mesh_path.is_file():
            raise ConfigError(f"{path}: scene.mesh.file: {scene.mesh.file} not found (relative to {Path(path).parent})")
        scene = scene.model_copy(update={"mesh": scene.mesh.model_copy(update={"file": str(mesh_path)})})
    return scene, terrain
