"""Tests for echoguide.sim.cardiac (rhythm, EKG, phase functions) and
echoguide.sim.motion (mitral annulus template and trajectory, cam profile)."""

import numpy as np
import pytest

from echoguide.sim.cardiac import (
    SYSTOLE_PHASE,
    CardiacRhythm,
    contraction,
    leaflet_opening,
    systole_duration_s,
)
from echoguide.sim.motion import (
    THESIS_EIGENVALUES_MM2,
    CamProfile,
    MitralMotion,
    PhaseTemplate,
    mitral_template,
)

EIG = np.array(THESIS_EIGENVALUES_MM2)


def _irregular_rhythm(duration_s=30.0, seed=1):
    return CardiacRhythm.generate(
        duration_s, bpm=70.0, variability=0.15, premature_beat_rate=0.2, seed=seed
    )


def _pca(x):
    """Eigenvalues (descending) and eigenvectors (columns) of the sample covariance."""
    w, v = np.linalg.eigh(np.cov(x.T))
    return w[::-1], v[:, ::-1]


def _rotation_xyz(ax, ay, az):
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


# --------------------------------------------------------------------------
# rhythm


def test_zero_variability_gives_exact_periodic_r_peaks():
    r = CardiacRhythm.generate(10.0, bpm=75.0, t0_s=2.0)
    rr = 60.0 / 75.0
    np.testing.assert_allclose(np.diff(r.r_peaks_s), rr, rtol=0, atol=1e-12)
    assert r.r_peaks_s[0] == pytest.approx(2.0 - rr, abs=1e-12)
    assert r.start_s <= 2.0 - rr and r.end_s >= 2.0 + 10.0 + rr
    np.testing.assert_allclose(r.r_peaks_between(2.0, 4.0), [2.0, 2.8, 3.6], atol=1e-12)
    assert not r.premature.any()


def test_mean_rr_matches_bpm_and_variability_sets_rr_sd():
    r = CardiacRhythm.generate(2000.0, bpm=72.0, variability=0.1, seed=7)
    rr = r.rr_intervals_s
    assert rr.size > 2000
    assert rr.mean() == pytest.approx(60.0 / 72.0, rel=0.01)
    assert rr.std() / rr.mean() == pytest.approx(0.10, abs=0.01)
    assert rr.min() >= 0.3 - 1e-12 and rr.max() <= 3.0 + 1e-12


def test_premature_beats_rate_and_compensatory_pause():
    rate = 0.1
    r = CardiacRhythm.generate(3000.0, bpm=60.0, premature_beat_rate=rate, seed=3)
    rr = r.rr_intervals_s
    j = np.flatnonzero(r.premature)  # R-peak j is premature: rr[j-1] short, rr[j] long
    assert j.size / r.n_beats == pytest.approx(rate, abs=0.02)
    assert j.min() >= 1 and j.max() < r.n_beats  # every premature beat has its pause
    np.testing.assert_allclose(rr[j - 1], 0.65, atol=1e-9)
    np.testing.assert_allclose(rr[j], 1.35, atol=1e-9)
    np.testing.assert_allclose(rr[j - 1] + rr[j], 2.0, atol=1e-9)
    sinus = np.setdiff1d(np.arange(r.n_beats), np.r_[j - 1, j])
    np.testing.assert_allclose(rr[sinus], 1.0, atol=1e-9)


def test_premature_pause_spans_two_sinus_intervals_with_variability():
    r = CardiacRhythm.generate(2000.0, bpm=60.0, variability=0.05, premature_beat_rate=0.1, seed=4)
    rr = r.rr_intervals_s
    j = np.flatnonzero(r.premature)
    assert j.size / r.n_beats == pytest.approx(0.1, abs=0.02)
    assert np.mean(rr[j - 1]) == pytest.approx(0.65, abs=0.02)
    assert np.mean(rr[j - 1] + rr[j]) == pytest.approx(2.0, abs=0.02)


def test_premature_rate_half_is_bigeminy():
    r = CardiacRhythm.generate(100.0, premature_beat_rate=0.5, seed=0)
    p = r.premature[1:-1]
    assert np.all(p[1:] != p[:-1])
    np.testing.assert_allclose(np.sort(np.unique(np.round(r.rr_intervals_s, 9))), [0.65, 1.35])


