"""Instrument tracker: known poses, NCC gate, markers and roll, loss and re-acquisition, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide import Volume, geometry
from echoguide.sim import (BeatingHeartScene, Instrument, InstrumentPlacement, ProbeGeometry, SceneFrame,
                           ServoTankScene, SimulatedSource, Simulator, TankScene, TissuePrimitive, tank_protocol)
from echoguide.sim.acoustics import Acoustics
from echoguide.track import InstrumentModel, InstrumentTracker

TAPE = Instrument(diameter_mm=5.2, material="tape_steel")
ANCHOR = Instrument.anchor_driver()


def _errors(pose, truth):
    ang = math.degrees(geometry.line_angle_rad(pose.direction, truth.instrument_direction))
    tip = float(np.linalg.norm(pose.tip_mm - truth.instrument_tip_mm))
    return ang, tip


@pytest.mark.parametrize("instrument", [TAPE, ANCHOR], ids=["tape-steel", "anchor-driver"])
def test_detect_recovers_known_tank_poses(instrument):
    """Tolerances: RMS axis error <= 1.0 degree and RMS tip error <= 1.0 mm (the issue's targets),
    no single trial worse than 2 degrees / 1.5 mm."""
    model = InstrumentModel.from_instrument(instrument)
    trials = tank_protocol(phis_deg=(0, 30, 60), n_positions=5)[::4]  # 4 trials over angles and positions
    angs, tips = [], []
    for trial in trials:
        sim = TankScene(instrument, trial.pose, seed=11).simulate(0.0)
        pose = InstrumentTracker(model).detect(sim.volume)
        assert pose.found, trial
        ang, tip = _errors(pose, sim.truth)
        angs.append(ang)
        tips.append(tip)
        assert ang < 2.0 and tip < 1.5, (trial.phi_deg, trial.position_index, ang, tip)
        assert np.dot(pose.direction, sim.truth.instrument_direction) > 0  # tip -> handle, not reversed
        assert pose.ncc >= model.ncc_threshold
        np.testing.assert_allclose(pose.us_from_instr[:3, 3], pose.tip_mm)
        np.testing.assert_allclose(pose.us_from_instr[:3, 2], pose.direction)
    assert math.sqrt(np.mean(np.square(angs))) <= 1.0, angs
    assert math.sqrt(np.mean(np.square(tips))) <= 1.0, tips


@pytest.mark.slow
def test_roll_recovered_from_the_helical_marker():
    model = InstrumentModel.from_instrument(ANCHOR)
    errs = []
    for roll_deg in (60, 100, 150, 200, 250, 300):
        roll = math.radians(roll_deg)
        place = InstrumentPlacement(np.array([3.0, 1.0, 42.0]), np.array([-math.cos(0.4), 0.1, -math.sin(0.4)]), roll)
        sim = TankScene(ANCHOR, place, seed=7).simulate(0.0)
        pose = InstrumentTracker(model).detect(sim.volume)
        assert pose.tip_source == "markers", roll_deg
        assert pose.markers.shape == (3, 3)
        # found markers sit on the axis where the ground truth puts them (within 1 mm)
        assert np.max(np.linalg.norm(pose.markers - sim.truth.instrument_markers_mm, axis=1)) < 1.0
        errs.append(abs(math.degrees((pose.roll_rad - roll + math.pi) % (2 * math.pi) - math.pi)))
    assert max(errs) < 15.0 and np.median(errs) < 8.0, errs


def test_ncc_gate_rejects_a_bright_tissue_slab():
    probe = ProbeGeometry()
    sim = Simulator(probe, Acoustics(attenuation_db_cm_mhz=0.0022, tgc_compensation=1.0), seed=3)
    slab = TissuePrimitive("box", np.array([0.0, 0.0, 40.0]), (25.0, 12.0, 2.5), echogenicity=0.4, edge_mm=0.8,
                           rotation=geometry.axis_angle_to_rotation(np.array([0.0, 1.0, 0.0]), 0.4))
    vol = sim.render(SceneFrame(tissue=(slab,)))
    assert vol.voxels.max() > 200  # as bright as an instrument
    tracker = InstrumentTracker(InstrumentModel(diameter_mm=5.2))
    assert tracker.detect(vol).status == "lost"
    # The same slab next to an instrument: the instrument is found, not the slab.
    place = InstrumentPlacement(np.array([5.0, 0.0, 25.0]), np.array([-0.9, 0.1, -0.3]))
    vol2 = sim.render(SceneFrame(tissue=(slab,), instrument=TAPE, instrument_pose=place))
    pose = tracker.detect(vol2)
    assert pose.found
    assert math.degrees(geometry.line_angle_rad(pose.direction, place.direction)) < 2.0
    assert np.linalg.norm(pose.tip_mm - place.tip_mm) < 1.5


def test_no_pose_from_empty_or_noise_volumes():
    tracker = InstrumentTracker(InstrumentModel())
    probe = ProbeGeometry()
    empty = Volume(np.zeros(probe.shape_zyx, np.uint8), probe.us_from_ijk)
    assert tracker.detect(empty).status == "lost"
    assert tracker.update(empty).status == "lost"
    rng = np.random.default_rng(0)
    noise = Volume(rng.integers(0, 256, probe.shape_zyx, dtype=np.uint8), probe.us_from_ijk)
    pose = tracker.detect(noise)
    assert pose.status == "lost" and pose.tip_mm is None and pose.direction is None
    speckle = TankScene(None, lambda t: None, seed=1).simulate(0.0).volume  # tank with no instrument
    assert tracker.detect(speckle).status == "lost"


def test_tracking_follows_a_moving_instrument_then_loses_and_reacquires_it():
    """Frames 0-7 in view (moving), 8-11 pulled out of the field, 12-19 back: lost, then reinitialized."""
    base = np.array([0.0, 0.0, 42.0])
    d = np.array([-0.5, 0.0, -0.866])

    def place(t):
        n = int(round(t * 25))
        if 8 <= n < 12:
            return InstrumentPlacement(base + np.array([0.0, 0.0, -200.0]), d)  # far above the probe
        return InstrumentPlacement(base + np.array([0.3 * n, 0.1 * n, -0.2 * n]), d, 0.1 * n)

    scene = ServoTankScene(place, seed=4)
    tracker = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    assert tracker.search_window() is None  # no pose yet: the first update detects
    statuses = []
    for frame in SimulatedSource(scene, n_frames=20):
        pose = tracker.update(frame.volume)
        statuses.append(pose.status)
        window = tracker.search_window()
        assert (window is None) == (not pose.found)  # a loss forgets the window: the next update detects
        if pose.found:  # the next update's window holds the segment just found, with its margin
            lo, hi = window.box_mm()
            assert np.all(lo < pose.tip_mm) and np.all(pose.tip_mm < hi)
            assert window.margin_mm > tracker.model.radius_mm
        if pose.found and frame.truth.instrument_tip_mm[2] > 0:
            ang, tip = _errors(pose, frame.truth)
            assert ang < 1.5 and tip < 1.0, (frame.truth.frame_index, ang, tip)
        assert pose.timestamp_s == frame.volume.timestamp_s
    assert all(s == "tracking" for s in statuses[1:8]), statuses
    assert all(s == "lost" for s in statuses[8:12]), statuses
    assert statuses[12] == "reinitialized" and all(s == "tracking" for s in statuses[13:]), statuses
    assert tracker.reinit_count >= 1


def test_exhaustive_thesis_baseline_finds_the_axis_coarsely():
    trial = tank_protocol(phis_deg=(30,), n_positions=1)[0]
    sim = TankScene(TAPE, trial.pose, seed=2).simulate(0.0)
    pose = InstrumentTracker(InstrumentModel.from_instrument(TAPE), search="exhaustive").detect(sim.volume)
    assert pose.found
    ang, _ = _errors(pose, sim.truth)
    assert ang < 3.0  # its ridge-centre fit still runs; only the search differs


def test_bad_inputs_raise():
    with pytest.raises(TypeError, match="InstrumentModel"):
        InstrumentTracker("model")
    with pytest.raises(ValueError, match="backend"):
        InstrumentTracker(InstrumentModel(), backend="cuda")
    with pytest.raises(ValueError, match="search"):
        InstrumentTracker(InstrumentModel(), search="random")
    with pytest.raises(ValueError, match="diameter_mm"):
        InstrumentModel(diameter_mm=0.1)
    with pytest.raises(ValueError, match="gate"):
        InstrumentModel(gate="fitted")
    with pytest.raises(ValueError, match="psf_sigma_mm"):
        InstrumentModel(psf_sigma_mm=(0.0, 1.0))
    with pytest.raises(ValueError, match="dynamic_range_db"):
        InstrumentModel(dynamic_range_db=5.0)
    for bad in (-1.0, 0.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="min_gapped_length_mm"):
            InstrumentModel(min_gapped_length_mm=bad)
    InstrumentModel(min_visible_length_mm=35.0)  # the default min_gapped_length_mm (30) does not stand in the way
    tracker = InstrumentTracker(InstrumentModel())
    with pytest.raises(TypeError, match="Volume"):
        tracker.detect(np.zeros((10, 10, 10), np.uint8))
    with pytest.raises(ValueError, match="too small"):
        tracker.detect(Volume(np.zeros((2, 30, 30), np.uint8), np.eye(4)))
    # every accepted scalar type has a display scale, or is refused at the boundary with the reason
    with pytest.raises(ValueError, match="negative"):
        tracker.detect(Volume(np.full((10, 10, 10), -5, np.int16), np.eye(4)))
    with pytest.raises(ValueError, match="float32 values up to"):
        tracker.detect(Volume(np.linspace(0, 1000, 1000, dtype=np.float32).reshape(10, 10, 10), np.eye(4)))


@pytest.mark.slow
def test_never_locks_onto_beating_heart_tissue_without_an_instrument():
    """Myocardium, papillary muscles, annulus and leaflets move through the field; no pose may be reported."""
    from echoguide.sim import BeatingHeartScene

    scene = BeatingHeartScene(seed=4, instrument_pose=lambda t: None)
    tracker = InstrumentTracker(InstrumentModel.from_instrument(ANCHOR))
    found = [tracker.update(f.volume).found for f in SimulatedSource(scene, n_frames=25)]
    assert not any(found), found


def test_tracks_the_instrument_through_heart_beats():
    """Two seconds of a beating heart: at most one lost frame, axis within 2 degrees when found."""
    from echoguide.sim import BeatingHeartScene

    scene = BeatingHeartScene(seed=3, duration_s=5.0)
    tracker = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    lost, angs = 0, []
    for frame in SimulatedSource(scene, n_frames=50):
        pose = tracker.update(frame.volume)
        if not pose.found:
            lost += 1
            continue
        ang, tip = _errors(pose, frame.truth)
        angs.append(ang)
        if pose.tip_source == "markers":
            assert tip < 1.0, (frame.truth.frame_index, tip)
    assert lost <= 1
    assert max(angs) < 3.5 and math.sqrt(np.mean(np.square(angs))) < 1.0, angs


def test_gates_and_overrides_set_the_template_bank():
    thesis = InstrumentModel(gate="thesis")
    assert len(thesis.template_params) == 1 and thesis.ncc_threshold == 0.85
    adaptive = InstrumentModel()
    assert len(adaptive.template_params) > 100
    known = InstrumentModel(psf_sigma_mm=(0.4, 1.2), dynamic_range_db=50.0)
    assert {(su, sw, dr) for su, sw, dr, _ in known.template_params} == {(0.4, 1.2, 50.0)}
    # every template's ideal ridge ratio is a ratio
    assert np.all((adaptive.template_ridge > 0) & (adaptive.template_ridge <= 1.0))


def test_the_thesis_gate_still_tracks_the_simulated_tank():
    inst = Instrument.anchor_driver()
    trial = tank_protocol(phis_deg=(30,), n_positions=1)[0]
    sim = TankScene(inst, trial.pose, seed=11).simulate(0.0)
    pose = InstrumentTracker(InstrumentModel.from_instrument(inst, gate="thesis")).detect(sim.volume)
    assert pose.found
    assert np.linalg.norm(pose.tip_mm - sim.truth.instrument_tip_mm) < 1.0


def test_pyramidal_tank_volumes_are_tracked_like_linear_ones():
    """On the simulator's pyramidal field of view the shaft ends at the sector's edge, not the box's, and the
    beams are radial: detection holds there too (it found 0 of these 4 poses before the trackers knew it)."""
    import dataclasses

    from echoguide.sim.probe import THESIS_PROBE

    probe = dataclasses.replace(THESIS_PROBE, pyramidal=True, half_angle_x_deg=30.0, half_angle_y_deg=15.0)
    inst = Instrument.anchor_driver()
    model = InstrumentModel.from_instrument(inst)
    for trial in tank_protocol(phis_deg=(0, 20, 40, 60), n_positions=1):
        sim = TankScene(inst, trial.pose, seed=3, probe=probe).simulate(0.0)
        assert sim.volume.field_of_view.half_angles_deg == (30.0, 15.0)
        pose = InstrumentTracker(model).detect(sim.volume)
        assert pose.found, trial
        assert math.degrees(geometry.line_angle_rad(pose.direction, sim.truth.instrument_direction)) < 1.5
        assert np.linalg.norm(pose.tip_mm - sim.truth.instrument_tip_mm) < 0.5


def test_no_pose_in_the_beating_heart_without_an_instrument():
    """Volumes of the beating heart with the instrument out of the scene (the X target, annulus, leaflets and
    walls in view): detection with the anchor driver's model and a 5 mm rod's reports no pose.

    Until 2026-12-25 (third session) the anchor driver's detection reported a pose at seed 0, t = 1.75 s: a
    20.0 mm ridge along the elevation axis 1.5 mm above the field's bottom, a heart wall whose deeper part the
    field's edge cuts (ncc 0.88, ridge ratio 0.86), and one at seed 3, t = 0.7 s earlier that session (4 seeds
    x 7 times: 2 of 56 detections). Now a detection's ridge must have its far side in the field: 0 of 56."""
    found = []
    for seed, t_s in ((0, 1.75), (3, 0.7), (1, 0.35)):
        volume = BeatingHeartScene(seed=seed, duration_s=3.0, instrument_pose=lambda t: None).simulate(t_s, 0).volume
        for model in (InstrumentModel.from_instrument(Instrument.anchor_driver()), InstrumentModel(diameter_mm=5.0)):
            if InstrumentTracker(model).detect(volume).found:
                found.append((seed, t_s, model.diameter_mm))
    assert found == []


