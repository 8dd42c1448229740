"""RealtimeServo: the closed loop in real time on the device interfaces, with the simulator's devices or others."""

from __future__ import annotations

import functools
import gc
import math
import os
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from echoguide.devices import EkgSource, Robot, RobotState, SourceFrame, VolumeSource
from echoguide.robot.servo import UltrasoundServo
from echoguide.runtime.servo_loop import RealtimeServo
from echoguide.runtime.simulated import simulated_devices
from echoguide.sim.rigs import servo_tank_rig
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetTracker
from echoguide.volume import Volume
from wait_support import wait_until

OFFSET = (-4.0, 0.0, -5.0)
WAIT_S = 240.0  # real-time tests wait this long at most, and stop as soon as their condition holds


@pytest.mark.realtime
@pytest.mark.parametrize("mode", ["one-tracking-thread", "thread-per-tracker", "tracker-process",
                                  "tracker-and-scanner-process"])
def test_realtime_servo_runs_and_stops_cleanly(mode):
    """Real time: volumes flow, results arrive, the loop commands the robot; stop() ends every thread."""
    parallel = mode == "thread-per-tracker"
    factory = functools.partial(servo_tank_rig, bpm=60.0, seed=1, cam_stroke_mm=5.0, tip_offset_us_mm=OFFSET)
    rig = factory()
    devices = simulated_devices(rig, simulator_threads=1,
                                rig_factory=factory if mode == "tracker-and-scanner-process" else None)
    servo = UltrasoundServo(devices.robot.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm)
    states = []
    done = threading.Event()

    def on_state(s):
        states.append(s)
        if s.get("registered") and "target" in s and len(states) > 40:
            done.set()

    first = devices.source.prepare()
    rt = RealtimeServo(devices.source, devices.robot, devices.ekg, servo=servo,
                       instrument_tracker=InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)),
                       target_tracker=TargetTracker(), monitor=devices.monitor, on_state=on_state,
                       parallel_trackers=parallel, tracker_process=mode.startswith("tracker-"), warm_up=first)
    interval = sys.getswitchinterval()
    with rt:
        child = rt._process.pids[0] if rt.tracker_process else None
        scanner = rt.source.process._child[0].pid if rt.source.process is not None else None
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
        assert rt.source.process is None and not _pid_alive(scanner)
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


def test_simulated_robot_watchdog_is_25_control_periods():
    """README: the watchdog brakes the robot once the control loop is silent for 25 ms."""
    rig = servo_tank_rig(bpm=60.0, seed=1)
    devices = simulated_devices(rig)
    assert devices.robot.command_timeout_s == pytest.approx(0.025, rel=1e-12)
    assert devices.robot.kinematics is rig.kinematics


def test_simulated_scanner_refuses_a_rig_factory_unlike_its_rig():
    rig = servo_tank_rig(bpm=60.0, seed=1)
    devices = simulated_devices(rig, rig_factory=functools.partial(servo_tank_rig, bpm=72.0, seed=1))
    with pytest.raises(ValueError, match="another rig"):
        devices.source.prepare()
    assert devices.source.process is None
    with pytest.raises(TypeError, match="rig_factory"):
        simulated_devices(rig, rig_factory="servo_tank_rig")


