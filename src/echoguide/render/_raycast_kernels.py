"""Ray-casting kernels (numba) and their plain-numpy references.

Private: :func:`echoguide.render.raycast.render` validates inputs and calls
these. Kernels trust their inputs:

* ``vol``: float32 (nz, ny, nx), C-contiguous, the *classified* sample value
  ``I`` in [0, 1] per voxel (window/level and transfer already applied);
  every axis has at least 2 voxels.
* ``ijk_from_us``: float64 (4, 4).
* The sampled box is ``[0, n - 1]`` per index axis (between the outermost
  voxel centres, where trilinear interpolation needs no extrapolation).
* Samples at ``t_k = t_in + k * step_mm`` (``t`` = mm along the unit us-frame
  ray from the eye), ``k = 0 .. K - 1``, ``K = floor((t_out - t_in) / step + 1e-6) + 1``,
  ``t_in = max(entry, 0)``; compounding Eqs. 2.1-2.2:
  ``i_{k+1} = i_k + (1 - o_k) I_k``, ``o_{k+1} = o_k + (1 - o_k) I_k``.
* ``term``: stop a ray once ``1 - o <= term`` (0: never).
* ``hit_opacity``: ``depth`` is ``t_k`` of the first sample after which ``o > hit_opacity``; inf if never.
* Depth range (``use_clip``): the ray interval is also limited to where the us-frame depth ``z`` of the
  ray lies in ``[z_near, z_far]`` (two planes parallel to the transducer face), before the samples are
  placed, so the first sample lies on the near plane where that is inside the box.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_EPS_K = 1e-6  # relative slack on the sample count so an exit exactly on a sample is included

BRICK = 8
# fastmath without "nnan"/"ninf": depths use inf for "no hit"
_OPTS = dict(cache=True, nogil=True, fastmath={"contract", "arcp", "nsz", "afn", "reassoc"}, error_model="numpy")


@numba.njit(inline="always", **_OPTS)
def _slab(o0, o1, o2, d0, d1, d2, n0, n1, n2):
    """Ray parameter interval inside the box [0, n-1]^3 (index space), clipped to t >= 0."""
    tn = 0.0
    tf = math.inf
    for a in range(3):
        if a == 0:
            o, d, hi = o0, d0, n0 - 1.0
        elif a == 1:
            o, d, hi = o1, d1, n1 - 1.0
        else:
            o, d, hi = o2, d2, n2 - 1.0
        if abs(d) < 1e-15:
            if o < 0.0 or o > hi:
                return 1.0, 0.0
        else:
            ta = (0.0 - o) / d
            tb = (hi - o) / d
            if ta > tb:
                ta, tb = tb, ta
            if ta > tn:
                tn = ta
            if tb < tf:
                tf = tb
    return tn, tf


@numba.njit(inline="always", **_OPTS)
def _depth_clip(tn, tf, ez, dz, z_near, z_far):
    """``[tn, tf]`` limited to where ``ez + t dz`` (us-frame depth along the ray) lies in ``[z_near, z_far]``."""
    if abs(dz) < 1e-15:
        if ez < z_near or ez > z_far:
            return 1.0, 0.0
        return tn, tf
    ta = (z_near - ez) / dz
    tb = (z_far - ez) / dz
    if ta > tb:
        ta, tb = tb, ta
    return max(tn, ta), min(tf, tb)


@numba.njit(inline="always", **_OPTS)
def _trilinear(vol, x, y, z):
    nz, ny, nx = vol.shape
    # inside the box [0, n-1] (the caller clips rays to it), so truncation is floor up to rounding
    i0 = int(x)
    j0 = int(y)
    k0 = int(z)
    i0 = min(max(i0, 0), nx - 2)
    j0 = min(max(j0, 0), ny - 2)
    k0 = min(max(k0, 0), nz - 2)
    fx = min(max(x - np.float32(i0), np.float32(0.0)), np.float32(1.0))
    fy = min(max(y - np.float32(j0), np.float32(0.0)), np.float32(1.0))
    fz = min(max(z - np.float32(k0), np.float32(0.0)), np.float32(1.0))
    c00 = vol[k0, j0, i0] + fx * (vol[k0, j0, i0 + 1] - vol[k0, j0, i0])
    c01 = vol[k0, j0 + 1, i0] + fx * (vol[k0, j0 + 1, i0 + 1] - vol[k0, j0 + 1, i0])
    c10 = vol[k0 + 1, j0, i0] + fx * (vol[k0 + 1, j0, i0 + 1] - vol[k0 + 1, j0, i0])
    c11 = vol[k0 + 1, j0 + 1, i0] + fx * (vol[k0 + 1, j0 + 1, i0 + 1] - vol[k0 + 1, j0 + 1, i0])
    c0 = c00 + fy * (c01 - c00)
    c1 = c10 + fy * (c11 - c10)
    return c0 + fz * (c1 - c0)


@numba.njit(**_OPTS)
def _cast_one(vol, A, e0, e1, e2, dx, dy, dz, step_mm, term, hit_opacity, bricks, use_skip, use_clip, z_near,
              z_far):
    nz, ny, nx = vol.shape
    # eye and direction in index space
    o0 = A[0, 0] * e0 + A[0, 1] * e1 + A[0, 2] * e2 + A[0, 3]
    o1 = A[1, 0] * e0 + A[1, 1] * e1 + A[1, 2] * e2 + A[1, 3]
    o2 = A[2, 0] * e0 + A[2, 1] * e1 + A[2, 2] * e2 + A[2, 3]
    d0 = A[0, 0] * dx + A[0, 1] * dy + A[0, 2] * dz
    d1 = A[1, 0] * dx + A[1, 1] * dy + A[1, 2] * dz
    d2 = A[2, 0] * dx + A[2, 1] * dy + A[2, 2] * dz
    tn, tf = _slab(o0, o1, o2, d0, d1, d2, nx, ny, nz)
    if use_clip:
        tn, tf = _depth_clip(tn, tf, e2, dz, z_near, z_far)
    if not tn <= tf:
        return 0.0, 0.0, math.inf
    n_samples = int(math.floor((tf - tn) / step_mm + _EPS_K)) + 1
    # march in float32: index coordinates < 2**12 keep ~1e-4 voxel precision over the ray
    p0 = np.float32(o0 + d0 * tn)
    p1 = np.float32(o1 + d1 * tn)
    p2 = np.float32(o2 + d2 * tn)
    s0 = np.float32(d0 * step_mm)
    s1 = np.float32(d1 * step_mm)
    s2 = np.float32(d2 * step_mm)
    inten = 0.0
    opac = 0.0
    depth = math.inf
    k = 0
    while k < n_samples:
        kf = np.float32(k)
        x = p0 + kf * s0
        y = p1 + kf * s1
        z = p2 + kf * s2
        if use_skip:
            bi = min(max(int(math.floor(x)), 0), nx - 1) // BRICK
            bj = min(max(int(math.floor(y)), 0), ny - 1) // BRICK
            bk = min(max(int(math.floor(z)), 0), nz - 1) // BRICK
            if bricks[bk, bj, bi] == 0.0:
                # distance (mm) to where the ray leaves this brick's box
                tl = math.inf
                if d0 > 0.0:
                    tl = min(tl, ((bi + 1) * BRICK - x) / d0)
                elif d0 < 0.0:
                    tl = min(tl, (bi * BRICK - x) / d0)
                if d1 > 0.0:
                    tl = min(tl, ((bj + 1) * BRICK - y) / d1)
                elif d1 < 0.0:
                    tl = min(tl, (bj * BRICK - y) / d1)
                if d2 > 0.0:
                    tl = min(tl, ((bk + 1) * BRICK - z) / d2)
                elif d2 < 0.0:
                    tl = min(tl, (bk * BRICK - z) / d2)
                kn = k + int(math.floor(tl / step_mm))
                k = kn if kn > k else k + 1
                continue
        v = _trilinear(vol, x, y, z)
        if v != 0.0:
            rem = 1.0 - opac
            inten += rem * v
            opac += rem * v
            if opac > hit_opacity and depth == math.inf:
                depth = tn + k * step_mm
            if 1.0 - opac <= term:
                break
        k += 1
    return inten, opac, depth


@numba.njit(parallel=True, **_OPTS)
def raycast_pinhole(vol, A, eye, fwd, right, up, tan_half, width, height, step_mm, term, hit_opacity,
                    bricks, use_skip, use_clip, z_near, z_far, image, opacity, depth):
    """Cast one ray per pixel of a pinhole camera; writes ``image``, ``opacity``, ``depth`` (H, W)."""
    half_h = height / 2.0
    for r in numba.prange(height):
        yn = (half_h - (r + 0.5)) / half_h * tan_half
        for c in range(width):
            xn = (c + 0.5 - width / 2.0) / half_h * tan_half
            dx = fwd[0] + xn * right[0] + yn * up[0]
            dy = fwd[1] + xn * right[1] + yn * up[1]
            dz = fwd[2] + xn * right[2] + yn * up[2]
            nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
            dx /= nrm
            dy /= nrm
            dz /= nrm
            i, o, t = _cast_one(vol, A, eye[0], eye[1], eye[2], dx, dy, dz, step_mm, term, hit_opacity,
                                bricks, use_skip, use_clip, z_near, z_far)
            image[r, c] = i
            opacity[r, c] = o
            depth[r, c] = t


@numba.njit(parallel=True, nogil=True, cache=True)
def brick_max(vol, brick):
    """Max of ``vol`` over each brick's voxels dilated by one voxel on every side; (nbz, nby, nbx) float32."""
    nz, ny, nx = vol.shape
    nbz = (nz + brick - 1) // brick
    nby = (ny + brick - 1) // brick
    nbx = (nx + brick - 1) // brick
    out = np.zeros((nbz, nby, nbx), dtype=np.float32)
    for bk in numba.prange(nbz):
        k_lo = max(bk * brick - 1, 0)
        k_hi = min(bk * brick + brick + 1, nz)
        for bj in range(nby):
            j_lo = max(bj * brick - 1, 0)
            j_hi = min(bj * brick + brick + 1, ny)
            for bi in range(nbx):
                i_lo = max(bi * brick - 1, 0)
                i_hi = min(bi * brick + brick + 1, nx)
                m = np.float32(0.0)
                for k in range(k_lo, k_hi):
                    for j in range(j_lo, j_hi):
                        for i in range(i_lo, i_hi):
                            if vol[k, j, i] > m:
                                m = vol[k, j, i]
                out[bk, bj, bi] = m
    return out


