"""Pieces of local instrument tracking: marker assignment with the previous roll, the wide local search,
the fast paths (perturbation basis, background median) against their references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide import Volume
from echoguide.markers import MarkerLayout
from echoguide.track.instrument import _Background
from echoguide.track.markers import assign_markers
from echoguide.track.radon import RadonSampler
from echoguide.track.search import (
    Line,
    local_candidates,
    perturbation_bases,
    perturbation_basis,
    refine_line,
    ridge_contrast,
)

LAYOUT = MarkerLayout()  # rings at 3 and 8 mm, helix over 11-21 mm


def _peaks(tip_mm: float, roll_rad: float, extra=()):
    offs = LAYOUT.marker_offsets_mm(roll_rad)
    p = np.sort(np.concatenate([tip_mm + offs, np.asarray(extra, dtype=float)]))
    return p, np.full(len(p), 0.7)


def test_a_triple_must_keep_the_previous_roll():
    roll = math.radians(180.0)
    peaks, scores = _peaks(0.0, roll)
    fit = assign_markers(peaks, scores, LAYOUT, extent_tip_mm=0.0, prev_tip_mm=0.5, prev_roll_rad=roll + 0.1)
    assert fit is not None and abs(fit.tip_offset_mm) < 1e-9
    assert abs(fit.roll_rad - roll) < 1e-6
    # the same triple 30 degrees away from the previous roll has taken tissue for a marker
    assert assign_markers(peaks, scores, LAYOUT, extent_tip_mm=0.0, prev_tip_mm=0.5,
                          prev_roll_rad=roll + math.radians(30.0), pairs=False) is None
    # without a previous roll (detection) it is accepted as before
    assert assign_markers(peaks, scores, LAYOUT, extent_tip_mm=0.0, prev_tip_mm=0.5) is not None


def test_a_pair_stands_in_for_a_hidden_marker_only_with_the_previous_roll():
    roll = math.radians(180.0)
    offs = LAYOUT.marker_offsets_mm(roll)
    tip = -4.0  # the visible echo starts 4 mm after the tip (tissue hides the shaft's end and ring 1)
    peaks, scores = np.array([tip + offs[1], tip + offs[2]]), np.array([0.7, 0.7])
    assert assign_markers(peaks, scores, LAYOUT, extent_tip_mm=0.0) is None  # two peaks are no triple
    kw = {"extent_tip_mm": 0.0, "extent_before_mm": 28.0, "prev_roll_rad": roll}
    fit = assign_markers(peaks, scores, LAYOUT, prev_tip_mm=tip + 1.0, **kw)
    assert fit is not None and abs(fit.tip_offset_mm - tip) < 1e-9
    assert abs((fit.roll_rad - roll + math.pi) % (2 * math.pi) - math.pi) < 1e-6
    assert assign_markers(peaks, scores, LAYOUT, prev_tip_mm=tip + 1.0, pairs=False, **kw) is None
    # a pair is weaker evidence: it must agree with the previous tip within 4 mm (a triple: prev_tol_mm)
    assert assign_markers(peaks, scores, LAYOUT, prev_tip_mm=tip + 6.0, prev_tol_mm=10.0, **kw) is None


def test_a_pair_that_fits_two_hypotheses_is_ambiguous():
    # roll such that helix - ring 2 equals the ring gap: (ring 1, ring 2) and (ring 2, helix) look alike
    roll = LAYOUT.roll_from_helix_offset(LAYOUT.ring_offsets_mm[1] + 5.0)
    peaks, scores = np.array([8.0, 13.0]), np.array([0.7, 0.7])
    assert assign_markers(peaks, scores, LAYOUT, extent_tip_mm=2.0, prev_tip_mm=2.0, prev_roll_rad=roll,
                          extent_before_mm=10.0) is None


def _line_volume(center, direction, shape=(120, 60, 80), spacing=0.5):
    """A bright thin line (grey 200) on dark speckle-free background; voxel (k, j, i), isotropic spacing."""
    nz, ny, nx = shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    origin = -0.5 * spacing * np.array([nx - 1, ny - 1, 0.0])
    p = np.stack([i, j, k], axis=-1) * spacing + origin
    v = p - center
    dist = np.linalg.norm(v - (v @ direction)[..., None] * direction, axis=-1)
    vox = np.clip(200.0 * np.exp(-0.5 * (dist / 0.6) ** 2) + 20.0, 0, 255).astype(np.uint8)
    aff = np.eye(4)
    aff[:3, :3] *= spacing
    aff[:3, 3] = origin
    return Volume(vox, aff)


def test_local_candidates_find_a_line_beyond_the_thesis_window():
    """The line moved 5 mm and 12 degrees from the previous one: the wide search's best candidate, refined,
    lies on it (the +-2.4 mm / +-10 degree window of the refinement alone does not reach it)."""
    d0 = np.array([1.0, 0.0, 0.5]) / math.sqrt(1.25)
    c0 = np.array([0.0, 0.0, 30.0])
    e1, e2 = perturbation_basis(d0)
    t = math.tan(math.radians(12.0))
    d1 = (d0 + t * e2) / np.linalg.norm(d0 + t * e2)
    c1 = c0 + 5.0 * e1
    sampler = RadonSampler(_line_volume(c1, d1))
    prev = Line(c0, d0, -math.inf)
    cands = local_candidates(sampler, prev, 20.0, offset_mm=7.0, tilt_deg=20.0)
    assert cands
    levels = ((0.6, 2.0, 1, True), (0.5, 1.5, 1, False), (0.25, 0.75, 1, False), (0.12, 0.35, 1, False))
    best = max((refine_line(sampler, c, 20.0, levels) for c in cands), key=lambda ln: ln.value)
    v = best.center_mm - c1
    assert np.linalg.norm(v - (v @ d1) * d1) < 0.3
    assert math.degrees(math.acos(min(1.0, abs(float(best.direction @ d1))))) < 1.5
    narrow = refine_line(sampler, prev, 20.0, ((1.2, 5.0, 2, True), (0.5, 1.5, 1, False)))
    w = narrow.center_mm - c1
    assert np.linalg.norm(w - (w @ d1) * d1) > 1.0  # the thesis' window alone stays off the line


def test_perturbation_basis_fast_path_matches_the_batched_one():
    rng = np.random.default_rng(5)
    d = rng.normal(size=(500, 3))
    d = np.vstack([d, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1e-9, 0.0, 1.0]]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    e1, e2 = perturbation_bases(d)
    for k in range(len(d)):
        a, b = perturbation_basis(d[k])
        np.testing.assert_allclose(a, e1[k], atol=1e-12)
        np.testing.assert_allclose(b, e2[k], atol=1e-12)


@pytest.mark.parametrize("shape", [(204, 48, 128), (13, 7, 9), (5, 5, 5)])
def test_background_median_by_histogram_equals_numpy(shape):
    rng = np.random.default_rng(1)
    for trial in range(10):
        v = (rng.integers(0, 256, shape) if trial % 2 else rng.integers(0, 4, shape) * 60).astype(np.uint8)
        assert _Background.of(v).median == float(np.median(v[::4, ::4, ::4]))
    f = rng.random(shape).astype(np.float32)
    assert _Background.of(f).median == float(np.median(f[::4, ::4, ::4]))


def test_ridge_contrast_outside_the_field_is_not_a_dark_side():
    """A bright line one voxel inside the box's edge, its outer side line outside the volume: with
    ``field_only`` the ridge is not shown (-inf), without it the outside (read as 0) passes for dark."""
    vox = np.zeros((40, 40, 40), np.uint8)
    vox[20, :, 1] = 200  # along y, at x = 1 voxel from the x = 0 face
    vox[20, :, 20] = 200  # and the same line well inside
    vol = Volume(vox, np.eye(4))
    sampler = RadonSampler(vol, backend="numpy")
    c, d = np.array([[1.0, 20.0, 20.0]]), np.array([[0.0, 1.0, 0.0]])
    e1, e2 = np.array([[0.0, 0.0, -1.0]]), np.array([[1.0, 0.0, 0.0]])
    value = sampler.segment_means(c, d, 20.0)
    kw = dict(offset_mm=4.0, behind=False, bases=(e1, e2))
    assert ridge_contrast(sampler, c, d, value, 20.0, **kw)[0] > 150
    assert ridge_contrast(sampler, c, d, value, 20.0, field_only=True, **kw)[0] == -np.inf
    # the same line well inside: both agree
    c_in = np.array([[20.0, 20.0, 20.0]])
    v_in = sampler.segment_means(c_in, d, 20.0)
    assert ridge_contrast(sampler, c_in, d, v_in, 20.0, field_only=True, **kw)[0] == \
        ridge_contrast(sampler, c_in, d, v_in, 20.0, **kw)[0]


def test_coarse_candidates_on_two_grid_phases():
    """``phases=2`` adds the position grid shifted by half a step (a body-centred lattice): a bright tube
    in speckle-like noise is found by both, within the 10 degree lattice and a pooled grid step; any
    other phase count is refused."""
    from echoguide.track.search import coarse_candidates

    rng = np.random.default_rng(3)
    nz, ny, nx = 60, 40, 70
    z, y, x = np.meshgrid(np.arange(nz) * 0.6, np.arange(ny) * 0.6, np.arange(nx) * 0.6, indexing="ij")
    p0, d = np.array([8.0, 11.7, 14.0]), np.array([math.cos(0.4), 0.1, -math.sin(0.4)])
    d /= np.linalg.norm(d)
    rel = np.stack([x, y, z], axis=-1) - p0
    dist = np.linalg.norm(rel - (rel @ d)[..., None] * d, axis=-1)
    along = rel @ d
    vox = 30 * rng.random((nz, ny, nx)) + 200 * np.exp(-0.5 * (dist / 1.0) ** 2) * ((along > 0) & (along < 30))
    vol = Volume(np.clip(vox, 0, 255).astype(np.uint8), np.diag([0.6, 0.6, 0.6, 1.0]))
    for phases in (1, 2):
        sampler = RadonSampler(vol)
        lines = coarse_candidates(sampler, 20.0, max_keep=6, phases=phases)
        best = lines[0]
        u = best.direction / np.linalg.norm(best.direction)
        assert math.degrees(math.acos(min(abs(float(u @ d)), 1.0))) < 10.0, phases
        off = best.center_mm - p0
        assert np.linalg.norm(off - (off @ d) * d) < 2.5, phases
        # every candidate sits on a grid position of the pooled volume: all indices even (the first grid,
        # step 2), or all odd (the second); the second grid only with phases=2
        coarse = sampler.coarse()
        ijk = np.array([coarse.ijk_from_us[:3, :3] @ ln.center_mm + coarse.ijk_from_us[:3, 3] for ln in lines])
        np.testing.assert_allclose(ijk, np.round(ijk), atol=1e-6)
        parity = np.round(ijk).astype(int) % 2
        assert np.all((parity == 0).all(axis=1) | (parity == 1).all(axis=1)), parity
        assert parity.any() == (phases == 2), (phases, parity)
    with pytest.raises(ValueError, match="phases"):
        coarse_candidates(RadonSampler(vol), 20.0, phases=3)
    with pytest.raises(ValueError, match="grid_step"):
        coarse_candidates(RadonSampler(vol), 20.0, phases=2, grid_step=1)
