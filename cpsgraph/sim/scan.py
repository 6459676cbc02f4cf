"""One simulated yaw-table scan: the scanner model of :mod:`cpsgraph.sensors.laser_scanner` ray-cast in a scene.

What the scan gets wrong, beyond the white range noise of the sensor config (``range_sigma_m``):

* **Range bias** (``range_bias_m``): the SICK LMS200's technical description gives a *systematic*
  error of typ. +-15 mm (mm mode, up to 8 m) besides its statistical error; one value per scanner.
* **Mixed pixels** (``beam_divergence_mrad``): the LMS200's beam is not a line.  A beam whose
  footprint straddles a depth edge returns a range between the two surfaces (Ye & Borenstein,
  "Characterization of a 2-D laser scanner for mobile robot obstacle negotiation", ICRA 2002: the
  LMS200's mixed pixels at edges).  With beams 0.5 deg apart (paper Table 2) a footprint of
  divergence ``delta`` straddles the edge between two neighbours with probability ``delta /
  spacing`` (the spacing of the pair's axis: slit step along the slit, table step across table
  positions); such a beam returns ``w r_near + (1 - w) r_far``, ``w ~ U(0, 1)``, when the gap is
  between ``mixed_pixel_min_gap_m`` and ``mixed_pixel_max_gap_m`` (beyond it the pulse separates
  the echoes).  4.4 mrad (0.25 deg) is *assumed*: SICK's later LMS1xx/5xx manuals give 4.6-15 mrad.
* **Yaw table mechanics** (``axis_offset_m``, ``encoder_sigma_deg``): the LMS200's optical centre
  sits off the table's rotation axis by a vector fixed in the turning table (the mapping assumes it
  on the axis), and the table's encoder reads each position with an error (white per position).
  Both magnitudes are *assumed* (a few mm of mounting tolerance; 0.01 deg for an encoder of ~2^15
  counts per turn): the paper gives none.

The scan is cast once, in float32 (Open3D's precision), with the table effects applied to the rays'
origins and directions; the points are reported through the NOMINAL model (origin on the axis,
nominal table angles), as the real instrument would report them.

Speed (issue 10: a scan within 2x of Open3D's raw ``cast_rays`` on the same rays, measured by
``benchmarks/bench_scanner.py``).  On 2 idle cores the cast (~12 ms for 361 x 720 rays) uses both,
the rest one or two, so the idle machine is the hard case.  Beyond the cast, full resolution, indoor
hall (medians of 28 scans, side by side with the serial code it replaced, load < 0.5): 7.8 ms against
13.8.  The ray table 1.2-1.4 ms (one batched float32 matmul into a reused buffer), mixed pixels 1.2 ms
(was 1.9: the edge finder's neighbour test first, in contiguous passes), then 5.0 ms (was 10.5) for a
pipeline over chunks of returns: a helper thread draws the range noise (2.6 ms of float32 normals, the
largest stage; one generator stream, so one thread) while this thread tests the body box (two float32
comparisons per return against per-ray bounds cached per mount) and writes ray indices, float64 ranges
and points once each.  Same draws, in the same order, as one serial pass: points, ranges, ray indices
and the generator state after a scan are bit for bit those of the serial code (tests/test_scanner.py
compares chunked and whole).
"""

from __future__ import annotations

import logging
import os
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from pydantic import Field

from cpsgraph.config import StrictModel
from cpsgraph.geometry import FloatArray, as_pose_matrix
from cpsgraph.sensors.laser_scanner import BodyMaskConfig, LaserScannerConfig, ScanPoints

logger = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]


class ScannerEffectsConfig(StrictModel):
    """LMS200 and yaw-table effects of the simulated scan; all off by default."""

    range_bias_m: float = Field(0.0, description="systematic range error of this scanner (datasheet: typ. +-15 mm)")
    beam_divergence_mrad: float = Field(0.0, ge=0.0, description="footprint divergence; 0 = no mixed pixels")
    mixed_pixel_min_gap_m: float = Field(0.05, ge=0.0)
    mixed_pixel_max_gap_m: float = Field(2.0, gt=0.0)
    axis_offset_m: Vec3 = Field((0.0, 0.0, 0.0), description="optical centre off the table axis, turning-table frame")
    encoder_sigma_deg: float = Field(0.0, ge=0.0, description="1-sigma table-angle error, white per table position")

    @property
    def table_effects(self) -> bool:
        return bool(self.encoder_sigma_deg or any(self.axis_offset_m))


