"""The voxel map out of core (issue 19): tiles spilled to disk and merged tile by tile give the map the
in-memory voxel map gives, whoever merges them; memory stays that of the region being scanned."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from test_experiments import EXPERIMENTS, reduced_data

from cpsgraph.campaign.folder import read_campaign
from cpsgraph.io.formats import read_ply, write_ply_parts
from cpsgraph.mapping.stream import stream_campaign_map, write_voxel_map
from cpsgraph.mapping.voxels import StreamingVoxelMap, VoxelMap, merge_tile_group
from cpsgraph.pipeline import map_campaign, map_options, solve_stage
from cpsgraph.studies.mapping_run import run_mapping

ROOM_M = np.array([10.0, 8.0, 3.0])


def _rooms(n_scans: int, n_points: int = 4000, revisit: bool = True) -> list[np.ndarray]:
    """Scans of a row of 10 m rooms, each scan its own room's walls; with ``revisit`` scans 6 and 7 go
    back to rooms 0 and 1 (a second visit to tiles spilled long before)."""
    rng = np.random.default_rng(5)
    clouds = []
    for scan in range(n_scans):
        room = scan - 6 if revisit and scan >= 6 else scan
        points = rng.uniform(0.0, 1.0, (n_points, 3)) * ROOM_M
        wall = rng.integers(0, 3, n_points)
        points[np.arange(n_points), wall] = np.where(rng.random(n_points) < 0.5, 0.0, ROOM_M[wall])
        points[:, 0] += 10.0 * room
        clouds.append(points + rng.normal(0.0, 0.01, points.shape))
    return clouds


def _mapped(clouds: list[np.ndarray], spill_dir: Path | None, batch_voxels: int = 1) -> StreamingVoxelMap:
    vmap = StreamingVoxelMap(0.1, batch_voxels=batch_voxels, spill_dir=spill_dir, keep_merges=2, memory_voxels=0)
    for scan_id, points in enumerate(clouds):
        vmap.add(points, scan_id, intensity=np.full(len(points), float(scan_id)))
    vmap.finish()
    return vmap


def test_spilled_tiles_merge_into_the_in_memory_map(tmp_path: Path) -> None:
    clouds = _rooms(8)
    in_memory = _mapped(clouds, None).result()
    spilled_map = _mapped(clouds, tmp_path / "tiles")
    assert spilled_map._blocks and len(spilled_map._tiles) < len(spilled_map._blocks)  # most of it on disk
    revisited = [t for t, blocks in spilled_map._blocks.items() if len(blocks) > 1 or t in spilled_map._tiles]
    assert revisited  # rooms 0 and 1 seen twice: their tiles spilled, then filled again
    spilled = spilled_map.result()
    np.testing.assert_array_equal(spilled.count, in_memory.count)
    np.testing.assert_array_equal(spilled.scan_id, in_memory.scan_id)  # the first visit's scan is kept
    np.testing.assert_allclose(spilled.points_xyz, in_memory.points_xyz, rtol=0, atol=1e-12)
    np.testing.assert_allclose(spilled.intensity, in_memory.intensity, rtol=0, atol=1e-12)
    assert spilled.count.sum() == sum(len(c) for c in clouds)


def test_memory_holds_the_region_being_scanned_not_the_map(tmp_path: Path) -> None:
    """A row of rooms, one scan each: the voxels in memory stay those of the last few rooms."""
    few, many = (_mapped(_rooms(n, revisit=False), tmp_path / f"t{n}") for n in (6, 24))
    assert many.peak_voxels_in_memory <= 1.05 * few.peak_voxels_in_memory
    assert many.n_voxels > 3.5 * few.n_voxels  # while the map itself grew four times
    in_memory = _mapped(_rooms(24, revisit=False), None)
    assert in_memory.peak_voxels_in_memory > 3.5 * many.peak_voxels_in_memory  # what it was before


def test_any_executor_gives_the_same_map(tmp_path: Path) -> None:
    vmap = _mapped(_rooms(8), tmp_path / "tiles")
    calls = []

    def elsewhere(fn, jobs):  # what Ray does: each job a pure function of the spill files
        calls.append(len(jobs))
        return [fn(job) for job in reversed(jobs)][::-1]

    here = VoxelMap.concatenate(list(vmap.tiles()))
    there = VoxelMap.concatenate(list(vmap.tiles(elsewhere)))
    assert calls and sum(calls) == len(vmap.tile_groups())
    np.testing.assert_array_equal(here.points_xyz, there.points_xyz)
    assert merge_tile_group(vmap.tile_groups()[0]).points_xyz.shape[1] == 3


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed (an optional extra)")
def test_ray_merges_the_tiles_identically(tmp_path: Path, private_ray: str) -> None:
    from cpsgraph.studies.executor import tile_executor

    vmap = _mapped(_rooms(8), tmp_path / "tiles")
    n_here = write_voxel_map(vmap, tmp_path / "here.ply")
    n_ray = write_voxel_map(vmap, tmp_path / "ray.ply", executor=tile_executor("ray", 2))
    assert n_here == n_ray and (tmp_path / "here.ply").read_bytes() == (tmp_path / "ray.ply").read_bytes()


def test_map_ply_written_tile_by_tile_is_the_whole_map(tmp_path: Path) -> None:
    vmap = _mapped(_rooms(8), tmp_path / "tiles")
    whole = vmap.result()
    assert write_voxel_map(vmap, tmp_path / "map.ply") == len(whole)
    np.testing.assert_array_equal(read_ply(tmp_path / "map.ply"), whole.points_xyz)
    assert write_ply_parts(tmp_path / "empty.ply", []) == 0


def test_cpsgraph_map_leaves_no_tiles_and_maps_as_before(tmp_path: Path) -> None:
    """The pipeline's map through the tiles equals the voxel map of the same points built in memory."""
    run_mapping(reduced_data("indoor_hall", 3), EXPERIMENTS / "indoor_hall.yaml", tmp_path / "run", progress=False)
    map_campaign(tmp_path / "run", tmp_path / "map", progress=False)
    assert not any(p.name.startswith(".voxel") for p in (tmp_path / "map").iterdir())
    folder = read_campaign(tmp_path / "run")
    solution, _, _ = solve_stage(folder, map_options(folder))
    poses = {stop: solution.pose(stop) for stop in folder.scan_stations}
    streamed = stream_campaign_map(list(folder.scan_files.items()), poses, folder.rig, 0.05)  # all in memory
    reference = streamed.voxel_map
    ply = read_ply(tmp_path / "map" / "map.ply")
    summary = json.loads((tmp_path / "map" / "summary.json").read_text())
    assert len(ply) == summary["n_map_points"] == len(reference)
    np.testing.assert_allclose(ply, reference.points_xyz, rtol=0, atol=1e-12)
    assert 0 < summary["map_voxel_accuracy_rms_m"] < 0.05
