"""The committed physics validation set (validation/physics/volumes, made with pymust, never echoguide.sim).

The set is loaded and evaluated once per run through the public API with default settings
(echoguide.validation.evaluate: ``InstrumentTracker(InstrumentModel(diameter_mm=...)).detect(volume)``).
Figures the trackers do not reach yet are asserted at the issue's targets under ``xfail(strict=True)``
with the values measured when they were written: such a test fails as soon as the target is met, so
that it is promoted to a plain assertion then.
"""

from __future__ import annotations

import collections
import importlib.util
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from echoguide.validation import evaluate, load_labelled_folder, summarize, summarize_by_field_of_view

SET = Path(__file__).resolve().parents[2] / "validation" / "physics" / "volumes"
GENERATE = SET.parent / "generate.py"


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


@pytest.fixture(scope="module")
def generate():
    """validation/physics/generate.py as a module (it imports pymust only inside its imaging functions)."""
    spec = importlib.util.spec_from_file_location("echoguide_physics_generate", GENERATE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


def test_the_sidecars_record_the_readme_parameters(generate):
    """README "Validation on independent physics volumes", figure by figure, against the committed
    sidecars (written by generate.py from its literals: exact equality) and generate.py's scene list."""
    sides = {p.stem: json.loads(p.read_text()) for p in sorted(SET.glob("*.json"))}
    # "Scenes (37 volumes, each with a fixed seed)": the committed set is generate.py's scene list
    assert len(sides) == 37 and len(list(SET.glob("*.nrrd"))) == 37
    scenes = {s.name: s for s in generate._scenes()}
    assert set(sides) == set(scenes)
    assert len({s.seed for s in scenes.values()}) == 37
    assert all(side["imaging"]["seed"] == scenes[name].seed for name, side in sides.items())
    im = [side["imaging"] for side in sides.values()]
    # "Two matrix-array probes, 24 x 24 elements each": probe A at 3 MHz (70 % bandwidth), pitch 0.32 mm,
    # receive f-number 0.5; probe B at 4.5 MHz (55 %), 0.22 mm, f-number 0.8
    probes = {i["probe"]["name"]: i["probe"] for i in im}
    assert probes == {"A": {"name": "A", "fc_hz": 3.0e6, "bandwidth_pct": 70.0, "n_side": 24, "pitch_mm": 0.32,
                            "fnumber": 0.5},
                      "B": {"name": "B", "fc_hz": 4.5e6, "bandwidth_pct": 55.0, "n_side": 24, "pitch_mm": 0.22,
                            "fnumber": 0.8}}
    assert {k: asdict(v) for k, v in generate.PROBES.items()} == probes
    # derived, at the README's rounding: 7.7 / 5.3 mm apertures, 0.62 / 0.64 wavelength at c = 1540 m/s
    for name, aperture, pitch_wl in (("A", 7.7, 0.62), ("B", 5.3, 0.64)):
        p = probes[name]
        assert p["n_side"] * p["pitch_mm"] == pytest.approx(aperture, abs=0.05)
        assert p["pitch_mm"] / (1540.0e3 / p["fc_hz"]) == pytest.approx(pitch_wl, abs=0.005)
    # "One diverging-wave transmit per volume ... static Hann receive apodization"
    assert {(i["transmit"], i["receive_apodization"]) for i in im} == {("one diverging wave", "Hann")}
    # "Voxel spacings from 0.4 to 0.8 mm, never the same on all three axes, varying from volume to volume"
    spacings = [tuple(i["spacing_mm"]) for i in im]
    assert min(map(min, spacings)) == 0.4 and max(map(max, spacings)) == 0.8
    assert all(len(set(sp)) >= 2 for sp in spacings) and len(set(spacings)) >= 2
    # "Attenuation 0.3 dB/cm/MHz, RF noise 60 dB (one volume 50 dB) below the strongest element signal"
    assert {i["attenuation_db_cm_mhz"] for i in im} == {0.3}
    assert collections.Counter(i["noise_db"] for i in im) == {-60.0: 36, -50.0: 1}
    # "some volumes with 2-3 dB of display gain"
    assert collections.Counter(i["gain_db"] for i in im) == {0.0: 33, 2.0: 2, 3.0: 2}
    # "boxes (42 x 24 mm, 10-58 mm deep) and pyramidal sectors (26 x 20 degree half angles from the array's
    # centre)"
    linear = [s for s in sides.values() if s["scene"]["fov"] == "linear"]
    pyramids = [s for s in sides.values() if s["scene"]["fov"] == "pyramid"]
    assert len(linear) + len(pyramids) == 37 and len(pyramids) >= 4
    assert all(s["scene"]["extent_mm"] == [42.0, 24.0] and s["scene"]["z_range_mm"] == [10.0, 58.0] for s in linear)
    assert all(s["field_of_view"]["half_angles_deg"] is None for s in linear)  # the box: beams diverge over it all
    assert all(s["field_of_view"] == {"kind": "sector", "apex_mm": [0.0, 0.0, 0.0], "half_angles_deg": [26.0, 20.0]}
               for s in pyramids)
    # "the 2.1 mm anchor driver with its foam markers (two rings and a helix, thesis Fig. 3.3)"
    anchors = [s["instrument"] for s in sides.values()
               if s["instrument"] and s["instrument"]["kind"] == "anchor_driver"]
    assert anchors and all(a["diameter_mm"] == 2.1 for a in anchors)
    assert all(a["markers"] == {"ring_offsets_mm": [3.0, 8.0], "helix_start_mm": 11.0, "helix_pitch_mm": 10.0,
                                "band_width_mm": 1.2, "height_mm": 0.8} for a in anchors)
    assert generate.ANCHOR_MARKERS == anchors[0]["markers"]
    # "the X fiducial (two crossed 14 mm suture strings)"
    targets = [s["target"] for s in sides.values() if s["target"]]
    assert len(targets) == 5 and all(t["string_length_mm"] == 14.0 and len(t["directions"]) == 2 for t in targets)
    assert {s["scene"]["wall"] for s in sides.values()} == {None, "crossed", "beside"}


def test_generate_py_builds_the_readme_walls_and_strings(generate):
    """README figures that only generate.py's code holds (no sidecar records them): c = 1540 m/s, the
    6 mm walls, "beside" 3 mm from the shaft's rim, the 14 mm strings. Plain numpy: no pymust needed."""
    assert generate.C_M_S == 1540.0
    scenes = {s.name: s for s in generate._scenes()}

    # walls: 6 mm thick; "beside": parallel to the shaft, near face 3 mm from its rim (rod r 2.5, anchor 1.05).
    # The scatterers are uniform in the wall (~13000), so the extremes reach the faces to well under 0.01 mm.
    for name in ("rod_B_phi00_beside", "anchor_A_phi30_roll045_beside", "rod_B_phi15_crossed"):
        sc = scenes[name]
        pts, _ = generate._tissue_scatterers(sc, np.random.default_rng(sc.seed))[-1]  # the wall is added last
        d = generate.shaft_direction(sc)
        if sc.wall == "beside":
            n = np.cross(d, [0.0, 0.0, 1.0])
            n /= np.linalg.norm(n)
            rim = 2.5 if sc.instrument == "rod" else 1.05
            off = (pts - np.asarray(sc.tip_mm)) @ n  # distance from the shaft's axis across the wall
            assert off.min() - rim == pytest.approx(3.0, abs=0.01), name
            # 6 mm across n, a direction perpendicular to the shaft: the wall is a slab parallel to it
            assert np.ptp(off) == pytest.approx(6.0, abs=0.01), name
        else:
            centred = pts - pts.mean(axis=0)
            thickness = np.linalg.svd(centred, full_matrices=False)[2][-1]  # the wall's thinnest axis
            assert np.ptp(centred @ thickness) == pytest.approx(6.0, abs=0.01), name

    # the X: two strings 14 mm long (+-0.1 mm scatterer jitter; the README's rounding, 0.5 mm)
    sc = scenes["xtarget_A_0"]
    parts, truth = generate._target_scatterers(sc, np.random.default_rng(0))
    assert truth["string_length_mm"] == 14.0
    for (pts, _), direction in zip(parts, truth["directions"]):
        assert np.ptp((pts - truth["position_mm"]) @ np.asarray(direction)) == pytest.approx(14.0, abs=0.5)



def test_generate_py_images_with_the_readme_probe_settings_and_shadow(generate):
    """The rest of those figures, in pymust's Param and in simulate(): c, element width 0.9 x pitch,
    sampling at 4 x the centre frequency, 0.3 dB/cm/MHz, and the -40 dB two-way shadow behind the shaft."""
    pymust = pytest.importorskip("pymust")
    for probe in generate.PROBES.values():
        p = generate._param(probe)
        assert p.c == 1540.0 and p.attenuation == 0.3  # m/s; dB/cm/MHz
        assert p.width == p.height == pytest.approx(0.9 * probe.pitch_mm * 1e-3, rel=1e-12)  # 0.9 x pitch
        assert p.fs == 4 * probe.fc_hz  # sampling at 4 x the centre frequency
    scenes = {s.name: s for s in generate._scenes()}

    # the shadow: a scatterer behind the shaft keeps 10 ** (-40 / 20) of its amplitude (-40 dB two-way).
    # simulate() is stopped at SIMUS3, where its scatterers are compared with the same seed's unshadowed ones.
    class _Stop(Exception):
        pass

    seen = {}

    def simus3(x, y, z, amp, *args, **kw):
        seen["xyz"], seen["amp"] = np.concatenate([x, y, z]).T, amp.ravel()
        raise _Stop

    sc = scenes["rod_A_phi10"]  # above a tissue slab, which the 5 mm rod shadows
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pymust, "simus3", simus3)
        with pytest.raises(_Stop):
            generate.simulate(sc, "/nonexistent-never-written")
    rng = np.random.default_rng(sc.seed)
    src = generate._virtual_source_mm(generate.PROBES[sc.probe], 30.0)
    _, _, _, shaft = generate._instrument_scatterers(sc, rng, src)
    (slab, amp0), = generate._tissue_scatterers(sc, rng)
    shadowed = generate._shadowed(slab, src, shaft)
    index = {tuple(p): a for p, a in zip(seen["xyz"], seen["amp"])}
    ratio, behind = [], []
    for p, a, s in zip(slab * 1e-3, amp0, shadowed):
        if tuple(p) in index:  # kept inside the field
            ratio.append(index[tuple(p)] / a)
            behind.append(s)
    ratio, behind = np.array(ratio), np.array(behind)
    assert behind.sum() > 100 and (~behind).sum() > 1000
    np.testing.assert_allclose(ratio[behind], 10 ** (-40 / 20), rtol=1e-12)
    np.testing.assert_allclose(ratio[~behind], 1.0, rtol=1e-12)


