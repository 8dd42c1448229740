"""CLI tests: the demo, simulate and bench commands run end to end and write what they say."""

from __future__ import annotations

import json

import nrrd
import numpy as np
import pytest

from echoguide import io
from echoguide.cli import main


def test_simulate_writes_recording_sidecar_and_preview(tmp_path, capsys):
    out = tmp_path / "tank.seq.nrrd"
    rc = main(["simulate", "--scene", "tank", "--frames", "3", "--out", str(out), "--preview", "--json", "--quiet"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 3
    rec = io.read_sequence(out)
    assert len(rec.volumes) == 3
    np.testing.assert_allclose(rec.timestamps_s, [0.0, 0.04, 0.08])
    assert rec.frames[0]["instrument_tip_mm"] is not None
    assert rec.metadata["scene"] == "tank"
    data, header = nrrd.read(str(out))  # plain pynrrd reads it
    assert data.shape == (128, 48, 204, 3)
    png = tmp_path / "tank-preview.png"
    assert png.exists() and png.stat().st_size > 10_000


def test_simulate_rejects_bad_output_name(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--scene", "tank", "--frames", "1", "--out", "x.nrrd"])
    assert "seq.nrrd" in capsys.readouterr().err


def test_demo_runs(tmp_path, capsys):
    rc = main(["demo", "--offline", "--out", str(tmp_path), "--seconds", "0.2", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "demo.seq.nrrd" in text and "preview" in text
    rec = io.read_sequence(tmp_path / "demo.seq.nrrd")
    assert len(rec.volumes) == 5
    assert all(f["cardiac_phase"] is not None for f in rec.frames)


@pytest.mark.slow
def test_bench_sim_quick_prints_one_json_object(capsys):
    rc = main(["bench", "sim", "--json", "--quick"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "sim"
    assert result["volumes_per_s"] > 0 and result["modern"]["volumes_per_s"] > 0
    assert result["baseline_numpy_reference"]["volumes_per_s"] > 0
    same = result["baseline_numpy_reference"]["same_frames"]  # both backends timed on the same frames
    assert same["echoguide_n_volumes"] == same["baseline_n_volumes"] > 0
    for key in ("echoguide_ms_median", "baseline_ms_median", "speedup"):
        assert np.isfinite(same[key]) and same[key] > 0, key
    assert result["speedup_vs_numpy"] == same["speedup"]
    cfg = result["baseline_config"]
    assert "backend='numpy'" in cfg["implementation"] and cfg["n_volumes"] == same["baseline_n_volumes"]
    assert cfg["repetitions_per_volume"] == 1 and cfg["threads"]["echoguide_numba"] == result["numba_threads"]


@pytest.mark.slow
def test_bench_track_quick_prints_one_json_object(capsys):
    pytest.importorskip("skimage")
    rc = main(["bench", "track", "--json", "--quick"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "track"
    for key in ("update_ms_median", "detect_ms_median", "baseline_exhaustive", "baseline_ransac", "tank_sweep",
                "beating_heart_sequence", "baseline_config"):
        assert key in result
    assert result["tank_sweep"]["tape_steel"]["trials"] > 0
    assert "speedup_vs_ransac" not in result  # the old detection-vs-update ratio is gone
    ransac, exhaustive, cfg = result["baseline_ransac"], result["baseline_exhaustive"], result["baseline_config"]
    for comparison in (ransac["detect"], ransac["window"], exhaustive["detect"], exhaustive["window"]):
        assert comparison["echoguide_n_volumes"] == comparison["baseline_n_volumes"] > 0  # the same volumes
        for key in ("echoguide_ms_median", "baseline_ms_median", "speedup"):
            assert np.isfinite(comparison[key]) and comparison[key] > 0, (key, comparison)
    assert result["speedup_vs_ransac_detect"] == ransac["detect"]["speedup"]
    assert result["speedup_vs_ransac_window"] == ransac["window"]["speedup"]
    # detection: every sweep volume on both sides; the window: every windowed servo-tank frame
    sweep = result["tank_sweep"]
    assert ransac["detect"]["baseline_n_volumes"] == sweep["tape_steel"]["trials"] + sweep["anchor_driver"]["trials"]
    servo = result["servo_tank_sequence"]
    assert ransac["window"]["baseline_n_volumes"] == servo["windowed_frames"] > 0
    assert exhaustive["window"]["baseline_n_volumes"] <= servo["windowed_frames"]
    assert ransac["window"]["candidate_points_median"] < ransac["detect"]["candidate_points_median"]  # a window
    for name, comparison in (("ransac_detect", ransac["detect"]), ("ransac_window", ransac["window"]),
                             ("exhaustive_detect", exhaustive["detect"]), ("exhaustive_window", exhaustive["window"])):
        assert cfg[name]["n_volumes"] == comparison["baseline_n_volumes"]
        assert cfg[name]["repetitions_per_volume"] == 1 and "threads" in cfg[name] and cfg[name]["arguments"]
    assert cfg["ransac_window"]["function"] == "echoguide.track.ransac.ransac_line"
    physics = result["physics_set"]
    if "skipped" not in physics:  # the set is part of a source checkout, not of an installed wheel
        for key in ("folder", "volumes", "subset", "detected_fraction", "angle_rms_deg", "angle_max_deg",
                    "axis_offset_max_mm", "tip_rms_mm", "false_poses", "target_rms_mm", "ransac",
                    "by_field_of_view", "baseline_config"):
            assert key in physics
        assert physics["subset"] == "every 4th volume" and physics["volumes"] > 0
        assert physics["baseline_config"]["function"] == "echoguide.track.ransac.ransac_line"


@pytest.mark.slow
def test_bench_target_quick_prints_one_json_object(capsys):
    rc = main(["bench", "target", "--json", "--quick"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "target"
    for key in ("rms_mm", "max_mm", "update_ms_median", "confusions_with_instrument", "frames_tracked",
                "frames_total", "instrument_tip_touching_target", "baseline_config"):
        assert key in result
    assert result["baseline_config"]["measured_in_this_run"] is False  # compared with the thesis' figures only


def test_render_writes_anaglyph_frames_with_overlays(tmp_path, capsys):
    rec = tmp_path / "heart.seq.nrrd"
    assert main(["simulate", "--scene", "beating-heart", "--frames", "2", "--out", str(rec), "--quiet"]) == 0
    out = tmp_path / "frames"
    rc = main(["render", str(rec), "--stereo", "anaglyph", "--overlays", str(tmp_path / "heart.seq.json"),
               "--out", str(out), "--width", "96", "--height", "72", "--quiet"])
    assert rc == 0
    pngs = sorted(out.glob("frame_*.png"))
    assert len(pngs) == 2
    from PIL import Image

    im = Image.open(pngs[0])
    assert im.size == (96, 72) and im.mode == "RGB"


def test_render_rejects_mismatched_overlays(tmp_path, capsys):
    rec = tmp_path / "tank.seq.nrrd"
    assert main(["simulate", "--scene", "tank", "--frames", "2", "--out", str(rec), "--quiet"]) == 0
    bad = tmp_path / "poses.json"
    bad.write_text("[{}]")
    assert main(["render", str(rec), "--overlays", str(bad), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "--overlays" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_render_quick_prints_one_json_object(capsys):
    rc = main(["bench", "render", "--json", "--quick"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "render" and result["stereo_fps"] > 0
    ref = result["baseline_numpy_reference"]
    assert ref["n_volumes"] == ref["numba_n_volumes"] > 0  # both backends rendered the same volumes
    for value in (ref["stereo_fps_640x480_equiv"], ref["ms_median"], ref["numba_ms_median"],
                  ref["numba_1_thread_ms_median"], result["speedup_vs_numpy"], result["speedup_vs_numpy_1_thread"]):
        assert np.isfinite(value) and value > 0
    cfg = result["baseline_config"]
    # both sides stop rays at the same opacity: the headline numba configuration's default threshold
    from echoguide.render import DEFAULT_EARLY_TERMINATION

    assert cfg["early_termination"] == {"baseline": DEFAULT_EARLY_TERMINATION, "echoguide": DEFAULT_EARLY_TERMINATION}
    assert cfg["arguments"]["early_termination_threshold"] == DEFAULT_EARLY_TERMINATION
    assert cfg["n_volumes"] == ref["n_volumes"] and cfg["image_per_eye"] == ref["image_per_eye"]
    assert cfg["threads"]["echoguide_numba"] == result["numba_threads"]


def test_render_writes_an_mp4_when_the_encoder_is_installed(tmp_path, capsys):
    pytest.importorskip("imageio_ffmpeg")
    rec = tmp_path / "tank.seq.nrrd"
    assert main(["simulate", "--scene", "tank", "--frames", "3", "--out", str(rec), "--quiet"]) == 0
    out = tmp_path / "frames"
    assert main(["render", str(rec), "--out", str(out), "--width", "64", "--height", "48", "--mp4", "--quiet"]) == 0
    video = out / "frames.mp4"
    assert video.exists() and video.stat().st_size > 1000
    import imageio_ffmpeg

    n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(video))
    assert n_frames == 3
