"""``echoguide demo`` headless: the real-time loop runs, reports and stops; an OpenIGTLink source is tracked.

Real time on a shared CI machine: the assertions are about what the run did
(volumes, registration, following, files), never about how fast it went.
"""

from __future__ import annotations

import json
import math
import re
import threading

import pytest

from echoguide.cli import main
from echoguide.demo import run_demo

WAIT_S = 240.0  # the bound on a real-time run; each stops as soon as its condition holds


@pytest.mark.slow
@pytest.mark.realtime
def test_headless_tank_demo_reports(tmp_path):
    """The loop registers and follows; the report is written. How fast or how well it follows in real
    time depends on the machine: accuracy is asserted in simulated time (tests/test_pipeline.py,
    tests/experiments/test_servo_experiments.py), here only what the run did."""
    def enough(m):  # registered, 40 volumes in, and tip errors counted (from demo.SETTLE_S on)
        return m["registered"] and m["frames"] >= 40 and m["tip_error_rms_mm_all"] is not None

    m = run_demo(scene="servo-tank", headless=True, duration_s=WAIT_S, until=enough, report_dir=tmp_path / "rep",
                 print_metrics=False)
    assert enough(m), m
    assert m["settle_s"] == 5.0  # README: the tip-error figures leave out the first 5 s
    assert m["found_fraction"]["instrument"] > 0 and m["found_fraction"]["target"] > 0
    assert m["latency_ms_median"] >= m["imaging_delay_ms"] == 30.0  # the modelled scanner delay is included
    assert m["receive_to_pose_ms"]["median"] < m["latency_ms_median"]
    assert math.isfinite(m["tip_error_rms_mm_all"]) and math.isfinite(m["tip_error_max_mm_all"])
    assert isinstance(m["frames_dropped"], int)
    page = (tmp_path / "rep" / "report.html").read_text()
    assert "acquisition to pose" in page and page.count("data:image/png") == 2
    json.dumps(m, allow_nan=False)


def test_live_line_and_real_time_hint():
    from echoguide.demo import _line, _real_time_hint

    m = {"frames": 120, "volume_rate_hz": 24.8, "latency_ms_median": 38.6, "latency_ms_p99": 45.2,
         "receive_to_pose_ms": {"median": 8.44, "p99": 12.96}, "tip_error_rms_mm": 1.561,
         "dropped_volumes": {"trackers": 2}, "control_real_time": True}
    line = _line(m, 4.96)
    assert "volumes   120 (24.8/s)" in line and "acquisition->pose 39 ms median, 45 p99" in line
    assert "received->pose 8.4 / 13.0 ms" in line and "1.56 mm RMS" in line and line.endswith("skipped 2")
    assert "received->pose — / — ms" in _line({**m, "receive_to_pose_ms": {"median": None, "p99": None}}, 1.0)
    assert _real_time_hint(m) is None  # granted
    assert _real_time_hint({**m, "control_real_time": None}) is None  # not asked (an OpenIGTLink source)
    hint = _real_time_hint({**m, "control_real_time": False})
    assert "SCHED_FIFO" in hint and "CAP_SYS_NICE" in hint and "ulimit -r" in hint


def test_demo_cli_rejects_bad_options(capsys):
    with pytest.raises(SystemExit) as exc:  # checked by argparse, before anything starts
        main(["demo", "--headless", "--source", "http://x"])
    assert exc.value.code == 2 and "igtl://" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["demo", "--duration", "-1"])
    with pytest.raises(SystemExit):
        main(["demo", "--scene", "moon"])


