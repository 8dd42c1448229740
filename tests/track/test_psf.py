"""estimate_psf: the PSF's sigmas measured from synthetic speckle of a known anisotropic Gaussian PSF."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from echoguide.track.psf import SpeckleSize, estimate_psf

SIGMA_XYZ = np.array([1.0, 1.5, 0.4])     # amplitude-PSF sigmas (mm) along x, y, z
SPACING_XYZ = np.array([0.5, 0.5, 0.25])  # voxel spacing (mm)
SHAPE_ZYX = (64, 64, 64)
#: what estimate_psf reports for that PSF: it adds the trilinear interpolation blur s^2 / 6 per axis
EXPECTED = np.sqrt(SIGMA_XYZ ** 2 + SPACING_XYZ ** 2 / 6.0)
#: log compression narrows the speckle's correlation; the issue's tolerance is 35 %
REL_TOL = 0.35


def _envelope(seed, sigma_xyz=SIGMA_XYZ, shape=SHAPE_ZYX):
    """|h * n| for complex white Gaussian noise n and a Gaussian amplitude PSF h (fully developed speckle)."""
    rng = np.random.default_rng(seed)
    s_vox = (np.asarray(sigma_xyz) / SPACING_XYZ)[::-1]  # (z, y, x) in voxels
    re = ndimage.gaussian_filter(rng.standard_normal(shape), s_vox, mode="wrap")
    im = ndimage.gaussian_filter(rng.standard_normal(shape), s_vox, mode="wrap")
    return np.hypot(re, im)


def _log_compressed(env, dynamic_range_db=50.0):
    grey = 255.0 * (1.0 + 20.0 * np.log10(env / env.max()) / dynamic_range_db)
    return np.clip(grey, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("seed", [0, 1])
def test_sigmas_of_log_compressed_speckle(seed):
    grey = _log_compressed(_envelope(seed))
    assert 0 < np.mean(grey == 0) < 0.01  # the 50 dB display keeps almost every voxel
    est = estimate_psf(grey, SPACING_XYZ)
    assert isinstance(est, SpeckleSize)
    got = np.array(est.sigma_xyz_mm)
    assert got.shape == (3,)
    np.testing.assert_allclose(got, EXPECTED, rtol=REL_TOL, atol=0,
                               err_msg=f"estimated {got}, expected {EXPECTED} (relative {got / EXPECTED - 1})")
    # the textured voxels counted: all but the eroded border, the zeros and the saturated maximum
    assert 0.7 * grey.size < est.voxels <= grey.size


def test_sigmas_of_the_speckle_intensity_are_close():
    """Without log compression (a linear display of the intensity) the estimate is near the theory (10 %)."""
    env = _envelope(2)
    inten = env ** 2
    grey = np.clip(inten / np.percentile(inten, 99.9) * 254.0, 1.0, 254.0).astype(np.float32)
    got = np.array(estimate_psf(grey, SPACING_XYZ).sigma_xyz_mm)
    np.testing.assert_allclose(got, EXPECTED, rtol=0.10, atol=0)


def test_the_estimate_follows_the_psf():
    """A PSF twice as wide laterally gives a lateral sigma about twice as large; the others stay."""
    narrow = np.array(estimate_psf(_log_compressed(_envelope(3)), SPACING_XYZ).sigma_xyz_mm)
    wide_sigma = SIGMA_XYZ * np.array([2.0, 1.0, 1.0])
    wide = np.array(estimate_psf(_log_compressed(_envelope(3, wide_sigma)), SPACING_XYZ).sigma_xyz_mm)
    assert 1.6 < wide[0] / narrow[0] < 2.4, (narrow, wide)
    np.testing.assert_allclose(wide[1:], narrow[1:], rtol=0.15)


def test_only_imaged_voxels_count():
    grey = _log_compressed(_envelope(4))
    full = estimate_psf(grey, SPACING_XYZ)
    half = np.zeros(grey.shape, bool)
    half[:, :, :32] = True
    part = estimate_psf(grey, SPACING_XYZ, imaged=half)
    assert part is not None
    assert part.voxels < 0.55 * full.voxels
    np.testing.assert_allclose(part.sigma_xyz_mm, EXPECTED, rtol=REL_TOL)
    # too few imaged voxels: no estimate
    tiny = np.zeros(grey.shape, bool)
    tiny[:10, :10, :10] = True
    assert estimate_psf(grey, SPACING_XYZ, imaged=tiny) is None


def test_all_zero_volume_gives_none():
    assert estimate_psf(np.zeros(SHAPE_ZYX, np.uint8), SPACING_XYZ) is None


def test_saturated_volume_gives_none():
    assert estimate_psf(np.full(SHAPE_ZYX, 255, np.uint8), SPACING_XYZ) is None


def test_along_projects_the_ellipsoid():
    s = SpeckleSize((1.0, 2.0, 0.5), 5000)
    assert s.along(np.array([1.0, 0.0, 0.0])) == pytest.approx(1.0)
    assert s.along(np.array([0.0, -1.0, 0.0])) == pytest.approx(2.0)
    assert s.along(np.array([0.0, 0.0, 1.0])) == pytest.approx(0.5)
    d = np.array([1.0, 1.0, 1.0]) / math.sqrt(3.0)
    assert s.along(d) == pytest.approx(math.sqrt((1.0 + 4.0 + 0.25) / 3.0))


def test_speckle_past_the_last_whole_block_is_found():
    """Texture only in the remainder past the corner tiling's last whole block along z (a tissue slab at the
    bottom of a water-filled field): the tiling from the far end finds it, with the same sigmas."""
    grey = _log_compressed(_envelope(5))
    blk_z = int(round(10.0 / SPACING_XYZ[2]))  # the estimator's 10 mm blocks: 40 voxels along z
    assert SHAPE_ZYX[0] % blk_z > 0
    slab = grey.copy()
    slab[: (SHAPE_ZYX[0] // blk_z) * blk_z] = 0  # water above: below the display's floor
    est = estimate_psf(slab, SPACING_XYZ)
    assert est is not None
    np.testing.assert_allclose(est.sigma_xyz_mm, EXPECTED, rtol=REL_TOL)
