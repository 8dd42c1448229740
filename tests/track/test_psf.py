"""estimate_psf: the PSF's sigmas measured from synthetic speckle of a known anisotropic Gaussian PSF."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from echoguide.track.psf import SpeckleSize, estimate_dynamic_range_db, estimate_psf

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


# ------------------------------------------------------------------ the display's dynamic range
def _display(env, dynamic_range_db, level_db=-25.0):
    """A display linear in dB over ``dynamic_range_db``: the speckle's rms amplitude at ``level_db`` below full scale."""
    rms = np.sqrt(np.mean(env ** 2))
    grey = 255.0 * (1.0 + (20.0 * np.log10(env / rms) + level_db) / dynamic_range_db)
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("dynamic_range_db", [40.0, 50.0, 60.0])
@pytest.mark.parametrize("sigma_xyz", [tuple(SIGMA_XYZ), (2.0, 1.0, 0.6)])
def test_dynamic_range_of_fully_developed_speckle(dynamic_range_db, sigma_xyz):
    """Rayleigh speckle's log-amplitude spreads by 5.57 dB: shown mid-display, the range comes back
    within 12 % (measured +4 to +9 %: a 4 mm window spreads a little less than the population)."""
    grey = _display(_envelope(3, sigma_xyz=sigma_xyz), dynamic_range_db, level_db=-0.5 * dynamic_range_db + 2.5)
    got = estimate_dynamic_range_db(grey, SPACING_XYZ)
    assert got == pytest.approx(dynamic_range_db, rel=0.12)


def test_dynamic_range_does_not_depend_on_gain():
    """The spread of log-Rayleigh speckle is the same at any mean level the display does not clip."""
    env = _envelope(4)
    a = estimate_dynamic_range_db(_display(env, 60.0, level_db=-24.0), SPACING_XYZ)
    b = estimate_dynamic_range_db(_display(env, 60.0, level_db=-30.0), SPACING_XYZ)
    assert a == pytest.approx(b, rel=0.05)


def test_no_dynamic_range_without_speckle():
    """Water with one bright line, or a volume of a single grey level: nothing to measure."""
    vol = np.zeros(SHAPE_ZYX, np.uint8)
    vol[30:33, 30:33, :] = 200
    assert estimate_dynamic_range_db(vol, SPACING_XYZ) is None
    assert estimate_dynamic_range_db(np.full(SHAPE_ZYX, 120, np.uint8), SPACING_XYZ) is None


def test_dynamic_range_on_the_physics_set():
    """On pymust's volumes (40-60 dB) the estimate, where made, lies within 30 % of the generator's range.

    Measured 2026-12-25: made on 20 of the 37 volumes (the others hold too little tissue), -26 % to +25 %
    of the true range, median 6 %: the tolerance is the worst case rounded up, not a fit.
    """
    from echoguide.track.field import field_of_view
    from echoguide.track.intensity import tracking_voxels
    from echoguide.validation.labels import load_labelled_folder
    from pathlib import Path

    folder = Path(__file__).resolve().parents[2] / "validation" / "physics" / "volumes"
    made = []
    for lv in load_labelled_folder(folder):
        v = lv.volume
        fov = field_of_view(v)
        imaged = None
        if fov.half_angles_deg is not None:
            nz, ny, nx = v.voxels.shape
            k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
            imaged = fov.contains(v.us_from_ijk_points(np.stack([i, j, k], axis=-1).astype(float)))
        got = estimate_dynamic_range_db(tracking_voxels(v), v.spacing_mm, imaged=imaged)
        if got is not None:
            made.append((lv.name, got, lv.extra["scene"]["dynamic_range_db"]))
    assert len(made) >= 15
    for name, got, true in made:
        assert got == pytest.approx(true, rel=0.30), name


def test_dynamic_range_of_echoguides_heart_volume():
    """On a beating-heart volume of echoguide's own simulator (55 dB display, its speckle from a different
    scatterer model than pymust's) the estimate lies within 12 % (measured 53.3 dB, -3 %)."""
    from echoguide.sim import BeatingHeartScene
    from echoguide.track.intensity import tracking_voxels

    scene = BeatingHeartScene(seed=2, duration_s=2.0)
    volume = scene.simulate(0.0, 0).volume
    got = estimate_dynamic_range_db(tracking_voxels(volume), volume.spacing_mm)
    assert got == pytest.approx(scene.simulator.acoustics.dynamic_range_db, rel=0.12)