@pytest.mark.realtime
@pytest.mark.slow
def test_demo_tracks_volumes_from_an_openigtlink_sender():
    """A sender streams a simulated heart volume; the demo connects, tracks both objects, and stops.

    The sender repeats one volume, so every volume the trackers take (however many a loaded machine
    lets them see) shows the same scene, and the found fraction does not depend on timing. Every
    other message is a 2-D image, as PLUS sends B-mode slices: counted untrackable and skipped."""
    import numpy as np

    from echoguide.sim import BeatingHeartScene
    from echoguide.stream.codec import ImageMessage, volume_to_image
    from echoguide.stream.transport import IgtlServer

    volume = BeatingHeartScene(bpm=60, seed=3, duration_s=30.0).simulate(0.2, 0).volume
    slice_2d = np.zeros((1, 64, 64), np.uint8)
    stop = threading.Event()
    with IgtlServer("127.0.0.1", 0) as sender:
        def send():
            k = 0
            while not stop.is_set():
                if k % 2:
                    sender.broadcast(ImageMessage(voxels=slice_2d, ijk_to_world=np.eye(4), device_name="Image",
                                                  timestamp_s=0.04 * k))
                else:
                    sender.broadcast(volume_to_image(volume.with_voxels(volume.voxels, timestamp_s=0.04 * k)))
                k += 1
                stop.wait(0.04)
        th = threading.Thread(target=send, daemon=True)
        th.start()
        try:
            m = run_demo(source=f"igtl://127.0.0.1:{sender.port}", headless=True, duration_s=WAIT_S,
                         until=lambda m: m["frames"] >= 20 and m["frames_untrackable"] >= 5, print_metrics=False)
        finally:
            stop.set()
            th.join(WAIT_S)
    assert m["frames"] >= 20 and m["frames_untrackable"] >= 5  # stopped on the condition, not on the bound
    assert m["found_fraction"]["instrument"] > 0.8 and m["found_fraction"]["target"] > 0.8
    assert m["latency_ms_median"] is not None and m["imaging_delay_ms"] is None
    assert m["tip_error_rms_mm"] is None  # no robot in an outside source's images


class _StubLoop:
    """Stands in for the pipeline in run_demo: counts the metric snapshots it is asked for."""

    failed = None

    def __init__(self):
        self.snapshots = 0

    def start(self):
        pass

    def stop(self):
        pass

    def metrics(self, settle_s=0.0):
        self.snapshots += 1
        return {"frames": 10 * self.snapshots, "dropped_volumes": {"trackers": 0}, "latency_ms_median": 40.0,
                "latency_ms_p99": 45.0, "receive_to_pose_ms": {"median": 8.0, "p99": 12.0},
                "tip_error_rms_mm": 1.0, "control_real_time": True}

    def traces(self):
        return {}


class _CountingStop:
    """A stop event whose waits are recorded instead of slept; set after three waits."""

    def __init__(self):
        self.waits = []

    def is_set(self):
        return len(self.waits) >= 3

    def wait(self, timeout):
        self.waits.append(timeout)
        return False

    def set(self):
        pass


def test_one_metrics_line_a_second(monkeypatch, capsys):
    """README: the demo prints one line of live metrics a second (its wait, not a clock, is checked)."""
    import echoguide.demo as demo

    loop = _StubLoop()
    monkeypatch.setattr(demo, "build_demo", lambda **kw: loop)
    stop = _CountingStop()
    m = demo.run_demo(headless=True, stop_event=stop)
    assert stop.waits == [1.0, 1.0, 1.0]
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.lstrip().startswith("t ")]
    assert len(lines) == 3
    assert m["frames"] == 40 and m["frames_dropped"] == 0


class _Clock:
    """A fake ``time`` module for run_demo: ``monotonic()`` advances only when the stop event waits."""

    def __init__(self):
        self.t = 100.0

    def monotonic(self):
        return self.t


class _TickingStop(_CountingStop):
    """Each wait advances the clock by its timeout; set after ``n`` waits."""

    def __init__(self, clock, n):
        super().__init__()
        self.clock, self.n = clock, n

    def is_set(self):
        return len(self.waits) >= self.n

    def wait(self, timeout):
        self.clock.t += timeout
        return super().wait(timeout)


class _SlowLoop(_StubLoop):
    """A servo loop at 6 volumes/s instead of 25, with its robot's watchdog tripping once after 4 s."""

    def __init__(self, clock):
        from types import SimpleNamespace

        super().__init__()
        # what the health check reads from a RealtimeServo: its source's nominal rate and its control rate
        self.clock, self.t0 = clock, clock.t
        self.source, self.control_hz = SimpleNamespace(rate_hz=25.0), 1000.0

    def metrics(self, settle_s=0.0):
        t = self.clock.t - self.t0
        return {**super().metrics(settle_s), "frames": int(6 * t), "control_overruns": int(3 * t),
                "robot_watchdog_trips": int(t >= 4), "control_step_max_ms": 31.0}


