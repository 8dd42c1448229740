"""Generalized Radon transform over line segments (thesis Eq. 3.11).

``R(p) = integral over s in [-1, 1] of I(c + d (L / 2) s) ds`` for a segment of
centre ``c`` (mm, us frame), unit direction ``d`` and length ``L``, sampled
with trilinear interpolation. :class:`RadonSampler` evaluates the *mean*
intensity along segments (``R / 2``, i.e. the integral divided by the
parameter length, so values stay on the 0..255 grey scale whatever ``L``);
:func:`line_integral` gives Eq. 3.11 itself in grey-level x mm.

The numba kernels live in ``_radon_kernels.py``; the plain-numpy functions
here (``*_numpy``) are their reference implementation.
"""

from __future__ import annotations

import numpy as np

from echoguide.track import _radon_kernels as _k
from echoguide.volume import LINEAR, Volume

__all__ = ["RadonSampler", "line_integral", "BACKENDS", "check_tracking_volume", "tracking_problem"]

BACKENDS = ("numba", "numpy")
# Batches smaller than these run single-threaded (see _radon_kernels.segment_means_serial): a
# parallel region waits for every worker thread, and on a loaded machine (the demo's control loop
# and simulator share the CPUs) a preempted worker stalls it for a scheduler slice, 100x the work
# itself at the tracking steady state's sizes (5-20 thousand samples, a 0.1-0.3 M voxel region).
_SERIAL_BELOW = 50_000  # trilinear samples
_POOL_SERIAL_BELOW = 400_000  # voxels pooled


