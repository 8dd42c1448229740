"""The servo pipeline: simulated-time determinism, thesis latencies, closed-loop following; real time; helpers."""

from __future__ import annotations

import functools
import gc
import math
import os
import sys
import threading
import time

import numpy as np
import pytest

from echoguide.pipeline import (PipelineTiming, RealtimeServo, lag_by_xcorr_s, servo_metrics,
                                servo_tank_rig, simulate_servo)
from echoguide.robot.servo import UltrasoundServo
from echoguide.slots import LatestSlot
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetTracker

OFFSET = (-4.0, 0.0, -5.0)
WAIT_S = 240.0  # real-time tests wait this long at most, and stop as soon as their condition holds


def _run(duration_s=3.0, bpm=60.0, seed=1, timing=PipelineTiming()):
    rig = servo_tank_rig(bpm=bpm, seed=seed, cam_stroke_mm=5.0, tip_offset_us_mm=OFFSET)
    servo = UltrasoundServo(rig.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm)
    run = simulate_servo(rig, duration_s, servo=servo,
                         instrument_tracker=InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)),
                         target_tracker=TargetTracker(), timing=timing)
    return rig, servo, run


@pytest.fixture(scope="module")
def run60():
    return _run()


@pytest.mark.slow
def test_simulated_time_is_deterministic(run60):
    _, _, a = run60
    _, _, b = _run()
    for name in ("tip_mm", "force_N", "target_us_mm", "registration_error_mm"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    # the README's rates: the loop steps at 1 kHz, volumes come at 25 per second (exact in simulated time)
    np.testing.assert_allclose(np.diff(a.t_s), 1e-3, atol=1e-9)
    np.testing.assert_allclose(np.diff(a.volume_t_s), 0.04, atol=1e-9)


def test_heart_rig_holds_the_tip_5_mm_from_the_target():
    """The demo's rig (README: "keeps its tip 5 mm from the X fiducial"): exact geometry."""
    from echoguide import geometry
    from echoguide.pipeline import servo_heart_rig

    rig = servo_heart_rig(bpm=60.0, seed=0, duration_s=5.0)
    for t in (0.0, 0.37, 1.1):
        target_robot = geometry.apply_transform(rig.robot_from_us_at(t), rig.target_center_us(t))
        assert np.linalg.norm(rig.desired_tip_robot(t) - target_robot) == pytest.approx(5.0, abs=1e-9)


def test_simulated_robot_watchdog_is_25_control_periods():
    """README: the watchdog brakes the robot once the control loop is silent for 25 ms."""
    rig = servo_tank_rig(bpm=60.0, seed=1)
    rt = RealtimeServo(rig, servo=UltrasoundServo(rig.kinematics), instrument_tracker=None, target_tracker=None)
    assert rt.robot.command_timeout_s == pytest.approx(0.025, rel=1e-12)


def test_thesis_latencies_and_following(run60):
    rig, servo, run = run60
    m = servo_metrics(run, start_s=1.5)
    # 30 ms imaging + 30 ms tracking: every target result is 60 ms old when the loop first uses it
    assert m.latency_ms_median == pytest.approx(60.0, abs=1.0)
    assert m.latency_ms_p99 <= 61.0
    assert servo.registered and m.registration_error_mm < 1.0
    assert m.target_tracked_fraction > 0.9 and m.target_rms_mm < 0.5
    # the robot follows a 5 mm cam stroke with a lag above the 60 ms of imaging and tracking
    assert m.tracking_fraction > 0.95
    assert 60.0 < m.lag_ms < 200.0
    assert m.rms_mm < 2.5
    # the volumes show the instrument where the robot held it at acquisition
    err = np.linalg.norm(run.instrument_tip_us_mm - run.instrument_tip_true_us_mm, axis=1)
    assert np.nanmedian(err[25:]) < 0.6


def test_volumes_render_the_robot_pose():
    rig = servo_tank_rig(bpm=60.0, seed=2, tip_offset_us_mm=OFFSET)
    w = rig.wrist0_mm + np.array([3.0, -2.0, 1.0])
    pl = rig.placement_for_wrist(w, 0.0)
    rig.hold(pl)
    sim = rig.scene.simulate(0.0, 0)
    np.testing.assert_allclose(sim.truth.instrument_tip_mm, pl.tip_mm)
    # and that placement is the robot's tip through the true registration
    from echoguide import geometry
    np.testing.assert_allclose(geometry.apply_transform(rig.robot_from_us_at(0.0), pl.tip_mm),
                               rig.kinematics.tip_for_wrist(w), atol=1e-9)


def test_lag_by_cross_correlation_recovers_a_known_delay():
    dt = 1e-3
    t = np.arange(0, 6, dt)
    x = np.sin(2 * np.pi * t) + 0.3 * np.sin(2 * np.pi * 3 * t + 0.4)
    delayed = np.sin(2 * np.pi * (t - 0.0874)) + 0.3 * np.sin(2 * np.pi * 3 * (t - 0.0874) + 0.4)
    assert lag_by_xcorr_s(x, delayed, dt) == pytest.approx(0.0874, abs=5e-4)
    assert lag_by_xcorr_s(delayed, x, dt) == pytest.approx(-0.0874, abs=5e-4)


def test_latest_slot_keeps_only_the_newest_and_bounds_the_wait():
    slot = LatestSlot()
    assert slot.get(timeout=0.01) is None  # bounded wait, nothing there
    for v in range(5):
        slot.put(v)
    assert slot.get(timeout=0.01) == 4 and slot.overwritten == 4
    assert slot.get(timeout=0.01) is None
    got = []
    th = threading.Thread(target=lambda: got.append(slot.get(timeout=5.0)))
    th.start()
    slot.put("new")
    th.join(5.0)
    assert got == ["new"]


def test_timing_validation():
    with pytest.raises(ValueError, match="multiple"):
        PipelineTiming(rate_hz=30.0, control_hz=1000.0)
    with pytest.raises(ValueError, match="imaging_delay_s"):
        PipelineTiming(imaging_delay_s=-0.01)
    rig = servo_tank_rig(bpm=60.0, seed=1)
    with pytest.raises(ValueError, match="duration_s"):
        simulate_servo(rig, 0.0, servo=UltrasoundServo(rig.kinematics), instrument_tracker=None, target_tracker=None)


@pytest.mark.realtime
@pytest.mark.parametrize("mode", ["one-tracking-thread", "thread-per-tracker", "tracker-process",
                                  "tracker-and-scanner-process"])
def test_realtime_servo_runs_and_stops_cleanly(mode):
    """Real time: volumes flow, results arrive, the loop commands the robot; stop() ends every thread."""
    parallel = mode == "thread-per-tracker"
    factory = functools.partial(servo_tank_rig, bpm=60.0, seed=1, cam_stroke_mm=5.0, tip_offset_us_mm=OFFSET)
    rig = factory()
    servo = UltrasoundServo(rig.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm)
    states = []
    done = threading.Event()

    def on_state(s):
        states.append(s)
        if s.get("registered") and "target" in s and len(states) > 40:
            done.set()

    rt = RealtimeServo(rig, servo=servo,
                       instrument_tracker=InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)),
                       target_tracker=TargetTracker(), on_state=on_state, parallel_trackers=parallel,
                       simulator_threads=1, tracker_process=mode.startswith("tracker-"),
                       rig_factory=factory if mode == "tracker-and-scanner-process" else None)
    interval = sys.getswitchinterval()
    with rt:
        child = rt._process.pids[0] if rt.tracker_process else None
        scanner = rt._scanner._child[0].pid if rt._scanner is not None else None
        # start-up objects are out of the collector's way (a full collection stalled the 1 kHz loop ~85 ms)
        assert gc.get_freeze_count() > 10_000
        assert done.wait(WAIT_S), f"no registered target state within {WAIT_S:g} s"
        threads = {th.name: th for th in threading.enumerate()}
        names = set(threads)
        if sys.platform.startswith("linux"):  # the simulator (the scanner's stand-in) yields the CPU
            base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
            low = os.getpriority(os.PRIO_PROCESS, scanner if scanner else threads["echoguide-acquire"].native_id)
            assert low == min(19, base + 10)
            assert os.getpriority(os.PRIO_PROCESS, threads["echoguide-control"].native_id) == base
            policy = os.sched_getscheduler(threads["echoguide-control"].native_id)
            assert (policy == os.SCHED_FIFO) == rt.control_real_time  # granted where permitted (root here)
            assert sys.getswitchinterval() == pytest.approx(0.0005)
            if scanner:  # the acquisition thread only waits for the scanner's volumes
                assert os.getpriority(os.PRIO_PROCESS, threads["echoguide-acquire"].native_id) == base
            # with tracker processes, the volume's path to its poses is real-time below the control loop
            feeders = [th for n, th in threads.items() if n.startswith("echoguide-track")]
            if rt.tracker_process and rt.control_real_time:
                assert rt.tracking_real_time
                for tid in [th.native_id for th in feeders] + list(rt._process.pids):
                    assert os.sched_getscheduler(tid) == os.SCHED_FIFO
                    assert os.sched_getparam(tid).sched_priority == rt.tracking_priority < rt.control_priority
                assert (os.sched_getscheduler(threads["echoguide-acquire"].native_id) == os.SCHED_FIFO) \
                    == bool(scanner)
            else:
                assert not rt.tracking_real_time
                assert all(os.sched_getscheduler(th.native_id) == os.SCHED_OTHER for th in feeders)
    assert rt.failed is None
    assert {"echoguide-acquire", "echoguide-control"} <= names
    assert ({"echoguide-track-instrument", "echoguide-track-target"} <= names) == parallel
    assert ("echoguide-track" in names) != parallel
    assert not any(th.is_alive() for th in threading.enumerate() if th.name.startswith("echoguide-"))
    assert gc.get_freeze_count() == 0
    assert sys.getswitchinterval() == interval  # restored
    if child is not None:  # stop() ended the tracker process too
        assert rt._process is None and not _pid_alive(child)
    if scanner is not None:
        assert rt._scanner is None and not _pid_alive(scanner)
    m = rt.metrics()
    assert m["frames"] > 10 and m["latency_ms_median"] is not None
    assert m["latency_ms_median"] >= 30.0  # at least the modelled imaging delay
    assert math.isfinite(m["tip_error_rms_mm"])
    # how many volumes each tracker found depends on how many the machine let it see: the run is
    # asserted to have found the target (done), not at what rate
    assert set(m["found_fraction"]) == {"instrument", "target"} and m["found_fraction"]["target"] > 0
    assert m["robot_watchdog_trips"] >= 0 and m["control_step_max_ms"] >= 1.0
    assert m["control_real_time"] is rt.control_real_time
    assert m["tracking_real_time"] is rt.tracking_real_time
    if rt.tracker_process:  # each tracker's own time in its process
        assert all(m["tracker_compute_ms"][k]["median"] > 0 for k in ("instrument", "target"))
    else:
        assert m["tracker_compute_ms"] is None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_realtime_servo_refuses_a_scanner_rig_unlike_its_own():
    rig = servo_tank_rig(bpm=60.0, seed=1)
    rt = RealtimeServo(rig, servo=UltrasoundServo(rig.kinematics), instrument_tracker=None, target_tracker=None,
                       rig_factory=functools.partial(servo_tank_rig, bpm=72.0, seed=1))
    with pytest.raises(ValueError, match="another rig"):
        rt.start()
    assert rt._scanner is None and not rt._threads
    with pytest.raises(TypeError, match="rig_factory"):
        RealtimeServo(rig, servo=UltrasoundServo(rig.kinematics), instrument_tracker=None, target_tracker=None,
                      rig_factory="servo_tank_rig")


