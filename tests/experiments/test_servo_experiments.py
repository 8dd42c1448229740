"""Chapter 4 experiments: servo (short run), bode and mitral-pca; their files and their numbers."""

from __future__ import annotations

import json

import pytest

from echoguide.cli import main
from echoguide.experiments.mitral_pca import run_mitral_pca_experiment
from echoguide.experiments.servo import run_servo_experiment


def test_servo_experiment_writes_its_outputs_and_follows_the_target(tmp_path):
    res = run_servo_experiment(tmp_path / "servo", bpms=(60.0,), duration_s=5.0, progress=False)
    m = res.figures["none"]["60"]
    for key in ("rms_mm", "max_mm", "lag_ms", "target_rms_mm"):
        assert isinstance(m[key], float)
    # the thesis' structure: 60 ms latency, lag above it; the robot follows a 5 mm stroke
    assert m["latency_ms_median"] == pytest.approx(60.0, abs=1.0)
    assert 60.0 < m["lag_ms"] < 200.0 and m["rms_mm"] < 2.5 and m["target_rms_mm"] < 0.5
    for name in ("json", "markdown", "fig4_6", "fig4_7"):
        assert (tmp_path / "servo" / res.paths[name].split("/")[-1]).stat().st_size > 200
    data = json.loads((tmp_path / "servo" / "servo.json").read_text())
    assert data["predictors"]["none"]["60"]["rms_mm"] == m["rms_mm"]
    assert data["thesis"]["robot_servo"]["by_bpm"]["60"]["lag_ms"] == 130


def test_bode_reports_the_thesis_bandwidth(tmp_path, capsys):
    assert main(["experiment", "bode", "--quick", "--json", "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert 6.0 <= out["bandwidth_hz"] <= 8.0  # thesis Fig. 4.4: 7 Hz
    assert out["peak_db"] > 1.0  # underdamped
    assert (tmp_path / "fig4_4_bode.png").stat().st_size > 1000


def test_mitral_pca_matches_the_thesis_eigenvalues(tmp_path):
    res = run_mitral_pca_experiment(tmp_path)
    s = res.summary
    assert s["volumes"] == 20  # 75 bpm at 25 volumes/s, as the thesis' one beat
    assert s["pc1_explained"] == pytest.approx(0.70, abs=0.05)
    # the residual of a PCA is fixed by its eigenvalues: sqrt(l2 + l3) (n-1 normalised)
    l2, l3 = s["eigenvalues_mm2"][1:]
    assert s["pc1_rms_error_mm"] == pytest.approx(((l2 + l3) * 19 / 20) ** 0.5, rel=0.02)
    assert (tmp_path / "fig4_3_mitral_pca.png").stat().st_size > 1000


def test_servo_cli_rejects_unknown_predictors(tmp_path, capsys):
    assert main(["experiment", "servo", "--predictor", "crystal-ball", "--out", str(tmp_path)]) == 2
    assert "unknown predictor" in capsys.readouterr().err