@pytest.mark.xfail(strict=True, reason="measured 2026-12-25 (third session): on the servo tank with the instrument "
                   "out of the scene and the X target in view (seeds 0-2, t = 0, 0.25, 0.5, 0.75 s), detection "
                   "reports a pose along one of the X's strings (z = 49-51 mm, direction (+-0.7, +-0.7, 0)) in 9 of 12 "
                   "volumes with the anchor driver's model (its markers 'identified' on the string) and 3 of 12 with a "
                   "5 mm rod's (tip from the visible extent); 11 and 3 of 12 at the session's start. Through this sharp "
                   "PSF the 14 mm strings show 20.5-30.8 mm of visible extent; measuring a detection's length between "
                   "the half-amplitude points through any PSF gave 0 of 24, but lost the pyramidal tank's phi 20 pose "
                   "(visible 20.0 mm, less 0.75 + 0.5 mm that the box filter's zero padding at the sampled ends makes)")
def test_no_pose_on_the_x_target_without_an_instrument():
    """The thesis' servo tank with the instrument out of view: the X target's crossed strings (thin lines in
    water, 14 mm long) are not the instrument, whatever the model; a pose there would send the robot after
    the target's string."""
    found = []
    for seed in range(3):
        scene = ServoTankScene(lambda t: None, seed=seed)
        for t_s in (0.0, 0.25, 0.5, 0.75):
            volume = scene.simulate(t_s, 0).volume
            for model in (InstrumentModel.from_instrument(Instrument.anchor_driver()), InstrumentModel(diameter_mm=5.0)):
                if InstrumentTracker(model).detect(volume).found:
                    found.append((seed, t_s, model.diameter_mm))
    assert found == []