# ---------------------------------------------------------------- numpy reference
def sample_numpy(vol: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Trilinear samples at (N, 3) (i, j, k) points, 0 outside (reference for ``_k.sample_points``)."""
    vol = np.asarray(vol, dtype=np.float64)
    nz, ny, nx = vol.shape
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    i0, j0, k0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64), np.floor(z).astype(np.int64)
    fx, fy, fz = x - i0, y - j0, z - k0
    out = np.zeros(len(points))
    for dk, wz in ((0, 1 - fz), (1, fz)):
        for dj, wy in ((0, 1 - fy), (1, fy)):
            for di, wx in ((0, 1 - fx), (1, fx)):
                i, j, k = i0 + di, j0 + dj, k0 + dk
                ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny) & (k >= 0) & (k < nz)
                v = np.zeros(len(points))
                v[ok] = vol[k[ok], j[ok], i[ok]]
                out += wx * wy * wz * v
    far = (x < -1) | (y < -1) | (z < -1) | (x > nx) | (y > ny) | (z > nz)
    out[far] = 0.0
    return out


def segment_means_numpy(vol, origins, steps, n):
    m = np.arange(n)
    pts = origins[:, None, :] + m[None, :, None] * steps[:, None, :]
    return sample_numpy(vol, pts.reshape(-1, 3)).reshape(len(origins), n).mean(axis=1)


def segment_means_grid_numpy(vol, centers, steps, n):
    half = 0.5 * (n - 1)
    P, D = len(centers), len(steps)
    origins = (centers[:, None, :] - half * steps[None, :, :]).reshape(-1, 3)
    return segment_means_numpy(vol, origins, np.broadcast_to(steps, (P, D, 3)).reshape(-1, 3), n).reshape(P, D)


def pool_smooth_numpy(vol):
    """2x max-pool then [1, 2, 1] / 4 smoothing per axis with clamped edges."""
    v = np.asarray(vol, dtype=np.float32)
    nz, ny, nx = v.shape
    cz, cy, cx = (nz + 1) // 2, (ny + 1) // 2, (nx + 1) // 2
    pad = np.pad(v, ((0, 2 * cz - nz), (0, 2 * cy - ny), (0, 2 * cx - nx)), mode="edge")
    p = pad.reshape(cz, 2, cy, 2, cx, 2).max(axis=(1, 3, 5))
    for axis in (2, 1, 0):
        e = np.pad(p, [(1, 1) if a == axis else (0, 0) for a in range(3)], mode="edge")
        sl = [slice(None)] * 3
        lo, mid, hi = list(sl), list(sl), list(sl)
        lo[axis], mid[axis], hi[axis] = slice(0, -2), slice(1, -1), slice(2, None)
        p = (0.25 * (e[tuple(lo)] + 2.0 * e[tuple(mid)] + e[tuple(hi)])).astype(np.float32)
    return p


# ---------------------------------------------------------------- public API
def check_tracking_volume(volume) -> None:
    """Raise TypeError / ValueError unless ``volume`` is a Volume the trackers can search."""
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a Volume, got {type(volume).__name__}")
    if volume.voxels.dtype not in (np.uint8, np.uint16, np.int16, np.float32):
        raise ValueError(f"volume.voxels must be uint8, uint16, int16 or float32, got {volume.voxels.dtype}")
    if min(volume.voxels.shape) < 4:
        raise ValueError(f"volume too small for tracking: shape {volume.voxels.shape}")


def tracking_problem(volume) -> str | None:
    """Why the trackers cannot search ``volume``, in one line, or None if they can.

    The checks the trackers make at their boundary (type, at least 4 voxels on
    every axis, a grey scale :func:`~echoguide.track.intensity.tracking_voxels`
    can put on 0-255), without raising: a stream of images, some of them 2-D
    or of another scalar type, can skip or answer the ones it cannot track.
    """
    from echoguide.track.intensity import tracking_voxels

    try:
        check_tracking_volume(volume)
        if volume.voxels.dtype != np.uint8:
            tracking_voxels(volume)
    except (TypeError, ValueError) as exc:
        return str(exc)
    return None



class RadonSampler:
    """Line-segment Radon values on one volume, with mm/us-frame inputs.

    Parameters
    ----------
    volume : Volume
        Any scalar dtype Volume accepts; sampled as is (uint8 stays uint8).
    backend : {"numba", "numpy"}
    """

    def __init__(self, volume: Volume, *, backend: str = "numba", _voxels=None, _ijk_from_us=None) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if _voxels is None:
            if not isinstance(volume, Volume):
                raise TypeError(f"volume must be a Volume, got {type(volume).__name__}")
            _voxels, _ijk_from_us = volume.voxels, volume.ijk_from_us
        self.voxels = _voxels
        self.ijk_from_us = np.asarray(_ijk_from_us, dtype=np.float64)
        self._rot_t = np.ascontiguousarray(self.ijk_from_us[:3, :3].T)  # hot path of to_ijk
        self._shift = self.ijk_from_us[:3, 3].copy()
        self._half_diagonal_mm: float | None = None
        self.backend = backend
        self.volume = volume
        #: the imaging geometry the trackers read (set by them; parallel beams over the whole box by default)
        self.field_of_view = LINEAR
        self._coarse: RadonSampler | None = None

    # conversions -------------------------------------------------------------
    def to_ijk(self, points_mm: np.ndarray) -> np.ndarray:
        p = np.asarray(points_mm, dtype=np.float64)
        return p @ self._rot_t + self._shift

    def vectors_to_ijk(self, vectors_mm: np.ndarray) -> np.ndarray:
        return np.asarray(vectors_mm, dtype=np.float64) @ self._rot_t

    @property
    def half_diagonal_mm(self) -> float:
        """Half the length of the volume's diagonal (mm): no line inside it is longer than twice this."""
        if self._half_diagonal_mm is None:
            nz, ny, nx = self.voxels.shape
            size = np.linalg.solve(self.ijk_from_us[:3, :3], np.array([nx, ny, nz], dtype=float))
            self._half_diagonal_mm = 0.5 * float(np.linalg.norm(size))
        return self._half_diagonal_mm

    @staticmethod
    def n_samples(length_mm: float, step_mm: float) -> int:
        return max(2, int(round(length_mm / step_mm)) + 1)

    # evaluation --------------------------------------------------------------
    def sample(self, points_mm: np.ndarray) -> np.ndarray:
        """Trilinear intensity at (N, 3) points (mm)."""
        ijk = np.ascontiguousarray(self.to_ijk(np.reshape(points_mm, (-1, 3))))
        if self.backend == "numba":
            kernel = _k.sample_points_serial if len(ijk) < _SERIAL_BELOW else _k.sample_points
            return kernel(self.voxels, ijk)
        return sample_numpy(self.voxels, ijk)

    def sample_offsets(self, base_mm, offsets_mm) -> np.ndarray:
        """Trilinear intensity at every ``base_mm[p] + offsets_mm[q]``: (n, 3) and (m, 3) mm; out (n, m).

        The same samples as :meth:`sample` on those n * m points (to rounding:
        the numba backend maps the bases and offsets to index space, not each
        point), without building them: e.g. cross-sections (offsets on a grid
        across a line) at points along it.
        """
        base = np.reshape(np.asarray(base_mm, dtype=np.float64), (-1, 3))
        off = np.reshape(np.asarray(offsets_mm, dtype=np.float64), (-1, 3))
        if self.backend == "numba":
            return _k.sample_offsets_serial(self.voxels, np.ascontiguousarray(self.to_ijk(base)),
                                            np.ascontiguousarray(self.vectors_to_ijk(off)))
        return self.sample((base[:, None] + off[None]).reshape(-1, 3)).reshape(len(base), len(off))

    def segment_means(self, centers_mm, directions, length_mm: float, step_mm: float = 0.5) -> np.ndarray:
        """Mean intensity along N segments (centres (N, 3) mm, unit directions (N, 3)); out (N,)."""
        c = np.reshape(np.asarray(centers_mm, dtype=np.float64), (-1, 3))
        d = np.reshape(np.asarray(directions, dtype=np.float64), (-1, 3))
        n = self.n_samples(length_mm, step_mm)
        step = length_mm / (n - 1)
        origins = np.ascontiguousarray(self.to_ijk(c - 0.5 * length_mm * d))
        steps = np.ascontiguousarray(self.vectors_to_ijk(d * step))
        if self.backend == "numba":
            kernel = _k.segment_means_serial if len(origins) * n < _SERIAL_BELOW else _k.segment_means
            return kernel(self.voxels, origins, steps, n)
        return segment_means_numpy(self.voxels, origins, steps, n)

    def segment_means_grid(self, centers_mm, directions, length_mm: float, step_mm: float = 0.5) -> np.ndarray:
        """Mean intensity for every centre (P, 3) x direction (D, 3) pair; out (P, D)."""
        c = np.ascontiguousarray(self.to_ijk(np.reshape(centers_mm, (-1, 3))))
        d = np.reshape(np.asarray(directions, dtype=np.float64), (-1, 3))
        n = self.n_samples(length_mm, step_mm)
        steps = np.ascontiguousarray(self.vectors_to_ijk(d * (length_mm / (n - 1))))
        if self.backend == "numba":
            return _k.segment_means_grid(self.voxels, c, steps, n)
        return segment_means_grid_numpy(self.voxels, c, steps, n)

    def coarse(self) -> "RadonSampler":
        """Sampler on the 2x max-pooled, [1, 2, 1]-smoothed volume (thin echoes made thick for coarse grids).

        Covers the whole volume, or only the region set by :meth:`restrict_coarse`.
        """
        if self._coarse is None:
            self._coarse = self._pooled(np.zeros(3, dtype=np.int64), np.asarray(self.voxels.shape[::-1]))
        return self._coarse

    def restrict_coarse(self, lo_mm: np.ndarray, hi_mm: np.ndarray) -> None:
        """Pool only the voxels inside the box [lo_mm, hi_mm] (us frame) for :meth:`coarse` (tracking ROI)."""
        corners = np.array([[x, y, z] for x in (lo_mm[0], hi_mm[0]) for y in (lo_mm[1], hi_mm[1])
                            for z in (lo_mm[2], hi_mm[2])])
        ijk = self.to_ijk(corners)
        n = np.asarray(self.voxels.shape[::-1])
        lo = np.clip(np.floor(ijk.min(axis=0)).astype(np.int64), 0, n)
        hi = np.clip(np.ceil(ijk.max(axis=0)).astype(np.int64) + 1, 0, n)
        if np.any(hi - lo < 2):
            lo, hi = np.zeros(3, dtype=np.int64), n
        self._coarse = self._pooled(lo, hi)

    def _pooled(self, lo: np.ndarray, hi: np.ndarray) -> "RadonSampler":
        sub = self.voxels[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]]
        nz, ny, nx = sub.shape
        if self.backend == "numba":
            pooled = np.empty(((nz + 1) // 2, (ny + 1) // 2, (nx + 1) // 2), dtype=np.float32)
            kernel = _k.pool_smooth_serial if sub.size < _POOL_SERIAL_BELOW else _k.pool_smooth
            kernel(_readonly(np.ascontiguousarray(sub)), pooled)
        else:
            pooled = pool_smooth_numpy(sub)
        fine_from_coarse = np.array([[2.0, 0, 0, 0.5 + lo[0]], [0, 2.0, 0, 0.5 + lo[1]],
                                     [0, 0, 2.0, 0.5 + lo[2]], [0, 0, 0, 1]])
        coarse_from_us = np.linalg.inv(fine_from_coarse) @ self.ijk_from_us
        return RadonSampler(self.volume, backend=self.backend, _voxels=pooled, _ijk_from_us=coarse_from_us)


def _readonly(a: np.ndarray) -> np.ndarray:
    """``a`` as a read-only view: a whole volume (read-only) and a copied region then reach a kernel as
    one numba type, so a tracking region does not compile a second specialisation in the middle of a run."""
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def line_integral(volume: Volume, center_mm, direction, length_mm: float, *, step_mm: float = 0.25,
                  backend: str = "numba") -> float:
    """Eq. 3.11 for one segment: the integral of intensity along it (grey level x mm)."""
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    n = np.linalg.norm(d)
    if not np.isfinite(n) or n == 0:
        raise ValueError("direction must be a non-zero finite 3-vector")
    if not (np.isfinite(length_mm) and length_mm > 0):
        raise ValueError(f"length_mm must be positive, got {length_mm}")
    s = RadonSampler(volume, backend=backend)
    return float(s.segment_means(np.reshape(center_mm, (1, 3)), (d / n)[None], length_mm, step_mm)[0] * length_mm)
