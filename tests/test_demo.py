"""``echoguide demo`` headless: the real-time loop runs, reports and stops; an OpenIGTLink source is tracked.

Real time on a shared CI machine: the assertions are about what the run did
(volumes, registration, following, files), never about how fast it went.
"""

from __future__ import annotations

import json
import threading
import time

import pytest

from echoguide.cli import main
from echoguide.demo import run_demo


def test_headless_tank_demo_reports(tmp_path):
    # the tip-error figures count from demo.SETTLE_S = 5 s on: 10 s leaves 5 s of them
    m = run_demo(scene="tank", headless=True, duration_s=10.0, report_dir=tmp_path / "rep", print_metrics=False)
    assert m["frames"] >= 40  # 25 volumes/s nominal; a loaded machine skips some
    assert m["registered"] and m["found_fraction"]["instrument"] > 0.8 and m["found_fraction"]["target"] > 0.8
    assert m["latency_ms_median"] >= m["imaging_delay_ms"] == 30.0  # the modelled scanner delay is included
    assert m["receive_to_pose_ms"]["median"] < m["latency_ms_median"]
    assert m["tip_error_rms_mm_all"] is not None and m["tip_error_rms_mm_all"] < 3.0  # 5 mm stroke, followed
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
    assert main(["demo", "--headless", "--source", "http://x"]) == 2
    assert "igtl://" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["demo", "--duration", "-1"])
    with pytest.raises(SystemExit):
        main(["demo", "--scene", "moon"])


def test_demo_tracks_volumes_from_an_openigtlink_sender():
    """A sender streams simulated heart volumes; the demo connects, tracks both objects, stops on time."""
    from echoguide.sim import BeatingHeartScene
    from echoguide.stream.codec import volume_to_image
    from echoguide.stream.transport import IgtlServer

    scene = BeatingHeartScene(bpm=60, seed=3, duration_s=30.0)
    volumes = [scene.simulate(0.04 * k, k).volume for k in range(25)]
    stop = threading.Event()
    with IgtlServer("127.0.0.1", 0) as sender:
        def send():
            k = 0
            while not stop.is_set():
                sender.broadcast(volume_to_image(volumes[k % len(volumes)]))
                k += 1
                stop.wait(0.04)
        th = threading.Thread(target=send, daemon=True)
        th.start()
        t0 = time.monotonic()
        try:
            m = run_demo(source=f"igtl://127.0.0.1:{sender.port}", headless=True, duration_s=5.0,
                         print_metrics=False)
        finally:
            stop.set()
            th.join(2.0)
    assert time.monotonic() - t0 < 20.0
    assert m["frames"] >= 20
    assert m["found_fraction"]["instrument"] > 0.8
    assert m["latency_ms_median"] is not None and m["imaging_delay_ms"] is None
    assert m["tip_error_rms_mm"] is None  # no robot in an outside source's images