def test_same_seed_same_rhythm_different_seed_different():
    kw = dict(bpm=80.0, variability=0.1, premature_beat_rate=0.1)
    a = CardiacRhythm.generate(60.0, seed=11, **kw)
    b = CardiacRhythm.generate(60.0, seed=11, **kw)
    c = CardiacRhythm.generate(60.0, seed=12, **kw)
    np.testing.assert_array_equal(a.r_peaks_s, b.r_peaks_s)
    np.testing.assert_array_equal(a.premature, b.premature)
    assert a.r_peaks_s.shape != c.r_peaks_s.shape or not np.array_equal(a.r_peaks_s, c.r_peaks_s)
    g1 = CardiacRhythm.generate(60.0, seed=np.random.default_rng(5), **kw)
    g2 = CardiacRhythm.generate(60.0, seed=np.random.default_rng(5), **kw)
    np.testing.assert_array_equal(g1.r_peaks_s, g2.r_peaks_s)


def test_longer_duration_extends_the_same_rhythm():
    kw = dict(bpm=65.0, variability=0.1, premature_beat_rate=0.15, seed=2)
    short = CardiacRhythm.generate(20.0, **kw)
    long = CardiacRhythm.generate(200.0, **kw)
    n = len(short.r_peaks_s)
    np.testing.assert_array_equal(long.r_peaks_s[:n], short.r_peaks_s)
    np.testing.assert_array_equal(long.premature[:n], short.premature)


def test_rhythm_arrays_are_read_only():
    r = CardiacRhythm.generate(5.0)
    with pytest.raises(ValueError):
        r.r_peaks_s[0] = 0.0


def test_phase_in_unit_interval_zero_at_r_peaks_and_monotone():
    r = _irregular_rhythm()
    t = np.linspace(r.start_s, r.end_s, 200_001)[:-1]
    phase = r.phase(t)
    assert phase.min() >= 0.0 and phase.max() < 1.0
    np.testing.assert_array_equal(r.phase(r.r_peaks_s[:-1]), 0.0)
    np.testing.assert_array_equal(r.beat_index(r.r_peaks_s[:-1]), np.arange(r.n_beats))
    unwrapped = r.unwrapped_phase(t)
    assert np.all(np.diff(unwrapped) > 0)
    np.testing.assert_allclose(unwrapped, r.beat_index(t) + phase, atol=1e-12)


def test_systole_boundary_at_documented_time():
    r = _irregular_rhythm()
    k = np.arange(r.n_beats)
    rr = r.rr_intervals_s
    # systole follows the preceding RR interval (beat 0: its own), at most 0.8 of the beat
    preceding = np.concatenate((rr[:1], rr[:-1]))
    t_end_systole = r.r_peaks_s[:-1] + np.minimum(0.35 * np.sqrt(preceding), 0.8 * rr)
    np.testing.assert_allclose(r.systole_end_s(k), t_end_systole, atol=1e-12)
    np.testing.assert_allclose(r.phase(t_end_systole), SYSTOLE_PHASE, atol=1e-9)
    # just before / after the boundary: systole / diastole
    assert np.all(r.phase(t_end_systole - 1e-4) < SYSTOLE_PHASE)
    assert np.all(r.phase(t_end_systole + 1e-4) > SYSTOLE_PHASE)
    assert systole_duration_s(1.0) == pytest.approx(0.35)
    assert systole_duration_s(0.5) == pytest.approx(0.35 * np.sqrt(0.5))


def test_warp_is_identity_at_60_bpm():
    r = CardiacRhythm.generate(10.0, bpm=60.0)
    t = np.linspace(0.0, 10.0, 10_001)[:-1]
    np.testing.assert_allclose(r.phase(t), t - np.floor(t), atol=1e-9)
    np.testing.assert_allclose(r.phase_rate_per_s(t), 1.0, atol=1e-9)