def test_volumes_are_uint8_with_the_labelled_geometry(volumes):
    for lv in volumes:
        assert lv.volume.voxels.dtype == np.uint8
        # the trackers are not told the field of view: the files do not carry it
        assert lv.volume.field_of_view is None
        if lv.instrument is not None:
            ijk = lv.volume.ijk_from_us_points(lv.instrument.tip_mm)
            assert np.all(ijk >= 0) and np.all(ijk <= np.array(lv.volume.shape_xyz) - 1), lv.name


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason='measured 2026-12-25 (third session): 0.828 of the 29 instrument volumes (box 0.84, pyramidal 0.75; 0.724 at the session\'s start: a detection\'s last pass takes a shaft of 30 mm or more whose far end lies inside the field, which finds rod_A_phi50 and rod_B_phi45, and the coarse search\'s second grid phase finds anchor_B_phi10 with its markers); 5 missed: anchor_B_phi30 (ridge 0.35-0.38 of the line\'s height, under the 0.38-0.39 asked, 0.6 of an ideal shaft\'s), anchor_B_phi50 (handle gap 10 mm, markers not identified, under 30 mm less its blooms), pyr_anchor_B_phi20 (short after fit, ncc 0.80), rod_B_phi30_crossed and rod_B_phi60_beside (ncc 0.5-0.83 beside walls); the thesis gate finds 0')
def test_instruments_are_detected(summary):
    assert summary["detected_fraction"] >= 0.95


