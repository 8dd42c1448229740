"""InstrumentTracker._half_amplitude_blooms: a shaft's ends through a wide PSF, against a synthetic ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import erf

from echoguide.track.instrument import InstrumentTracker
from echoguide.track.radon import RadonSampler
from echoguide.volume import Volume


def _blurred_segment(start_mm, end_mm, sigma_mm, range_db, field_end_mm=None):
    """A bright line along x at y = 0, z = 30 from start_mm to end_mm, blurred along x by a Gaussian of
    sigma_mm and shown in dB over range_db (uint8), in 0.25 mm voxels; the volume ends at field_end_mm
    (default: 15 mm past the line's end)."""
    sp = 0.25
    x_hi = end_mm + 15.0 if field_end_mm is None else field_end_mm
    x = np.arange(start_mm - 15.0, x_hi + 1e-9, sp)
    amp = 0.5 * (erf((x - start_mm) / (math.sqrt(2) * sigma_mm)) - erf((x - end_mm) / (math.sqrt(2) * sigma_mm)))
    grey = np.clip(255.0 * (1.0 + 20.0 * np.log10(np.maximum(amp, 1e-12)) / range_db), 0, 255)
    vox = np.zeros((5, 5, len(x)), np.uint8)
    vox[2, 2, :] = np.round(grey).astype(np.uint8)
    A = np.diag([sp, sp, sp, 1.0])
    A[:3, 3] = (x[0], -2 * sp, 30.0 - 2 * sp)
    return Volume(vox, A), x, grey


@pytest.mark.parametrize("sigma_mm", [1.0, 2.5])
@pytest.mark.parametrize("range_db", [40.0, 60.0])
def test_ends_are_found_at_the_true_ends_whatever_the_blur_and_range(sigma_mm, range_db):
    # the visible extent: where the echo is above the display's floor (grey > 0), as the extent walk sees it
    vol, x, grey = _blurred_segment(0.0, 30.0, sigma_mm, range_db)
    seen = x[grey > 0]
    c = np.array([0.0, 0.0, 30.0])
    d = np.array([1.0, 0.0, 0.0])
    bloom_tip, bloom_far = InstrumentTracker._half_amplitude_blooms(RadonSampler(vol), c, d, float(seen[0]),
                                                                    float(seen[-1]), range_db)
    # the visible echo runs a few sigmas past each end; the half-amplitude points are the ends (0.5 mm:
    # two samples of the 0.25 mm walk and the 1.5 mm box filter's rounding)
    assert seen[0] < -sigma_mm and seen[-1] > 30.0 + sigma_mm
    assert abs(seen[0] + bloom_tip - 0.0) <= 0.5
    assert abs(seen[-1] - bloom_far - 30.0) <= 0.5


def test_an_end_cut_by_the_field_edge_does_not_bloom():
    # the shaft runs on to 60 mm; the field ends at 30 mm, where its echo is still at the shaft's level
    vol, x, grey = _blurred_segment(0.0, 60.0, 2.0, 50.0, field_end_mm=30.0)
    seen = x[grey > 0]
    _, bloom_far = InstrumentTracker._half_amplitude_blooms(
        RadonSampler(vol), np.array([0.0, 0.0, 30.0]), np.array([1.0, 0.0, 0.0]), float(seen[0]), float(seen[-1]), 50.0)
    assert seen[-1] >= 29.75 and bloom_far <= 0.5


def test_box_interval_matches_sampling_the_line():
    """_box_interval: the s range where a line lies in the voxel box, against a dense sampling of the line."""
    from echoguide.track.instrument import _box_interval

    rng = np.random.default_rng(0)
    hi = (69.0, 33.0, 95.0)
    s = np.linspace(-300.0, 300.0, 120001)  # 0.005 mm steps
    for _ in range(50):
        p0 = rng.uniform(-20.0, 120.0, 3)
        d = rng.normal(size=3)
        d[rng.integers(3)] *= rng.choice([0.0, 1.0])  # some lines parallel to a face
        pts = p0[None] + s[:, None] * d[None]
        ok = np.all((pts >= 0) & (pts <= np.asarray(hi)), axis=1)
        lo_s, hi_s = _box_interval(p0, d, hi)
        if not ok.any():
            assert lo_s > hi_s or hi_s - lo_s < 0.02
            continue
        step = s[1] - s[0]  # the sampled ends lie within one step inside the true ones
        assert lo_s == pytest.approx(s[ok][0], abs=step + 1e-9)
        assert hi_s == pytest.approx(s[ok][-1], abs=step + 1e-9)


@pytest.mark.parametrize("n", [1, 2, 5, 30, 31])
def test_median_over_rows_is_numpys(n):
    """_median_over_rows gives np.median(a, axis=0) exactly, odd and even counts."""
    from echoguide.track.instrument import _median_over_rows

    a = np.random.default_rng(n).normal(size=(n, 40))
    assert np.array_equal(_median_over_rows(a), np.median(a, axis=0))
