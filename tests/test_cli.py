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


def test_bench_sim_quick_prints_one_json_object(capsys):
    rc = main(["bench", "sim", "--json", "--quick"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "sim"
    assert result["volumes_per_s"] > 0 and result["modern"]["volumes_per_s"] > 0
    assert result["baseline_numpy_reference"]["volumes_per_s"] > 0


def test_bench_track_quick_prints_one_json_object(capsys):
    pytest.importorskip("skimage")
    rc = main(["bench", "track", "--json", "--quick"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "track"
    for key in ("update_ms_median", "detect_ms_median", "baseline_exhaustive", "baseline_ransac", "tank_sweep",
                "beating_heart_sequence"):
        assert key in result
    assert result["tank_sweep"]["tape_steel"]["trials"] > 0
    physics = result["physics_set"]
    if "skipped" not in physics:  # the set is part of a source checkout, not of an installed wheel
        for key in ("folder", "volumes", "subset", "detected_fraction", "angle_rms_deg", "angle_max_deg",
                    "axis_offset_max_mm", "tip_rms_mm", "false_poses", "target_rms_mm", "ransac",
                    "by_field_of_view", "baseline_config"):
            assert key in physics
        assert physics["subset"] == "every 4th volume" and physics["volumes"] > 0
        assert physics["baseline_config"]["function"] == "echoguide.track.ransac.ransac_line"


def test_bench_target_quick_prints_one_json_object(capsys):
    rc = main(["bench", "target", "--json", "--quick"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "target"
    for key in ("rms_mm", "max_mm", "update_ms_median", "confusions_with_instrument", "frames_tracked",
                "frames_total", "instrument_tip_touching_target"):
        assert key in result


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


def test_bench_render_quick_prints_one_json_object(capsys):
    rc = main(["bench", "render", "--json", "--quick"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "render" and result["stereo_fps"] > 0
    assert result["baseline_numpy_reference"]["stereo_fps_640x480_equiv"] > 0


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
