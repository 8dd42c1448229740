"""Search strategies over line segments: the thesis' exhaustive grids, coarse-to-fine, local refinement.

A candidate line is a :class:`Line` (centre of the segment in mm, unit
direction, mean intensity). All searches evaluate the Radon transform through
a :class:`~echoguide.track.radon.RadonSampler`.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from echoguide import geometry
from echoguide.track import _search_kernels as _sk
from echoguide.track.radon import RadonSampler

__all__ = ["Line", "hemisphere_directions", "thesis_directions", "perturbation_basis", "refine_line",
           "coarse_candidates", "local_candidates", "ridge_contrast", "exhaustive_grid_search", "fit_ridge_line", "non_maximum_suppression", "line_distance_mm"]


@dataclass(frozen=True)
class Line:
    """A segment of the Radon parameter space: centre (mm, us), unit direction, mean intensity."""

    center_mm: np.ndarray
    direction: np.ndarray
    value: float


def _norm(v: np.ndarray) -> float:
    """``np.linalg.norm`` of one 3-vector, bit for bit, in one call instead of eight (hot path)."""
    return math.sqrt(v.dot(v))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, bit for bit (the same products and differences), without its
    dozen Python-level calls (hot path)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def hemisphere_directions(spacing_deg: float) -> np.ndarray:
    """Nearly uniform unit directions on the z >= 0 hemisphere (Fibonacci lattice), (N, 3).

    N is chosen so neighbouring directions are about ``spacing_deg`` apart;
    an undirected line has exactly one representative (up to the equator).
    """
    cell = math.radians(spacing_deg) ** 2
    n = max(8, int(round(2 * math.pi / cell)))
    k = np.arange(n) + 0.5
    z = k / n  # uniform in z on (0, 1): uniform area on the hemisphere
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def thesis_directions(step_deg: float = 10.0) -> np.ndarray:
    """The thesis' angular grid: theta and phi of Eq. 3.10 each over [0, 180) degrees in ``step_deg``."""
    t = np.radians(np.arange(0.0, 180.0, step_deg))
    tt, pp = np.meshgrid(t, t - math.pi / 2, indexing="ij")  # phi over [-90, 90): the same 180-degree span
    return geometry.direction_from_angles(tt.ravel(), pp.ravel())


def perturbation_basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``direction``: :func:`echoguide.geometry.roll_reference`
    (toward the probe, and across), without its input validation (hot path, trusted input)."""
    d = np.asarray(direction, dtype=float)
    dx, dy, dz = float(d[0]), float(d[1]), float(d[2])
    # up = (0, 0, -1): e1 = up - (d . up) d, written out for one vector (the batched version costs
    # ~25 us a call, and trackers call this a dozen times per volume)
    e1x, e1y, e1z = dz * dx, dz * dy, dz * dz - 1.0
    n1 = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    if n1 < 1e-6:
        e1, e2 = perturbation_bases(d[None])
        return e1[0], e2[0]
    e1x, e1y, e1z = e1x / n1, e1y / n1, e1z / n1
    return (np.array([e1x, e1y, e1z]),
            np.array([dy * e1z - dz * e1y, dz * e1x - dx * e1z, dx * e1y - dy * e1x]))


def perturbation_bases(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`perturbation_basis` for (N, 3) unit directions: (e1, e2), each (N, 3)."""
    d = np.asarray(directions, dtype=float)
    up = np.array([0.0, 0.0, -1.0])
    e1 = up[None] - (d @ up)[:, None] * d
    n1 = np.linalg.norm(e1, axis=1)
    degenerate = n1 < 1e-6
    if degenerate.any():
        x = np.array([1.0, 0.0, 0.0])
        e1[degenerate] = x[None] - (d[degenerate] @ x)[:, None] * d[degenerate]
        n1[degenerate] = np.linalg.norm(e1[degenerate], axis=1)
    e1 /= n1[:, None]
    # d x e1, written out: np.cross costs ~40 us a call, and this runs thousands of times per volume
    e2 = np.empty_like(e1)
    e2[:, 0] = d[:, 1] * e1[:, 2] - d[:, 2] * e1[:, 1]
    e2[:, 1] = d[:, 2] * e1[:, 0] - d[:, 0] * e1[:, 2]
    e2[:, 2] = d[:, 0] * e1[:, 1] - d[:, 1] * e1[:, 0]
    return e1, e2