def test_phase_rate_is_continuous_derivative_of_unwrapped_phase():
    r = _irregular_rhythm()
    t = np.linspace(r.start_s + 0.01, r.end_s - 0.01, 20_001)
    h = 1e-6
    fd = (r.unwrapped_phase(t + h) - r.unwrapped_phase(t - h)) / (2 * h)
    rate = r.phase_rate_per_s(t)
    np.testing.assert_allclose(rate, fd, rtol=0, atol=1e-5)
    assert rate.min() > 0
    # continuous at the R-peaks, where the RR interval changes
    rp = r.r_peaks_s[1:-1]
    np.testing.assert_allclose(
        r.phase_rate_per_s(rp - 1e-9), r.phase_rate_per_s(rp + 1e-9), atol=1e-5
    )


def test_beat_index_rr_and_heart_rate():
    r = _irregular_rhythm()
    mid = 0.5 * (r.r_peaks_s[:-1] + r.r_peaks_s[1:])
    np.testing.assert_array_equal(r.beat_index(mid), np.arange(r.n_beats))
    np.testing.assert_allclose(r.rr_s(mid), r.rr_intervals_s)
    np.testing.assert_allclose(r.heart_rate_bpm(mid), 60.0 / r.rr_intervals_s)
    assert np.ndim(r.phase(mid[3])) == 0 and np.ndim(r.beat_index(mid[3])) == 0
    assert r.phase(mid.reshape(-1, 1)).shape == (r.n_beats, 1)


def test_r_peaks_between_half_open():
    r = CardiacRhythm.generate(10.0, bpm=60.0)
    np.testing.assert_allclose(r.r_peaks_between(1.0, 4.0), [1.0, 2.0, 3.0], atol=1e-12)
    assert r.r_peaks_between(1.2, 1.8).size == 0


def test_ekg_peaks_exactly_at_r_peaks_with_about_one_millivolt():
    r = _irregular_rhythm()
    for rp in r.r_peaks_s[1:-1]:
        dt = np.arange(-0.02, 0.02 + 1e-12, 1e-4)
        ekg = r.ekg_mv(rp + dt)
        assert abs(dt[np.argmax(ekg)]) <= 1e-4 + 1e-12
    at_r = r.ekg_mv(r.r_peaks_s[1:-1])
    np.testing.assert_allclose(at_r, 1.0, atol=0.02)
    # R is the largest deflection of every beat: nothing between two R-peaks exceeds them.
    # (A premature R-peak can sit on the tail of the coupling beat's T wave -- its QT follows
    # the preceding RR -- and so be 2e-4 mV higher than the R-peak that starts the beat: the
    # rising edge of the next R wave, sampled just before it, belongs to this beat.)
    t = np.arange(r.r_peaks_s[1], r.r_peaks_s[-1], 1e-3)
    ekg = r.ekg_mv(t)
    k = r.beat_index(t)
    r_mv = np.append(r.ekg_mv(r.r_peaks_s[:-1]), -np.inf)  # the last R-peak is outside the rhythm
    for i in range(1, r.n_beats):
        assert ekg[k == i].max() <= max(r_mv[i], r_mv[i + 1]) + 1e-12
    assert ekg.min() > -0.3


def test_rhythm_from_measured_r_peaks():
    r = CardiacRhythm([0.0, 0.9, 1.7, 2.7])
    assert r.bpm == pytest.approx(60.0 / 0.9)
    assert r.n_beats == 3
    assert r.phase(0.9) == 0.0
    with pytest.raises(ValueError, match="r_peaks_s"):
        CardiacRhythm([0.0, 1.0, 0.9])
    with pytest.raises(ValueError, match="r_peaks_s"):
        CardiacRhythm([0.0, 0.1])  # shorter than its systole
    with pytest.raises(ValueError, match="r_peaks_s"):
        CardiacRhythm([0.0])
    with pytest.raises(ValueError, match="premature"):
        CardiacRhythm([0.0, 1.0, 2.0], premature=[True, False])


@pytest.mark.parametrize(
    ("kwargs", "name", "exc"),
    [
        (dict(bpm=19.0), "bpm", ValueError),
        (dict(bpm=201.0), "bpm", ValueError),
        (dict(bpm=float("nan")), "bpm", ValueError),
        (dict(bpm="60"), "bpm", TypeError),
        (dict(duration_s=-1.0), "duration_s", ValueError),
        (dict(variability=-0.1), "variability", ValueError),
        (dict(variability=1.5), "variability", ValueError),
        (dict(premature_beat_rate=-0.1), "premature_beat_rate", ValueError),
        (dict(premature_beat_rate=0.6), "premature_beat_rate", ValueError),
        (dict(seed=-1), "seed", ValueError),
        (dict(seed=1.5), "seed", TypeError),
        (dict(t0_s=float("inf")), "t0_s", ValueError),
    ],
)
def test_generate_rejects_bad_input(kwargs, name, exc):
    args = dict(duration_s=10.0)
    args.update(kwargs)
    duration_s = args.pop("duration_s")
    with pytest.raises(exc, match=name):
        CardiacRhythm.generate(duration_s, **args)


