"""Tests of the tank experiment (echoguide.experiments.tank): one quick run, its files and its numbers."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

from PIL import Image  # noqa: E402

from echoguide.experiments.tank import (ANCHOR_DRIVER, TRACKED_MAX_ERROR_DEG, TankExperimentResult,  # noqa: E402
                                        TankTrialRecord, load_thesis_figures, run_tank_experiment)

PACKAGED_FIGURES = Path(__file__).resolve().parents[2] / "src" / "echoguide" / "data" / "thesis_figures.json"
FILES = ("tank.json", "tank.md", "fig3_6_materials.png", "fig3_7_anchor_angle.png", "fig3_8_anchor_tip.png")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> tuple[TankExperimentResult, Path]:
    out = tmp_path_factory.mktemp("tank") / "nested" / "out"  # created with parents
    return run_tank_experiment(out, quick=True, seed=0, progress=False), out


def _strict_json(path: Path):
    def reject(token):
        raise ValueError(f"non-standard JSON constant {token}")

    return json.loads(path.read_text("utf-8"), parse_constant=reject)


@pytest.mark.slow
def test_writes_every_file_atomically(quick_run):
    result, out = quick_run
    for name in FILES:
        assert (out / name).is_file(), name
    assert {p.name for p in result.paths.values()} == set(FILES)
    assert all(p.parent == out for p in result.paths.values())
    # Atomic writes leave no temporary files behind.
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES)


@pytest.mark.slow
@pytest.mark.parametrize("name", [f for f in FILES if f.endswith(".png")])
def test_pngs_are_real_figures(quick_run, name):
    _, out = quick_run
    path = out / name
    assert path.stat().st_size > 5_000
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
        assert w >= 400 and h >= 300
        # Not a blank canvas: a figure with axes, lines and text has many distinct colours.
        assert len(im.convert("RGB").getcolors(maxcolors=1 << 20)) > 20


@pytest.mark.slow
def test_json_records_and_summary(quick_run):
    result, out = quick_run
    doc = _strict_json(out / "tank.json")  # NaN is written as null, never as a bare NaN
    trials = doc["trials"]
    # quick: (tape, bare steel, anchor driver) x 3 angles x 2 positions
    assert len(trials) == len(result.records) == 18
    assert {t["instrument"] for t in trials} == {"tape_steel", "bare_steel", ANCHOR_DRIVER}
    assert set(trials[0]) == {f.name for f in dataclasses.fields(TankTrialRecord)}
    for t in trials:
        if t["detected"]:
            for key in ("angle_error_deg", "tip_error_mm", "measured_phi_deg"):
                assert t[key] is not None and math.isfinite(t[key]) and t[key] >= 0, (key, t)
            assert t["angle_error_deg"] <= 90.0
        else:
            assert t["angle_error_deg"] is None and t["tip_error_mm"] is None
            assert t["status"] == "lost"
    summary = doc["summary"]
    assert summary == result.summary
    for key in ("materials", "anchor_driver", "criteria", "phis_deg", "n_positions", "ransac_available"):
        assert key in summary
    assert summary["phis_deg"] == [0.0, 30.0, 60.0]
    for name in ("tape_steel", "bare_steel"):
        m = summary["materials"][name]
        assert set(m["by_phi"]) == {"0", "30", "60"}
        for s in m["by_phi"].values():
            assert {"angle_error_mean_deg", "angle_error_sd_deg", "detection_rate", "n_trials"} <= set(s)
            assert s["n_trials"] == 2
    a = summary["anchor_driver"]
    for key in ("rms_angle_error_deg", "rms_tip_error_mm", "misidentified_markers", "n_lost"):
        assert key in a
    assert a["misidentified_markers"] == sum(bool(r.misidentified) for r in result.records
                                             if r.instrument == ANCHOR_DRIVER)
    assert doc["thesis"]["angle_rms_deg_anchor_driver"] == 1.07


@pytest.mark.slow
def test_records_match_the_file(quick_run):
    result, out = quick_run
    doc = _strict_json(out / "tank.json")
    for rec, t in zip(result.records, doc["trials"], strict=True):
        assert rec.to_dict() == t
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.records[0].detected = False  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.elapsed_s = 0.0  # type: ignore[misc]


@pytest.mark.slow
def test_tape_coated_steel_at_phi_0_is_tracked(quick_run):
    result, _ = quick_run
    recs = [r for r in result.records if r.instrument == "tape_steel" and r.phi_deg == 0.0]
    assert len(recs) == 2
    for r in recs:
        assert r.detected, r
        assert r.angle_error_deg < 2.0
        assert abs(r.measured_phi_deg - 0.0) < 2.0
    assert 0.0 in result.summary["materials"]["tape_steel"]["tracked_phis_deg"]


@pytest.mark.slow
def test_bare_steel_at_phi_60_is_not_tracked(quick_run):
    # Uncoated steel is an almost perfect specular reflector (MATERIALS["bare_steel"]: a 4 degree
    # specular lobe, a tiny diffuse part and strong comet-tail reverberation). Tilted 60 degrees,
    # the echo goes away from the probe (Huang et al., thesis section 3.3), so the shaft is nearly
    # invisible. On the current simulator the tracker reports every bare-steel trial lost (at 60
    # degrees, and even at 0 degrees, where the reverberation tail spoils the cross-section NCC
    # gate). We assert only what the experiment is about: no trial at 60 degrees yields an axis
    # within the 2 degree criterion, so 60 degrees is not in the tracked range.
    result, _ = quick_run
    recs = [r for r in result.records if r.instrument == "bare_steel" and r.phi_deg == 60.0]
    assert len(recs) == 2
    for r in recs:
        assert (not r.detected) or r.angle_error_deg > TRACKED_MAX_ERROR_DEG, r
    m = result.summary["materials"]["bare_steel"]
    assert 60.0 not in m["tracked_phis_deg"]
    assert m["by_phi"]["60"]["n_detected"] == sum(r.detected for r in recs)
    assert m["in_thesis_figure"] is False and m["thesis_limit_deg"] is None


@pytest.mark.slow
def test_anchor_driver_uses_markers(quick_run):
    result, _ = quick_run
    recs = [r for r in result.records if r.instrument == ANCHOR_DRIVER]
    assert len(recs) == 6
    for r in recs:
        assert r.misidentified is not None
        if r.detected and r.tip_source == "markers":
            assert math.isfinite(r.roll_error_deg) and abs(r.roll_error_deg) <= 180.0
            assert math.isfinite(r.marker_error_mm)
    a = result.summary["anchor_driver"]
    if a["rms_angle_error_deg"] is not None:
        assert a["rms_angle_error_deg"] >= 0.0
    # Material trials carry no marker fields.
    for r in result.records:
        if r.instrument != ANCHOR_DRIVER:
            assert r.misidentified is None and math.isnan(r.roll_error_deg)


@pytest.mark.slow
def test_markdown_has_the_thesis_numbers(quick_run):
    result, out = quick_run
    text = (out / "tank.md").read_text("utf-8")
    assert text.startswith("# Tank experiment")
    for needle in ("1.07°", "1.8 mm", "8 of 35", "0–50°", "not in the thesis figure", "RMS tip error"):
        assert needle in text, needle
    assert "| stainless steel, tape coated |" in text
    if result.summary["ransac_available"]:
        assert "RANSAC" in text
    summary_text = result.summary_text()
    assert "tape_steel" in summary_text and "anchor driver" in summary_text


def test_thesis_figures_are_packaged():
    figs = load_thesis_figures()
    assert figs["material_limits_deg"] == {"tape_steel": 50, "acetyl": 45, "wood": 30, "acrylic_steel": 20}
    assert figs["tip_rms_mm_markers_found"] == 1.8
    assert figs["tip_error_over_5mm_trials"] == 8
    # the loader returns the repository's own copy of the thesis' figures, whole (a clean clone has no seed folder)
    assert figs == json.loads(PACKAGED_FIGURES.read_text("utf-8"))["instrument_tracking"]


def test_rejects_bad_arguments(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        run_tank_experiment(blocker, quick=True, progress=False)
    with pytest.raises(ValueError, match="cannot be created"):
        run_tank_experiment(blocker / "sub", quick=True, progress=False)
    with pytest.raises(TypeError, match="out_dir"):
        run_tank_experiment(3, quick=True, progress=False)
    with pytest.raises(ValueError, match="seed"):
        run_tank_experiment(tmp_path / "o", quick=True, seed=-1, progress=False)
    with pytest.raises(TypeError, match="seed"):
        run_tank_experiment(tmp_path / "o", quick=True, seed=1.5, progress=False)
    with pytest.raises(TypeError, match="quick"):
        run_tank_experiment(tmp_path / "o", quick="yes", progress=False)
    with pytest.raises(TypeError, match="progress"):
        run_tank_experiment(tmp_path / "o", quick=True, progress=None)