def test_realtime_servo_and_simulated_devices_reject_bad_settings():
    rig = servo_tank_rig(bpm=60.0, seed=1)
    devices = simulated_devices(rig)
    servo = UltrasoundServo(rig.kinematics)

    def loop(**kw):
        return RealtimeServo(devices.source, devices.robot, devices.ekg, servo=servo, instrument_tracker=None,
                             target_tracker=None, **kw)

    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="simulator threads"):
            simulated_devices(rig, simulator_threads=bad)
    for bad in (-1, 20, 2.0):
        with pytest.raises(ValueError, match="simulator nice"):
            simulated_devices(rig, simulator_nice=bad)
    for bad in (-1, 100, 2.0):
        with pytest.raises(ValueError, match="control_priority"):
            loop(control_priority=bad)
    for bad, control in ((-1, 10), (10, 10), (11, 10), (1, 0), (2.0, 10)):  # below the control loop's
        with pytest.raises(ValueError, match="tracking_priority"):
            loop(tracking_priority=bad, control_priority=control)
    with pytest.raises(TypeError, match="source must be a VolumeSource"):
        RealtimeServo(rig.scene, devices.robot, servo=servo, instrument_tracker=None, target_tracker=None)
    with pytest.raises(TypeError, match="robot must be a Robot or a PositionRobot"):
        RealtimeServo(devices.source, rig, servo=servo, instrument_tracker=None, target_tracker=None)


# --------------------------------------------------------------------------- the loop on other devices

KIN_PORT_MM = (0.0, 0.0, 100.0)
WRIST_MM = np.array([0.0, 0.0, 250.0])


class _ScriptedSource(VolumeSource):
    """Frames of one volume at 25 Hz, acquired 30 ms before they arrive, with a side-channel marker."""

    def __init__(self, volume):
        self.volume = volume
        self.epoch_s = None
        self.acquired = []
        self._closed = threading.Event()

    @property
    def rate_hz(self):
        return 25.0

    def start(self, epoch_s):
        self.epoch_s = epoch_s

    def __iter__(self):
        k = 0
        while not self._closed.wait(0.04):  # the device's own pacing
            now = time.perf_counter()
            self.acquired.append(now - 0.03)
            yield SourceFrame(self.volume.with_voxels(self.volume.voxels, frame_index=k), truth=("truth", k),
                              acquired_s=now - 0.03, received_s=now)
            k += 1

    def close(self):
        self._closed.set()


class _RecordingRobot(Robot):
    def __init__(self, kinematics):
        self.kinematics = kinematics
        self.commands = []
        self.started = None

    def start(self, epoch_s):
        self.started = epoch_s

    def read(self):
        return RobotState(time.perf_counter(), WRIST_MM.copy(), np.zeros(3))

    def command_force(self, force_N):
        self.commands.append(np.array(force_N, dtype=float))


class _TwoPeaks(EkgSource):
    """R-peaks at loop times 0.25 s and 0.5 s (host clock: the epoch plus those)."""

    def __init__(self):
        self.pending = []
        self.closed = False

    def start(self, epoch_s):
        self.pending = [epoch_s + 0.25, epoch_s + 0.5]

    def poll(self):
        now = time.perf_counter()
        due = [p for p in self.pending if p <= now]
        self.pending = self.pending[len(due):]
        return due

    def close(self):
        self.closed = True


class _Predictor:
    def __init__(self):
        self.peaks = []
        self.both = threading.Event()

    def observe_r_peak(self, t_s):
        self.peaks.append(t_s)
        if len(self.peaks) == 2:
            self.both.set()

    def update(self, t_s, position_mm):
        pass

    def predict(self, t_s, now_s=None):
        return SimpleNamespace(valid=False)


class _LostTracker:
    """Sees volumes, finds nothing (records the timestamps and frame indices it was given)."""

    def __init__(self):
        self.seen = []
        self.five = threading.Event()

    def update(self, volume, exclude=None):
        self.seen.append((volume.timestamp_s, volume.frame_index))
        if len(self.seen) >= 5:
            self.five.set()
        return SimpleNamespace(found=False, status="lost", us_from_instr=None, tip_mm=None, direction=None,
                               position_mm=None, normal=None, timestamp_s=volume.timestamp_s)


