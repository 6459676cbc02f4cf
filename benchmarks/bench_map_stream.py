"""Stream a large campaign into a map: points per second end to end vs merely reading the same files.

Run: ``nice -n 10 python benchmarks/bench_map_stream.py [--stops 300] [--points 250000] [--format laz]
[--layout corridor|rooms] [--writers process|threads]``.

1. Generates (once per work folder) ``--stops`` synthetic scans of ``--points`` points each, by
   analytic ray casting of uniformly random directions (0.3-80 m, 10 mm range noise), points in the
   scanner frame with intensity and time, in ``--format`` (laz, e57 or ply), into ``--workdir``
   (default: a temporary folder, removed at the end).  ``--layout corridor``: stops 5 m apart along a
   1.5 km corridor (8 m wide, 3 m high), each scan overlapping its 16 neighbours each way.
   ``--layout rooms``: the low-overlap campaign, a long building of 10 m rooms (8 m wide, 3 m high,
   closed by cross walls), one stop per room, so each stop sees new walls only: the voxel map grows
   by ~110 k voxels of 5 cm per stop.
2. Floor: a fresh process reads every scan file (:func:`cpsgraph.campaign.scans.read_scan`), nothing else.
3. End to end: a fresh process runs :func:`cpsgraph.mapping.stream.stream_campaign_map` (read,
   transform, voxelise at ``--voxel`` out of core, append to ``map.laz`` and ``map.e57``) and
   :func:`cpsgraph.mapping.stream.write_voxel_map` (``map.ply``, merged tile by tile).  Its peak RSS is
   the memory figure (goal < 2 GB for 300 x 250 k points, flat in the stop count).
   ``--writers``: ``map.laz`` and ``map.e57`` written by the child process of
   :mod:`cpsgraph.mapping.writer_process` (the default, what ``cpsgraph map`` does on a campaign this
   size) or by threads of the mapping process (the serial path: every stage holds the GIL).
4. The floor is run again after the end-to-end run; the ratio uses the faster floor (the harder test).

Prints points/s of each, the ratio (goal: within 2x of the floor), the CPU seconds of each (all threads,
so lazrs' parallel (de)compression counts) and their ratio, per-stage wall and thread-CPU time, and the
peak memory.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from cpsgraph.campaign.rig import RigConfig  # noqa: E402
from cpsgraph.campaign.scans import Scan, read_scan  # noqa: E402
from cpsgraph.geometry import transform_points  # noqa: E402

_PROCESSES = (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
GOAL_RATIO = 2.0
GOAL_PEAK_GIB = 2.0
HALF_WIDTH_M, HEIGHT_M, SPACING_M = 4.0, 3.0, 5.0
ROOM_M = 10.0  # --layout rooms: room length along x, one stop per room


def pose(stop: int, layout: str = "corridor") -> np.ndarray:
    """Body pose of stop ``stop``: 5 m apart along x (rooms: at each room's middle), a little off the
    axis, any heading."""
    rng = np.random.default_rng(1000 + stop)
    T = np.eye(4)
    yaw = rng.uniform(-np.pi, np.pi)
    T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    x = SPACING_M * stop if layout == "corridor" else ROOM_M * (stop + 0.5) + rng.uniform(-1.0, 1.0)
    T[:3, 3] = [x, rng.uniform(-1.0, 1.0), 0.0]
    return T


def _walls(stop: int, layout: str) -> list[tuple[int, float]]:
    """(axis, coordinate) of the planes a scan of ``stop`` can hit."""
    planes = [(1, HALF_WIDTH_M), (1, -HALF_WIDTH_M), (2, 0.0), (2, HEIGHT_M)]
    if layout == "rooms":
        planes += [(0, ROOM_M * stop), (0, ROOM_M * (stop + 1))]
    return planes


def synthetic_scan(stop: int, n_points: int, rig: RigConfig, layout: str = "corridor") -> Scan:
    """Scanner-frame points of the corridor (or of its room) seen from stop ``stop`` (analytic ray casting)."""
    rng = np.random.default_rng(stop)
    T_world_scanner = pose(stop, layout) @ rig.T_body_scanner
    directions = rng.normal(size=(int(n_points * 1.25), 3))
    directions /= np.sqrt(np.einsum("ij,ij->i", directions, directions))[:, None]
    world = transform_points(directions, T_world_scanner[:3, :3])  # einsum: no BLAS threads
    origin = T_world_scanner[:3, 3]
    ranges = np.full(len(directions), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, plane in _walls(stop, layout):
            t = (plane - origin[axis]) / world[:, axis]
            ranges = np.where(t > 0.0, np.minimum(ranges, t), ranges)
    keep = np.flatnonzero((ranges >= 0.3) & (ranges <= 80.0))[:n_points]
    r = ranges[keep] + rng.normal(0.0, 0.010, len(keep))
    points = directions[keep] * r[:, None]
    intensity = np.clip(3000.0 - 30.0 * r + rng.normal(0.0, 50.0, len(r)), 0, 65535).astype(np.float32)
    return Scan(points, intensity, np.linspace(0.0, 37.8, len(r)))


def scan_paths(workdir: Path, stops: int, fmt: str) -> list[Path]:
    return [workdir / "scans" / f"S{stop:04d}.{fmt}" for stop in range(stops)]


def generate(workdir: Path, stops: int, n_points: int, fmt: str, layout: str = "corridor") -> float:
    from cpsgraph.io.scan_files import write_scan

    stamp = workdir / "scans" / f".made-{stops}-{n_points}-{fmt}-{layout}"
    if stamp.exists():
        return 0.0
    (workdir / "scans").mkdir(parents=True, exist_ok=True)
    rig = RigConfig()
    t0 = time.perf_counter()
    for stop, path in enumerate(scan_paths(workdir, stops, fmt)):
        if not path.exists():  # an interrupted generation resumes (each scan is a pure function of its stop)
            write_scan(path, synthetic_scan(stop, n_points, rig, layout))
    stamp.touch()
    return time.perf_counter() - t0


def warm_imports() -> None:
    """Import the I/O libraries before any clock starts (Open3D alone takes ~1 s)."""
    import laspy  # noqa: F401
    import pye57  # noqa: F401

    from cpsgraph._open3d import import_open3d

    import_open3d()


def process_cpu_s() -> float:
    """CPU seconds of this process so far, all threads (lazrs' worker threads included), and of its
    finished children (the map writer process, :mod:`cpsgraph.mapping.writer_process`)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime + children.ru_utime + children.ru_stime


def phase_floor(workdir: Path, stops: int, fmt: str) -> dict:
    rig = RigConfig()
    warm_imports()
    t0, cpu0 = time.perf_counter(), process_cpu_s()
    n = sum(len(read_scan(path, rig)) for path in scan_paths(workdir, stops, fmt))
    return {"points": n, "seconds": time.perf_counter() - t0, "cpu_seconds": process_cpu_s() - cpu0}


def phase_map(
    workdir: Path, stops: int, fmt: str, voxel_m: float, layout: str = "corridor", writers: str = "process"
) -> dict:
    from cpsgraph.mapping.stream import stream_campaign_map, write_voxel_map

    rig = RigConfig()
    paths = scan_paths(workdir, stops, fmt)
    stations = [p.name.split(".")[0] for p in paths]
    out = workdir / "out"
    out.mkdir(exist_ok=True)
    warm_imports()
    t0, cpu0 = time.perf_counter(), process_cpu_s()
    result = stream_campaign_map(
        list(zip(stations, paths, strict=True)),
        {s: pose(i, layout) for i, s in enumerate(stations)},
        rig,
        voxel_m,
        out / "map.laz",
        out / "map.e57",
        spill_dir=out / ".voxel-tiles",
        writer_process=writers == "process",
    )
    t_ply = time.perf_counter()
    n_voxels = write_voxel_map(result.voxels, out / "map.ply")
    spilled = result.voxels.n_spilled_voxels
    peak_in_memory = result.voxels.peak_voxels_in_memory
    result.voxels.remove_spill()
    seconds = time.perf_counter() - t0
    cpu_seconds = process_cpu_s() - cpu0
    stages = {**result.stage_seconds, "ply": seconds - (t_ply - t0)}
    main_thread = ("read", "transform", "wait", "result", "ply")  # voxelise, laz, e57 run beside
    stages["close"] = seconds - sum(stages.get(k, 0.0) for k in main_thread)  # writers draining and closing
    sizes = {p.name: p.stat().st_size for p in out.iterdir()}
    return {
        "points": result.n_points,
        "seconds": seconds,
        "voxels": n_voxels,
        "voxels_spilled": spilled,
        "peak_voxels_in_memory": peak_in_memory,
        "bytes": sizes,
        "stages": stages,
        "stage_cpu": result.stage_cpu_seconds,
        "cpu_seconds": cpu_seconds,
    }


def run_phase(name: str, args: argparse.Namespace) -> dict:
    command = [sys.executable, __file__, "--phase", name, "--workdir", str(args.workdir), "--stops", str(args.stops)]
    command += ["--points", str(args.points), "--format", args.format, "--voxel", str(args.voxel)]
    command += ["--layout", args.layout, "--writers", args.writers]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stops", type=int, default=300)
    parser.add_argument("--points", type=int, default=250_000)
    parser.add_argument("--format", choices=["laz", "e57", "ply"], default="laz")
    parser.add_argument("--voxel", type=float, default=0.05, help="voxel size of the map, m")
    parser.add_argument("--layout", choices=["corridor", "rooms"], default="corridor", help="rooms: low overlap")
    parser.add_argument(
        "--writers", choices=["process", "threads"], default="process", help="map.laz and map.e57 written by"
    )
    parser.add_argument("--workdir", type=Path, default=None, help="keep the generated scans here (reused)")
    parser.add_argument("--phase", choices=["floor", "map"], default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.phase is not None:  # a child process: one phase, one JSON line with its own peak RSS
        result = (
            phase_floor(args.workdir, args.stops, args.format)
            if args.phase == "floor"
            else phase_map(args.workdir, args.stops, args.format, args.voxel, args.layout, args.writers)
        )
        # this process's peak plus its largest child's (the writer process): an upper bound of the sum at
        # any moment (the shared-memory blocks count in both)
        result["peak_rss_bytes"] = sum(resource.getrusage(who).ru_maxrss * 1024 for who in _PROCESSES)
        result["child_peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
        children = resource.getrusage(resource.RUSAGE_CHILDREN)
        result["child_cpu_seconds"] = children.ru_utime + children.ru_stime  # the writer process, imports included
        print(json.dumps(result))
        return 0

    temporary = args.workdir is None
    args.workdir = Path(tempfile.mkdtemp(prefix="cpsgraph-bench-map-")) if temporary else args.workdir
    try:
        generate_s = generate(args.workdir, args.stops, args.points, args.format, args.layout)
        floor_before = run_phase("floor", args)
        mapped = run_phase("map", args)
        floor_after = run_phase("floor", args)
    finally:
        if temporary:
            shutil.rmtree(args.workdir, ignore_errors=True)
        else:
            shutil.rmtree(args.workdir / "out", ignore_errors=True)
    floor_s = min(floor_before["seconds"], floor_after["seconds"])
    n = mapped["points"]
    ratio = mapped["seconds"] / floor_s
    peak_gib = mapped["peak_rss_bytes"] / 2**30
    print(
        f"campaign      {args.layout}: {args.stops} stops x {args.points} points = {n / 1e6:.1f} M points "
        f"({args.format} scans; map.laz and map.e57 written by {args.writers})"
    )
    if generate_s:
        print(f"generated     in {generate_s:.0f} s (not timed below)")
    floor_cpu_s = min(floor_before["cpu_seconds"], floor_after["cpu_seconds"])
    print(
        f"floor (read)  {floor_s:.1f} s = {n / floor_s / 1e6:.2f} M points/s "
        f"(runs: {floor_before['seconds']:.1f} s, {floor_after['seconds']:.1f} s; CPU {floor_cpu_s:.1f} s)"
    )
    print(
        f"end to end    {mapped['seconds']:.1f} s = {n / mapped['seconds'] / 1e6:.2f} M points/s "
        f"(read, transform, voxelise, map.laz + map.e57 + map.ply; CPU {mapped['cpu_seconds']:.1f} s)"
    )
    print(
        f"ratio         {ratio:.2f}x the read floor (goal <= {GOAL_RATIO:.1f}x): "
        f"{'met' if ratio <= GOAL_RATIO else 'NOT met'}"
    )
    print(
        f"CPU ratio     {mapped['cpu_seconds'] / floor_cpu_s:.2f}x the floor's CPU time "
        "(the work done, all threads, timed part only; on a loaded machine the steadier figure)"
    )
    print(
        f"cores used    floor {floor_cpu_s / floor_s:.2f}, end to end {mapped['cpu_seconds'] / mapped['seconds']:.2f} "
        f"(CPU / wall: at most 2 on this machine; under another load the wall ratio says little); "
        f"the writer process's CPU {mapped['child_cpu_seconds']:.1f} s"
    )
    print("stages        " + ", ".join(f"{k} {v:.1f} s" for k, v in mapped["stages"].items()))
    print("              (voxelise in a worker thread; laz and e57 in the writer process, overlapping the reading)")
    print("stage CPU     " + ", ".join(f"{k} {v:.1f} s" for k, v in mapped["stage_cpu"].items()))
    print(
        f"voxel map     {mapped['voxels']} voxels of {args.voxel} m; at most {mapped['peak_voxels_in_memory']} "
        f"in memory, {mapped['voxels_spilled']} spilled to disk and merged tile by tile"
    )
    print(
        f"peak memory   {peak_gib:.2f} GiB RSS (goal < {GOAL_PEAK_GIB:.0f} GB): "
        f"{'met' if peak_gib * 2**30 < GOAL_PEAK_GIB * 1e9 else 'NOT met'} "
        f"(this process + the writer process's {mapped['child_peak_rss_bytes'] / 2**30:.2f} GiB)"
    )
    print("outputs       " + ", ".join(f"{k} {v / 1e6:.0f} MB" for k, v in sorted(mapped["bytes"].items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