def test_queries_outside_rhythm_or_bad_times_raise():
    r = CardiacRhythm.generate(10.0)
    for method in (r.phase, r.beat_index, r.rr_s, r.ekg_mv, r.phase_rate_per_s):
        with pytest.raises(ValueError, match="t_s"):
            method(r.end_s)
        with pytest.raises(ValueError, match="t_s"):
            method(r.start_s - 0.1)
        with pytest.raises(ValueError, match="t_s"):
            method(np.nan)
        with pytest.raises(TypeError, match="t_s"):
            method("soon")
    with pytest.raises(ValueError, match="t1_s"):
        r.r_peaks_between(3.0, 2.0)


# --------------------------------------------------------------------------
# mitral annulus template and motion


def test_pca_of_sampled_motion_matches_thesis_eigenvalues():
    # thesis 4.1.3: centroid sampled at 25 volumes/s; here 20 beats at 60 bpm
    m = MitralMotion(CardiacRhythm.generate(20.0, bpm=60.0))
    t = np.arange(0.0, 20.0, 1.0 / 25.0)
    eigenvalues, axes = _pca(m.displacement_mm(t))
    np.testing.assert_allclose(eigenvalues, EIG, rtol=0.05)
    explained = eigenvalues[0] / eigenvalues.sum()
    assert 0.65 <= explained <= 0.75
    # the PC frame is the principal-axis frame
    np.testing.assert_allclose(np.abs(axes), np.eye(3), atol=1e-6)


def test_pca_with_variable_rhythm_is_still_dominated_by_pc1():
    m = MitralMotion(CardiacRhythm.generate(120.0, bpm=70.0, variability=0.1, seed=9))
    eigenvalues, axes = _pca(m.displacement_mm(np.arange(0.0, 120.0, 0.04)))
    np.testing.assert_allclose(eigenvalues, EIG, rtol=0.25)
    assert 0.65 <= eigenvalues[0] / eigenvalues.sum() <= 0.8
    assert abs(axes[0, 0]) > 0.98


def test_thesis_eigenvalues_are_the_packaged_thesis_figures():
    """README: principal components 21.75, 5.49, 2.97 mm^2 (thesis Fig. 4.3); the constant the motion is
    built from is the packaged thesis figure, exactly."""
    from echoguide.experiments._output import thesis_figures

    assert THESIS_EIGENVALUES_MM2 == (21.75, 5.49, 2.97)
    assert list(THESIS_EIGENVALUES_MM2) == thesis_figures("mitral_motion")["eigenvalues_mm2"]


def test_template_is_zero_mean_uncorrelated_with_thesis_variances():
    tpl = mitral_template()
    assert tpl.n_components == 3 and tpl.n_harmonics == 10
    phase = np.arange(1000) / 1000.0
    x = tpl.value(phase)
    np.testing.assert_allclose(x.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cov(x.T, bias=True), np.diag(EIG), atol=1e-9)
    np.testing.assert_allclose(tpl.covariance_mm2(), np.diag(EIG), atol=1e-12)
    # exact for any uniform sampling with more than 20 points per cycle
    x21 = tpl.value(0.013 + np.arange(21) / 21.0)
    np.testing.assert_allclose(np.cov(x21.T, bias=True), np.diag(EIG), atol=1e-9)