def test_realtime_servo_rejects_bad_thread_counts():
    rig = servo_tank_rig(bpm=60.0, seed=1)
    servo = UltrasoundServo(rig.kinematics)
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="simulator_threads"):
            RealtimeServo(rig, servo=servo, instrument_tracker=None, target_tracker=None, simulator_threads=bad)
    for bad in (-1, 100, 2.0):
        with pytest.raises(ValueError, match="control_priority"):
            RealtimeServo(rig, servo=servo, instrument_tracker=None, target_tracker=None, control_priority=bad)
    for bad, control in ((-1, 10), (10, 10), (11, 10), (1, 0), (2.0, 10)):  # below the control loop's
        with pytest.raises(ValueError, match="tracking_priority"):
            RealtimeServo(rig, servo=servo, instrument_tracker=None, target_tracker=None, tracking_priority=bad,
                          control_priority=control)
    for bad in (-1, 20, 2.0):
        with pytest.raises(ValueError, match="simulator_nice"):
            RealtimeServo(rig, servo=servo, instrument_tracker=None, target_tracker=None, simulator_nice=bad)


@pytest.mark.realtime
@pytest.mark.parametrize("in_process", [False, True], ids=["thread", "tracker-process"])
def test_realtime_tracking_reports_poses_of_streamed_volumes(in_process):
    """RealtimeTracking on an OpenIGTLink stream of one heart volume: the poses it publishes are the truth's."""
    from echoguide.pipeline import RealtimeTracking
    from echoguide.sim import BeatingHeartScene
    from echoguide.stream.codec import volume_to_image
    from echoguide.stream.sources import IgtlVolumeSource
    from echoguide.stream.transport import IgtlServer
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.target import TargetTracker

    scene = BeatingHeartScene(bpm=60, seed=2, duration_s=5.0)
    sim = scene.simulate(0.5, 0)
    states = []
    stop = threading.Event()
    with IgtlServer("127.0.0.1", 0) as sender:
        source = IgtlVolumeSource("127.0.0.1", sender.port)
        rt = RealtimeTracking(source, instrument_tracker=InstrumentTracker(
            InstrumentModel.from_instrument(scene.instrument)), target_tracker=TargetTracker(),
            on_state=states.append, tracker_process=in_process, warm_up=sim.volume if in_process else None)
        rt.start()

        def send():
            while not stop.is_set():
                sender.broadcast(volume_to_image(sim.volume))
                stop.wait(0.04)
        th = threading.Thread(target=send, daemon=True)
        th.start()
        try:
            deadline = time.monotonic() + WAIT_S  # ends as soon as the poses are in
            while time.monotonic() < deadline and (rt.frames < 12 or sum("instrument" in s for s in states) < 10):
                time.sleep(0.05)
        finally:
            stop.set()
            rt.stop()
            th.join(2.0)
    assert rt.failed is None
    tips = [s["instrument"]["tip_mm"] for s in states if "instrument" in s and s["instrument"]["tip_mm"]]
    assert len(tips) >= 8
    # Every volume is the same, so the tracker goes through the same poses whichever volumes the loop
    # takes: what is published must be that sequence, in order (each pose may be published more than
    # once). On this volume the extent-based tip alternates by ~2.8 mm from one update to the next (a
    # tracker defect, the same before and after issue 17): an accuracy median over the published poses
    # depended on which of them the timing let through, and failed 1 run in 4 on e20a632.
    offline = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    expected = [offline.update(sim.volume.with_voxels(sim.volume.voxels, timestamp_s=0.04 * k)).tip_mm
                for k in range(len(tips) + 2)]
    published = [t for k, t in enumerate(tips) if k == 0 or not np.allclose(t, tips[k - 1], atol=1e-9)]
    assert len(published) >= 3
    # (the IMAGE message carries the geometry in float32: micrometres apart)
    np.testing.assert_allclose(np.asarray(published), np.asarray(expected[:len(published)]), atol=1e-3)
    assert np.linalg.norm(expected[1] - sim.truth.instrument_tip_mm) < 1.0  # once tracking, it is on the tip
    m = rt.metrics()
    assert m["frames"] >= 10 and m["latency_ms_median"] > 0 and m["found_fraction"]["instrument"] > 0.8
    assert all(s["source"] == "openigtlink" and s["acquired_unix_s"] > 0 for s in states)
