"""Compile every tracking kernel before a real-time run starts.

numba compiles a kernel for each combination of argument types on its first call, holding the
GIL for seconds. The samplers pass a whole volume's voxels (read-only uint8) or a pooled coarse
copy (writable float32), and each Radon kernel has a threaded and a serial variant chosen by batch
size; which of these a run reaches depends on the scene. Left to the first call, one compiles on a
tracked volume in the middle of a run: seconds without a pose, and every other thread of the process
(a robot link, the control loop) starved. :func:`compile_kernels` reaches them all on tiny inputs,
without a volume: once numba's cache holds them (``cache=True``) it costs milliseconds.
"""

from __future__ import annotations

import numpy as np

from echoguide.track import _radon_kernels as _k
from echoguide.track import _search_kernels as _sk
from echoguide.track.radon import _readonly

__all__ = ["compile_kernels"]


def compile_kernels() -> None:
    """Compile (or load from numba's cache) the tracking kernels for every argument type the trackers pass."""
    uint8_vol = _readonly(np.zeros((4, 4, 4), dtype=np.uint8))
    float_vol = np.zeros((4, 4, 4), dtype=np.float32)
    pts = np.ones((2, 3), dtype=np.float64)
    for vol in (uint8_vol, float_vol):
        for kernel in (_k.sample_points, _k.sample_points_serial):
            kernel(vol, pts)
        _k.sample_offsets_serial(vol, pts, pts)
        for kernel in (_k.segment_means, _k.segment_means_serial, _k.segment_means_grid):
            kernel(vol, pts, pts, 3)
    pooled = np.empty((2, 2, 2), dtype=np.float32)
    for kernel in (_k.pool_smooth, _k.pool_smooth_serial):
        kernel(uint8_vol, pooled)
    # the search kernels take float64 / bool arrays and Python scalars only (one signature each)
    axis = np.arange(3, dtype=np.float64)
    _sk.ridge_centres(np.zeros((1, 3, 3)), axis, axis, -1.0)
    flags = np.ones(8, dtype=np.bool_)
    _sk.extent_walk(flags, np.zeros(8), flags, 0.5, 3, 1, 1, 1, 1)
    _sk.string_extent(np.zeros(8), flags, 0.5, 3, 1, 0.5)