# --------------------------------------------------------------------------- numpy references


def brick_max_reference(vol, brick=BRICK):
    """Plain-numpy :func:`brick_max`."""
    nz, ny, nx = vol.shape
    shape = tuple((n + brick - 1) // brick for n in vol.shape)
    out = np.zeros(shape, dtype=np.float32)
    for bk in range(shape[0]):
        for bj in range(shape[1]):
            for bi in range(shape[2]):
                sl = vol[max(bk * brick - 1, 0):min(bk * brick + brick + 1, nz),
                         max(bj * brick - 1, 0):min(bj * brick + brick + 1, ny),
                         max(bi * brick - 1, 0):min(bi * brick + brick + 1, nx)]
                out[bk, bj, bi] = sl.max()
    return out


def _trilinear_reference(vol, p):
    nz, ny, nx = vol.shape
    f = np.floor(p)
    i0 = np.clip(f[:, 0].astype(np.int64), 0, nx - 2)
    j0 = np.clip(f[:, 1].astype(np.int64), 0, ny - 2)
    k0 = np.clip(f[:, 2].astype(np.int64), 0, nz - 2)
    fx = np.clip(p[:, 0] - i0, 0.0, 1.0)
    fy = np.clip(p[:, 1] - j0, 0.0, 1.0)
    fz = np.clip(p[:, 2] - k0, 0.0, 1.0)
    v = vol.astype(np.float64, copy=False)

    def g(dk, dj, di):
        return v[k0 + dk, j0 + dj, i0 + di]

    c00 = g(0, 0, 0) + fx * (g(0, 0, 1) - g(0, 0, 0))
    c01 = g(0, 1, 0) + fx * (g(0, 1, 1) - g(0, 1, 0))
    c10 = g(1, 0, 0) + fx * (g(1, 0, 1) - g(1, 0, 0))
    c11 = g(1, 1, 0) + fx * (g(1, 1, 1) - g(1, 1, 0))
    c0 = c00 + fy * (c01 - c00)
    c1 = c10 + fy * (c11 - c10)
    return c0 + fz * (c1 - c0)


def raycast_reference(vol, A, origins, directions, step_mm, term, hit_opacity, depth_range=None):
    """Plain-numpy ray caster, vectorised over rays, looping over samples.

    Parameters
    ----------
    vol : float32 (nz, ny, nx)
    A : float64 (4, 4) ``ijk_from_us``
    origins, directions : float64 (N, 3), us frame, unit directions
    step_mm, term, hit_opacity : float
    depth_range : (z_near, z_far) or None
        The us-frame depth interval the rays are limited to (None: the whole box).

    Returns
    -------
    image, opacity, depth : float64 (N,)
    """
    nz, ny, nx = vol.shape
    o = origins @ A[:3, :3].T + A[:3, 3]
    d = directions @ A[:3, :3].T
    n = np.array([nx, ny, nz], dtype=np.float64) - 1.0
    tn = np.zeros(len(o))
    tf = np.full(len(o), np.inf)
    miss = np.zeros(len(o), dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            flat = np.abs(d[:, a]) < 1e-15
            miss |= flat & ((o[:, a] < 0.0) | (o[:, a] > n[a]))
            ta = (0.0 - o[:, a]) / d[:, a]
            tb = (n[a] - o[:, a]) / d[:, a]
            lo = np.where(flat, -np.inf, np.minimum(ta, tb))
            hi = np.where(flat, np.inf, np.maximum(ta, tb))
            tn = np.maximum(tn, lo)
            tf = np.minimum(tf, hi)
        if depth_range is not None:
            ez, dz = origins[:, 2], directions[:, 2]
            flat = np.abs(dz) < 1e-15
            miss |= flat & ((ez < depth_range[0]) | (ez > depth_range[1]))
            ta = (depth_range[0] - ez) / dz
            tb = (depth_range[1] - ez) / dz
            tn = np.maximum(tn, np.where(flat, -np.inf, np.minimum(ta, tb)))
            tf = np.minimum(tf, np.where(flat, np.inf, np.maximum(ta, tb)))
    hit = ~miss & (tn <= tf)
    count = np.zeros(len(o), dtype=np.int64)
    count[hit] = np.floor((tf[hit] - tn[hit]) / step_mm + _EPS_K).astype(np.int64) + 1
    p0 = o + d * np.where(hit, tn, 0.0)[:, None]
    s = d * step_mm
    inten = np.zeros(len(o))
    opac = np.zeros(len(o))
    depth = np.full(len(o), np.inf)
    alive = hit.copy()
    for k in range(int(count.max(initial=0))):
        alive &= count > k
        idx = np.nonzero(alive)[0]
        if idx.size == 0:
            break
        v = _trilinear_reference(vol, p0[idx] + k * s[idx])
        rem = 1.0 - opac[idx]
        inten[idx] += rem * v
        opac[idx] += rem * v
        first = (opac[idx] > hit_opacity) & np.isinf(depth[idx])
        depth[idx[first]] = tn[idx[first]] + k * step_mm
        if term > 0.0:
            alive[idx[1.0 - opac[idx] <= term]] = False
    return inten, opac, depth
