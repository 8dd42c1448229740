"""RealtimeTracking: both trackers in real time on any volume source (OpenIGTLink, a recording)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from echoguide.runtime.tracking_loop import RealtimeTracking

WAIT_S = 240.0  # real-time tests wait this long at most, and stop as soon as their condition holds


@pytest.mark.realtime
@pytest.mark.parametrize("in_process", [False, True], ids=["thread", "tracker-process"])
def test_realtime_tracking_reports_poses_of_streamed_volumes(in_process):
    """RealtimeTracking on an OpenIGTLink stream of one heart volume: the poses it publishes are the truth's."""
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
    # Once tracking, it is on the tip: in the alternation's good phase within 1 mm, and in its other phase no
    # farther than the ~2.8 mm the alternation moves it (3.5 mm). Which update falls in which phase depends on
    # the first detection: updates 1, 3, ... were the good ones before 2026-12-25 (third session), where the
    # first detection put its tip 17.8 mm off; since the coarse search's second grid phase that detection is
    # 0.5 mm off and updates 0, 2, 4 are the good ones. (The cycle's cause is not pinned down: the two poses'
    # search lines differ by a fraction of a millimetre across the shaft, and the visible extent's walk toward
    # the tip ends 3 mm apart on them; the gate's PSF carried between updates, and the line's centre along the
    # same line, were tried and do not move it.)
    errs = [float(np.linalg.norm(e - sim.truth.instrument_tip_mm)) for e in expected[1:5]]
    assert min(errs[:2]) < 1.0 and max(errs) < 3.5, errs
    m = rt.metrics()
    assert m["frames"] >= 10 and m["latency_ms_median"] > 0 and m["found_fraction"]["instrument"] > 0.8
    assert all(s["source"] == "openigtlink" and s["acquired_unix_s"] > 0 for s in states)


class _LostTracker:
    def __init__(self):
        self.seen = []
        self.enough = threading.Event()

    def update(self, volume, exclude=None):
        self.seen.append(int(volume.frame_index))
        if len(self.seen) >= 6:
            self.enough.set()
        return type("Lost", (), {"found": False, "status": "lost", "tip_mm": None, "direction": None,
                                 "position_mm": None, "normal": None})()


@pytest.mark.realtime
def test_realtime_tracking_takes_a_recording_played_back(tmp_path):
    """Any VolumeSource: a .seq.nrrd played back in a loop (PlaybackSource has no received_volumes())."""
    from echoguide import io
    from echoguide.stream.sources import PlaybackSource
    from echoguide.volume import Volume

    rng = np.random.default_rng(0)
    vols = [Volume(rng.integers(0, 255, (12, 10, 14), dtype=np.uint8), np.eye(4), timestamp_s=0.04 * k,
                   frame_index=k) for k in range(3)]
    path = tmp_path / "rec.seq.nrrd"
    io.write_sequence(path, vols)
    source = PlaybackSource(path, loop=True)
    assert not hasattr(source, "received_volumes")
    inst, target = _LostTracker(), _LostTracker()
    states = []
    rt = RealtimeTracking(source, instrument_tracker=inst, target_tracker=target, on_state=states.append,
                          parallel_trackers=False)
    rt.start()
    try:
        assert target.enough.wait(WAIT_S)
    finally:
        rt.stop()
    assert rt.failed is None
    # each volume tracked once, in playback order (looping on: frame indices keep increasing)
    assert inst.seen == sorted(inst.seen) and len(set(inst.seen)) == len(inst.seen)
    m = rt.metrics()
    assert m["frames"] >= 6 and m["frames_untrackable"] == 0
    assert rt.traces()["results"].shape[0] >= 12  # both trackers, on each volume taken
    assert states and all("instrument" in s or "target" in s for s in states)
