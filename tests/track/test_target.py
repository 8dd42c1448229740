"""X-target tracker: known poses, no confusion with the instrument, tracking on the cam, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide import Volume
from echoguide.sim import InstrumentPlacement, ServoTankScene, SimulatedSource
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetModel, TargetTracker


def _line_angle_deg(a, b):
    return math.degrees(math.acos(min(1.0, abs(float(np.dot(a, b))))))


@pytest.mark.parametrize("centre", [(0.0, 0.0, 48.0), (-12.0, 3.0, 35.0), (10.0, -4.0, 60.0)])
def test_detect_recovers_known_target_poses(centre):
    """Tolerances: crossing within 0.6 mm, normal within 6 degrees, strings within 6 degrees."""
    far_away = InstrumentPlacement(np.array([0.0, 0.0, -300.0]), np.array([0.0, 0.0, -1.0]))  # out of view
    scene = ServoTankScene(far_away, target_center_mm=np.array(centre), seed=2)
    sim = scene.simulate(0.1)
    pose = TargetTracker().detect(sim.volume)
    truth = sim.truth
    assert pose.found
    assert np.linalg.norm(pose.position_mm - truth.target_position_mm) < 0.6
    assert _line_angle_deg(pose.normal, truth.target_normal) < 6.0
    for d in (pose.direction1, pose.direction2):
        assert min(_line_angle_deg(d, truth.target_direction1), _line_angle_deg(d, truth.target_direction2)) < 6.0
    R = pose.us_from_target[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0
    np.testing.assert_allclose(pose.us_from_target[:3, 3], pose.position_mm)
    n = np.cross(pose.direction1, pose.direction2)
    np.testing.assert_allclose(pose.normal, n / np.linalg.norm(n), atol=1e-9)  # unit d1 x d2


def _provoking_scene():
    """The shaft passes over the crossing perpendicular to string 1 (25 degrees out of the target's
    plane, tip 6 mm past the crossing), so shaft + string 1 make a perpendicular, intersecting pair."""
    c = np.array([0.0, 0.0, 48.0])
    s = 1 / math.sqrt(2)
    d2 = np.array([s, -s, 0.0])
    shaft = d2 * math.cos(math.radians(25.0)) + np.array([0.0, 0.0, -math.sin(math.radians(25.0))])
    place = InstrumentPlacement(c - 6.0 * shaft + np.array([0.0, 0.0, -0.8]), shaft)
    return ServoTankScene(place, target_center_mm=c, seed=3)


def _uses_shaft(pose, truth) -> bool:
    return min(_line_angle_deg(d, truth.instrument_direction) for d in (pose.direction1, pose.direction2)) < 12.0


def test_instrument_string_confusion_impossible_in_a_provoking_scene():
    scene = _provoking_scene()
    itrack = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    found = 0
    for n in range(8):
        sim = scene.simulate(n / 25, n)
        pose = TargetTracker().detect(sim.volume, exclude=itrack.update(sim.volume))
        if not pose.found:
            continue
        found += 1
        assert not _uses_shaft(pose, sim.truth), n
        assert np.linalg.norm(pose.position_mm - sim.truth.target_position_mm) < 1.5
    assert found >= 3


def test_the_provoking_scene_does_provoke():
    """Without its instrument checks the pair search does take the shaft here (so the test above can fail)."""
    scene = _provoking_scene()
    used = 0
    for n in range(8):
        sim = scene.simulate(n / 25, n)
        tracker = TargetTracker()
        tracker._is_instrument = lambda *args, **kwargs: False  # disable every instrument check
        pose = tracker.detect(sim.volume)
        used += bool(pose.found and _uses_shaft(pose, sim.truth))
    assert used >= 1


def test_tracks_the_target_on_the_cam_with_the_instrument_present():
    scene = ServoTankScene(bpm=60.0, seed=2)
    itrack = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    ttrack = TargetTracker()
    errs = []
    for frame in SimulatedSource(scene, n_frames=30):
        pose = ttrack.update(frame.volume, exclude=itrack.update(frame.volume))
        if pose.found:
            errs.append(np.linalg.norm(pose.position_mm - frame.truth.target_position_mm))
    assert len(errs) >= 28
    assert math.sqrt(np.mean(np.square(errs))) < 0.5 and max(errs) < 1.5, errs


def test_no_target_in_an_empty_volume_and_bad_inputs():
    vol = Volume(np.zeros((60, 40, 60), np.uint8), np.eye(4))
    assert TargetTracker().detect(vol).status == "lost"
    with pytest.raises(TypeError, match="TargetModel"):
        TargetTracker("model")
    with pytest.raises(ValueError, match="backend"):
        TargetTracker(backend="gpu")
    with pytest.raises(TypeError, match="Volume"):
        TargetTracker().detect(np.zeros((5, 5, 5)))
    with pytest.raises(TypeError, match="exclude"):
        TargetTracker().detect(vol, exclude="instrument")
    with pytest.raises(ValueError, match="perpendicular_tol_deg"):
        TargetModel(perpendicular_tol_deg=60.0)
    with pytest.raises(ValueError, match="segment_length_mm"):
        TargetModel(segment_length_mm=20.0, string_length_mm=14.0)


def test_measured_calibration_is_the_fixed_geometry_on_a_sharp_psf():
    """On echoguide's tank (strings ~2 mm wide at half height: within the fixed side lines) the default
    measured calibration does exactly what calibration="thesis" does, and reports no wide echo."""
    scene = ServoTankScene(bpm=60.0, seed=2)
    itrack = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    measured, thesis = TargetTracker(), TargetTracker(TargetModel(calibration="thesis"))
    for frame in SimulatedSource(scene, n_frames=6):
        exclude = itrack.update(frame.volume)
        a, b = measured.update(frame.volume, exclude=exclude), thesis.update(frame.volume, exclude=exclude)
        assert a.status == b.status
        if a.found:
            np.testing.assert_array_equal(a.position_mm, b.position_mm)
    assert measured.string_echo is None
    with pytest.raises(ValueError, match="calibration"):
        TargetModel(calibration="adaptive")


def _wide_x_volume(sigma_lateral_mm: float, seed: int = 0, dynamic_range_db: float = 50.0):
    """A box volume (0.4 mm voxels) of an X imaged with a Gaussian PSF: not echoguide.sim.

    Two perpendicular 14 mm strings of random-amplitude point scatterers (25 per mm, random phase: the
    strings' echoes are speckled along their length) crossing at a known point, their plane tilted 12
    degrees from the beam's normal; complex amplitudes convolved with a Gaussian IQ PSF (sigma
    ``sigma_lateral_mm`` across the beam, 0.35 mm along it); the envelope log-compressed over
    ``dynamic_range_db`` (0 dB at the brightest voxel) onto 8 bits, in water (-60 dB noise).
    Returns (Volume, crossing (3,), (d1, d2)).
    """
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    h = 0.4
    shape = (100, 75, 100)  # z, y, x
    origin = np.array([-20.0, -15.0, 25.0])
    centre = np.array([1.3, -0.7, 45.0])
    rot, tilt = math.radians(25.0), math.radians(12.0)
    d1 = np.array([math.cos(rot), math.sin(rot), 0.0])
    d2 = np.array([-math.sin(rot), math.cos(rot), 0.0])
    d2 = math.cos(tilt) * d2 + math.sin(tilt) * np.cross(d1, d2)
    field = np.zeros(shape, np.complex128)
    for d in (d1, d2):
        t = rng.uniform(-7.0, 7.0, 350)
        pts = centre + t[:, None] * d
        ijk = np.rint((pts - origin) / h).astype(int)
        amp = rng.standard_normal(350) * np.exp(2j * np.pi * rng.uniform(size=350))
        np.add.at(field, (ijk[:, 2], ijk[:, 1], ijk[:, 0]), amp)
    sig = (0.35 / h, sigma_lateral_mm / h, sigma_lateral_mm / h)
    env = np.abs(ndimage.gaussian_filter(field.real, sig) + 1j * ndimage.gaussian_filter(field.imag, sig))
    env = env / env.max() + 1e-3 * rng.rayleigh(size=shape) * 10 ** (-60 / 20)
    grey = np.clip(1.0 + 20 * np.log10(env / env.max()) / dynamic_range_db, 0, 1) * 255
    affine = np.diag([h, h, h, 1.0])
    affine[:3, 3] = origin
    return Volume(np.rint(grey).astype(np.uint8), affine), centre, (d1, d2)


@pytest.mark.parametrize("sigma_mm, thesis_finds", [(1.6, True), (2.2, False)])
def test_detects_an_x_blurred_by_a_wide_psf(sigma_mm, thesis_finds):
    """Strings whose echo is 4-5 mm wide at half height (the lateral PSF of an unfocused or low-frequency
    matrix probe): the measured calibration finds the X within 0.5 mm and its strings within 6 degrees,
    through its wide geometry. The fixed (thesis) geometry, whose side lines lie inside the strings'
    echo, still finds this Gaussian-PSF X at sigma 1.6 mm (measured when written: 0.05 mm; 2.2 and 4.7
    mm off on other seeds at 1.6 and 1.9 mm) and nothing at 2.2 mm."""
    vol, centre, dirs = _wide_x_volume(sigma_mm)
    tracker = TargetTracker()
    pose = tracker.detect(vol)
    assert pose.found
    assert np.linalg.norm(pose.position_mm - centre) < 0.5
    for d in (pose.direction1, pose.direction2):
        assert min(_line_angle_deg(d, t) for t in dirs) < 6.0
    assert tracker.string_echo is not None and tracker.string_echo.wide(tracker.model)
    assert TargetTracker(TargetModel(calibration="thesis")).detect(vol).found == thesis_finds


def test_tracks_a_wide_x_and_takes_a_given_echo_width():
    """The wide X moving 0.4 mm per volume along x: tracked (not re-detected) in every volume within 0.5 mm;
    a user's ``string_echo_mm`` replaces the measured widths; bad ones are refused."""
    from scipy import ndimage

    vol, centre, _ = _wide_x_volume(2.2)
    tracker = TargetTracker()
    for k in range(6):
        moved = ndimage.shift(vol.voxels.astype(np.float32), (0.0, 0.0, k * 0.4 / 0.4), order=1)
        frame = Volume(np.rint(moved).astype(np.uint8), vol.us_from_ijk, timestamp_s=k / 25.0)
        pose = tracker.update(frame)
        assert pose.status == "tracking", k
        assert np.linalg.norm(pose.position_mm - (centre + [0.4 * k, 0.0, 0.0])) < 0.5, k
    given = TargetTracker(TargetModel(string_echo_mm=(5.0, 1.0)))
    assert given.detect(vol).found and given.string_echo.across_mm == 5.0
    with pytest.raises(ValueError, match="string_echo_mm"):
        TargetModel(string_echo_mm=(5.0,))