@pytest.mark.realtime
def test_realtime_servo_runs_on_any_devices_with_their_clock_converted():
    """No simulator: a scripted source, a recording robot, an EKG with two peaks; times land on the loop clock."""
    from echoguide.devices import PortKinematics

    kin = PortKinematics(np.array(KIN_PORT_MM), 150.0)
    source, robot, ekg, predictor = _ScriptedSource(Volume(np.zeros((8, 8, 8), np.uint8), np.eye(4))), \
        _RecordingRobot(kin), _TwoPeaks(), _Predictor()
    inst, target = _LostTracker(), _LostTracker()
    truths = []
    rt = RealtimeServo(source, robot, ekg, servo=UltrasoundServo(robot.kinematics, predictor=predictor),
                       instrument_tracker=inst, target_tracker=target,
                       on_volume=lambda volume, truth, unix_s: truths.append(truth), parallel_trackers=False)
    with rt:
        assert predictor.both.wait(WAIT_S) and target.five.wait(WAIT_S)
    assert rt.failed is None
    assert source.epoch_s == robot.started == rt._epoch_s  # one clock zero for every device
    # the R-peaks reach the predictor in loop time
    np.testing.assert_allclose(predictor.peaks, [0.25, 0.5], atol=1e-9)
    assert ekg.closed
    # every volume is restamped with its acquisition on the loop clock before a tracker sees it
    acquired_loop = [a - source.epoch_s for a in source.acquired]
    for t_s, k in inst.seen:
        assert t_s == pytest.approx(acquired_loop[k], abs=1e-9)
    # the truth side channel reaches on_volume unread, in order
    assert truths[:3] == [("truth", 0), ("truth", 1), ("truth", 2)]
    # the robot was commanded, and left with zero force
    assert len(robot.commands) > 1 and np.all(robot.commands[-1] == 0.0)
    m = rt.metrics()
    assert m["frames"] >= 5 and m["robot_watchdog_trips"] is None and m["tip_error_rms_mm"] is None
    assert m["found_fraction"] == {"instrument": 0.0, "target": 0.0}
    tr = rt.traces()
    res = tr["results"]  # acquired 30 ms before received, for every result
    np.testing.assert_allclose(res[:, 1] - res[:, 0], 0.03, atol=1e-6)
    assert tr["t_s"].size == 0  # no monitor, no truth trace


def _wait(cond, what):
    return wait_until(cond, what, WAIT_S)


@pytest.mark.realtime
def test_a_silent_robot_stops_the_loop_and_its_watchdog_stops_the_arm():
    """RealtimeServo on the bridge: the robot stops reporting, read() raises, the loop stops, the arm brakes."""
    from echoguide.devices import PortKinematics, RobotLinkError
    from echoguide.runtime.sim_robot_server import SimulatedRobotServer
    from echoguide.stream.robot_bridge import IgtlRobot

    server = SimulatedRobotServer(wrist0_mm=(0.0, 0.0, 0.0)).start()
    kin = PortKinematics(np.array([0.0, 0.0, -100.0]), 150.0)
    robot = IgtlRobot("127.0.0.1", server.port, kinematics=kin, stale_after_s=0.1)
    rt = RealtimeServo(_ScriptedSource(Volume(np.zeros((8, 8, 8), np.uint8), np.eye(4))), robot,
                       servo=UltrasoundServo(kin), instrument_tracker=_LostTracker(), target_tracker=_LostTracker(),
                       parallel_trackers=False)
    rt.start()
    try:
        # no target: the loop holds the wrist where it is, one set point per control step
        _wait(lambda: server.log()["set_points"] > 100, "the loop's set points arriving")
        server.mute(True)  # the robot's reports stall
        _wait(lambda: rt.failed is not None, "the loop to stop on the silent robot")
        assert isinstance(rt.failed, RobotLinkError)
        log = _wait(lambda: (lambda g: g if g["braking"] and (g["brake_started_s"] or 0) > g["last_set_point_s"]
                             else None)(server.log()), "the robot's watchdog braking")
        assert 0.025 - 2e-4 <= log["brake_started_s"] - log["last_set_point_s"] <= 0.025 + 1e-9
    finally:
        rt.stop()
        server.close()