@pytest.mark.slow
def test_no_pose_on_volumes_without_an_instrument(results):
    """No instrument pose on the 8 volumes without one. Measured: 2 false poses until 2026-12-25 (the X strings
    of xtarget_A_0 and xtarget_A_4, which bloom to 21-27 mm through the PSF's tails in water); 0 since a
    shaft's ends through a wide or unmeasured PSF are its echo's half-amplitude points (the strings then
    measure ~14 mm, under the 20 mm a detection needs)."""
    false = [r.name for r in results if not r.has_instrument and r.instrument_found]
    assert false == []


@pytest.mark.slow
def test_no_pose_has_its_tip_at_the_handle_end(results):
    """Every pose found puts its tip near the true tip, markers or not (no shaft reported the wrong way round).

    Until 2026-12-25 rod_B_phi45 came out with its tip 30.7 mm off, at the handle end: the extent sampled the
    line only half the box's diagonal either side of a candidate's centre, so from a centre near the handle
    end the line seemed to reach the field's edge at the tip end. Measured since: the worst tip error over
    the poses found is 2.16 mm (rod_B_phi00_beside, from its visible extent); 1.85 mm (rod_B_phi45) since the
    third session of 2026-12-25 (the coarse search's second grid phase, and shafts whose far end lies inside
    the field). A shaft reported the wrong way
    round has its tip at the far end of its visible shaft, at least 20 mm (the shortest a detection accepts)
    from the true tip: 5 mm tells the two apart with room for the visible extent's error."""
    tips = {r.name: r.instrument.tip_mm for r in results if r.instrument_found and r.instrument is not None}
    assert tips
    assert max(tips.values()) <= 5.0, max(tips.items(), key=lambda kv: kv[1])


