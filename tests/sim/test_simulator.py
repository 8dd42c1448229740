"""Simulator tests: kernel agreement, speckle statistics, instrument appearance, materials, shadow, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide.experiments.tank import load_thesis_figures
from echoguide.sim import (Acoustics, BeatingHeartScene, Instrument, InstrumentPlacement, MarkerLayout, ProbeGeometry,
                           SceneFrame, ServoTankScene, SimulatedSource, Simulator, TankScene, TissuePrimitive,
                           XTarget, tank_protocol)
from echoguide.sim import _kernels, _reference

SMALL = ProbeGeometry(shape_xyz=(40, 16, 56), extent_mm=(24.0, 10.0, 24.0))
SMALL_PYR = ProbeGeometry(shape_xyz=(40, 16, 56), extent_mm=(24.0, 10.0, 24.0), pyramidal=True,
                          half_angle_x_deg=35.0, half_angle_y_deg=20.0)


def _busy_frame():
    """Every primitive type, a marker-equipped metal instrument, the X target and blood."""
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    tissue = (
        TissuePrimitive("shell", np.array([0.0, 0.0, 12.0]), (9.0, 6.0, 8.0), 0.08, thickness_mm=2.0,
                        material_scale=(1.1, 0.9, 1.0), clip_z_mm=5.0),
        TissuePrimitive("ellipsoid", np.array([3.0, 1.0, 15.0]), (2.0, 2.0, 4.0), 0.1, rotation=rot),
        TissuePrimitive("torus", np.array([-2.0, 0.0, 18.0]), (5.0, 1.2, 0.0), 0.15, field_offset=(7.0, 3.0, 1.0)),
        TissuePrimitive("box", np.array([4.0, 0.0, 6.0]), (3.0, 4.0, 0.6), 0.12, anchor_mm=np.array([4.5, 0.0, 6.2])),
        TissuePrimitive("halfspace", np.array([0.0, 0.0, 21.0]), (0, 0, 0), 0.03),
    )
    inst = Instrument(diameter_mm=2.1, material="bare_steel", markers=MarkerLayout())
    pose = InstrumentPlacement(np.array([-3.0, 0.5, 10.0]), np.array([-0.9, 0.1, -0.3]), 1.0)
    target = XTarget(np.array([2.0, 0.0, 14.0]), np.array([1.0, 0.2, 0.0]), np.array([0.0, 1.0, 0.1]))
    return SceneFrame(tissue=tissue, blood_echogenicity=0.004, instrument=inst, instrument_pose=pose, target=target)


@pytest.mark.parametrize("probe", [SMALL, SMALL_PYR], ids=["box", "pyramid"])
def test_numba_kernels_agree_with_numpy_reference(probe):
    frame = _busy_frame()
    sims = {b: Simulator(probe, Acoustics(), seed=3, backend=b) for b in ("numba", "numpy")}
    vols = {}
    envs = {}
    for b, sim in sims.items():
        vols[b], envs[b] = sim.render(frame, t_s=0.5, frame_index=7, return_envelope=True)
    # Envelopes agree to float32 rounding (kernels accumulate in complex64, the reference in complex128).
    np.testing.assert_allclose(envs["numba"], envs["numpy"], rtol=2e-4, atol=1e-7)
    # The kernel's log compression bins the power to 2**-8 relative (< 0.02 dB): at most one grey level apart.
    diff = np.abs(vols["numba"].voxels.astype(int) - vols["numpy"].voxels.astype(int))
    assert diff.max() <= 1
    assert np.mean(diff) < 0.05
    assert vols["numba"].voxels.std() > 10  # the scene is not empty


def test_tissue_block_culling_changes_nothing():
    """The kernel's block skipping must not drop voxels: compare with the unblocked reference per primitive."""
    frame = _busy_frame()
    sim = Simulator(SMALL, seed=1)
    for prim in frame.tissue:
        a = sim.empty_echo()
        b = sim.empty_echo()
        prims = prim.pack()[None, :]
        boxes = sim._box_around(prim.center_mm, prim.bounding_radius_mm())[None, :]
        _kernels.tissue_pass(a, prims, boxes, sim.field, sim._origin, sim._spacing)
        _reference.tissue_pass(b, prims, boxes, sim.field, sim._origin, sim._spacing)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, err_msg=prim.kind)
        assert np.abs(a).max() > 0, prim.kind


