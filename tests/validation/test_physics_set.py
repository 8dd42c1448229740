"""The committed physics validation set (validation/physics/volumes, made with pymust, never echoguide.sim).

The set is loaded and evaluated once per run through the public API with default settings
(echoguide.validation.evaluate: ``InstrumentTracker(InstrumentModel(diameter_mm=...)).detect(volume)``).
Figures the trackers do not reach yet are asserted at the issue's targets under ``xfail(strict=True)``
with the values measured when they were written: such a test fails as soon as the target is met, so
that it is promoted to a plain assertion then.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from echoguide.validation import evaluate, load_labelled_folder, summarize, summarize_by_field_of_view

SET = Path(__file__).resolve().parents[2] / "validation" / "physics" / "volumes"


@pytest.fixture(scope="module")
def volumes():
    if not SET.is_dir():
        pytest.fail(f"the physics validation set is missing: {SET}")
    return load_labelled_folder(SET)


@pytest.fixture(scope="module")
def results(volumes):
    return evaluate(volumes, ransac=True)


@pytest.fixture(scope="module")
def summary(results):
    return summarize(results)


def test_the_set_spans_what_the_issue_asks_for(volumes):
    inst = [lv for lv in volumes if lv.instrument is not None]
    assert len(inst) >= 24
    assert sum(lv.instrument is None and lv.target is None for lv in volumes) >= 4
    xs = [lv for lv in volumes if lv.target is not None]
    assert len(xs) >= 4 and any(lv.instrument is not None for lv in xs) and any(lv.instrument is None for lv in xs)
    assert {lv.instrument.diameter_mm for lv in inst} == {5.0, 2.1}
    assert any(lv.instrument.markers is not None for lv in inst)
    phis = [math.degrees(math.asin(abs(lv.instrument.direction[2]))) for lv in inst]
    assert min(phis) < 1.0 and max(phis) > 59.0
    # out of plane: the shaft's azimuth in the x-y plane
    assert max(abs(math.degrees(math.atan2(lv.instrument.direction[1], lv.instrument.direction[0]))) for lv in inst) >= 15
    probes = {lv.extra["imaging"]["probe"]["name"]: lv.extra["imaging"]["probe"] for lv in volumes}
    assert len(probes) >= 2
    assert all(2.5e6 <= p["fc_hz"] <= 5e6 for p in probes.values())
    assert len({p["n_side"] * p["pitch_mm"] for p in probes.values()}) >= 2  # apertures
    assert len({p["fnumber"] for p in probes.values()}) >= 2
    drs = {lv.extra["imaging"]["dynamic_range_db"] for lv in volumes}
    assert min(drs) == 40.0 and max(drs) == 60.0
    sp = np.array([lv.volume.spacing_mm for lv in volumes])
    assert sp.min() == pytest.approx(0.4) and sp.max() == pytest.approx(0.8)
    assert sum(lv.geometry == "pyramidal" for lv in volumes) >= 4
    walls = {lv.extra["scene"]["wall"] for lv in inst}
    assert {"crossed", "beside"} <= walls and any(lv.extra["scene"]["slab"] for lv in inst)
    size = sum(p.stat().st_size for p in SET.iterdir())
    assert size < 20e6


def test_volumes_are_uint8_with_the_labelled_geometry(volumes):
    for lv in volumes:
        assert lv.volume.voxels.dtype == np.uint8
        # the trackers are not told the field of view: the files do not carry it
        assert lv.volume.field_of_view is None
        if lv.instrument is not None:
            ijk = lv.volume.ijk_from_us_points(lv.instrument.tip_mm)
            assert np.all(ijk >= 0) and np.all(ijk <= np.array(lv.volume.shape_xyz) - 1), lv.name


@pytest.mark.xfail(strict=True, reason='measured 2026-12-18: 0.621 of the 29 instrument volumes (box 0.56, pyramidal 1.0); 11 missed, most anchors with probe B, rods crossing a wall, rod_A_phi10/30/50; the thesis gate finds 0')
def test_instruments_are_detected(summary):
    assert summary["detected_fraction"] >= 0.95


@pytest.mark.xfail(strict=True, reason='measured 2026-12-18: 4 false poses (empty_A_4, empty_B_1, empty_B_3, xtarget_A_0): tissue edges and a blurred X string pass the gate through a wide PSF')
def test_no_pose_on_volumes_without_an_instrument(results):
    false = [r.name for r in results if not r.has_instrument and r.instrument_found]
    assert false == []


@pytest.mark.xfail(strict=True, reason="measured 2026-12-18: angle RMS 3.42 deg, max 7.18 deg, centreline offset max 2.65 mm (speckle of the coating and the diverging wave's curved PSF at 4-5 mm lateral resolution)")
def test_axis_accuracy(summary):
    assert summary["angle_rms_deg"] <= 1.0
    assert summary["angle_max_deg"] <= 2.0
    assert summary["axis_offset_max_mm"] <= 1.0


@pytest.mark.xfail(strict=True, reason='measured 2026-12-18: tip RMS 2.15 mm on the marker volumes found; markers found on 1 of the 12 marker volumes')
def test_tip_accuracy_with_markers(summary):
    assert summary["tip_rms_mm"] is not None and summary["tip_rms_mm"] <= 1.0


@pytest.mark.xfail(strict=True, reason='measured 2026-12-18: the X is found in 0 of 5 volumes (its 14 mm strings blurred to ~22 mm)')
def test_x_target(summary):
    assert summary["target_detected_fraction"] >= 0.95
    assert summary["target_rms_mm"] <= 0.5
    assert summary["target_false_poses"] == 0


def test_the_ransac_peer_is_measured_on_the_same_volumes(results, summary):
    peer = summary["ransac"]
    assert peer["detected_fraction"] == 1.0  # no gate: a line on every volume
    assert peer["angle_rms_deg"] is not None and peer["angle_rms_deg"] > 0
    assert sum(r.ransac is not None for r in results if r.has_instrument) == summary["instrument_volumes"]


def test_pyramidal_volumes_are_reported_apart(results):
    by = summarize_by_field_of_view(results)
    assert set(by) == {"all", "box", "pyramidal"}
    assert by["pyramidal"]["volumes"] + by["box"]["volumes"] == by["all"]["volumes"]


def _display_variants(lv):
    """The same volume as the scanner would show it with +-6 dB of gain, a 20 % narrower / 25 % wider
    display range, and resampled to 0.8 x and 1.3 x the voxel spacing (trilinear)."""
    from scipy import ndimage

    from echoguide.volume import Volume

    x = lv.volume.voxels.astype(np.float64)
    dr = lv.extra["imaging"]["dynamic_range_db"]
    grey = {"gain +6 dB": x + 6 * 255 / dr, "gain -6 dB": x - 6 * 255 / dr,
            "range x0.8": 255 + (x - 255) / 0.8, "range x1.25": 255 + (x - 255) / 1.25}
    out = {k: Volume(np.rint(np.clip(v, 0, 255)).astype(np.uint8), lv.volume.us_from_ijk) for k, v in grey.items()}
    for f in (0.8, 1.3):
        z = ndimage.zoom(x, 1 / f, order=1)
        scale = (np.array(x.shape[::-1]) - 1) / (np.array(z.shape[::-1]) - 1)
        affine = lv.volume.us_from_ijk.copy()
        affine[:3, :3] = lv.volume.us_from_ijk[:3, :3] * scale[None, :]
        out[f"spacing x{f}"] = Volume(np.rint(np.clip(z, 0, 255)).astype(np.uint8), affine)
    return out


@pytest.mark.xfail(strict=True, reason='measured 2026-12-18 on 5 volumes x 6 variants: found in one display and not the other 3 times (pyr_rod_B_phi40 at +6 dB and a 25 % wider range, anchor_B_phi20_roll330_crossed at 1.3 x spacing); up to 9.0 deg and 5.3 mm apart (pyr_rod_B_phi40, 20 % narrower range)')
def test_pose_is_the_same_for_another_gain_range_or_voxel_size(volumes):
    from echoguide import geometry
    from echoguide.track import InstrumentModel, InstrumentTracker

    picked = [lv for lv in volumes if lv.instrument is not None][::6]
    worst, lost = [], []
    for lv in picked:
        model = InstrumentModel(diameter_mm=lv.instrument.diameter_mm, markers=lv.instrument.markers)
        ref = InstrumentTracker(model).detect(lv.volume)
        for name, vol in _display_variants(lv).items():
            p = InstrumentTracker(model).detect(vol)
            if not (ref.found and p.found):
                if ref.found or p.found:  # found in one display and not in the other
                    lost.append((lv.name, name))
                continue
            worst.append((math.degrees(geometry.line_angle_rad(p.direction, ref.direction)),
                          float(np.linalg.norm(p.tip_mm - ref.tip_mm)), lv.name, name))
    assert worst and lost == []
    assert max(w[0] for w in worst) <= 0.5, max(worst)
    assert max(w[1] for w in worst) <= 0.3, max(worst, key=lambda w: w[1])


def test_the_thesis_gate_stays_available_and_shows_the_difference(volumes, summary):
    """The thesis' fixed template and 0.85 (InstrumentModel(gate="thesis")) on the same volumes: the
    adaptive gate exists because this one rejects instruments imaged by another system."""
    thesis = summarize(evaluate(volumes, ransac=False, gate="thesis"))
    assert thesis["detected_fraction"] < summary["detected_fraction"]