class RayCaster(Protocol):
    """What :func:`simulate_scan` needs from a scene (``cpsgraph.sim.scene.SceneRaycaster``)."""

    @property
    def frame_origin_xyz(self) -> FloatArray: ...

    def cast_local_rays(self, rays_local_f32: np.ndarray) -> np.ndarray: ...


def grid_shape(config: LaserScannerConfig) -> tuple[int, int]:
    """(table positions, beams per slit) of the ray table, after decimation."""
    n_rays = len(config.directions_scanner())
    n_beams = (
        int(np.floor((config.slit_max_elevation_deg - config.slit_min_elevation_deg) / config.slit_step_deg + 1e-9)) + 1
    )
    n_beams = len(range(0, n_beams, config.decimation))
    return n_rays // n_beams, n_beams


_TABLE: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}


def _ray_table(
    config: LaserScannerConfig, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nominal directions (float64, cached by the sensor module) as a table: (d64, cos e, sin e, psi).

    Row ``k * n_beams + j`` is ``Rz(psi_k) (cos e_j, 0, sin e_j)``, so a ray's world direction is
    ``cos e_j u_k + sin e_j z`` with ``u_k`` the world direction of table angle ``psi_k``: three outer
    products instead of a 260 k x 3 matrix product (cached here, read off the sensor's own table).
    """
    d64 = config.directions_scanner()
    cached = _TABLE.get(id(d64))
    if cached is None or cached[0] is not d64:
        grid = d64.reshape(*shape, 3)
        cos_e, sin_e = grid[0, :, 0].copy(), grid[0, :, 2].copy()  # table angle 0: (cos e, 0, sin e)
        j = int(np.argmax(cos_e))
        psi = np.arctan2(grid[:, j, 1], grid[:, j, 0])
        cached = (d64, cos_e.astype(np.float32), sin_e.astype(np.float32), psi)
        _TABLE[id(d64)] = cached
    return cached


def _table_rays(
    table: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    shape: tuple[int, int],
    T_world_scanner: FloatArray,
    frame_origin_xyz: FloatArray,
    effects: ScannerEffectsConfig,
    rng: np.random.Generator,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 6) float32 rays of the turning table: true origins (raycaster frame) and unit world directions.

    The table really stands at ``psi + eps`` (encoder error) and the optical centre turns with it
    ``axis_offset_m`` off the axis; both only change the 720 per-angle vectors.  Ray ``(k, j)`` is
    ``(1, cos e_j, sin e_j) @ [[o_k, 0], [0, u_k], [0, z]]``: ONE batched float32 matmul writes the
    contiguous (N, 6) table (measured: 0.4 ms against 3.3 ms for per-column strided writes, whose
    origin fill alone took 1.2 ms); ``out`` reuses a buffer (a fresh 6 MB array costs ~1.5 ms of
    page faults per scan).
    """
    _, cos_e, sin_e, psi = table
    n_table, n_beams = shape
    R_ws, t_local = T_world_scanner[:3, :3], T_world_scanner[:3, 3] - frame_origin_xyz
    angle = (
        psi + np.deg2rad(effects.encoder_sigma_deg) * rng.standard_normal(n_table) if effects.encoder_sigma_deg else psi
    )
    c, s = np.cos(angle), np.sin(angle)
    blocks = np.zeros((n_table, 3, 6), dtype=np.float32)  # per table angle: rows (origin, u_k, z)
    blocks[:, 1, 3:] = np.column_stack([c, s, np.zeros(n_table)]) @ R_ws.T
    blocks[:, 2, 3:] = R_ws[:, 2]
    off = np.asarray(effects.axis_offset_m, float)
    if any(off):
        origin_scanner = np.column_stack([c * off[0] - s * off[1], s * off[0] + c * off[1], np.full(n_table, off[2])])
        blocks[:, 0, :3] = origin_scanner @ R_ws.T + t_local
    else:
        blocks[:, 0, :3] = t_local
    weights = np.column_stack([np.ones(n_beams, np.float32), cos_e, sin_e])  # (n_beams, 3)
    if out is None or out.shape != (n_table * n_beams, 6) or out.dtype != np.float32:
        out = np.empty((n_table * n_beams, 6), dtype=np.float32)
    np.matmul(weights[None], blocks, out=out.reshape(n_table, n_beams, 6))
    return out


_BUFFERS = threading.local()  # per thread: the scan's ray table, rewritten by every scan


def _ray_buffer(n_rays: int) -> np.ndarray | None:
    buffer = getattr(_BUFFERS, "rays", None)
    return buffer if buffer is not None and len(buffer) == n_rays else None


@dataclass(frozen=True)
class _BodyBox:
    """Per ray of the direction table, the range interval in which its return lies inside the body box.

    In the nominal model a return is the point ``r d`` of the scanner frame, ``t + r R d`` of the
    body: inside the box exactly for ``r`` in the slab interval ``[r_in, r_out]`` of its ray (a
    ray meets a convex box in one interval; empty: ``+inf, -inf``), so the mask is two comparisons
    per return instead of a rotated point and six (8 + 4 ms at full resolution, measured).  Dense
    over the table: a chunk of returns reads its rays' bounds as a slice when every ray returned.
    """

    r_in_m: np.ndarray
    r_out_m: np.ndarray
    r_in_f32: np.ndarray  # the least float32 >= r_in_m: for a float32 r, r >= r_in_m exactly when r >= r_in_f32
    r_out_f32: np.ndarray  # the greatest float32 <= r_out_m

    def kept(self, ranges: np.ndarray, rays: slice | np.ndarray, quantum_m: float) -> np.ndarray | None:
        """Indices into ``ranges`` (measured, float32, of the rays ``rays``) outside the box; None: all of them."""
        if quantum_m > 0.0:  # the instrument's rounded ranges against the float64 intervals
            r, r_in, r_out = _metres(ranges, quantum_m), self.r_in_m, self.r_out_m
        else:  # the float64 test on float32 ranges, exactly
            r, r_in, r_out = ranges, self.r_in_f32, self.r_out_f32
        if isinstance(rays, slice):
            r_in, r_out = r_in[rays], r_out[rays]
        else:
            r_in, r_out = np.take(r_in, rays), np.take(r_out, rays)
        keep = np.less(r, r_in)  # not in [r_in, r_out]: ranges and bounds are never nan
        keep |= np.greater(r, r_out)
        kept = np.flatnonzero(keep)
        return None if len(kept) == len(keep) else kept


def _float32_bounds(r_in_m: np.ndarray, r_out_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Float32 bounds that keep the float64 interval test of float32 ranges exact (no conversion per scan)."""
    with np.errstate(over="ignore"):  # a near-parallel face: |r| > 3.4e38 m becomes +-inf, then the largest float32
        r_in, r_out = r_in_m.astype(np.float32), r_out_m.astype(np.float32)
    up, down = r_in < r_in_m, r_out > r_out_m
    r_in[up] = np.nextafter(r_in[up], np.float32(np.inf))
    r_out[down] = np.nextafter(r_out[down], np.float32(-np.inf))
    return r_in, r_out


_MASKS: dict[tuple, tuple[np.ndarray, _BodyBox]] = {}


def _body_box(d64: np.ndarray, T_body_scanner: FloatArray, box: BodyMaskConfig) -> _BodyBox:
    lo, hi = np.asarray(box.min_xyz_m, float), np.asarray(box.max_xyz_m, float)
    key = (id(d64), T_body_scanner.tobytes(), lo.tobytes(), hi.tobytes())
    cached = _MASKS.get(key)
    if cached is not None and cached[0] is d64:
        return cached[1]
    R, t = T_body_scanner[:3, :3], T_body_scanner[:3, 3]
    d_body = d64 @ R.T
    r_in = np.full(len(d64), -np.inf)
    r_out = np.full(len(d64), np.inf)
    for axis in range(3):
        v = d_body[:, axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (lo[axis] - t[axis]) / v, (hi[axis] - t[axis]) / v
        parallel = v == 0.0
        outside = parallel & ((t[axis] < lo[axis]) | (t[axis] > hi[axis]))
        a = np.where(parallel, np.where(outside, np.inf, -np.inf), a)
        b = np.where(parallel, np.where(outside, -np.inf, np.inf), b)
        np.maximum(r_in, np.minimum(a, b), out=r_in)
        np.minimum(r_out, np.maximum(a, b), out=r_out)
    missed = ~((r_in <= r_out) & (r_out >= 0.0))  # a measured range is never negative
    r_in[missed], r_out[missed] = np.inf, -np.inf
    body_box = _BodyBox(r_in, r_out, *_float32_bounds(r_in, r_out))
    if len(_MASKS) >= 4:  # a few mounts per process (6 bytes x 4 per ray each); never grow without bound
        _MASKS.clear()
    _MASKS[key] = (d64, body_box)
    return body_box


def _edges(grid: np.ndarray, axis: int, effects: ScannerEffectsConfig) -> np.ndarray:
    """Flat indices of the neighbour pairs along ``axis`` of ``grid`` that cross a depth DISCONTINUITY.

    Indices into the pairs' own array: ``grid[:, :-1]`` for axis 1 (along the slit), ``grid[:-1, :]``
    for axis 0 (across table positions).  A jump of min-max gap that is also 4x the neighbouring steps
    on both sides: a continuous surface seen at grazing incidence has large but smooth steps and is
    not an edge.  A pair next to a miss (inf - inf = nan) is not an edge either.

    The neighbour test runs first, on every pair, in contiguous float32 passes over the flat grid:
    pair ``p`` is ``(p, p + step)``, its gap sits between -1 pads (a border pair has one neighbour:
    ``gap > 4 max(-1, other)``; along the slit the row-crossing pairs are pads too).  The gap band
    then only on its few candidates (~500 along the slit in the hall, where the band alone passes
    76 k pairs of the grazing floor).  Measured at full resolution: 0.5 + 0.3 ms against 1.1 + 0.6 ms
    for the band first on strided views; the same pairs, bit for bit.
    """
    mid = 0.5 * (effects.mixed_pixel_min_gap_m + effects.mixed_pixel_max_gap_m)
    half = 0.5 * (effects.mixed_pixel_max_gap_m - effects.mixed_pixel_min_gap_m)
    rows, cols = grid.shape
    if (cols if axis == 1 else rows) < 2:
        return np.zeros(0, dtype=np.intp)
    flat = np.ascontiguousarray(grid, dtype=np.float32).reshape(-1)
    n, step = len(flat), 1 if axis == 1 else cols
    padded = np.empty(n + step, dtype=np.float32)  # step pads, the n - step pairs, step pads
    padded[:step] = padded[n:] = -1.0
    gap = padded[step:n]
    with np.errstate(invalid="ignore"):
        np.subtract(flat[:-step], flat[step:], out=gap)
        np.abs(gap, out=gap)
        if axis == 1:
            gap[cols - 1 :: cols] = -1.0  # (k, last beam) - (k + 1, first beam): not a pair
        neighbour = np.maximum(padded[: n - step], padded[2 * step :])
        neighbour *= 4.0
        candidate = np.flatnonzero(gap > neighbour)
        band = np.take(gap, candidate) - mid
        np.abs(band, out=band)
        edge = candidate[band < half]  # a row-crossing pad: |-1 - mid| >= half
    return edge - edge // cols if axis == 1 else edge  # (k, j) of the flat grid -> k (cols - 1) + j


def _mix_edges(
    ranges: np.ndarray,
    shape: tuple[int, int],
    effects: ScannerEffectsConfig,
    spacing_rad: FloatArray,
    rng: np.random.Generator,
) -> None:
    """Mixed pixels, in place: neighbours across a depth edge (along the slit and across table positions).

    ``spacing_rad``: (table step, slit step) after decimation; a footprint straddles the edge between
    two neighbours with probability divergence / their spacing.
    """
    grid = ranges.reshape(shape)
    for axis in (1, 0):
        p = min(1.0, 1e-3 * effects.beam_divergence_mrad / float(spacing_rad[axis]))
        a = grid[:, :-1] if axis == 1 else grid[:-1, :]  # the pairs' first beams
        edge = _edges(grid, axis, effects)
        edge = edge[rng.random(len(edge)) < p]
        if not len(edge):
            continue
        ia, ib = np.unravel_index(edge, a.shape)
        ja, jb = (ia, ib + 1) if axis == 1 else (ia + 1, ib)
        w = rng.random(len(edge)).astype(np.float32)
        mixed = w * grid[ia, ib] + (1 - w) * grid[ja, jb]
        first = rng.random(len(edge)) < 0.5  # which of the two beams straddles the edge
        grid[ia[first], ib[first]] = mixed[first]
        grid[ja[~first], jb[~first]] = mixed[~first]


_WORKERS: dict[int, ThreadPoolExecutor] = {}


def _worker() -> ThreadPoolExecutor:
    """This process's helper thread (numpy releases the GIL in its random fills)."""
    pid = os.getpid()
    pool = _WORKERS.get(pid)
    if pool is None:
        _WORKERS.clear()  # a forked child's copy of its parent's pool has no thread behind it
        pool = _WORKERS[pid] = ThreadPoolExecutor(1, thread_name_prefix="cpsgraph-scan")
    return pool


def _range_noise(rng: np.random.Generator, n: int, sigma_m: float) -> np.ndarray:
    noise = rng.standard_normal(n, dtype=np.float32)
    noise *= sigma_m
    return noise


def _measure(chunk: np.ndarray, rng: np.random.Generator, sigma_m: float, bias_m: float) -> None:
    """True ranges to measured ones, in place: range noise (one float32 normal per return), then the bias."""
    if sigma_m > 0.0:
        chunk += _range_noise(rng, len(chunk), sigma_m)
    if bias_m:
        chunk += bias_m


def _measure_chunks(
    true_range_m: np.ndarray,
    ray_index: np.ndarray | None,
    chunks: list[tuple[int, int]],
    rng: np.random.Generator,
    sigma_m: float,
    bias_m: float,
    done: queue.SimpleQueue,
) -> None:
    """The helper thread's part of the range pipeline: the returns' ranges, then chunk after chunk measured.

    Puts the ranges array, then the end of each chunk once it is measured (the draws of one call
    for all chunks: the fill is sequential), or the error that stopped it.
    """
    try:
        # np.take: ~10x faster than fancy indexing here
        ranges_f32 = true_range_m.copy() if ray_index is None else np.take(true_range_m, ray_index)
        done.put(ranges_f32)
        for lo, hi in chunks:
            _measure(ranges_f32[lo:hi], rng, sigma_m, bias_m)
            done.put(hi)
    except BaseException as error:  # noqa: BLE001 - handed to the consumer, which raises it
        done.put(error)


def _next(done: queue.SimpleQueue) -> Any:
    item = done.get()
    if isinstance(item, BaseException):
        raise item
    return item


CHUNK_RETURNS = 32768  # returns per chunk of the range pipeline (~0.8 MB of points, in the core's L2)


def _chunks(n_returned: int) -> list[tuple[int, int]]:
    """Consecutive (lo, hi) positions of the returns: half a chunk first (less to wait for), then full ones."""
    bounds = [0, *range(min(CHUNK_RETURNS // 2, n_returned), n_returned, CHUNK_RETURNS), n_returned]
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def simulate_scan(
    raycaster: RayCaster,
    T_world_body: Any,
    config: LaserScannerConfig,
    rng: np.random.Generator,
    effects: ScannerEffectsConfig | None = None,
) -> ScanPoints:
    """Simulate one full yaw-table scan from a static body pose (one batched float32 ray cast).

    The draws, in this order: encoder errors, mixed pixels (per axis: which pairs, weights, sides),
    range noise (one float32 normal per return, in ray order).
    """
    effects = effects or ScannerEffectsConfig()
    T_world_body = as_pose_matrix(T_world_body)
    T_body_scanner = config.T_body_scanner
    T_world_scanner = T_world_body @ T_body_scanner
    shape = grid_shape(config)
    table = _ray_table(config, shape)
    d64 = table[0]
    rays = _table_rays(
        table, shape, T_world_scanner, raycaster.frame_origin_xyz, effects, rng, out=_ray_buffer(len(d64))
    )
    _BUFFERS.rays = rays  # the cast is done with it before the next scan of this thread rewrites it
    true_range_m = raycaster.cast_local_rays(rays)
    if effects.beam_divergence_mrad > 0:
        spacing_rad = np.deg2rad([config.table_step_deg, config.slit_step_deg]) * config.decimation
        _mix_edges(true_range_m, shape, effects, spacing_rad, rng)

    returned = (true_range_m >= config.min_range_m) & (true_range_m <= config.max_range_m)
    n_returned = int(np.count_nonzero(returned))
    # a closed room: a return's position is its ray
    ray_index = None if n_returned == len(returned) else np.flatnonzero(returned)
    chunks = _chunks(n_returned)
    sigma_m, bias_m = config.range_sigma_m, effects.range_bias_m
    # The range pipeline: the helper thread draws the noise chunk after chunk (compute-bound: 2.6 ms
    # for 260 k returns) while this thread masks and forms the points of the chunks measured
    # (memory-bound, ~3 ms); nothing else draws meanwhile.  Measured ranges and points: the same.
    # A single chunk or no noise: the same producer runs first, in this thread.
    done: queue.SimpleQueue = queue.SimpleQueue()
    args = (true_range_m, ray_index, chunks, rng, sigma_m, bias_m, done)
    job = _worker().submit(_measure_chunks, *args) if sigma_m > 0.0 and len(chunks) > 1 else None
    if job is None:
        _measure_chunks(*args)
    try:
        box = config.body_mask
        body = None if box is None else _body_box(d64, T_body_scanner, box)
        out = _Returns(n_returned, d64, ray_index, config.range_quantisation_m)
        ranges_f32 = _next(done)
        for lo, hi in chunks:
            _next(done)  # this chunk is measured
            chunk_rays = slice(lo, hi) if ray_index is None else ray_index[lo:hi]
            kept = None if body is None else body.kept(ranges_f32[lo:hi], chunk_rays, out.quantum_m)
            out.add(lo, hi, ranges_f32, kept)
    finally:
        if job is not None:
            job.result()  # the generator is the caller's again only once every chunk is drawn
    ray_index, ranges_m, points_scanner_xyz = out.arrays()

    if len(points_scanner_xyz) == 0:
        logger.warning(
            "scan from %s returned no points (nothing within %.2f-%.1f m outside the body mask)",
            np.round(T_world_body[:3, 3], 3).tolist(),
            config.min_range_m,
            config.max_range_m,
        )
    logger.debug("scan: %d rays, %d points", len(d64), len(points_scanner_xyz))
    return ScanPoints(points_scanner_xyz, T_body_scanner, ranges_m, ray_index, len(d64))


def _metres(ranges_f32: np.ndarray, quantum_m: float) -> np.ndarray:
    """Float64 ranges (float32 holds 80 m to 5 um, the cast's own precision), rounded to ``quantum_m`` if > 0."""
    ranges_m = ranges_f32.astype(np.float64)
    if quantum_m > 0.0:
        ranges_m = np.round(ranges_m / quantum_m) * quantum_m
    return ranges_m


class _Returns:
    """The scan's outputs, written chunk by chunk: ray indices, float64 ranges and the nominal points ``r d``.

    Allocated for every return and shrunk in place at the end (the body mask drops ~20 % at full
    resolution): one pass over each output, while its chunk is still in cache.
    """

    def __init__(self, n_returned: int, d64: np.ndarray, ray_index: np.ndarray | None, quantum_m: float) -> None:
        self.d64, self.ray_index, self.quantum_m = d64, ray_index, quantum_m
        self._rays = np.empty(n_returned, dtype=np.intp)
        self._ranges_m = np.empty(n_returned)
        self._points = np.empty((n_returned, 3))
        self._n = 0

    def add(self, lo: int, hi: int, ranges_f32: np.ndarray, kept: np.ndarray | None) -> None:
        """The returns at positions ``lo:hi``, or only those ``kept`` (sorted indices into the chunk)."""
        n, m = self._n, hi - lo if kept is None else len(kept)
        rays, ranges_m, points = self._rays[n : n + m], self._ranges_m[n : n + m], self._points[n : n + m]
        if kept is None:
            rays[:] = np.arange(lo, hi) if self.ray_index is None else self.ray_index[lo:hi]
            ranges_m[:] = ranges_f32[lo:hi]  # float32 -> float64, exact
        else:
            if self.ray_index is None:
                np.add(kept, lo, out=rays)
            else:
                np.take(self.ray_index[lo:hi], kept, out=rays, mode="clip")
            ranges_m[:] = np.take(ranges_f32[lo:hi], kept)
        if self.quantum_m > 0.0:
            np.divide(ranges_m, self.quantum_m, out=ranges_m)
            np.round(ranges_m, out=ranges_m)
            np.multiply(ranges_m, self.quantum_m, out=ranges_m)
        np.take(self.d64, rays, axis=0, out=points, mode="clip")  # the nominal model: origin on the axis
        np.multiply(points.T, ranges_m, out=points.T, order="C")  # ("clip": valid indices; "raise" buffers out)
        self._n = n + m

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._n < len(self._rays):  # no view of them is alive: realloc shrinks them where they are
            self._rays.resize(self._n, refcheck=False)
            self._ranges_m.resize(self._n, refcheck=False)
            self._points.resize((self._n, 3), refcheck=False)
        return self._rays, self._ranges_m, self._points