def test_speckle_is_fully_developed_rayleigh():
    """Envelope mean/std in a homogeneous region before log compression: Rayleigh value 1.91."""
    probe = ProbeGeometry(shape_xyz=(96, 32, 128), extent_mm=(50.0, 20.0, 50.0))
    ac = Acoustics(attenuation_db_cm_mhz=0.0, noise_level=0.0)
    sim = Simulator(probe, ac, seed=11)
    frame = SceneFrame(tissue=(TissuePrimitive("box", np.array([0.0, 0.0, 25.0]), (30.0, 15.0, 30.0), 0.1),))
    _, env = sim.render(frame, return_envelope=True)
    region = env[10:-10, 4:-4, 8:-8].astype(np.float64)
    ratio = region.mean() / region.std()
    rayleigh = math.sqrt(math.pi / (4 - math.pi))  # 1.913
    assert abs(ratio - rayleigh) < 0.06, ratio


def test_lateral_psf_widens_with_depth():
    probe = ProbeGeometry(shape_xyz=(128, 16, 160), extent_mm=(60.0, 10.0, 80.0))
    sim = Simulator(probe, Acoustics(attenuation_db_cm_mhz=0.0, noise_level=0.0), seed=2)
    frame = SceneFrame(tissue=(TissuePrimitive("box", np.array([0.0, 0.0, 40.0]), (40.0, 10.0, 45.0), 0.1),))
    _, env = sim.render(frame, return_envelope=True)

    def corr_len(rows):
        x = rows - rows.mean(axis=-1, keepdims=True)
        f = np.fft.rfft(x, axis=-1)
        ac = np.fft.irfft(np.abs(f) ** 2, axis=-1).mean(axis=(0, 1))
        ac /= ac[0]
        return int(np.argmax(ac < 0.5))

    shallow = corr_len(env[20:40].astype(float))
    deep = corr_len(env[130:150].astype(float))
    assert deep > shallow, (shallow, deep)


def _surface_line_profile(volume, pose, radius_mm, offset_mm=(0.0, 0.0), s_range=(2.0, 25.0)):
    """Mean grey value along the shaft's leading-surface line, shifted by offset (lateral-ish, toward probe)."""
    d = pose.direction
    up = np.array([0.0, 0.0, -1.0])
    up = up - np.dot(up, d) * d
    up /= np.linalg.norm(up)
    side = np.cross(d, up)
    s = np.arange(*s_range, 0.25)
    pts = pose.tip_mm + s[:, None] * d + (radius_mm + offset_mm[1]) * up + offset_mm[0] * side
    ijk = np.rint(volume.ijk_from_us_points(pts)).astype(int)
    nz, ny, nx = volume.voxels.shape
    ok = (ijk >= 0).all(1) & (ijk[:, 0] < nx) & (ijk[:, 1] < ny) & (ijk[:, 2] < nz)
    ijk = ijk[ok]
    return float(volume.voxels[ijk[:, 2], ijk[:, 1], ijk[:, 0]].astype(float).mean())


# Thesis Fig. 3.6 / section 3.3: the angle beyond which each material was no longer tracked
# (echoguide/data/thesis_figures.json, instrument_tracking.material_limits_deg: tape 50, acetyl 45,
# wood 30, acrylic-coated steel 20), and uncoated metal (Huang et al., quoted there) ~20 degrees.
THESIS_LIMIT_DEG = {m: load_thesis_figures()["material_limits_deg"][m] for m in ("acrylic_steel", "wood", "acetyl")}
TANK_PHIS = {"tape_steel": (0, 30, 50, 60), "bare_steel": (0, 20, 30, 50),
             **{m: (0, lim - 10, lim + 10) for m, lim in THESIS_LIMIT_DEG.items()}}


@pytest.fixture(scope="module")
def tank_volumes():
    """Tank volumes of a rod of each material at the angles of TANK_PHIS (centre position)."""
    out = {}
    trials = {t.phi_deg: t for t in tank_protocol(phis_deg=sorted({p for ps in TANK_PHIS.values() for p in ps}),
                                                  n_positions=1)}
    for material, phis in TANK_PHIS.items():
        inst = Instrument(diameter_mm=5.2, material=material)
        for phi in phis:
            scene = TankScene(inst, trials[phi].pose, seed=5)
            out[material, phi] = (scene.simulate(0.0, 0), trials[phi].pose)
    return out


def _contrast(tank_volumes, material, phi):
    """Grey level on the shaft's leading surface minus 6 mm beside it."""
    sim, pose = tank_volumes[material, phi]
    return _surface_line_profile(sim.volume, pose, 2.6) - _surface_line_profile(sim.volume, pose, 2.6, (6.0, 0.0))


def test_instrument_appears_where_ground_truth_says(tank_volumes):
    sim, pose = tank_volumes["tape_steel", 30]
    assert np.allclose(sim.truth.instrument_tip_mm, pose.tip_mm)
    on = _surface_line_profile(sim.volume, pose, 2.6)
    for off in ((3.0, 0.0), (-3.0, 0.0), (0.0, 3.0)):
        away = _surface_line_profile(sim.volume, pose, 2.6, off)
        assert on > away + 40, (on, off, away)
    # Nothing beyond the tip.
    beyond = _surface_line_profile(sim.volume, pose, 2.6, s_range=(-20.0, -4.0))
    assert on > beyond + 40


