"""The scanner's point spread function and display range, measured from a volume's own speckle.

Speckle is the PSF's fingerprint: the image of many unresolved scatterers
has the size of the resolution cell. For an amplitude PSF
``h ~ exp(-x^2 / 2 sigma^2)`` along an axis, the intensity's autocorrelation
coefficient is ``|R_h(dx)|^2 = exp(-dx^2 / 2 sigma^2)`` (Goodman, *Speckle
Phenomena in Optics*, 2007, ch. 4; Wagner et al., IEEE Trans. Sonics
Ultrason. 30:156, 1983), so the lag at which it falls to 1/2 gives
``sigma = lag / sqrt(2 ln 2)`` along each voxel axis. Log compression
narrows the correlation: on log-compressed Gaussian-PSF speckle over 50 dB
the estimate reads about 25 % low (7 % on a linear display;
``tests/track/test_psf.py``), and the 6 mm detrending and the 10-lag limit
squash PSFs wider than ~2 mm. The trackers allow for that with a band of
widths around the estimate.

Structures larger than speckle (walls, the instrument's ribbon, the field's
edge) are removed first by subtracting a local mean, so that the
autocorrelation is that of the texture. Only imaged, non-zero and
non-saturated voxels take part.

Speckle also fixes the display's scale. Fully developed speckle has a
Rayleigh-distributed amplitude, whose logarithm has a standard deviation of
``20 log10(e) * pi / sqrt(24) = 5.57 dB`` whatever the mean level
(Burckhardt, IEEE Trans. Sonics Ultrason. 25:1, 1978; Thijssen, Pattern
Recognit. Lett. 24:659, 2003). On a display linear in dB over ``DR`` dB
across 255 grey levels, speckle's grey-level spread is ``5.57 / DR * 255``:
:func:`estimate_dynamic_range_db` inverts that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = ["SpeckleSize", "estimate_psf", "estimate_dynamic_range_db"]

#: width (mm) of the local mean removed before the autocorrelation (several speckle grains)
_DETREND_MM = 6.0
#: lags examined per axis (voxels)
_MAX_LAG = 10
#: side of the blocks whose autocorrelations are combined by their median (mm)
_BLOCK_MM = 10.0
#: standard deviation (dB) of the log-amplitude of fully developed speckle (Rayleigh amplitude)
SPECKLE_LOG_SD_DB = 20.0 / math.log(10.0) * math.pi / math.sqrt(24.0)
#: window (mm) of the local grey-level statistics for the display range: a few speckle grains, small
#: enough to fit in a thin tissue layer
_RANGE_WINDOW_MM = 4.0
#: fewest speckle voxels for a display-range estimate
_RANGE_MIN_VOXELS = 2000


@dataclass(frozen=True)
class SpeckleSize:
    """Gaussian amplitude-PSF sigmas (mm) along the volume's x, y and z axes, and how many voxels told."""

    sigma_xyz_mm: tuple
    voxels: int

    def along(self, direction: np.ndarray) -> float:
        """The PSF's sigma (mm) along a unit vector of the us frame (an ellipsoid's radius, Gaussian-projected)."""
        d = np.asarray(direction, dtype=np.float64)
        s = np.asarray(self.sigma_xyz_mm, dtype=np.float64)
        return float(np.sqrt(np.sum((d * s) ** 2)))


def _half_lag(rho: np.ndarray) -> float:
    """The (fractional) lag where the autocorrelation coefficient first falls to 1/2."""
    below = np.flatnonzero(rho < 0.5)
    if below.size == 0:
        return float(len(rho) - 1)
    k = int(below[0])
    if k == 0:
        return 0.0
    r0, r1 = float(rho[k - 1]), float(rho[k])
    return (k - 1) + (r0 - 0.5) / max(r0 - r1, 1e-12)


