"""Peer baseline: RANSAC line fit on the brightest voxels of a volume.

This is the comparison method for the instrument tracker's generalized
Radon transform, in the style of Uhercik et al. (2010): threshold the volume
to its brightest voxels, fit a 3D line to them with RANSAC
(:func:`skimage.measure.ransac` with :class:`skimage.measure.LineModelND`),
then refit the line by least squares (principal component of the inliers).

It is deliberately naive: it knows nothing about the scene, so in a water
tank it can lock onto the bright absorptive mat at the bottom of the field
instead of the instrument. That is a property of the peer, not a bug to be
worked around here.

Requires scikit-image (imported lazily, on the first call).

Conventions (see ``docs/ARCHITECTURE.md``): points and directions are ``(x, y, z)``
in mm in the ultrasound frame "us"; the voxel array is ``(nz, ny, nx)``
indexed ``[k, j, i]``.
"""

from __future__ import annotations

import dataclasses
import logging
import numbers
import time

import numpy as np

from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = ["RansacLine", "ransac_line"]


@dataclasses.dataclass(frozen=True, eq=False)
class RansacLine:
    """A line fitted by :func:`ransac_line`.

    Attributes
    ----------
    point_mm : (3,) ndarray of float64
        A point on the line (the centroid of the inliers), us frame, mm.
    direction : (3,) ndarray of float64
        Unit direction, oriented from :attr:`tip_mm` toward the other end of
        the inlier segment (tip -> handle, the tracker's convention).
    inlier_count : int
        Number of inliers the final least-squares refit used (RANSAC's
        consensus set, or the re-selected set with ``refit_iterations > 0``).
    n_points : int
        Number of bright voxels given to RANSAC.
    tip_mm : (3,) ndarray of float64
        The chosen end of the inlier segment, on the refitted line, us
        frame, mm (see :func:`ransac_line` for the rule). For an instrument
        this is the tip of its bright leading surface, about one radius
        toward the transducer from the shaft's axis.
    elapsed_s : float
        Wall time of the whole call (selection, RANSAC, refit), seconds.
    timestamp_s : float
        Acquisition time of the volume the line came from.
    """

    point_mm: np.ndarray
    direction: np.ndarray
    inlier_count: int
    n_points: int
    tip_mm: np.ndarray
    elapsed_s: float
    timestamp_s: float = 0.0


def _readonly(arr):
    arr = np.array(arr, dtype=np.float64)
    arr.flags.writeable = False
    return arr


def _check_int(value, name, minimum):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    value = int(value)
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def _check_real(value, name):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    return float(value)


def _brightest_indices(flat, n, rng):
    """Flat indices of the ``n`` brightest entries of ``flat``, sorted ascending.

    Voxels strictly brighter than the n-th largest value are all kept; the
    remaining places are filled from the voxels equal to it, chosen by
    ``rng`` (deterministic for a given seed, and not biased toward any part
    of the volume as a memory-order tie break would be).
    """
    size = flat.size
    threshold = np.partition(flat, size - n)[size - n]
    above = np.flatnonzero(flat > threshold)
    need = n - above.size
    tied = np.flatnonzero(flat == threshold)
    if need < tied.size:
        tied = tied[np.sort(rng.choice(tied.size, need, replace=False))]
    return np.sort(np.concatenate([above, tied]))


def _principal_line(points):
    """Total-least-squares line of ``(n, 3)`` points: centroid and unit principal direction."""
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    return centroid, vt[0] / np.linalg.norm(vt[0])


def _main_run(t_sorted, max_gap_mm):
    """Ends ``(t_lo, t_hi)`` of the most populated gap-free run of sorted positions.

    Consecutive positions more than ``max_gap_mm`` apart start a new run; ties
    in population go to the first run. ``max_gap_mm=None``: the extremes.
    """
    if max_gap_mm is None:
        return float(t_sorted[0]), float(t_sorted[-1])
    breaks = np.flatnonzero(np.diff(t_sorted) > max_gap_mm)
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks, [t_sorted.size - 1]])
    best = int(np.argmax(stops - starts))
    return float(t_sorted[starts[best]]), float(t_sorted[stops[best]])


