"""The whole loop with every device outside the process (issue 19).

A simulated operating room in a child process (:class:`SimulatedRobotServer` with a servo-tank rig)
images the rig at 25 volumes/s and sends them over OpenIGTLink, and holds its robot behind another
OpenIGTLink port; a real recorded ECG (pyhrv's sample) is replayed over Lab Streaming Layer by a third
process. ``echoguide demo``'s outside-device loop (``run_demo(source=igtl://, robot=igtl://, ekg=lsl://,
port_calibration=FILE)``) knows nothing else: it registers, and the robot, started 4 mm off, converges on
the target (the room's ground truth, read back through its log).
"""

from __future__ import annotations

import functools
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pylsl")
pytest.importorskip("neurokit2")

from echoguide.demo import run_demo  # noqa: E402
from echoguide.devices import save_port_calibration  # noqa: E402
from echoguide.runtime.sim_robot_server import SimulatedRobotServer  # noqa: E402
from echoguide.sim.rigs import servo_tank_rig  # noqa: E402

OFFSET = (-4.0, 0.0, -5.0)
WAIT_S = 240.0
ECG = Path(__file__).parent.parent / "data" / "pyhrv_sample_ecg.txt"

REPLAY = """
import sys, numpy as np
from echoguide.lsl import EkgReplay
EkgReplay(np.loadtxt(sys.argv[1], comments="#"), 1000.0, name=sys.argv[2], loop=True).run()
"""


@pytest.mark.slow
@pytest.mark.realtime
def test_the_loop_closes_on_outside_devices_only(tmp_path):
    factory = functools.partial(servo_tank_rig, bpm=60.0, seed=1, cam_stroke_mm=1.0, tip_offset_us_mm=OFFSET)
    calibration = tmp_path / "port.json"
    save_port_calibration(calibration, factory().kinematics)  # the robot's port, "measured"
    name = f"echoguide-e2e-{uuid.uuid4().hex[:8]}"
    ekg = subprocess.Popen([sys.executable, "-c", REPLAY, str(ECG), name])
    try:
        with SimulatedRobotServer(rig_factory=factory, wrist_start_offset_mm=(3.0, -2.0, 2.0)) as room:
            start = room.log()
            assert start["tip_error_mm"] is None or start["tip_error_mm"] > 2.0
            seen = []

            def converged(m):
                log = room.log()
                seen.append(log)
                return (m["registered"] and m["ekg_r_peaks"] >= 2 and log["tip_error_rms_1s_mm"] is not None
                        and log["tip_error_rms_1s_mm"] < 1.0)

            m = run_demo(source=f"igtl://127.0.0.1:{room.scanner_port}", robot=f"igtl://127.0.0.1:{room.port}",
                         ekg=f"lsl://{name}", port_calibration=calibration, tip_offset_mm=OFFSET, predictor="none",
                         headless=True, duration_s=WAIT_S, print_metrics=False, tracker_process=False,
                         until=converged)
            end = room.log()
    finally:
        ekg.kill()
        ekg.wait(10)
    print("e2e:", {k: m[k] for k in ("frames", "registered", "ekg_r_peaks", "receive_to_pose_ms")},
          "tip error first", seen[0]["tip_error_mm"], "last 1 s rms", seen[-1]["tip_error_rms_1s_mm"], len(seen), "s")
    assert m["registered"] and m["frames"] > 10 and m["ekg_r_peaks"] >= 2
    first = next(g for g in seen if g["tip_error_mm"] is not None)
    assert first["tip_error_mm"] > 2.0  # it started off
    assert seen[-1]["tip_error_rms_1s_mm"] < 1.0  # and converged on the target plus the offset
    assert end["volumes"] > 10 and end["set_points"] > 1000
    # the loop stopped and closed the link: the room's watchdog brought the arm to rest
    assert np.isfinite(end["t_s"])


@pytest.mark.parametrize("argv, says", [
    (["--robot", "igtl://127.0.0.1:18944", "--headless"], "--robot"),
    (["--source", "igtl://127.0.0.1:18944", "--robot", "igtl://127.0.0.1:18945", "--headless"], "--port-calibration"),
    (["--ekg", "lsl://ECG", "--headless"], "--ekg"),
    (["--robot", "tcp://x:1"], "igtl://HOST:PORT"),
    (["--ekg", "ecg"], "lsl://STREAM_NAME"),
    (["--tip-offset-mm", "1,2"], "X,Y,Z"),
])
def test_demo_refuses_an_incomplete_outside_device_loop_in_one_line(argv, says, capsys):
    from echoguide.cli import main

    try:
        rc = main(["demo", *argv])
    except SystemExit as exc:  # argparse's own refusals
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and says in err and len(err.splitlines()) == 1, err