def _parabolic_offset(fm: float, f0: float, fp: float) -> float:
    den = fm - 2.0 * f0 + fp
    if den >= 0:  # not a maximum
        return 0.0
    return float(np.clip(0.5 * (fm - fp) / den, -0.5, 0.5))


def refine_line(sampler: RadonSampler, line: Line, length_mm: float, levels, *, step_mm: float = 0.5,
                subvoxel: bool = True) -> Line:
    """Local 4-DOF search (two offsets across the line, two tilts) from ``line``, coarse to fine.

    ``levels`` is a sequence of ``(offset_step_mm, tilt_step_deg, n_side, use_coarse)``: each level
    evaluates the (2 n_side + 1)^4 grid around the current best (on the pooled
    volume if ``use_coarse``) and moves there. After the last level the
    maximum is refined to sub-step precision by a parabola through its
    neighbours on each of the four axes.
    """
    c = np.asarray(line.center_mm, dtype=float)
    d = np.asarray(line.direction, dtype=float)
    best_val = line.value
    last = None
    for off_mm, tilt_deg, n_side, use_coarse in levels:
        s = sampler.coarse() if use_coarse else sampler
        e1, e2 = perturbation_basis(d)
        grid, grid_f = _refine_grid(n_side)  # (o1, o2, t1, t2)
        t = math.tan(math.radians(tilt_deg))
        centers, dirs = _perturbed(c, d, e1, e2, off_mm, t, grid_f)
        vals = s.segment_means(centers, dirs, length_mm, step_mm if not use_coarse else 2 * step_mm)
        b = int(np.argmax(vals))
        last = (c, d, e1, e2, off_mm, t, grid, vals, b, n_side, use_coarse)
        c, d, best_val = centers[b], dirs[b], float(vals[b])
    if subvoxel and last is not None:
        c0, d0, e1, e2, off_mm, t, grid, vals, b, n_side, use_coarse = last
        g = grid[b]
        if not use_coarse and np.all(np.abs(g) < n_side):
            width = 2 * n_side + 1
            flat = lambda q: int(np.ravel_multi_index(tuple(q + n_side), (width,) * 4))  # noqa: E731
            delta = np.zeros(4)
            for ax in range(4):
                lo, hi = g.copy(), g.copy()
                lo[ax] -= 1
                hi[ax] += 1
                delta[ax] = _parabolic_offset(vals[flat(lo)], vals[b], vals[flat(hi)])
            cs, ds = _perturbed(c0, d0, e1, e2, off_mm, t, (g + delta)[None].astype(float))
            v = float(sampler.segment_means(cs, ds, length_mm, step_mm)[0])
            if v >= best_val - 1e-9 * abs(best_val):
                c, d, best_val = cs[0], ds[0], v
    return Line(c, d, best_val)


@functools.lru_cache(maxsize=8)
def _refine_grid(n_side: int) -> tuple[np.ndarray, np.ndarray]:
    """The (2 n_side + 1)^4 offsets of a :func:`refine_line` level, int64 and float (read-only, cached)."""
    r = np.arange(-n_side, n_side + 1)
    grid = np.array(list(itertools.product(r, r, r, r)), dtype=np.int64)
    grid_f = grid.astype(float)
    grid.setflags(write=False)
    grid_f.setflags(write=False)
    return grid, grid_f


