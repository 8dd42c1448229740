"""The run report: files written atomically, tables carry the metrics, plots from the traces."""

from __future__ import annotations

import json

import numpy as np
import pytest

from echoguide.report import write_run_report


def _traces(n=500, m=60):
    t = np.arange(n) * 0.01
    target = 2.0 * np.sin(2 * np.pi * t)
    tip = 2.0 * np.sin(2 * np.pi * (t - 0.01))
    acq = np.arange(m) * 0.04
    res = np.column_stack([acq, acq + 0.03, acq + 0.03 + np.linspace(0.005, 0.02, m), np.arange(m) % 10 != 3])
    return {"t_s": t, "error_mm": np.abs(tip - target), "tip_axis_mm": tip, "target_axis_mm": target,
            "results": res, "result_tracker": np.array(["instrument", "target"] * (m // 2), dtype=object)}


def test_report_holds_the_metrics_and_plots(tmp_path):
    metrics = {"frames": 123, "frames_dropped": 4, "latency_ms_median": 41.25, "latency_ms_p99": 55.5,
               "receive_to_pose_ms": {"median": 11.25, "p99": 25.5}, "imaging_delay_ms": 30.0,
               "tip_error_rms_mm_all": 0.4321, "found_fraction": {"instrument": 0.98, "target": None}}
    paths = write_run_report(tmp_path / "rep", metrics, _traces(), settings={"scene": "heart <b>"}, settle_s=1.0)
    page = (tmp_path / "rep" / "report.html").read_text()
    assert "41.2" in page and "55.5" in page and "11.2" in page and "0.43" in page and "98.0" in page
    assert "heart &lt;b&gt;" in page  # settings are escaped
    assert page.count("data:image/png;base64,") == 2
    for name in ("run", "latency"):
        assert (tmp_path / "rep" / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert data["metrics"]["frames"] == 123 and data["settings"]["scene"] == "heart <b>"
    assert set(paths) == {"run", "latency", "json", "html"}
    assert not list((tmp_path / "rep").glob("*.tmp*"))  # no temporary file left behind


def test_report_without_a_robot_trace(tmp_path):
    tr = _traces()
    for k in ("t_s", "error_mm", "tip_axis_mm", "target_axis_mm"):
        tr[k] = np.empty(0)
    paths = write_run_report(tmp_path, {"frames": 3, "latency_ms_median": None}, tr)
    assert "run" not in paths and "latency" in paths
    assert "—" in (tmp_path / "report.html").read_text()


def test_report_refuses_a_file_as_folder(tmp_path):
    f = tmp_path / "x"
    f.write_text("keep me")
    with pytest.raises((ValueError, OSError)):
        write_run_report(f, {}, _traces())
    assert f.read_text() == "keep me"


def test_the_heart_figures_from_the_traces_and_beside_the_thesis_in_the_report(tmp_path):
    from echoguide.demo import heart_figures

    t = np.arange(2000) * 0.01  # 20 s, every 10 ms (the monitor's rate)
    target = 6.0 * np.sin(2 * np.pi * t)  # 60 bpm along the axis
    tip = 6.0 * np.sin(2 * np.pi * (t - 0.04))  # 40 ms behind
    err = np.abs(tip - target)
    traces = {"t_s": t, "error_mm": err, "tip_axis_mm": tip, "target_axis_mm": target}
    h = heart_figures(traces, bpm=60.0, settle_s=5.0)
    settled = err[t >= 5.0]
    assert h["tip_rms_mm"] == pytest.approx(np.sqrt(np.mean(settled ** 2)))
    assert h["tip_max_mm"] == pytest.approx(settled.max())
    assert h["lag_ms"] == pytest.approx(40.0, abs=1.0)
    assert h["thesis"] == {"rms_mm": 1.5, "max_mm": 3.9, "lag_ms": 130}  # the thesis at 60 bpm, no prediction
    assert heart_figures(traces, bpm=75.0, settle_s=5.0)["thesis"] is None  # no thesis figure at that rate
    assert heart_figures(traces, bpm=60.0, settle_s=19.95) is None  # too short a trace
    write_run_report(tmp_path, {"frames": 1, "heart": h}, _traces())
    page = (tmp_path / "report.html").read_text()
    assert "Beating heart at 60 bpm" in page and f"{h['tip_rms_mm']:.2f}" in page and "130" in page