def _end_touches_boundary(volume, point_mm, margin_mm):
    """Whether ``point_mm`` lies within ``margin_mm`` of a face of the voxel grid.

    The faces are the planes through the outermost voxel centres.
    """
    ijk = volume.ijk_from_us_points(point_mm)
    nx, ny, nz = volume.shape_xyz
    upper = np.array([nx - 1, ny - 1, nz - 1], dtype=np.float64)
    dist_mm = np.minimum(ijk, upper - ijk) * volume.spacing_mm
    return bool(np.min(dist_mm) <= margin_mm)


def ransac_line(volume, *, brightest_fraction=0.002, max_points=4000, residual_threshold_mm=1.5,
                max_trials=500, seed=0, min_inliers=20, refit_iterations=0, max_gap_mm=5.0):
    """Fit a straight line to the brightest voxels of a volume with RANSAC.

    Steps:

    1. Select the ``n = max(2, round(brightest_fraction * volume.voxels.size))``
       brightest voxels. Ties at the threshold value are broken by a draw
       from ``numpy.random.default_rng(seed)``. If ``n > max_points`` a
       uniform random subset of ``max_points`` of them is kept (same
       generator). Their indices ``(i, j, k)`` are mapped to mm with
       ``volume.us_from_ijk``.
    2. ``skimage.measure.ransac(points, LineModelND, min_samples=2,
       residual_threshold=residual_threshold_mm, max_trials=max_trials,
       rng=seed)``. ``max_trials`` is an upper bound: scikit-image stops
       earlier once its adaptive trial count for the current inlier ratio
       is reached.
    3. Least-squares refit on the RANSAC inliers: the line through their
       centroid along their principal direction (total least squares, PCA).
       With ``refit_iterations > 0`` the inliers are then re-selected as the
       points within ``residual_threshold_mm`` of the refitted line and the
       line refitted, up to ``refit_iterations`` times or until the inlier
       set stops changing (or would fall below ``min_inliers``). The default
       (0) is the plain peer: one refit on RANSAC's consensus set. When the
       bright band is about as wide as the threshold, the consensus set of a
       slightly tilted hypothesis is lopsided and the single refit inherits
       the tilt; a few iterations remove most of it.
    4. Segment. The inliers are projected onto the refitted line and split
       wherever two consecutive projections are more than ``max_gap_mm``
       apart; the most populated run is the instrument's segment, and its
       extremes are the two ends. (RANSAC's inliers include any bright voxel
       near the *infinite* line, e.g. a speckle or a patch of the tank's mat
       in line with the shaft far beyond its tip; with ``max_gap_mm=None``
       the ends are the plain inlier extremes and such a voxel moves the
       tip.) The line itself is fitted to all inliers.
    5. Orientation. An instrument enters the field from outside,
       so if exactly one end lies within ``max(residual_threshold_mm,
       2 * max(volume.spacing_mm))`` of a face of the voxel grid (the
       planes through the outermost voxel centres; a pyramidal scan's mask
       is not considered), the *other* end is the tip. Otherwise (both or
       neither end at the boundary) the deeper end (larger us ``z``; on an
       exact tie, the end with larger ``x``, then ``y``) is the tip. The
       direction points from the tip toward the other end.

    Parameters
    ----------
    volume : Volume
        Any supported voxel dtype; arrays ``(nz, ny, nx)``.
    brightest_fraction : float, optional
        Fraction of the voxels, in ``(0, 1]``, that are candidate points.
    max_points : int, optional
        Upper bound (>= 2) on the number of points given to RANSAC.
    residual_threshold_mm : float, optional
        Inlier distance to the line, mm, > 0.
    max_trials : int, optional
        Upper bound (>= 1) on the number of RANSAC trials (see step 2).
    seed : int, optional
        Seed (>= 0) of the voxel tie break / subsampling and of RANSAC's
        sampling; equal seeds give identical results.
    min_inliers : int, optional
        Minimum number (>= 2) of inliers for a line to be returned.
    refit_iterations : int, optional
        Extra inlier re-selection + refit rounds (>= 0) after the first
        least-squares refit; see step 3.
    max_gap_mm : float or None, optional
        Largest gap (mm, > 0) along the line inside the instrument's
        segment; see step 4. None: no splitting.

    Returns
    -------
    RansacLine or None
        None if the volume is blank (all voxels equal) or RANSAC finds fewer
        than ``min_inliers`` inliers.

    Raises
    ------
    TypeError
        If ``volume`` is not a :class:`~echoguide.Volume` or a parameter has
        the wrong type.
    ValueError
        If a parameter is out of range.
    ImportError
        If scikit-image is not installed.
    """
    t0 = time.perf_counter()
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be an echoguide.Volume, got {type(volume).__name__}")
    fraction = _check_real(brightest_fraction, "brightest_fraction")
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"brightest_fraction must be in (0, 1], got {brightest_fraction!r}")
    max_points = _check_int(max_points, "max_points", 2)
    threshold_mm = _check_real(residual_threshold_mm, "residual_threshold_mm")
    if not (np.isfinite(threshold_mm) and threshold_mm > 0.0):
        raise ValueError(f"residual_threshold_mm must be finite and > 0, got {residual_threshold_mm!r}")
    max_trials = _check_int(max_trials, "max_trials", 1)
    seed = _check_int(seed, "seed", 0)
    min_inliers = _check_int(min_inliers, "min_inliers", 2)
    refit_iterations = _check_int(refit_iterations, "refit_iterations", 0)
    if max_gap_mm is not None:
        max_gap_mm = _check_real(max_gap_mm, "max_gap_mm")
        if not max_gap_mm > 0.0:
            raise ValueError(f"max_gap_mm must be > 0 or None, got {max_gap_mm!r}")

    from skimage.measure import LineModelND, ransac

    flat = volume.voxels.ravel()
    if flat.min() == flat.max():
        return None
    rng = np.random.default_rng(seed)
    n = min(max(2, int(round(fraction * flat.size))), flat.size)
    idx = _brightest_indices(flat, n, rng)
    if idx.size > max_points:
        idx = np.sort(rng.choice(idx, max_points, replace=False))
    nz, ny, nx = volume.voxels.shape
    k, j, i = np.unravel_index(idx, (nz, ny, nx))
    points = volume.us_from_ijk_points(np.stack([i, j, k], axis=-1).astype(np.float64))

    # Each hypothesis passes through its two (distinct) samples, so the
    # consensus set is never empty and ransac() does not warn.
    model, inliers = ransac(points, LineModelND, min_samples=2, residual_threshold=threshold_mm,
                            max_trials=max_trials, rng=seed)
    if model is None or inliers is None:
        return None
    inlier_points = points[inliers]
    inlier_count = int(inlier_points.shape[0])
    if inlier_count < min_inliers:
        logger.debug("ransac_line: %d inliers < min_inliers=%d", inlier_count, min_inliers)
        return None

    # Least-squares refit: centroid + principal direction of the inliers,
    # optionally repeated with the inliers re-selected around the refitted line.
    centroid, direction = _principal_line(inlier_points)
    for _ in range(refit_iterations):
        v = points - centroid
        residual = np.linalg.norm(v - np.outer(v @ direction, direction), axis=1)
        new_inliers = residual < threshold_mm
        if np.array_equal(new_inliers, inliers) or np.count_nonzero(new_inliers) < min_inliers:
            break
        inliers = new_inliers
        inlier_points = points[inliers]
        centroid, direction = _principal_line(inlier_points)
    inlier_count = int(inlier_points.shape[0])

    t_lo, t_hi = _main_run(np.sort((inlier_points - centroid) @ direction), max_gap_mm)
    end_lo = centroid + t_lo * direction
    end_hi = centroid + t_hi * direction
    margin_mm = max(threshold_mm, 2.0 * float(np.max(volume.spacing_mm)))
    lo_out = _end_touches_boundary(volume, end_lo, margin_mm)
    hi_out = _end_touches_boundary(volume, end_hi, margin_mm)
    if lo_out != hi_out:
        tip_is_hi = lo_out
    else:
        # Deeper end; exact ties broken by x then y (lexicographic on (z, x, y)).
        key_lo = (end_lo[2], end_lo[0], end_lo[1])
        key_hi = (end_hi[2], end_hi[0], end_hi[1])
        tip_is_hi = key_hi >= key_lo
    if tip_is_hi:
        tip, direction = end_hi, -direction
    else:
        tip = end_lo

    return RansacLine(
        point_mm=_readonly(centroid),
        direction=_readonly(direction),
        inlier_count=inlier_count,
        n_points=int(points.shape[0]),
        tip_mm=_readonly(tip),
        elapsed_s=time.perf_counter() - t0,
        timestamp_s=volume.timestamp_s,
    )