def test_bare_steel_loses_contrast_with_angle_while_tape_keeps_it(tank_volumes):
    """README: bare steel specular and invisible beyond ~20 degrees, tape-coated steel diffuse to 60."""
    bare = {p: _contrast(tank_volumes, "bare_steel", p) for p in TANK_PHIS["bare_steel"]}
    tape = {p: _contrast(tank_volumes, "tape_steel", p) for p in TANK_PHIS["tape_steel"]}
    assert bare[0] > 80
    # invisible: under 5 % of its normal-incidence contrast, i.e. within the speckle (1-2 % measured)
    assert all(bare[p] < 0.05 * bare[0] for p in (20, 30, 50)), bare
    assert tape[50] > 0.6 * tape[0] and tape[50] > 60, tape
    # a Lambertian surface keeps cos 60 = 0.5 of its normal-incidence echo at 60 degrees
    assert tape[60] > 0.5 * tape[0] and tape[60] > 60, tape


@pytest.mark.parametrize("material", sorted(THESIS_LIMIT_DEG))
def test_coated_and_non_metal_rods_fade_near_the_thesis_limit(tank_volumes, material):
    """README: acrylic, wood and acetyl lie in between bare steel (gone by 20 degrees) and tape (kept to 60):
    each keeps over a quarter of its normal-incidence contrast 10 degrees below the angle where the thesis
    lost it and under a quarter 10 degrees above it, where tape still keeps over half its echo."""
    lim = THESIS_LIMIT_DEG[material]
    c = {p: _contrast(tank_volumes, material, p) for p in TANK_PHIS[material]}
    assert c[0] > 80, c
    assert c[lim - 10] > 0.25 * c[0], c
    assert c[lim + 10] < 0.25 * c[0], c
    tape0 = _contrast(tank_volumes, "tape_steel", 0)
    tape_at = _contrast(tank_volumes, "tape_steel", min((p for p in TANK_PHIS["tape_steel"] if p >= lim + 10)))
    assert tape_at > 0.5 * tape0


def test_acoustic_shadow_below_the_shaft(tank_volumes):
    sim, pose = tank_volumes["tape_steel", 0]
    vol = sim.volume
    # Horizontal rod at the centre along -x from the tip: mat columns under it vs. beside it.
    mat_k = slice(int(0.92 * vol.voxels.shape[0]), vol.voxels.shape[0])
    x_under = vol.ijk_from_us_points(np.array([pose.tip_mm[0] - 15.0, 0.0, 0.0]))[0]
    x_free = vol.ijk_from_us_points(np.array([pose.tip_mm[0] + 15.0, 0.0, 0.0]))[0]
    j_axis = int(round(vol.ijk_from_us_points(pose.tip_mm)[1]))
    under = vol.voxels[mat_k, j_axis - 1:j_axis + 2, int(x_under) - 5:int(x_under) + 5].mean()
    free = vol.voxels[mat_k, j_axis - 1:j_axis + 2, int(x_free) - 5:int(x_free) + 5].mean()
    assert under < free - 30, (under, free)


def test_markers_visible_and_roll_encoded():
    inst = Instrument.anchor_driver()
    mk = inst.markers
    for roll in (0.3, 2.0, 5.5):
        assert math.isclose(mk.roll_from_helix_offset(mk.helix_visible_offset_mm(roll)), roll, abs_tol=1e-9)
    pose = InstrumentPlacement(np.array([0.0, 0.0, 40.0]), np.array([-1.0, 0.0, -0.1]), 2.0)
    scene = TankScene(inst, pose, seed=1)
    sim = scene.simulate(0.0)
    markers = sim.truth.instrument_markers_mm
    assert markers.shape == (3, 3)
    np.testing.assert_allclose(markers[2], pose.tip_mm + mk.helix_visible_offset_mm(2.0) * pose.direction)
    vol = sim.volume
    r = inst.radius_mm + mk.height_mm
    up = np.array([0.0, 0.0, -1.0])

    def grey_at(offset):
        best = 0.0
        for lift in np.linspace(r - 0.6, r + 0.6, 5):
            p = pose.tip_mm + offset * pose.direction + lift * up
            i, j, k = np.rint(vol.ijk_from_us_points(p)).astype(int)
            best = max(best, float(vol.voxels[k, j, i]))
        return best

    on = [grey_at(o) for o in mk.marker_offsets_mm(2.0)]
    between = grey_at(0.5 * (mk.ring_offsets_mm[0] + mk.ring_offsets_mm[1]))
    assert min(on) > between + 15, (on, between)


