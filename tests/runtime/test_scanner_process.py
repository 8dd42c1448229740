"""ScannerProcess: the child renders what the rig renders in this process; failures surface here, bounded."""

from __future__ import annotations

import functools
import os
import threading
from multiprocessing import shared_memory

import numpy as np
import pytest

from echoguide.sim.rigs import servo_tank_rig
from echoguide.runtime.scanner_process import ScannerProcess, ScannerProcessError, rig_fingerprint
from echoguide.sim import FrameTruth, SimulatedVolume
from echoguide.volume import Volume

HANG_S = 60.0  # without the reply timeout, render() would return (with no error) only after this
TANK = functools.partial(servo_tank_rig, bpm=60.0, seed=3, cam_stroke_mm=5.0)


def test_child_renders_the_same_volume_and_truth_as_the_parent_rig():
    rig = TANK()
    with ScannerProcess(TANK, nice=0) as scanner:
        assert scanner.fingerprint == rig_fingerprint(rig)
        for n, (t, dx) in enumerate(((0.04, 0.0), (0.52, 3.0), (1.0, -2.0))):
            wrist = rig.wrist0_mm + np.array([dx, 0.5 * dx, 0.0])
            got = scanner.render(t, n, wrist)
            rig.hold(rig.placement_for_wrist(wrist, t))
            want = rig.scene.simulate(t, n)
            assert isinstance(got, SimulatedVolume) and isinstance(got.truth, FrameTruth)
            np.testing.assert_array_equal(got.volume.voxels, want.volume.voxels)  # same seed, same pose: same speckle
            np.testing.assert_allclose(got.volume.us_from_ijk, want.volume.us_from_ijk)
            assert got.volume.timestamp_s == t and got.volume.frame_index == n
            np.testing.assert_allclose(got.truth.instrument_tip_mm, want.truth.instrument_tip_mm)
            np.testing.assert_allclose(got.truth.target_position_mm, want.truth.target_position_mm)
            assert scanner.last_render_s > 0
        first = scanner.render(0.04, 0, rig.wrist0_mm)
        second = scanner.render(0.08, 1, rig.wrist0_mm)
        assert not np.shares_memory(first.volume.voxels, second.volume.voxels)  # the caller owns each volume
        name = scanner._shm.name
        pid = scanner._child[0].pid
    assert not scanner.running and not _alive(pid)
    with pytest.raises(FileNotFoundError):  # the parent unlinked the block
        shared_memory.SharedMemory(name=name)
    scanner.close()  # idempotent


def test_the_child_runs_at_the_lower_priority():
    base = os.getpriority(os.PRIO_PROCESS, 0)
    with ScannerProcess(TANK, nice=7) as scanner:
        assert os.getpriority(os.PRIO_PROCESS, scanner._child[0].pid) == min(19, base + 7)


class _FakeScene:
    class probe:  # noqa: N801 (a stand-in for the probe geometry)
        shape_zyx = (3, 4, 5)

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self.calls = 0

    def simulate(self, t_s, frame_index=0):
        self.calls += 1
        if self.calls > 2:  # the first call is the child's warm-up, the second a good volume
            if self.mode == "raise":
                raise ValueError("bad frame")
            if self.mode == "hang":  # a hung render: answers only after HANG_S, far past the reply timeout
                threading.Event().wait(HANG_S)
            if self.mode == "die":
                os._exit(3)
            if self.mode == "grow":
                return SimulatedVolume(Volume(np.zeros((6, 4, 5), np.uint8), np.eye(4)), None)
        vox = np.full(self.probe.shape_zyx, self.calls, dtype=np.uint8)
        return SimulatedVolume(Volume(vox, np.eye(4), timestamp_s=t_s), None)


class _FakeRig:
    r_peaks_s = None
    wrist0_mm = np.zeros(3)

    def __init__(self, mode: str) -> None:
        self.scene = _FakeScene(mode)

    def target_center_us(self, t_s):
        return np.zeros(3)

    def placement_for_wrist(self, wrist_mm, t_s):
        return None

    def hold(self, placement) -> None:
        pass


def _fake(mode: str) -> _FakeRig:
    if mode == "factory-fails":
        raise RuntimeError("no rig today")
    return _FakeRig(mode)


@pytest.mark.parametrize("mode, error", [("raise", "ValueError: bad frame"), ("hang", "did not answer"),
                                         ("die", "died"), ("grow", "does not fit")])
@pytest.mark.slow
def test_a_failing_child_raises_in_the_parent_within_the_bound(mode, error):
    with ScannerProcess(functools.partial(_fake, mode), nice=0, reply_timeout_s=3.0) as scanner:
        ok = scanner.render(0.0, 0, np.zeros(3))
        assert ok.volume.voxels.shape == (3, 4, 5) and int(ok.volume.voxels[0, 0, 0]) == 2
        # bounded by behaviour, not by a clock: without the reply timeout a hung render would return a
        # volume after HANG_S and raise nothing
        with pytest.raises(ScannerProcessError, match=error):
            scanner.render(0.04, 1, np.zeros(3))
            scanner.render(0.08, 2, np.zeros(3))  # a raising render reports the first call already


def test_start_errors_and_bad_arguments():
    with pytest.raises(ScannerProcessError, match="no rig today"):
        ScannerProcess(functools.partial(_fake, "factory-fails"), nice=0).start()
    with pytest.raises(TypeError):
        ScannerProcess("TANK")
    for kw in ({"nice": -1}, {"nice": 20}, {"threads": 0}, {"reply_timeout_s": 0.0}):
        with pytest.raises(ValueError):
            ScannerProcess(TANK, **kw)
    with pytest.raises(RuntimeError, match="not running"):
        ScannerProcess(TANK).render(0.0, 0, np.zeros(3))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True