def estimate_psf(voxels: np.ndarray, spacing_mm, *, imaged: np.ndarray | None = None,
                 full_scale: float = 255.0) -> SpeckleSize | None:
    """Measure the PSF's sigmas along the voxel axes from the speckle of ``voxels`` (nz, ny, nx).

    Parameters
    ----------
    voxels : (nz, ny, nx) array on the 0-255 display scale (:func:`~echoguide.track.intensity.tracking_voxels`)
    spacing_mm : (3,) voxel spacing (x, y, z), mm
    imaged : (nz, ny, nx) bool array, optional
        The imaged voxels (a sector's inside); None: all.
    full_scale : float
        Saturated voxels (at full scale) are left out.

    Returns
    -------
    SpeckleSize, or None when fewer than 2000 voxels carry texture (an empty volume).
    The sigmas include the blur of trilinear interpolation between voxels (``s^2 / 6`` per axis), which
    is what the trackers' sampled cross-sections see.
    """
    v = np.asarray(voxels, dtype=np.float32)
    sx, sy, sz = (float(x) for x in spacing_mm)
    use = (v > 0) & (v < full_scale)
    if imaged is not None:
        use &= imaged
    # a textured voxel has textured neighbours: erode once so the edges of empty regions do not count
    use = ndimage.binary_erosion(use, iterations=1)
    n = int(use.sum())
    if n < 2000:
        return None
    size = [max(3, int(round(_DETREND_MM / s)) | 1) for s in (sz, sy, sx)]
    w = use.astype(np.float32)
    mean = ndimage.uniform_filter(v * w, size) / np.maximum(ndimage.uniform_filter(w, size), 1e-6)
    t = np.where(use, v - mean, 0.0).astype(np.float32)
    # Per block (~_BLOCK_MM on a side) autocorrelation coefficients, then the median block: a bright
    # structure (the instrument's ribbon, a specular wall) that the local mean does not remove correlates
    # over its own length, but only in the few blocks it crosses.
    blk = [max(4, int(round(_BLOCK_MM / s))) for s in (sz, sy, sx)]
    nb = [m // b_ for m, b_ in zip(t.shape, blk)]
    if min(nb) < 1:
        return None
    # Whole blocks tiled from the volume's corner never look at the remainder past the last whole block
    # of each axis, which can hold all the speckle there is (a tissue slab 8 mm thick at the bottom of a
    # water-filled field). Where that tiling finds too little texture, the tiling from the far end of
    # every axis is added (elsewhere the estimate stays the corner tiling's).
    near = tuple(slice(0, n_ * b_) for n_, b_ in zip(nb, blk))
    far = tuple(slice(m - n_ * b_, m) for m, n_, b_ in zip(t.shape, nb, blk))
    rho = _block_correlations(t[near], w[near], blk, nb)
    if len(rho) < 3 and far != near:
        rho = np.concatenate([rho, _block_correlations(t[far], w[far], blk, nb)])
    if len(rho) < 3:
        return None
    sigmas = []
    for axis, s in enumerate((sx, sy, sz)):
        half = np.array([_half_lag(r) for r in rho[:, axis]])
        sigma = float(np.median(half)) * s / math.sqrt(2.0 * math.log(2.0))
        sigmas.append(math.sqrt(sigma ** 2 + s ** 2 / 6.0))
    return SpeckleSize(tuple(sigmas), n)


def _block_correlations(t: np.ndarray, w: np.ndarray, blk, nb) -> np.ndarray:
    """Autocorrelation coefficients of the detrended texture ``t`` per textured block of one tiling.

    ``t``, ``w``: (nz, ny, nx) texture and textured-voxel weight, cropped to whole blocks ``blk``
    (voxels per block along z, y, x; ``nb`` blocks). Returns (blocks, 3, lags + 1) along x, y, z for the
    blocks at least a quarter textured (possibly none).
    """
    def block_sums(x):
        return x.reshape(nb[0], blk[0], nb[1], blk[1], nb[2], blk[2]).sum(axis=(1, 3, 5)).ravel()

    good = block_sums(w) >= 0.25 * blk[0] * blk[1] * blk[2]
    p0 = block_sums(t * t)
    good &= p0 > 0
    out = np.ones((int(good.sum()), 3, _MAX_LAG + 1))
    for a, axis in enumerate((2, 1, 0)):
        for lag in range(1, _MAX_LAG + 1):
            shifted = np.zeros_like(t)
            dst = [slice(None)] * 3
            src = [slice(None)] * 3
            dst[axis] = slice(0, -lag)
            src[axis] = slice(lag, None)
            shifted[tuple(dst)] = t[tuple(src)]
            out[:, a, lag] = block_sums(t * shifted)[good] / p0[good]
    return out


def estimate_dynamic_range_db(voxels: np.ndarray, spacing_mm, *, imaged: np.ndarray | None = None,
                              full_scale: float = 255.0) -> float | None:
    """The display's dynamic range (dB over ``full_scale`` grey levels) from the spread of its speckle.

    Parameters
    ----------
    voxels : (nz, ny, nx) array on the 0-255 display scale (:func:`~echoguide.track.intensity.tracking_voxels`)
    spacing_mm : (3,) voxel spacing (x, y, z), mm
    imaged : (nz, ny, nx) bool array, optional
        The imaged voxels (a sector's inside); None: all.
    full_scale : float
        The display's top grey level.

    Returns
    -------
    float, or None where fewer than 2000 voxels lie in uniform speckle (water, a thin layer of tissue).

    Notes
    -----
    The grey levels' local mean and standard deviation are taken on windows of about 4 mm
    (:data:`_RANGE_WINDOW_MM`). Windows count that are texture throughout (at least 98 % of their voxels
    imaged, non-zero and below full scale) and whose mean lies three standard deviations inside the
    display, so that neither the floor nor full scale clips the spread much; the few speckle nulls
    clipped to 0 stay in the window's statistics (leaving them out would keep only the windows without
    deep nulls, the less spread ones). The median of those windows' spreads ``sd`` gives
    ``DR = 5.57 dB * full_scale / sd`` (module docstring). Biases: a window of a few speckle grains
    spreads a little less than the population (the estimate reads high: +4 to +9 % on synthetic
    Rayleigh speckle shown mid-display at 40-60 dB); speckle that is not fully developed spreads more,
    and structure inside a window adds spread (both read low; the median over windows limits it).
    Measured on the physics validation set (2026-12-25): made on 20 of its 37 volumes, from -26 % to
    +25 % of the true range, median 6 % (``tests/track/test_psf.py``).
    """
    v = np.asarray(voxels, dtype=np.float32)
    sx, sy, sz = (float(x) for x in spacing_mm)
    texture = (v > 0) & (v < full_scale)
    if imaged is not None:
        texture &= imaged
    if int(texture.sum()) < _RANGE_MIN_VOXELS:
        return None
    size = [max(3, int(round(_RANGE_WINDOW_MM / s)) | 1) for s in (sz, sy, sx)]
    frac = ndimage.uniform_filter(texture.astype(np.float32), size)
    mean = ndimage.uniform_filter(v, size)
    sd = np.sqrt(np.maximum(ndimage.uniform_filter(v * v, size) - mean * mean, 0.0))
    speckle = texture & (frac >= 0.98) & (mean > 3.0 * sd) & (mean + 3.0 * sd < full_scale) & (sd > 0)
    if int(speckle.sum()) < _RANGE_MIN_VOXELS:
        return None
    return float(SPECKLE_LOG_SD_DB * full_scale / np.median(sd[speckle]))
