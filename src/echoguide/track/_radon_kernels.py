"""numba kernels of the line-segment Radon transform (numpy reference in ``radon.py``).

Everything here works in voxel index space (i, j, k) on a uint8 or float32
volume of shape (nz, ny, nx). A segment is ``origin + m * step`` for
``m = 0 .. n - 1``; its value is the mean of trilinear samples (Eq. 3.11
divided by its length), samples outside the volume counting as 0.
Kernels trust their inputs; ``radon.py`` validates and converts from mm.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import prange

_OPTS = dict(cache=True, nogil=True, fastmath=True, error_model="numpy")


@numba.njit(inline="always", **_OPTS)
def _sample(vol, x, y, z):
    """Trilinear sample at index coordinates (x=i, y=j, z=k); 0 outside (edge voxels fade out)."""
    nz, ny, nx = vol.shape
    if x >= 0.0 and y >= 0.0 and z >= 0.0 and x < nx - 1 and y < ny - 1 and z < nz - 1:
        # fast path: all eight neighbours inside (the common case)
        i = int(x)
        j = int(y)
        k = int(z)
        fx = x - i
        fy = y - j
        fz = z - k
        c00 = vol[k, j, i] * (1.0 - fx) + vol[k, j, i + 1] * fx
        c01 = vol[k, j + 1, i] * (1.0 - fx) + vol[k, j + 1, i + 1] * fx
        c10 = vol[k + 1, j, i] * (1.0 - fx) + vol[k + 1, j, i + 1] * fx
        c11 = vol[k + 1, j + 1, i] * (1.0 - fx) + vol[k + 1, j + 1, i + 1] * fx
        return (c00 * (1.0 - fy) + c01 * fy) * (1.0 - fz) + (c10 * (1.0 - fy) + c11 * fy) * fz
    if x < -1.0 or y < -1.0 or z < -1.0 or x > nx or y > ny or z > nz:
        return 0.0
    i0 = int(math.floor(x))
    j0 = int(math.floor(y))
    k0 = int(math.floor(z))
    fx = x - i0
    fy = y - j0
    fz = z - k0
    acc = 0.0
    for dk in range(2):
        k = k0 + dk
        if k < 0 or k >= nz:
            continue
        wz = fz if dk else 1.0 - fz
        for dj in range(2):
            j = j0 + dj
            if j < 0 or j >= ny:
                continue
            wy = fy if dj else 1.0 - fy
            for di in range(2):
                i = i0 + di
                if i < 0 or i >= nx:
                    continue
                wx = fx if di else 1.0 - fx
                acc += wx * wy * wz * vol[k, j, i]
    return acc


@numba.njit(inline="always", **_OPTS)
def _segment_mean(vol, ox, oy, oz, sx, sy, sz, n):
    acc = 0.0
    for m in range(n):
        acc += _sample(vol, ox + m * sx, oy + m * sy, oz + m * sz)
    return acc / n


@numba.njit(parallel=True, **_OPTS)
def segment_means(vol, origins, steps, n):
    """Mean along N segments: ``origins`` (N, 3) and ``steps`` (N, 3) in (i, j, k); out (N,)."""
    out = np.empty(origins.shape[0], dtype=np.float64)
    for p in prange(origins.shape[0]):
        out[p] = _segment_mean(vol, origins[p, 0], origins[p, 1], origins[p, 2],
                               steps[p, 0], steps[p, 1], steps[p, 2], n)
    return out


@numba.njit(**_OPTS)
def segment_means_serial(vol, origins, steps, n):
    """:func:`segment_means` without threads, for small batches.

    Launching a parallel region costs far more than a few segments when the
    worker threads are still busy-waiting after another parallel kernel
    (measured: ~7 ms per call inside the tracker, 10 us in isolation).
    """
    out = np.empty(origins.shape[0], dtype=np.float64)
    for p in range(origins.shape[0]):
        out[p] = _segment_mean(vol, origins[p, 0], origins[p, 1], origins[p, 2],
                               steps[p, 0], steps[p, 1], steps[p, 2], n)
    return out


@numba.njit(**_OPTS)
def sample_points_serial(vol, points):
    """:func:`sample_points` without threads, for small batches."""
    out = np.empty(points.shape[0], dtype=np.float64)
    for p in range(points.shape[0]):
        out[p] = _sample(vol, points[p, 0], points[p, 1], points[p, 2])
    return out


@numba.njit(**_OPTS)
def sample_offsets_serial(vol, base, offsets):
    """Trilinear samples at ``base[p] + offsets[q]`` (index coordinates); out (n, m).

    ``base`` (n, 3), ``offsets`` (m, 3). The points are made here instead of
    in an (n * m, 3) array: a ridge fit's 17,000-point grid cost 0.45 ms to
    build and 0.18 ms to map to index space in numpy, more than its 0.33 ms
    of sampling.
    """
    n, m = base.shape[0], offsets.shape[0]
    out = np.empty((n, m), dtype=np.float64)
    for p in range(n):
        x, y, z = base[p, 0], base[p, 1], base[p, 2]
        for q in range(m):
            out[p, q] = _sample(vol, x + offsets[q, 0], y + offsets[q, 1], z + offsets[q, 2])
    return out


@numba.njit(parallel=True, **_OPTS)
def segment_means_grid(vol, centers, steps, n):
    """Mean along segments centred on each of P ``centers`` for each of D ``steps``: out (P, D)."""
    P = centers.shape[0]
    D = steps.shape[0]
    out = np.empty((P, D), dtype=np.float64)
    half = 0.5 * (n - 1)
    for p in prange(P):
        for d in range(D):
            out[p, d] = _segment_mean(vol, centers[p, 0] - half * steps[d, 0], centers[p, 1] - half * steps[d, 1],
                                      centers[p, 2] - half * steps[d, 2], steps[d, 0], steps[d, 1], steps[d, 2], n)
    return out


@numba.njit(parallel=True, **_OPTS)
def sample_points(vol, points):
    """Trilinear samples at (N, 3) index points; out (N,)."""
    out = np.empty(points.shape[0], dtype=np.float64)
    for p in prange(points.shape[0]):
        out[p] = _sample(vol, points[p, 0], points[p, 1], points[p, 2])
    return out


@numba.njit(inline="always", **_OPTS)
def _pool_slab(vol, tmp, k):
    """Slab k of the 2x max-pool of ``vol`` into ``tmp``."""
    nz, ny, nx = vol.shape
    _, cy, cx = tmp.shape
    for j in range(cy):
        for i in range(cx):
            m = 0.0
            for dk in range(2):
                kk = min(2 * k + dk, nz - 1)
                for dj in range(2):
                    jj = min(2 * j + dj, ny - 1)
                    for di in range(2):
                        ii = min(2 * i + di, nx - 1)
                        v = vol[kk, jj, ii]
                        if v > m:
                            m = v
            tmp[k, j, i] = m


@numba.njit(inline="always", **_OPTS)
def _smooth_slab(src, dst, k, axis):
    """Slab k of the [1, 2, 1] / 4 smoothing of ``src`` along ``axis`` (0 z, 1 y, 2 x), clamped edges."""
    cz, cy, cx = src.shape
    for j in range(cy):
        for i in range(cx):
            if axis == 2:
                a, b = src[k, j, max(i - 1, 0)], src[k, j, min(i + 1, cx - 1)]
            elif axis == 1:
                a, b = src[k, max(j - 1, 0), i], src[k, min(j + 1, cy - 1), i]
            else:
                a, b = src[max(k - 1, 0), j, i], src[min(k + 1, cz - 1), j, i]
            dst[k, j, i] = 0.25 * (a + 2.0 * src[k, j, i] + b)


@numba.njit(parallel=True, **_OPTS)
def pool_smooth(vol, out):
    """2x max-pool each axis, then a separable [1, 2, 1] / 4 smoothing; ``out`` (ceil(n/2),) * 3 float32."""
    cz = out.shape[0]
    tmp = np.empty(out.shape, dtype=np.float32)
    for k in prange(cz):
        _pool_slab(vol, tmp, k)
    # separable smoothing: x, then y, then z (ping-pong between out and tmp)
    for k in prange(cz):
        _smooth_slab(tmp, out, k, 2)
    for k in prange(cz):
        _smooth_slab(out, tmp, k, 1)
    for k in prange(cz):
        _smooth_slab(tmp, out, k, 0)


@numba.njit(**_OPTS)
def pool_smooth_serial(vol, out):
    """:func:`pool_smooth` without threads, for a tracking region (see :func:`segment_means_serial`)."""
    cz = out.shape[0]
    tmp = np.empty(out.shape, dtype=np.float32)
    for k in range(cz):
        _pool_slab(vol, tmp, k)
    for k in range(cz):
        _smooth_slab(tmp, out, k, 2)
    for k in range(cz):
        _smooth_slab(out, tmp, k, 1)
    for k in range(cz):
        _smooth_slab(tmp, out, k, 0)