@pytest.mark.slow
def test_a_long_shaft_whose_far_end_fades_inside_the_field_is_detected(volumes, results):
    """rod_A_phi50 and rod_B_phi45 (no markers) show 25-38 mm of shaft whose far end lies 6-12 mm inside the
    voxel box: the receive aperture's f-number no longer reaches the box's corner there, and the voxels do not
    say so (water is 0 on both sides of that edge). The detection's last pass takes a shaft whose far end lies
    inside the field where it is at least min_gapped_length_mm (30 mm) long, the right way round (the end
    nearer the field's edge is the handle's). Measured 2026-12-25 (third session): 1.99 and 2.44 deg, tips
    0.37 and 2.08 mm; 1.99 and 1.01 deg, 0.37 and 1.85 mm since the coarse search's second grid phase; both
    were missed before (handle gap). With the pass off (None) neither is found."""
    by = {r.name: r for r in results}
    for name in ("rod_A_phi50", "rod_B_phi45"):
        r = by[name]
        assert r.instrument_found, name
        assert r.instrument.angle_deg <= 3.0 and r.instrument.tip_mm <= 3.0, (name, r.instrument)
    from echoguide.track import InstrumentModel, InstrumentTracker
    for lv in (v for v in volumes if v.name in ("rod_A_phi50", "rod_B_phi45")):
        strict = InstrumentTracker(InstrumentModel(diameter_mm=lv.instrument.diameter_mm, min_gapped_length_mm=None))
        assert not strict.detect(lv.volume).found, lv.name


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured 2026-12-25 (third session): angle RMS 2.18 deg, max 4.96 deg (pyr_anchor_A_phi30), centreline offset max 1.51 mm, over the 24 volumes found (2.33 / 5.23 / 1.57 over 21 at the session's start, before the coarse search's second grid phase; 2.55 / 5.26 / 1.49 over 22 before the brightest-echo fit spanned the refined line's visible shaft through a wide PSF, 2.80 / 5.65 / 2.34 before a detection measured its pose on the brightest echo, 3.90 / 9.46 / 2.86 before physics17). The error is mostly across the shaft, and the echo's own amplitude-weighted centroid line, iterated from the true axis, is 2.36-2.46 deg RMS from it on the volumes found in the second session (bench/physics_echo_line.py): likely the coating's speckle through a 2-3 mm lateral PSF")
def test_axis_accuracy(summary):
    assert summary["angle_rms_deg"] <= 1.0
    assert summary["angle_max_deg"] <= 2.0
    assert summary["axis_offset_max_mm"] <= 1.0


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason='measured 2026-12-25 (third session): tip RMS 1.007 mm (max 1.83, pyr_anchor_A_phi30 from its markers) on the 9 marker volumes found (1.13 mm over 8 at the session\'s start, 1.44 mm before the pose was measured on the brightest echo), markers identified on 5 of the 12 marker volumes, roll RMS 38.4 deg (anchor_A_phi00: 72 deg); the tip comes from the visible extent where the markers are not identified')
def test_tip_accuracy_with_markers(summary):
    assert summary["tip_rms_mm"] is not None and summary["tip_rms_mm"] <= 1.0