def _perturbed(c, d, e1, e2, off_mm, tan_tilt, grid):
    """Centres and unit directions for grid rows (o1, o2, t1, t2) around (c, d)."""
    centers = c[None] + off_mm * (grid[:, 0:1] * e1[None] + grid[:, 1:2] * e2[None])
    dirs = d[None] + tan_tilt * (grid[:, 2:3] * e1[None] + grid[:, 3:4] * e2[None])
    dirs /= np.sqrt(np.add.reduce(dirs * dirs, axis=1, keepdims=True))  # np.linalg.norm, fewer calls
    return centers, dirs


@functools.lru_cache(maxsize=8)
def _local_grid(n_offset: int, n_tilt: int) -> np.ndarray:
    """Rows (o1, o2, t1, t2) of :func:`local_candidates`: a disc of offsets x a cone of tilts (read-only, cached)."""
    ro, rt = np.arange(-n_offset, n_offset + 1), np.arange(-n_tilt, n_tilt + 1)
    offs = np.array([(a, b) for a in ro for b in ro if a * a + b * b <= n_offset * n_offset + 1e-9], dtype=float)
    tilts = np.array([(a, b) for a in rt for b in rt if a * a + b * b <= n_tilt * n_tilt + 1e-9], dtype=float)
    grid = np.concatenate([np.repeat(offs, len(tilts), axis=0), np.tile(tilts, (len(offs), 1))], axis=1)
    grid.setflags(write=False)
    return grid


def local_candidates(sampler: RadonSampler, line: Line, length_mm: float, *, offset_mm: float, tilt_deg: float,
                     offset_step_mm: float = 1.2, tilt_step_deg: float = 4.0, max_keep: int = 3,
                     ridge_offset_mm: float = 2.5, brightest: int = 300, step_mm: float = 1.0) -> list[Line]:
    """A wide local search around ``line`` on the pooled volume, ranked by ridge contrast (tracking fallback).

    Every line of a 4-D grid around ``line`` is evaluated: its centre moved
    across the line within a disc of radius ``offset_mm`` (steps of
    ``offset_step_mm`` along the two :func:`perturbation_basis` vectors), its
    direction tilted within a cone of ``tilt_deg`` (steps of ``tilt_step_deg``).
    The ``brightest`` lines are ranked by :func:`ridge_contrast` (side lines
    ``ridge_offset_mm`` away), as in :func:`coarse_candidates`, so that bright
    tissue near the line does not crowd out a shaft; the ``max_keep``
    strongest distinct lines (non-maximum suppression) are returned, valued
    by their mean intensity on the pooled volume. Refine them with
    :func:`refine_line`. Pool only around the search region first
    (:meth:`RadonSampler.restrict_coarse`).
    """
    coarse = sampler.coarse()
    c = np.asarray(line.center_mm, dtype=float)
    d = np.asarray(line.direction, dtype=float)
    e1, e2 = perturbation_basis(d)
    grid = _local_grid(max(1, math.ceil(offset_mm / offset_step_mm - 1e-9)),
                       max(1, math.ceil(tilt_deg / tilt_step_deg - 1e-9)))
    centers, dirs = _perturbed(c, d, e1, e2, offset_step_mm, math.tan(math.radians(tilt_step_deg)), grid)
    vals = coarse.segment_means(centers, dirs, length_mm, step_mm)
    if len(vals) > brightest:
        top = np.argpartition(vals, len(vals) - brightest)[len(vals) - brightest:]
        centers, dirs, vals = centers[top], dirs[top], vals[top]
    ridge = ridge_contrast(coarse, centers, dirs, vals, length_mm, offset_mm=ridge_offset_mm, step_mm=step_mm)
    lines = [Line(centers[p], dirs[p], float(ridge[p])) for p in np.argsort(-ridge)[: 20 * max_keep]]
    kept = non_maximum_suppression(lines, max_keep=max_keep, angle_deg=2 * tilt_step_deg,
                                   distance_mm=2 * offset_step_mm)
    return [Line(k.center_mm, k.direction, float(coarse.segment_means(k.center_mm[None], k.direction[None],
                                                                       length_mm, step_mm)[0])) for k in kept]