def test_pc1_waveform_shape_systole_e_and_a_waves():
    m = MitralMotion(CardiacRhythm.generate(2.0))
    phase = np.arange(4000) / 4000.0
    pc1 = m.phase_displacement_mm(phase)[:, 0]
    stroke = pc1.max() - pc1.min()
    assert 10.0 < stroke < 20.0
    # fast systolic excursion toward the apex, peak at end-systole
    assert 0.28 <= phase[np.argmax(pc1)] <= 0.40
    assert pc1[int(0.30 * 4000)] - pc1[int(0.02 * 4000)] > 0.8 * stroke
    # E wave: most of the way back by mid-diastole
    assert pc1[int(0.36 * 4000)] - pc1[int(0.52 * 4000)] > 0.6 * stroke
    # A wave: a late-diastolic excursion, smaller than the systolic one
    late = (phase > 0.78) & (phase < 0.98)
    assert phase[np.argmin(pc1)] == pytest.approx(0.9, abs=0.04)
    a_wave = pc1[int(0.80 * 4000)] - pc1[late].min()
    assert 0.1 * stroke < a_wave < 0.5 * stroke
    # the other components are smaller
    other = m.phase_displacement_mm(phase)[:, 1:]
    assert np.all(other.max(axis=0) - other.min(axis=0) < 0.7 * stroke)


def test_frequency_content_reaches_10_hz_and_stops_there_at_60_bpm():
    m = MitralMotion(CardiacRhythm.generate(20.0, bpm=60.0))
    fs = 200.0
    t = np.arange(0.0, 20.0, 1.0 / fs)  # whole beats: no leakage
    x = m.displacement_mm(t)
    power = np.abs(np.fft.rfft(x, axis=0)) ** 2
    f = np.fft.rfftfreq(t.size, 1.0 / fs)
    total = power.sum(axis=0)
    assert np.all(power[f < 10.5].sum(axis=0) / total > 0.999)
    assert np.all(power[f > 10.5].sum(axis=0) / total < 1e-12)
    # there is content up to ~10 Hz: the 6-10 Hz band is not empty
    band = power[(f > 5.5) & (f < 10.5)].sum(axis=0) / total
    assert np.all(band > 1e-3)
    assert np.all(power[np.isclose(f, 10.0)][0] / total > 1e-5)


def test_velocity_and_acceleration_match_numerical_derivatives():
    m = MitralMotion(_irregular_rhythm())
    t = np.linspace(0.0, 30.0, 30_001)
    h = 1e-6
    v = m.velocity_mm_s(t)
    fd_v = (m.displacement_mm(t + h) - m.displacement_mm(t - h)) / (2 * h)
    # central differences: truncation ~h^2 |x'''|, rounding ~1e-16 |x| / h
    np.testing.assert_allclose(v, fd_v, rtol=0, atol=1e-5 * np.abs(v).max())
    a = m.acceleration_mm_s2(t)
    fd_a = (m.velocity_mm_s(t + h) - m.velocity_mm_s(t - h)) / (2 * h)
    # a jumps at the warp knots; a difference straddling one is off by <= jump / 2
    err = np.abs(a - fd_a)
    assert np.percentile(err, 99) < 1e-5 * np.abs(a).max()


def test_trajectory_is_continuous_across_changing_rr():
    m = MitralMotion(_irregular_rhythm())
    dt = 1e-3
    t = np.arange(0.0, 30.0, dt)
    x = m.displacement_mm(t)
    v = m.velocity_mm_s(t)
    a = m.acceleration_mm_s2(t)
    v_max, a_max = np.abs(v).max(), np.abs(a).max()
    # no jumps: a 1 ms step moves at most sup|v| dt, and the sampled max|v|
    # is within a_max dt / 2 of sup|v|
    step = np.abs(np.diff(x, axis=0))
    assert step.max() <= (v_max + 0.5 * a_max * dt) * dt
    # ... and locally (Taylor): at most |v(t)| dt + sup|a| dt^2 / 2, ~0.1 mm in a typical step;
    # a jump between beats would be several mm. (The fastest step here is 0.84 mm: the diastole
    # of a 0.46 s coupling beat that follows a 1.35 s compensatory pause, its systole set by the
    # pause, runs in 0.09 s.)
    assert np.all(step <= np.abs(v[:-1]) * dt + 0.5 * a_max * dt**2)
    # the velocity is continuous too (the time warp is C1): |dv| <= sup|a| dt
    assert np.abs(np.diff(v, axis=0)).max() <= 1.1 * a_max * dt
    rp = m.rhythm.r_peaks_s[1:-1]
    np.testing.assert_allclose(m.displacement_mm(rp - 1e-9), m.displacement_mm(rp), atol=1e-5)
    np.testing.assert_allclose(m.velocity_mm_s(rp - 1e-9), m.velocity_mm_s(rp), atol=1e-3)


