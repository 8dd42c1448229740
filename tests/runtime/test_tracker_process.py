"""TrackerProcess: the real trackers give the same poses in the child; failures surface in the parent, bounded."""

from __future__ import annotations

import os
import threading
from multiprocessing import shared_memory

import numpy as np
import pytest

from echoguide.runtime.tracker_process import TrackerProcess, TrackerProcessError, _current_cpu
from echoguide.volume import Volume

HANG_S = 60.0  # without the reply timeout, a call would return (with no error) only after this


class _Echo:
    """A picklable stand-in tracker: reports the volume's sum and shape, or misbehaves on request."""

    def __init__(self, mode: str = "ok") -> None:
        self.mode = mode
        self.calls = 0

    def update(self, volume, exclude=None):
        self.calls += 1
        if self.mode == "raise" and self.calls == 2:
            raise ValueError("bad volume")
        if self.mode == "hang":  # a hung tracker: answers only after HANG_S, far past any reply timeout
            threading.Event().wait(HANG_S)
        if self.mode == "die":
            os._exit(3)
        return {"sum": int(volume.voxels.sum()), "shape": volume.voxels.shape, "t": volume.timestamp_s,
                "calls": self.calls, "exclude": exclude}

    def reset(self) -> None:
        self.calls = 0


def _volume(shape=(4, 5, 6), value=1, t=0.0) -> Volume:
    return Volume(np.full(shape, value, dtype=np.uint8), np.eye(4), timestamp_s=t, frame_index=0)


def test_both_results_arrive_in_order_and_state_stays_in_the_child():
    with TrackerProcess(_Echo(), _Echo(), warm_up=_volume()) as proc:
        for n in range(3):
            (k1, a), (k2, b) = proc.track(_volume(value=n + 1, t=0.04 * n))
            assert (k1, k2) == ("instrument", "target")
            assert a["sum"] == 120 * (n + 1) and a["t"] == pytest.approx(0.04 * n)
            assert a["calls"] == n + 1  # warm-up then reset: the child's tracker counts from the first volume
            assert b["exclude"] == a  # the target excludes the same volume's instrument pose
        # a larger volume replaces the shared block
        (_, a), _ = proc.track(_volume(shape=(20, 30, 40), value=2))
        assert a["sum"] == 2 * 20 * 30 * 40 and a["shape"] == (20, 30, 40)
        name = proc._shm.name
    assert not proc.running
    with pytest.raises(FileNotFoundError):  # the parent unlinked it
        shared_memory.SharedMemory(name=name)
    proc.close()  # idempotent


def test_parallel_children_track_the_same_volume_at_once():
    with TrackerProcess(_Echo(), _Echo(), parallel=True, warm_up=_volume()) as proc:
        assert len(set(proc.pids)) == 2
        for n in range(3):
            got = dict(proc.track(_volume(value=n + 1), exclude={"previous": n}))
            assert set(got) == {"instrument", "target"}
            assert got["instrument"]["sum"] == got["target"]["sum"] == 120 * (n + 1)
            assert got["target"]["exclude"] == {"previous": n}  # the caller's pose, not this volume's
            assert got["instrument"]["exclude"] is None
        assert set(proc.last_compute_s) == {"instrument", "target"}
    assert not proc.running


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux CPU affinity and 2 CPUs")
def test_parallel_children_are_pinned_to_disjoint_cpu_halves_and_woken_other_half_first():
    cpus = sorted(os.sched_getaffinity(0))
    with TrackerProcess(_Echo(), _Echo(), parallel=True, warm_up=_volume()) as proc:
        a, b = proc.cpu_sets
        assert a | b == set(cpus) and not a & b and len(a) == len(cpus) // 2
        assert [os.sched_getaffinity(pid) for pid in proc.pids] == [set(a), set(b)]
        here = _current_cpu()
        order = proc._in_wake_order()
        assert sorted(order, key=id) == sorted(proc._children, key=id)
        if here is not None:  # the child that would run on this CPU is woken last
            assert here in proc.cpu_sets[proc._children.index(order[-1])]
        got = dict(proc.track(_volume(value=3)))
        assert got["instrument"]["sum"] == got["target"]["sum"] == 360
    with TrackerProcess(_Echo(), _Echo(), parallel=True, pin=False) as proc:
        assert proc.cpu_sets == [] and proc._in_wake_order() == proc._children
        assert all(os.sched_getaffinity(pid) == set(cpus) for pid in proc.pids)
    with TrackerProcess(_Echo(), _Echo()) as proc:  # one child: nothing to pin
        assert proc.cpu_sets == []


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no POSIX scheduling interface")
def test_children_run_real_time_where_permitted():
    with TrackerProcess(_Echo(), _Echo(), parallel=True, priority=3, warm_up=_volume()) as proc:
        policies = [os.sched_getscheduler(pid) for pid in proc.pids]
        # granted where permitted (root, CAP_SYS_NICE or RLIMIT_RTPRIO); otherwise all stay normal
        assert policies == [os.SCHED_FIFO] * 2 if proc.real_time else os.SCHED_FIFO not in policies
        if proc.real_time:
            assert [os.sched_getparam(pid).sched_priority for pid in proc.pids] == [3, 3]
        got = dict(proc.track(_volume(value=2)))
        assert got["instrument"]["sum"] == got["target"]["sum"] == 240
    assert not proc.real_time
    with TrackerProcess(_Echo(), _Echo()) as proc:  # default: the normal policy
        assert not proc.real_time and os.sched_getscheduler(proc.pids[0]) == os.SCHED_OTHER
    for bad in (-1, 100, 1.0):
        with pytest.raises(ValueError, match="priority"):
            TrackerProcess(_Echo(), _Echo(), priority=bad)


