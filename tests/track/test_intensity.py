"""tracking_voxels: every accepted scalar type on the trackers' 0-255 scale, and the same poses from each."""

from __future__ import annotations

import numpy as np
import pytest

from echoguide import Volume
from echoguide.sim import Instrument, TankScene, tank_protocol
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.intensity import tracking_voxels

SHAPE = (24, 20, 16)
SPACING = (0.5, 0.5, 0.4)


def _vol(vox):
    return Volume.from_spacing(vox, SPACING)


@pytest.fixture(scope="module")
def v8():
    v = np.random.default_rng(0).integers(0, 256, SHAPE, dtype=np.uint8)
    assert v.min() == 0 and v.max() == 255  # the whole 8-bit range, zeros included
    return v


def test_uint8_is_returned_as_is(v8):
    vol = _vol(v8)
    out = tracking_voxels(vol)
    assert out.dtype == np.uint8
    assert out is vol.voxels or np.shares_memory(out, vol.voxels)
    np.testing.assert_array_equal(out, v8)


@pytest.mark.parametrize("convert", [
    lambda v: (v.astype(np.float32) / np.float32(255.0)),
    lambda v: v.astype(np.uint16) * np.uint16(257),
    lambda v: v.astype(np.uint16) * np.uint16(256),
    lambda v: v.astype(np.int16) * np.int16(128),
], ids=["float32/255", "uint16*257", "uint16*256", "int16*128"])
def test_scaled_8bit_volumes_are_recovered_exactly(v8, convert):
    vox = convert(v8)
    assert vox.dtype != np.uint8
    out = tracking_voxels(_vol(vox))
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, v8)


def test_scaled_8bit_volume_without_zeros_or_low_levels_is_recovered(v8):
    """The step is found from the differences, not from the smallest value (no 0 or 1 in the data)."""
    v = np.clip(v8, 40, 255).astype(np.uint8)
    v[0, 0, :2] = (40, 41)
    out = tracking_voxels(_vol(v.astype(np.uint16) * np.uint16(257)))
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, v)


@pytest.mark.parametrize("convert", [
    lambda v: v.astype(np.float32) / np.float32(255.0),
    lambda v: v.astype(np.uint16) * np.uint16(257),
    lambda v: v.astype(np.uint16),
], ids=["float32/255", "uint16*257", "uint16-plain"])
def test_scaled_8bit_volume_with_few_grey_levels_is_recovered(convert):
    v = np.random.default_rng(7).choice(np.array([0, 100, 200], np.uint8), SHAPE)
    out = tracking_voxels(_vol(convert(v)))
    np.testing.assert_allclose(np.asarray(out, np.float64), v.astype(np.float64), atol=1e-3, rtol=0)


def test_genuine_16bit_uint16_is_taken_at_full_scale():
    v = np.random.default_rng(1).integers(0, 65536, SHAPE, dtype=np.uint16)
    assert v.max() > 65000
    out = tracking_voxels(_vol(v))
    assert out.dtype == np.float32
    assert out.min() >= 0.0 and out.max() <= 255.0
    np.testing.assert_allclose(out, v.astype(np.float64) * 255.0 / 65535.0, atol=1e-3, rtol=0)


def test_genuine_int16_is_taken_at_full_scale():
    v = np.random.default_rng(2).integers(0, 32768, SHAPE, dtype=np.int16)
    out = tracking_voxels(_vol(v))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, v.astype(np.float64) * 255.0 / 32767.0, atol=1e-3, rtol=0)


def test_continuous_float32_in_0_1_is_scaled_to_255():
    v = np.random.default_rng(3).random(SHAPE, dtype=np.float32)
    assert v.max() > 0.99
    out = tracking_voxels(_vol(v))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, v.astype(np.float64) * 255.0, atol=1e-3, rtol=0)


def test_continuous_float32_in_0_255_is_kept():
    v = (np.random.default_rng(4).random(SHAPE) * 255.0).astype(np.float32)
    assert v.max() > 250.0 and not np.all(v == np.rint(v))
    out = tracking_voxels(_vol(v))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, v, atol=1e-3, rtol=0)


def test_negative_values_are_refused():
    v = np.random.default_rng(5).integers(0, 1000, SHAPE).astype(np.int16)
    v[3, 4, 5] = -7
    with pytest.raises(ValueError, match="negative"):
        tracking_voxels(_vol(v))
    with pytest.raises(ValueError, match="negative"):
        tracking_voxels(_vol((v.astype(np.float32) / 1000.0)))


def test_float32_beyond_255_is_refused():
    v = (np.random.default_rng(6).random(SHAPE) * 1000.0).astype(np.float32)
    assert v.max() > 255.0
    with pytest.raises(ValueError, match="float32"):
        tracking_voxels(_vol(v))


# ----------------------------------------------------------------------------------------------
# End to end: the instrument tracker gives the same pose for every encoding of one tank volume
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tank():
    instrument = Instrument.anchor_driver()
    trial = tank_protocol(phis_deg=(30,), n_positions=1)[0]
    sim = TankScene(instrument, trial.pose, seed=11).simulate(0.0)
    model = InstrumentModel(diameter_mm=2.1, markers=instrument.markers)
    pose = InstrumentTracker(model).detect(sim.volume)
    assert sim.volume.voxels.dtype == np.uint8
    assert pose.found
    # the reference pose is a true one (so that equality below is not between two failures)
    assert np.linalg.norm(pose.tip_mm - sim.truth.instrument_tip_mm) < 1.5
    assert pose.direction @ sim.truth.instrument_direction > np.cos(np.radians(2.0))
    return sim.volume, model, pose


@pytest.mark.parametrize("convert", [
    lambda v: v.astype(np.float32) / np.float32(255.0),
    lambda v: v.astype(np.uint16) * np.uint16(257),
    lambda v: v.astype(np.int16) * np.int16(128),
], ids=["float32/255", "uint16*257", "int16*128"])
def test_the_same_pose_from_every_encoding(tank, convert):
    volume, model, ref = tank
    other = volume.with_voxels(convert(np.asarray(volume.voxels)))
    assert other.voxels.dtype != np.uint8 and other.field_of_view == volume.field_of_view
    pose = InstrumentTracker(model).detect(other)
    assert pose.found and pose.tip_source == ref.tip_source
    np.testing.assert_array_equal(pose.tip_mm, ref.tip_mm)
    np.testing.assert_array_equal(pose.direction, ref.direction)