def test_phase_displacement_matches_time_displacement():
    r = _irregular_rhythm()
    m = MitralMotion(r)
    t = np.linspace(0.0, 30.0, 1001)
    np.testing.assert_allclose(m.displacement_mm(t), m.phase_displacement_mm(r.phase(t)))
    np.testing.assert_allclose(m.phase_displacement_mm(0.25), m.phase_displacement_mm(3.25))
    assert m.displacement_mm(1.0).shape == (3,)
    assert m.displacement_mm(t.reshape(7, 143)).shape == (7, 143, 3)
    assert m.velocity_mm_s(t.reshape(7, 143)).shape == (7, 143, 3)


def test_scale_scales_amplitude():
    r = CardiacRhythm.generate(5.0)
    t = np.linspace(0.0, 5.0, 101)
    base = MitralMotion(r)
    double = MitralMotion(r, scale=2.0)
    np.testing.assert_allclose(double.displacement_mm(t), 2.0 * base.displacement_mm(t))
    np.testing.assert_allclose(double.velocity_mm_s(t), 2.0 * base.velocity_mm_s(t))
    np.testing.assert_allclose(double.template.covariance_mm2(), 4.0 * np.diag(EIG), atol=1e-9)


def test_scene_frame_rotation():
    rot = _rotation_xyz(0.3, -0.7, 1.1)
    m = MitralMotion(CardiacRhythm.generate(20.0), scene_from_pc=rot)
    t = np.arange(0.0, 20.0, 0.04)
    d_pc = m.displacement_mm(t)
    d_scene = m.displacement_mm(t, frame="scene")
    np.testing.assert_allclose(d_scene, d_pc @ rot.T, atol=1e-12)
    np.testing.assert_allclose(m.velocity_mm_s(t, frame="scene"), m.velocity_mm_s(t) @ rot.T)
    eigenvalues, axes = _pca(d_scene)
    np.testing.assert_allclose(eigenvalues, EIG, rtol=0.05)
    np.testing.assert_allclose(np.abs(np.sum(axes * rot, axis=0)), 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="frame"):
        m.displacement_mm(t, frame="us")


def test_motion_rejects_bad_input():
    r = CardiacRhythm.generate(5.0)
    with pytest.raises(TypeError, match="rhythm"):
        MitralMotion(60.0)
    with pytest.raises(ValueError, match="scale"):
        MitralMotion(r, scale=0.0)
    with pytest.raises(ValueError, match="scene_from_pc"):
        MitralMotion(r, scene_from_pc=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="scene_from_pc"):
        MitralMotion(r, scene_from_pc=np.eye(2))
    with pytest.raises(ValueError, match="eigenvalues_mm2"):
        MitralMotion(r, eigenvalues_mm2=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="t_s"):
        MitralMotion(r).displacement_mm(100.0)
    with pytest.raises(ValueError, match="phase"):
        MitralMotion(r).phase_displacement_mm(np.nan)
    with pytest.raises(ValueError, match="cos_mm"):
        PhaseTemplate(np.zeros((3, 4)), np.zeros((3, 5)))


# --------------------------------------------------------------------------
# cam


def test_cam_reproduces_pc1_at_60_bpm():
    cam = CamProfile()
    m = MitralMotion(CardiacRhythm.generate(5.0, bpm=60.0))
    t = np.linspace(0.0, 5.0, 501)
    np.testing.assert_allclose(cam.position_mm(t), m.displacement_mm(t)[:, 0], atol=1e-9)
    np.testing.assert_allclose(cam.velocity_mm_s(t), m.velocity_mm_s(t)[:, 0], atol=1e-7)
    x = cam.position_mm(np.arange(1000) / 1000.0)
    assert x.var() == pytest.approx(EIG[0], rel=1e-9)
    assert cam.stroke_mm == pytest.approx(x.max() - x.min(), rel=1e-2)