def test_a_tracker_exception_is_raised_in_the_parent():
    with TrackerProcess(_Echo("raise"), _Echo()) as proc:
        list(proc.track(_volume()))
        with pytest.raises(TrackerProcessError, match="ValueError: bad volume"):
            list(proc.track(_volume()))
        assert proc.running  # the child survives a failed volume
        assert len(list(proc.track(_volume()))) == 2


def test_a_hung_tracker_times_out():
    # The bound is shown by behaviour, not by a clock: without it, track() would return the hung
    # tracker's answer after HANG_S and raise nothing.
    with TrackerProcess(_Echo("hang"), _Echo(), reply_timeout_s=0.5) as proc:
        with pytest.raises(TrackerProcessError, match="did not answer"):
            list(proc.track(_volume()))
        proc._children[0][0].join(HANG_S)  # terminated at the timeout: its late answer must never be read
        assert not proc.running
    assert not proc.running


@pytest.mark.parametrize("parallel", [False, True])
def test_a_dead_child_is_reported(parallel):
    with TrackerProcess(_Echo(), _Echo("die"), parallel=parallel) as proc:
        with pytest.raises(TrackerProcessError, match="died"):
            list(proc.track(_volume()))


def test_bad_arguments():
    with pytest.raises(ValueError, match="positive"):
        TrackerProcess(_Echo(), _Echo(), reply_timeout_s=0.0)
    with pytest.raises(RuntimeError, match="not running"):
        list(TrackerProcess(_Echo(), _Echo()).track(_volume()))


def test_real_trackers_give_the_same_poses_in_the_child():
    from echoguide.sim.rigs import servo_heart_rig
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.target import TargetTracker

    rig = servo_heart_rig(bpm=60.0, seed=1)
    volumes = [rig.scene.simulate(0.04 * i, i).volume for i in range(6)]

    def trackers():
        return InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)), TargetTracker()

    itrack, ttrack = trackers()
    here = []
    for v in volumes:
        p = itrack.update(v)
        here.append((p, ttrack.update(v, exclude=p)))
    with TrackerProcess(*trackers(), warm_up=volumes[0]) as proc:
        there = [tuple(pose for _, pose in proc.track(v)) for v in volumes]
    for (pi, ti), (pc, tc) in zip(here, there):
        assert pi.status == pc.status and ti.status == tc.status
        if pi.found:
            np.testing.assert_array_equal(pi.us_from_instr, pc.us_from_instr)
        if ti.found:
            np.testing.assert_array_equal(ti.position_mm, tc.position_mm)
    # the comparison covers found poses of both (the target is found in 3 of these first 6 volumes)
    assert sum(p.found for p, _ in there) >= 5 and sum(t.found for _, t in there) >= 3
