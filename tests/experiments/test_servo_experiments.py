"""Chapter 4 experiments: servo (short run) and bode; their files and their numbers (mitral-pca: its own file)."""

from __future__ import annotations

import json

import pytest

from echoguide.cli import main
from echoguide.experiments.servo import run_servo_experiment


@pytest.mark.slow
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
    # README and thesis Fig. 4.4: -3 dB at 7 Hz, i.e. 6.5-7.5 Hz at the README's rounding (7.10 Hz measured
    # with --quick, 7.08 Hz without, 2026-12-18); the sweep is simulated time, so deterministic
    assert out["bandwidth_hz"] == pytest.approx(7.0, abs=0.5)
    assert out["peak_db"] > 1.0  # underdamped
    assert (tmp_path / "fig4_4_bode.png").stat().st_size > 1000


def test_servo_cli_rejects_unknown_predictors(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # checked by argparse, before the first run
        main(["experiment", "servo", "--predictor", "crystal-ball", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "--predictor must be one of none, fourier-ekf, ekg-fourier, all, got crystal-ball" in \
        capsys.readouterr().err


def test_servo_cli_heart_refuses_tank_only_options(tmp_path, capsys):
    rc = main(["experiment", "servo", "--scene", "heart", "--probe-drift", "1", "--out", str(tmp_path / "x")])
    assert rc == 2
    assert "--scene tank only" in capsys.readouterr().err


@pytest.mark.slow
def test_heart_servo_feedforward_follows_the_annulus_far_better_than_the_thesis_pd(tmp_path):
    # the beating heart at 60 bpm, short run (settling 3 s + 5 s): the EKG-aided predictor's trajectory
    # through the identified model against the thesis' PD on the newest target (the 14.4 mm human motion)
    res = run_servo_experiment(tmp_path / "heart", scene="heart", bpms=(60.0,), predictors=("none", "ekg-fourier"),
                               duration_s=8.0, progress=False)
    base, ff = res.figures["none"]["60"], res.figures["ekg-fourier"]["60"]
    assert res.settings["controller"] == "feedforward"
    assert base["rms_mm"] > 3.0 and base["lag_ms"] > 60.0  # no prediction: behind the 60 ms latency
    assert ff["rms_mm"] < 0.5 and ff["max_mm"] < 1.2 and abs(ff["lag_ms"]) < 10.0
    # identified from the robot's own response, not read from the plant: the nominal 0.228 kg within 10 %
    assert all(ff["identified_model"]["valid"])
    assert ff["identified_model"]["mass_kg"] == pytest.approx([0.228] * 3, rel=0.10)
    # the systole law is reported; at this steady rate it cannot be told apart, and stays at its start
    assert ff["learned_systole_law"] == {"T60_s": 0.35, "exponent": 0.5, "changes": 0}
    assert "learned_systole_law" not in base
    assert (tmp_path / "heart" / "heart_servo.png").stat().st_size > 1000