def test_cam_constant_rate_period_and_derivatives():
    cam = CamProfile(20.0, t0_s=0.5)
    t = np.linspace(0.0, 10.0, 2001)
    np.testing.assert_allclose(cam.position_mm(t + 3.0), cam.position_mm(t), atol=1e-9)
    assert cam.phase(0.5) == 0.0
    h = 1e-5
    v = cam.velocity_mm_s(t)
    fd_v = (cam.position_mm(t + h) - cam.position_mm(t - h)) / (2 * h)
    np.testing.assert_allclose(v, fd_v, atol=1e-5 * np.abs(v).max())
    a = cam.acceleration_mm_s2(t)
    fd_a = (cam.velocity_mm_s(t + h) - cam.velocity_mm_s(t - h)) / (2 * h)
    np.testing.assert_allclose(a, fd_a, atol=1e-5 * np.abs(a).max())
    # three times slower than 60 bpm: velocities a third
    fast = CamProfile(60.0, t0_s=0.5)
    assert np.abs(fast.velocity_mm_s(t)).max() == pytest.approx(3 * np.abs(v).max(), rel=1e-3)


def test_cam_driven_by_rhythm_follows_its_phase():
    r = _irregular_rhythm()
    cam = CamProfile(rhythm=r)
    m = MitralMotion(r)
    t = np.linspace(0.0, 30.0, 3001)
    np.testing.assert_allclose(cam.position_mm(t), m.displacement_mm(t)[:, 0], atol=1e-12)
    np.testing.assert_allclose(cam.velocity_mm_s(t), m.velocity_mm_s(t)[:, 0], atol=1e-9)
    np.testing.assert_allclose(cam.acceleration_mm_s2(t), m.acceleration_mm_s2(t)[:, 0], atol=1e-6)


def test_cam_rejects_bad_input():
    r = CardiacRhythm.generate(5.0)
    with pytest.raises(ValueError, match="bpm"):
        CamProfile(250.0)
    with pytest.raises(ValueError, match="bpm"):
        CamProfile(60.0, rhythm=r)
    with pytest.raises(TypeError, match="rhythm"):
        CamProfile(rhythm="sinus")
    with pytest.raises(ValueError, match="scale"):
        CamProfile(scale=-1.0)
    with pytest.raises(TypeError, match="t_s"):
        CamProfile().position_mm(None)


# --------------------------------------------------------------------------
# phase functions


@pytest.mark.parametrize("func", [contraction, leaflet_opening])
def test_phase_functions_are_bounded_smooth_and_periodic(func):
    phase = np.arange(10_000) / 10_000.0
    y = func(phase)
    assert y.min() >= 0.0 and y.max() <= 1.0
    np.testing.assert_allclose(func(phase + 1.0), y, atol=1e-12)
    np.testing.assert_allclose(func(phase - 2.0), y, atol=1e-12)
    # smooth and periodic: bounded first and second differences, also across 1 -> 0
    y_wrap = np.r_[y, y[:2]]
    d1 = np.diff(y_wrap) * 10_000
    d2 = np.diff(y_wrap, 2) * 10_000**2
    assert np.abs(d1).max() < 40.0
    assert np.abs(d2).max() < 5000.0
    assert np.ndim(func(0.3)) == 0


def test_contraction_end_diastole_to_end_systole():
    assert contraction(0.0) == 0.0
    assert contraction(SYSTOLE_PHASE) == pytest.approx(1.0)
    phase = np.linspace(0.0, SYSTOLE_PHASE, 200)
    assert np.all(np.diff(contraction(phase)) >= 0)  # ejection only shrinks the ventricle
    assert contraction(0.6) < 0.3  # E-wave filling
    assert contraction(0.98) == pytest.approx(0.0, abs=1e-12)


def test_leaflets_closed_in_systole_open_at_e_and_a():
    systole = np.linspace(0.0, SYSTOLE_PHASE, 200)
    np.testing.assert_array_equal(leaflet_opening(systole), 0.0)
    assert leaflet_opening(np.linspace(0.42, 0.50, 50)).max() > 0.95  # E
    assert leaflet_opening(np.linspace(0.64, 0.74, 50)).max() < 0.2  # diastasis
    assert leaflet_opening(np.linspace(0.82, 0.92, 50)).max() > 0.6  # A


def test_phase_functions_reject_bad_input():
    with pytest.raises(ValueError, match="phase"):
        contraction(np.inf)
    with pytest.raises(TypeError, match="phase"):
        leaflet_opening("diastole")