@pytest.mark.slow
def test_gates_that_reject_a_line_along_the_beam_and_a_sheet_cut_by_the_field_edge(results):
    """Each no-instrument volume that one of the physical detection gates rejects gives no pose: a line
    within 20 degrees of the beam (empty_A_4, a sector) and a leaflet cut by the box edge, whose far side
    lies outside the field (empty_B_3). Both gave a false pose before those gates."""
    by = {r.name: r for r in results}
    assert not by["empty_A_4"].instrument_found
    assert not by["empty_B_3"].instrument_found


@pytest.mark.slow
def test_markers_read_from_the_surface_profile_through_a_wide_psf(results):
    """An anchor driver whose markers the NCC template misses through a PSF wider than the bands: the profile
    fallback identifies them, and the tip they give is within the issue's 1 mm (anchor_A_phi40_roll200:
    0.42 mm, 0.30 mm since 2026-12-25, 0.58 mm since the coarse search's second grid phase). anchor_B_phi10 (no
    speckle in view; its far shaft fades 7 mm short of the field's edge) was the second case until 2026-12-25,
    then missed (18-19 mm between its echo's half-amplitude points, under the 20 mm a detection needs); since
    the second grid phase (2026-12-25, third session) a candidate with its markers identified is found again:
    tip 0.67 mm."""
    by = {r.name: r for r in results}
    for name in ("anchor_A_phi40_roll200", "anchor_B_phi10_roll135"):
        r = by[name]
        assert r.instrument_found and r.tip_source == "markers", name
        assert r.instrument.tip_mm <= 1.0, (name, r.instrument.tip_mm)


@pytest.mark.slow
def test_x_target(summary):
    """The issue's X figure through the public path (the instrument tracker's pose excluded): RMS of the
    crossing over the X volumes where it is found <= 0.5 mm. Measured when written: 4 of 5 found, RMS
    0.34 mm."""
    assert summary["target_rms_mm"] is not None and summary["target_rms_mm"] <= 0.5


@pytest.mark.slow
def test_x_target_is_detected(summary):
    """The X found on >= 95 % of the X volumes (the instrument tracker's pose excluded). Measured: 3 of 5 until
    2026-12-25 (the instrument tracker took an X string for a shaft on xtarget_A_0 and xtarget_A_4); 5 of 5
    since."""
    assert summary["target_detected_fraction"] >= 0.95


@pytest.mark.slow
def test_no_target_without_an_x(summary):
    """No X target on the 32 volumes without one (the public path: the instrument tracker's pose excluded).
    Measured 2026-12-18: 1 (anchor_A_phi30_roll045_beside, where the instrument tracker missed the anchor
    driver); 0 since the instrument tracker finds it (2026-12-25)."""
    assert summary["target_false_poses"] == 0


def _true_exclusion(lv):
    """The labelled instrument as the pose the target tracker excludes (None without one)."""
    from echoguide.track.instrument import InstrumentPose

    lab = lv.instrument
    return None if lab is None else InstrumentPose("tracking", 0.0, tip_mm=lab.tip_mm, direction=lab.direction)


@pytest.fixture(scope="module")
def x_with_true_instrument(volumes):
    """(name, error mm or None) on every X volume and the names of the other volumes given a target, the
    target tracker alone: default TargetTracker().detect(volume, exclude=<the labelled instrument>)."""
    from echoguide.track import TargetTracker

    errors, false = [], []
    for lv in volumes:
        pose = TargetTracker().detect(lv.volume, exclude=_true_exclusion(lv))
        if lv.target is not None:
            errors.append((lv.name, float(np.linalg.norm(pose.position_mm - lv.target.position_mm)) if pose.found
                           else None))
        elif pose.found:
            false.append(lv.name)
    return errors, false


