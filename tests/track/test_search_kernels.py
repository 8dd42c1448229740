"""The steady-state kernels (``_search_kernels``, serial ``_radon_kernels``) agree with their references bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide.track import _radon_kernels as _k
from echoguide.track import _search_kernels as _sk
from echoguide.track.instrument import _extent_walk_python
from echoguide.track.radon import pool_smooth_numpy
from echoguide.track.search import ridge_centres_numpy
from echoguide.track.target import _string_extent_python


def _ribbons(rng, n, na, nb):
    """Cross-sections with a blurred bright ribbon (and a second, fainter one), noise, some empty rows."""
    a = np.arange(na) * 0.2 - 0.1 * (na - 1)
    b = np.arange(nb) * 0.25 - 0.125 * (nb - 1)
    img = rng.uniform(0, 30, size=(n, na, nb))
    for r in range(n):
        for _ in range(2):
            ua, wb, amp = rng.uniform(a[0], a[-1]), rng.uniform(b[0], b[-1]), rng.uniform(50, 250)
            img[r] += amp * np.exp(-0.5 * ((a[:, None] - ua) / 0.4) ** 2 - 0.5 * ((b[None] - wb) / 0.9) ** 2)
    img[rng.random(n) < 0.1] = 0.0  # no ribbon at all
    img[rng.random(n) < 0.1, :, :] = 7.0  # flat: no weight above half the peak
    return np.round(img, 1), a, b  # ties between samples, as trilinear samples of uint8 voxels have


@pytest.mark.parametrize("nb", [17, 33, 6])
@pytest.mark.parametrize("leading_peak", [None, 0.7])
def test_ridge_centres_kernel_matches_numpy(nb, leading_peak):
    rng = np.random.default_rng(nb)
    img, a, b = _ribbons(rng, 60, 15, nb)
    want = ridge_centres_numpy(img, a, b, leading_peak)
    got = _sk.ridge_centres(img, a, b, -1.0 if leading_peak is None else leading_peak)
    for w, g in zip(want, got):
        np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("n", [1, 5, 8, 9, 16, 17, 33, 100, 128])
def test_numpy_order_sum(n):
    x = np.random.default_rng(n).normal(size=n) * 10.0 ** np.random.default_rng(n + 1).uniform(-3, 3, size=n)
    wts = np.abs(x)
    img = np.zeros((1, 3, n))
    img[0, 1] = wts
    # the centroid is sum(w * b) / sum(w), both summed as numpy sums
    b = x.copy()
    _, bc, _, ok = _sk.ridge_centres(img, np.array([-0.2, 0.0, 0.2]), b, -1.0)
    prof = np.clip(wts - 0.5 * wts.max(), 0.0, None)
    if ok[0]:
        assert bc[0] == (prof * b).sum() / prof.sum()


def _profiles(rng, n):
    q = rng.uniform(0, 200, size=n)
    ridge = rng.random(n) < 0.6
    ridge[n // 2 - 20: n // 2 + 20] = True
    inside = np.zeros(n, dtype=bool)
    lo, hi = sorted(rng.integers(0, n, size=2))
    inside[min(lo, n // 2 - 5): max(hi, n // 2 + 5)] = True
    return ridge & inside, q, inside


def test_extent_walk_kernel_matches_python():
    rng = np.random.default_rng(0)
    for trial in range(300):
        n = int(rng.integers(60, 700))
        ridge, q, inside = _profiles(rng, n)
        c0 = n // 2
        args = (float(rng.uniform(50, 150)), c0)
        kw = (int(rng.integers(1, 20)), int(rng.integers(1, 70)), int(rng.integers(1, 15)))
        for sign in (-1, 1):
            want = _extent_walk_python(ridge, q, inside, *args, sign, *kw)
            got = _sk.extent_walk(ridge, q, inside, *args, sign, *kw)
            assert (int(got[0]), bool(got[1]), int(got[2])) == (int(want[0]), bool(want[1]), int(want[2])), trial


def test_string_extent_kernel_matches_python():
    rng = np.random.default_rng(1)
    results = set()
    for trial in range(300):
        n = 241
        ridge = np.convolve(rng.normal(0, 20, size=n) + np.where(np.abs(np.arange(n) - 120) < rng.integers(5, 130),
                                                                  40.0, 0.0), np.ones(5) / 5, mode="same")
        inside = np.zeros(n, dtype=bool)
        inside[int(rng.integers(0, 110)): int(rng.integers(130, n + 1))] = True
        want = _string_extent_python(ridge, inside, 20.0, 120, 4, 0.5)
        got = _sk.string_extent(ridge, inside, 20.0, 120, 4, 0.5)
        assert got == want, trial
        results.add(math.isinf(want))
    assert results == {True, False}  # both outcomes exercised


@pytest.mark.parametrize("shape", [(7, 9, 11), (40, 20, 33), (1, 2, 3)])
def test_serial_pool_smooth_matches_parallel_and_numpy(shape):
    vol = np.random.default_rng(2).integers(0, 256, size=shape).astype(np.uint8)
    cz, cy, cx = ((n + 1) // 2 for n in shape)
    serial, parallel = np.empty((cz, cy, cx), np.float32), np.empty((cz, cy, cx), np.float32)
    _k.pool_smooth_serial(vol, serial)
    _k.pool_smooth(vol, parallel)
    np.testing.assert_array_equal(serial, parallel)
    np.testing.assert_allclose(serial, pool_smooth_numpy(vol), rtol=1e-6, atol=1e-4)


def test_small_vector_helpers_match_numpy_bit_for_bit():
    from echoguide.track.search import _cross, _norm

    rng = np.random.default_rng(3)
    for _ in range(2000):
        a, b = rng.normal(size=3) * 10.0 ** rng.uniform(-3, 3), rng.normal(size=3)
        assert _norm(a) == np.linalg.norm(a)
        np.testing.assert_array_equal(_cross(a, b), np.cross(a, b))
    x = rng.normal(size=(50, 3))
    np.testing.assert_array_equal(np.sqrt(np.add.reduce(x * x, axis=1)), np.linalg.norm(x, axis=1))