def test_a_run_below_real_time_is_flagged_live_in_the_json_and_in_the_report(monkeypatch, tmp_path, capsys):
    """Issue 22 item 11: a warning line when the loop falls below what the run needs, ``degraded`` with the
    reasons in the returned metrics (the JSON) and the report. Here the volume rate is 6/s of the scanner's
    25 and the robot's watchdog trips once: both are named; the 0.3 % late control steps are within 1 %."""
    import echoguide.demo as demo

    clock = _Clock()
    monkeypatch.setattr(demo, "time", clock)
    monkeypatch.setattr(demo, "build_demo", lambda **kw: _SlowLoop(clock))
    warnings = []
    m = demo.run_demo(headless=True, stop_event=_TickingStop(clock, 8), warn=warnings.append,
                      report_dir=tmp_path / "rep", print_metrics=True)
    assert len(warnings) == 1 and warnings[0].startswith("below real time: 6.0 volumes/s of the scanner's 25.0")
    assert "watchdog braked it 1 time" in warnings[0]
    assert m["degraded"] is True and m["degraded_s"] == 4.0  # the windows ending at 5, 6, 7 and 8 s
    assert m["degraded_reasons"] == [
        "6.0 volumes/s of the scanner's 25.0 (under 80 %: the loop is falling behind)",
        "the robot's watchdog braked it 1 time (the control loop fell silent)"]
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("t ")]
    assert not lines[3].endswith("BELOW REAL TIME") and lines[4].endswith("| BELOW REAL TIME")
    doc = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert doc["metrics"]["degraded"] is True and doc["metrics"]["degraded_reasons"] == m["degraded_reasons"]
    page = (tmp_path / "rep" / "report.html").read_text()
    assert "This run fell below real time" in page and "6.0 volumes/s of the scanner&#x27;s 25.0" in page


def test_a_run_that_keeps_up_is_not_flagged(monkeypatch, tmp_path):
    import echoguide.demo as demo

    class Loop(_SlowLoop):
        def metrics(self, settle_s=0.0):
            return {**super().metrics(settle_s), "frames": int(25 * (self.clock.t - self.t0)),
                    "robot_watchdog_trips": 0}

    clock = _Clock()
    monkeypatch.setattr(demo, "time", clock)
    monkeypatch.setattr(demo, "build_demo", lambda **kw: Loop(clock))
    warnings = []
    m = demo.run_demo(headless=True, stop_event=_TickingStop(clock, 8), warn=warnings.append,
                      report_dir=tmp_path / "rep", print_metrics=False)
    assert warnings == [] and m["degraded"] is False and m["degraded_reasons"] == []
    assert "kept up with real time" in (tmp_path / "rep" / "report.html").read_text()


def test_demo_json_keeps_stdout_for_the_json_and_shows_the_live_lines_on_stderr(monkeypatch, capsys):
    """Issue 22 item 8: progress (the live lines) on stderr with --json, stdout one JSON object; --quiet: none."""
    import echoguide.demo as demo

    monkeypatch.setattr(demo, "build_demo", lambda **kw: _StubLoop())
    assert main(["demo", "--headless", "--duration", "2", "--json"]) == 0
    out, err = capsys.readouterr()
    m = json.loads(out)
    assert m["frames"] > 0 and "degraded" in m
    assert re.match(r"t +\d+\.\d s \| volumes +\d+ ", [ln for ln in err.splitlines() if ln.startswith("t ")][0])
    assert main(["demo", "--headless", "--duration", "1", "--json", "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["frames"] > 0 and not [ln for ln in err.splitlines() if ln.startswith("t ")]


def test_the_health_check_reads_the_servo_loops_own_rates():
    """The monitor takes the volume source's nominal rate and the control rate from a real RealtimeServo (a
    stub loop alone cannot show that the demo's loop exposes them: after the runtime package moved the loop,
    the check once found neither and never flagged a run)."""
    import numpy as np

    import echoguide.demo as demo
    from echoguide.devices import PortKinematics
    from echoguide.robot.servo import UltrasoundServo
    from echoguide.runtime.servo_loop import RealtimeServo

    from echoguide.devices import Robot, RobotState, VolumeSource

    class Source(VolumeSource):
        rate_hz = 17.0

        def __iter__(self):
            return iter(())

    class Arm(Robot):
        kinematics = PortKinematics(np.array([0.0, 0.0, -150.0]), 150.0)

        def read(self):
            return RobotState(0.0, np.zeros(3), np.zeros(3))

        def command_force(self, force_N):
            pass

    loop = RealtimeServo(Source(), Arm(), None, servo=UltrasoundServo(Arm.kinematics), instrument_tracker=None,
                         target_tracker=None, control_hz=800.0, parallel_trackers=False)
    monitor = demo._health_monitor(loop, tracking=False)
    assert monitor.rate_hz == 17.0 and monitor.control_hz == 800.0