@pytest.mark.slow
def test_x_target_with_the_true_instrument(x_with_true_instrument):
    """The target tracker on its own (the labelled instrument excluded, as a correct instrument pose would
    be): every X found, crossing RMS <= 0.5 mm and worst <= 1.0 mm, no target elsewhere. Measured when
    written: all 5, RMS 0.37 mm, worst 0.49 mm (xtarget_A_0), none elsewhere."""
    errors, false = x_with_true_instrument
    assert all(e is not None for _, e in errors), errors
    e = np.array([e for _, e in errors])
    assert math.sqrt(float(np.mean(e ** 2))) <= 0.5, errors
    assert e.max() <= 1.0, errors
    assert false == []


@pytest.mark.slow
def test_the_thesis_calibration_stays_available_and_shows_the_difference(volumes, x_with_true_instrument):
    """TargetModel(calibration="thesis"): the fixed side lines and ridge-centre fit, whatever the PSF. On
    these volumes (strings blurred to 3-7 mm half widths) it finds no X; the default finds all."""
    from echoguide.track import TargetModel, TargetTracker

    thesis = [TargetTracker(TargetModel(calibration="thesis")).detect(lv.volume, exclude=_true_exclusion(lv)).found
              for lv in volumes if lv.target is not None]
    assert sum(thesis) < sum(e is not None for _, e in x_with_true_instrument[0])


@pytest.mark.slow
def test_x_pose_is_the_same_for_another_gain_range_or_voxel_size(volumes):
    """Each X volume in the six displays of :func:`_display_variants` (+-6 dB gain, a 20 % narrower / 25 %
    wider range, 0.8 x / 1.3 x the voxel size): wherever found in both, within 0.3 mm of the original
    display's crossing; lost in at most two variants per volume (measured when written: within 0.22 mm;
    lost twice in all, both on xtarget_A_2_anchor, whose X lies 16 dB below the anchor driver's echo and
    sinks to the display's floor at -6 dB gain and in the narrower range)."""
    from echoguide.track import TargetTracker

    worst, lost = [], collections.Counter()
    for lv in volumes:
        if lv.target is None:
            continue
        ref = TargetTracker().detect(lv.volume, exclude=_true_exclusion(lv))
        assert ref.found, lv.name
        for name, vol in _display_variants(lv).items():
            pose = TargetTracker().detect(vol, exclude=_true_exclusion(lv))
            if not pose.found:
                lost[lv.name] += 1
                continue
            worst.append((float(np.linalg.norm(pose.position_mm - ref.position_mm)), lv.name, name))
    assert max(worst)[0] <= 0.3, max(worst)
    assert all(n <= 2 for n in lost.values()), lost


@pytest.mark.slow
def test_the_ransac_peer_is_measured_on_the_same_volumes(results, summary):
    peer = summary["ransac"]
    assert peer["detected_fraction"] == 1.0  # no gate: a line on every volume
    assert peer["angle_rms_deg"] is not None and peer["angle_rms_deg"] > 0
    assert sum(r.ransac is not None for r in results if r.has_instrument) == summary["instrument_volumes"]


@pytest.mark.slow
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


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason='measured 2026-12-25 (third session) on 5 volumes x 6 variants: found in one display and not the other 3 times (pyr_rod_B_phi40 at +6 dB and a 25 % wider range, rod_B_phi30_crossed, missed in the original, found at a 20 % narrower range); up to 2.9 deg (anchor_B_phi20_roll330_crossed at a 20 % narrower range) and 3.3 mm (pyr_rod_B_phi40 at -6 dB) apart (3.4 deg / 4.4 mm at the session\'s start, 4.7 deg / 4.4 mm a session before, 9.0 deg / 5.3 mm before physics17)')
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


@pytest.mark.slow
def test_the_thesis_gate_stays_available_and_shows_the_difference(volumes, summary):
    """The thesis' fixed template and 0.85 (InstrumentModel(gate="thesis")) on the same volumes: the
    adaptive gate exists because this one rejects instruments imaged by another system."""
    thesis = summarize(evaluate(volumes, ransac=False, gate="thesis"))
    assert thesis["detected_fraction"] < summary["detected_fraction"]