def line_distance_mm(a: Line, b: Line) -> float:
    """Distance from b's centre to line a (mm)."""
    v = b.center_mm - a.center_mm
    return _norm(v - np.dot(v, a.direction) * a.direction)


def non_maximum_suppression(lines: list[Line], *, max_keep: int, angle_deg: float = 12.0,
                            distance_mm: float = 4.0) -> list[Line]:
    """Keep the strongest lines, dropping any within ``angle_deg`` and ``distance_mm`` of a kept one."""
    kept: list[Line] = []
    cos_tol = math.cos(math.radians(angle_deg))
    for ln in sorted(lines, key=lambda x: -x.value):
        if all(abs(np.dot(ln.direction, k.direction)) < cos_tol or line_distance_mm(k, ln) > distance_mm
               for k in kept):
            kept.append(ln)
            if len(kept) >= max_keep:
                break
    return kept


def coarse_candidates(sampler: RadonSampler, length_mm: float, *, spacing_deg: float = 10.0,
                      max_positions: int = 7200, refine_positions: int = 400, grid_step: int = 2,
                      max_keep: int = 6, ridge_offset_mm: float = 2.5, center_mm: np.ndarray | None = None,
                      radius_mm: float | None = None, ridge_offset_across_mm: float | None = None,
                      phases: int = 1) -> list[Line]:
    """Coarse stage of detection on the pooled volume, in two passes, ranked by ridge contrast.

    Positions are every ``grid_step`` pooled voxels (4 original voxels, finer
    than the thesis' 5) brighter than the pooled volume's median (at most
    ``max_positions``, the brightest). Pass 1 evaluates a 2 x ``spacing_deg``
    hemisphere lattice at every position and scores each position by the
    :func:`ridge_contrast` of its two best directions; pass 2 evaluates the
    full ``spacing_deg`` lattice at the ``refine_positions`` best positions
    and scores their three best directions the same way. Ranking by ridge
    contrast, not brightness, keeps bright tissue (myocardium, the tank's mat)
    from crowding the instrument out. Returns the strongest distinct lines
    (non-maximum suppression), valued by their mean intensity.

    ``center_mm`` (3,) and ``radius_mm`` (mm), both given or both None: only
    positions within ``radius_mm`` of ``center_mm`` (us frame) are searched (a
    region of interest; the median is then the region's). Pool only around it
    first (:meth:`RadonSampler.restrict_coarse`) to save the rest.
    ``ridge_offset_across_mm`` (mm, default ``ridge_offset_mm``): offset of the ridge
    contrast's side lines across the line (see :func:`ridge_contrast`).
    ``phases``: 1, the position grid from the pooled volume's first voxel; 2, also the grid shifted by
    ``grid_step // 2`` pooled voxels along every axis (a body-centred lattice; ``grid_step`` must then be
    at least 2), with ``max_positions`` and ``refine_positions`` doubled and pooled over both grids.
    Which positions fall near a shaft depends on where the grid is anchored; the second phase brings the
    worst distance from an axis-aligned line to the nearest position from 0.71 to 0.5 grid steps (lines
    along a lattice diagonal gain nothing); on the physics set it found one more shaft and lowered the
    angle error (2026-12-25). Detection still depends on how the voxel array is stored: the same volume
    with two of its axes reversed gives other candidates, and can be lost where the original is found
    (measured on the physics set with either phase count).
    """
    if phases not in (1, 2):
        raise ValueError(f"phases must be 1 or 2, got {phases}")
    if phases == 2 and grid_step < 2:
        raise ValueError(f"phases=2 needs grid_step >= 2, got {grid_step}")
    coarse = sampler.coarse()
    offsets = [(0, 0, 0)] + ([(grid_step // 2,) * 3] if phases == 2 else [])
    flats, ijks = [], []
    for o in offsets:
        sub = coarse.voxels[o[2]::grid_step, o[1]::grid_step, o[0]::grid_step]
        k, j, i = np.unravel_index(np.arange(sub.size), sub.shape)
        flats.append(sub.ravel())
        ijks.append(np.stack([i, j, k], axis=1) * grid_step + np.asarray(o))
    flat, ijk_all = np.concatenate(flats), np.concatenate(ijks)
    us_from_ijk = np.linalg.inv(coarse.ijk_from_us)
    if (center_mm is None) != (radius_mm is None):
        raise ValueError("center_mm and radius_mm go together")
    if center_mm is not None:
        pos = ijk_all.astype(float) @ us_from_ijk[:3, :3].T + us_from_ijk[:3, 3]
        inside = np.flatnonzero(np.sum((pos - np.asarray(center_mm, dtype=float)[None]) ** 2, axis=1)
                                <= float(radius_mm) ** 2)
        if inside.size == 0:
            return []
        bright = inside[flat[inside] > max(float(np.median(flat[inside])), 0.0)]
    else:
        bright = np.flatnonzero(flat > max(float(np.median(flat)), 0.0))
    if bright.size == 0:
        return []
    n_max = max_positions * len(offsets)
    if bright.size > n_max:
        bright = bright[np.argpartition(flat[bright], bright.size - n_max)[bright.size - n_max:]]
    centers = ijk_all[bright].astype(float) @ us_from_ijk[:3, :3].T + us_from_ijk[:3, 3]

    def best_ridges(cents, dirs, n_best, step_mm):
        vals = coarse.segment_means_grid(cents, dirs, length_mm, step_mm)
        top = np.argsort(-vals, axis=1)[:, :n_best]
        cand_dirs = dirs[top].reshape(-1, 3)
        cand_vals = np.take_along_axis(vals, top, axis=1).ravel()
        ridge = ridge_contrast(coarse, np.repeat(cents, n_best, axis=0), cand_dirs, cand_vals, length_mm,
                               offset_mm=ridge_offset_mm, step_mm=step_mm,
                               offset_across_mm=ridge_offset_across_mm).reshape(len(cents), n_best)
        b = np.argmax(ridge, axis=1)
        return ridge[np.arange(len(cents)), b], cand_dirs.reshape(len(cents), n_best, 3)[np.arange(len(cents)), b]

    ridge1, _ = best_ridges(centers, hemisphere_directions(2 * spacing_deg), 2, 2.5)
    keep = np.argsort(-ridge1)[:refine_positions * len(offsets)]
    centers = centers[keep]
    ridge, dirs = best_ridges(centers, hemisphere_directions(spacing_deg), 3, 1.5)
    order = np.argsort(-ridge)[: 20 * max_keep]
    lines = [Line(centers[p], dirs[p], float(ridge[p])) for p in order]
    kept = non_maximum_suppression(lines, max_keep=max_keep)
    # report the Radon value (mean intensity); the ranking used the ridge contrast
    return [Line(k.center_mm, k.direction, float(coarse.segment_means(k.center_mm[None], k.direction[None],
                                                                        length_mm, 1.5)[0])) for k in kept]


def ridge_contrast(sampler: RadonSampler, centers: np.ndarray, directions: np.ndarray, values: np.ndarray,
                   length_mm: float, *, offset_mm: float = 2.5, step_mm: float = 1.5,
                   offset_across_mm: float | None = None, behind: bool = True, bases=None,
                   field_only: bool = False) -> np.ndarray:
    """Line value minus the brightest of the four parallel lines ``offset_mm`` away, (N,).

    An instrument is a ridge: parallel lines beside it are dark. A plate of
    tissue (a wall, the tank's mat) is bright beside itself in its own plane,
    so its ridge contrast is near zero whatever its brightness.
    ``offset_across_mm`` (mm, default ``offset_mm``) moves the two side lines
    across the line (the second :func:`perturbation_basis` vector; the first
    points toward the probe) to that distance instead: a thin line is sharp
    along the beam but as wide as the lateral / elevation beam across it.
    ``behind=False`` leaves out the line behind (away from the probe): an instrument's acoustic shadow
    or its reverberation tail lies there, whatever the instrument is. ``bases``: the (e1, e2) vectors
    (N, 3) each, e1 toward the probe (default: :func:`perturbation_bases`, toward -z). ``field_only``: where a side
    line lies mostly outside the volume's box or field of view, the ridge is not shown there (-inf).
    """
    n = len(centers)
    e1, e2 = perturbation_bases(directions) if bases is None else bases
    across = offset_mm if offset_across_mm is None else offset_across_mm
    sides = [centers + offset_mm * e1, centers + across * e2, centers - across * e2]
    if behind:
        sides.append(centers - offset_mm * e1)
    offs = np.concatenate(sides)
    dirs = np.tile(directions, (len(sides), 1))
    side = sampler.segment_means(offs, dirs, length_mm, step_mm).reshape(len(sides), n)
    if field_only:
        # Outside the field there is no echo to see, not a dark one: a side line mostly outside says
        # nothing (a plate cut by the field's edge is not a ridge there), so the ridge is not shown (-inf).
        inside = _inside_fraction(sampler, offs, dirs, length_mm, step_mm).reshape(len(sides), n) >= 0.5
        return np.where(inside.all(axis=0), values - side.max(axis=0), -np.inf)
    return values - side.max(axis=0)


def _inside_fraction(sampler: RadonSampler, centers: np.ndarray, directions: np.ndarray, length_mm: float,
                     step_mm: float) -> np.ndarray:
    """Fraction (N,) of each segment's samples inside the volume's box and its field of view."""
    n = sampler.n_samples(length_mm, step_mm)
    t = np.linspace(-0.5 * length_mm, 0.5 * length_mm, n)
    pts = centers[:, None, :] + t[None, :, None] * directions[:, None, :]  # (N, n, 3)
    flat = pts.reshape(-1, 3)
    nz, ny, nx = sampler.voxels.shape
    ijk = sampler.to_ijk(flat)
    ok = np.all((ijk >= 0) & (ijk <= np.array([nx - 1, ny - 1, nz - 1])), axis=1)
    fov = getattr(sampler, "field_of_view", None)
    if fov is not None:
        ok &= np.asarray(fov.contains(flat), dtype=bool)
    return ok.reshape(len(centers), n).mean(axis=1)


def exhaustive_grid_search(sampler: RadonSampler, length_mm: float, *, spatial_step_voxels: int = 5,
                           angular_step_deg: float = 10.0, step_mm: float = 0.5,
                           center_mm: np.ndarray | None = None, window_voxels: int | None = None,
                           window_deg: float | None = None, direction: np.ndarray | None = None) -> Line:
    """The thesis' plain search (section 3.2.4), kept as a named baseline.

    Without ``center_mm``: every ``spatial_step_voxels`` voxel of the full-resolution
    volume x theta, phi on a ``angular_step_deg`` grid over 180 degrees
    (initial detection). With ``center_mm``/``direction``: the tracking window,
    +-``window_voxels`` voxels in x, y, z (step ``spatial_step_voxels``) and
    +-``window_deg`` in theta and phi (step ``angular_step_deg``) around the
    previous line. Returns the maximum; no refinement, no gate.
    """
    vol = sampler.voxels
    us_from_ijk = np.linalg.inv(sampler.ijk_from_us)
    if center_mm is None:
        nz, ny, nx = vol.shape
        s = spatial_step_voxels
        k, j, i = np.meshgrid(np.arange(0, nz, s), np.arange(0, ny, s), np.arange(0, nx, s), indexing="ij")
        ijk = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1).astype(float)
        dirs = thesis_directions(angular_step_deg)
    else:
        w = int(window_voxels)
        r = np.arange(-w, w + 1, spatial_step_voxels)
        base = sampler.to_ijk(np.reshape(center_mm, (1, 3)))[0]
        ijk = base[None] + np.array(list(itertools.product(r, r, r)), dtype=float)
        theta0, phi0 = geometry.angles_from_direction(direction)
        a = np.radians(np.arange(-window_deg, window_deg + 1e-9, angular_step_deg))
        tt, pp = np.meshgrid(theta0 + a, phi0 + a, indexing="ij")
        dirs = geometry.direction_from_angles(tt.ravel(), pp.ravel())
    centers = ijk @ us_from_ijk[:3, :3].T + us_from_ijk[:3, 3]
    vals = sampler.segment_means_grid(centers, dirs, length_mm, step_mm)
    p, dd = np.unravel_index(int(np.argmax(vals)), vals.shape)
    return Line(centers[p], dirs[dd], float(vals[p, dd]))


def fit_ridge_line(sampler: RadonSampler, point_mm: np.ndarray, direction: np.ndarray, s_from_mm: float,
                   s_to_mm: float, *, half_width_mm: float, step_mm: float = 1.5, iterations: int = 2,
                   use_slice=None, tol_deg: float | None = None, leading_peak: float | None = None) -> Line | None:
    """Sub-voxel, sub-degree axis refinement: a least-squares line through per-slice ridge centres.

    The mean along a segment barely changes when the segment tilts inside
    the bright ribbon of a shaft's leading surface (the ribbon is as wide as
    the rim plus the lateral PSF), so its maximum alone fixes the direction
    to a few degrees. The ribbon's centre is sharp, though: on cross-sections
    every ``step_mm`` from ``s_from_mm`` to ``s_to_mm`` along the line, the
    lateral (w) centre is the intensity centroid of the ribbon and the u
    position is the parabolic peak across it; a robust (MAD-trimmed) weighted
    line fit through those centres gives the axis. Returns None with fewer
    than 5 usable cross-sections. ``use_slice``, if given, maps the (n, 3) slice
    centres to a boolean mask of the cross-sections to use (e.g. to leave out
    those in an instrument's acoustic shadow). ``tol_deg``, if given, ends the iterations
    early once one turns the line by less than that (the cross-sections are perpendicular to the
    current line, and the ribbon leaves their window at the ends of a line a few degrees off, so a
    rough start needs more than one iteration). ``leading_peak``, if given (a fraction, e.g.
    0.7), takes on each cross-section the peak nearest the probe (largest u) among the local
    maxima at least that fraction of the brightest, instead of the brightest: the leading
    surface of a metal shaft, not its reverberations a chord length deeper.
    """
    c = np.asarray(point_mm, dtype=float)
    d = np.asarray(direction, dtype=float)
    d = d / _norm(d)
    if s_to_mm - s_from_mm < 4 * step_mm:
        return None
    a = np.arange(-1.4, 1.4 + 1e-9, 0.2)
    b = np.arange(-half_width_mm, half_width_mm + 1e-9, 0.25)
    for _ in range(iterations):
        u, w = perturbation_basis(d)
        s = np.arange(s_from_mm, s_to_mm + 1e-9, step_mm)
        base = c[None] + s[:, None] * d[None]
        grid = a[:, None, None] * u + b[None, :, None] * w  # (len(a), len(b), 3) across the line
        img = sampler.sample_offsets(base, grid.reshape(-1, 3)).reshape(len(s), len(a), len(b))
        if sampler.backend == "numba":
            ac, bc, peak, ok = _sk.ridge_centres(img, a, b, -1.0 if leading_peak is None else float(leading_peak))
        else:
            ac, bc, peak, ok = ridge_centres_numpy(img, a, b, leading_peak)
        if use_slice is not None:
            ok &= np.asarray(use_slice(base), dtype=bool)
        if ok.sum() < 5:
            return None
        pts_fit = base + ac[:, None] * u[None] + bc[:, None] * w[None]
        pts_fit, wt = pts_fit[ok], peak[ok]
        for _trim in range(2):
            centre = (wt[:, None] * pts_fit).sum(0) / wt.sum()
            X = (pts_fit - centre) * np.sqrt(wt)[:, None]
            _, _, vt = np.linalg.svd(X, full_matrices=False)
            dn = vt[0] if np.dot(vt[0], d) > 0 else -vt[0]
            r = pts_fit - centre
            x = r - (r @ dn)[:, None] * dn[None]
            res = np.sqrt(np.add.reduce(x * x, axis=1))  # np.linalg.norm(x, axis=1), fewer calls
            mad = np.median(res) + 1e-6
            keep = res < 3.0 * 1.4826 * mad + 0.1
            if keep.all() or keep.sum() < 5:
                break
            pts_fit, wt = pts_fit[keep], wt[keep]
        # re-anchor the centre at the original point's projection onto the new line
        c = centre + np.dot(c - centre, dn) * dn
        turned = float(np.dot(dn, d))
        d = dn
        if tol_deg is not None and turned >= math.cos(math.radians(tol_deg)):
            break
    value = float(sampler.segment_means(c[None], d[None], max(s_to_mm - s_from_mm, 5.0))[0])
    return Line(c, d, value)


def ridge_centres_numpy(img: np.ndarray, a: np.ndarray, b: np.ndarray, leading_peak: float | None = None):
    """Ridge centre on each cross-section of a shaft or string (reference for ``_sk.ridge_centres``).

    Parameters
    ----------
    img : (n, na, nb) array
        Samples on n cross-sections, on the grid ``a`` (na,) along u (toward the probe, 0.2 mm
        steps) x ``b`` (nb,) along w (across, 0.25 mm steps), mm from the line.
    leading_peak : float, optional
        See :func:`fit_ridge_line`.

    Returns
    -------
    ac, bc : (n,) arrays
        The centre's u (parabolic peak across the ribbon) and w (the ribbon's intensity
        centroid), mm.
    peak : (n,) array
        The cross-section's brightest sample (the fit's weight).
    ok : (n,) bool array
        Cross-sections with a ribbon (a positive peak and centroid weight).
    """
    n, na = img.shape[0], len(a)
    prof_w = img.max(axis=1)  # (n, nb)
    peak = prof_w.max(axis=1)
    wts = np.clip(prof_w - 0.5 * peak[:, None], 0.0, None)
    sw = wts.sum(axis=1)
    ok = (sw > 0) & (peak > 0)
    bc = np.where(ok, (wts * b[None]).sum(axis=1) / np.where(sw > 0, sw, 1), 0.0)
    col = np.clip(np.rint((bc - b[0]) / 0.25).astype(int), 0, len(b) - 1)
    prof_u = img[np.arange(n), :, col]  # (n, na)
    iu = np.argmax(prof_u, axis=1)
    if leading_peak is not None:
        inner = prof_u[:, 1:-1]
        cand = ((inner >= prof_u[:, :-2]) & (inner >= prof_u[:, 2:])
                & (inner >= leading_peak * prof_u.max(axis=1, keepdims=True)))
        last = na - 3 - np.argmax(cand[:, ::-1], axis=1)  # largest u among them
        iu = np.where(cand.any(axis=1), last + 1, iu)
    iu = np.clip(iu, 1, na - 2)
    fm, f0, fp = (prof_u[np.arange(n), iu + k] for k in (-1, 0, 1))
    den = fm - 2 * f0 + fp
    du = np.where(den < 0, np.clip(0.5 * (fm - fp) / np.where(den < 0, den, -1), -0.5, 0.5), 0.0)
    return a[iu] + du * 0.2, bc, peak, ok