def test_same_seed_same_volumes_and_different_seed_differs():
    a = [f.volume.voxels.copy() for f in SimulatedSource(BeatingHeartScene(seed=4), n_frames=3)]
    b = [f.volume.voxels.copy() for f in SimulatedSource(BeatingHeartScene(seed=4), n_frames=3)]
    c = BeatingHeartScene(seed=5).simulate(0.0, 0).volume.voxels
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c)
    assert not np.array_equal(a[0], a[1])  # the heart moves and the noise decorrelates


def test_pyramidal_field_of_view_is_zero_outside():
    sim = Simulator(SMALL_PYR, seed=0)
    frame = SceneFrame(tissue=(TissuePrimitive("halfspace", np.array([0.0, 0.0, 0.0]), (0, 0, 0), 0.1),))
    vol = sim.render(frame)
    mask = SMALL_PYR.fov_mask()
    assert not mask.all() and mask.any()
    assert np.all(vol.voxels[~mask] == 0)
    assert vol.voxels[mask].mean() > 50


def test_heart_scene_truth_follows_motion():
    scene = BeatingHeartScene(seed=0)
    pts = np.array([scene.simulate(t).truth.target_position_mm for t in np.arange(0.0, 1.0, 0.1)])
    assert np.ptp(pts[:, 2]) > 5.0  # PC1 along the beam: several mm per beat
    truth = scene.simulate(0.25).truth
    assert 0.0 <= truth.cardiac_phase < 1.0
    np.testing.assert_allclose(truth.us_from_target[:3, 3], truth.target_position_mm)
    R = truth.us_from_target[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) > 0


def test_servo_tank_uses_pose_callback_and_cam():
    calls = []

    def pose_at(t):
        calls.append(t)
        return InstrumentPlacement(np.array([0.0, 0.0, 40.0 + t]), np.array([-0.5, 0.0, -0.866]))

    scene = ServoTankScene(pose_at, bpm=60.0, seed=0)
    s0, s1 = scene.simulate(0.0, 0), scene.simulate(0.3, 1)
    assert calls == [0.0, 0.3]
    np.testing.assert_allclose(s1.truth.instrument_tip_mm, [0.0, 0.0, 40.3])
    moved = s1.truth.target_position_mm - s0.truth.target_position_mm
    assert abs(moved[0]) > 1.0 and np.allclose(moved[1:], 0.0)  # 1-D cam along x


def test_tank_protocol_is_the_thesis_fig_3_5_sweep():
    """README: ``echoguide simulate --scene tank`` steps the stage through phi 0-60 degrees x 5 positions
    (thesis Fig. 3.5: 7 angles 10 degrees apart, 5 positions each), one position per volume."""
    figs = load_thesis_figures()
    trials = tank_protocol()
    assert len(trials) == 35
    assert sorted({t.phi_deg for t in trials}) == [0, 10, 20, 30, 40, 50, 60] == figs["tank_phi_deg"]
    assert {t.position_index for t in trials} == set(range(5)) and figs["tank_positions_per_angle"] == 5
    for t in trials:  # the shaft's elevation out of the x-y plane is phi (Eq. 3.10)
        assert math.degrees(math.asin(abs(t.pose.direction[2]))) == pytest.approx(t.phi_deg, abs=1e-9)
    scene = TankScene.protocol_sweep(seed=0)
    assert len(scene.trials) == 35
    rate = scene.probe.rate_hz
    assert rate == 25.0
    for n in (0, 7, 34, 35):  # volume n depicts trial n (and the sweep repeats)
        frame = scene.frame_at(n / rate)
        np.testing.assert_array_equal(frame.instrument_pose.tip_mm, trials[n % 35].pose.tip_mm)
        np.testing.assert_array_equal(frame.instrument_pose.direction, trials[n % 35].pose.direction)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="shape_xyz"):
        ProbeGeometry(shape_xyz=(1, 2, 3))
    with pytest.raises(ValueError, match="backend"):
        Simulator(SMALL, backend="cuda")
    with pytest.raises(TypeError, match="SceneFrame"):
        Simulator(SMALL).render("not a frame")
    with pytest.raises(ValueError, match="material"):
        Instrument(material="gold")
    with pytest.raises(ValueError, match="diameter_mm"):
        Instrument(diameter_mm=30.0)
    with pytest.raises(ValueError, match="instrument and instrument_pose"):
        SceneFrame(instrument=Instrument())
    with pytest.raises(ValueError, match="direction"):
        InstrumentPlacement(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="frame_index"):
        TankScene(seed=0).simulate(0.0, -1)
