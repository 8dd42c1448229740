"""Sources (igtl client/server, playback), the pose sink, the recorder, the CLI commands and the bench smoke test."""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from echoguide import io
from echoguide.sim import THESIS_PROBE
from echoguide.stream import codec as c
from echoguide.stream.recorder import SequenceRecorder, record_source
from echoguide.stream.sinks import INSTRUMENT_DEVICE, STATUS_DEVICE, TARGET_DEVICE, IgtlPoseSink, pose_messages
from echoguide.stream.sources import IgtlVolumeSource, PlaybackSource, open_source, parse_igtl_spec
from echoguide.stream.transport import IgtlClient, IgtlServer
from echoguide.track.instrument import InstrumentPose
from echoguide.track.target import TargetPose
from echoguide.volume import Volume

TIMEOUT = 10.0


def _volumes(n, shape=(6, 5, 4), t0=10.0, dt=0.04):
    rng = np.random.default_rng(2)
    return [Volume.from_spacing(rng.integers(0, 255, shape, dtype=np.uint8), (0.5, 0.6, 0.7),
                                timestamp_s=t0 + dt * i, frame_index=i) for i in range(n)]


def test_parse_igtl_spec_forms():
    assert parse_igtl_spec("igtl://scanner:1234") == ("scanner", 1234, False)
    assert parse_igtl_spec("igtl://:18944?listen") == ("127.0.0.1", 18944, True)
    assert parse_igtl_spec("igtl://0.0.0.0:0?listen") == ("0.0.0.0", 0, True)
    assert parse_igtl_spec("igtl://host") == ("host", 18944, False)
    for bad in ("igtl://h:99999", "igtl://h:1?bogus", "igtl://h:0", "http://h:1"):
        with pytest.raises(ValueError):
            parse_igtl_spec(bad)
    with pytest.raises(ValueError, match="igtl://HOST:PORT"):
        open_source("nonsense")


def test_igtl_source_listen_receives_volumes_and_transforms():
    vols = _volumes(3)
    with open_source("igtl://127.0.0.1:0?listen") as src:
        cl = IgtlClient("127.0.0.1", src.port)
        try:
            assert cl.wait_connected(TIMEOUT)
            it = src.received_volumes()
            for v in vols:
                cl.send(c.TransformMessage(matrix=np.eye(4), device_name="ProbeToTracker", timestamp_s=v.timestamp_s))
                cl.send(c.volume_to_image(v, coordinates="lps"))
                item = next(it)
                np.testing.assert_array_equal(item.volume.voxels, v.voxels)
                np.testing.assert_allclose(item.volume.us_from_ijk, v.us_from_ijk, atol=1e-6)
                assert item.volume.timestamp_s == pytest.approx(v.timestamp_s, abs=1e-9)
                assert "ProbeToTracker" in item.transforms
        finally:
            cl.close()


def test_igtl_source_client_mode_connects_out():
    with IgtlServer("127.0.0.1", 0) as srv:
        with IgtlVolumeSource("127.0.0.1", srv.port) as src:
            assert src.wait_connected(TIMEOUT)
            deadline = time.monotonic() + TIMEOUT
            while not srv.connections and time.monotonic() < deadline:
                threading.Event().wait(0.01)
            v = _volumes(1)[0]
            srv.broadcast(c.volume_to_image(v))
            frame = next(iter(src))
            np.testing.assert_array_equal(frame.volume.voxels, v.voxels)


def test_pose_messages_devices_ras_lps_and_status():
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    ip = InstrumentPose(status="tracking", timestamp_s=4.0, tip_mm=np.array([1.0, 2, 3]),
                        direction=np.array([0, 0, 1.0]), us_from_instr=T)
    tp = TargetPose(status="lost", timestamp_s=4.0)
    msgs = pose_messages(ip, tp, timestamp_s=4.0, frame_index=9)
    assert [m.device_name for m in msgs] == [INSTRUMENT_DEVICE, STATUS_DEVICE]
    np.testing.assert_array_equal(msgs[0].matrix, np.diag([-1.0, -1.0, 1.0, 1.0]) @ T)  # default "ras": RAS numbers
    st = msgs[1]
    assert st.code == c.StatusCode.NOT_FOUND and st.subcode == 1 and st.error_name == "TargetLost"
    assert "frame=9" in st.status_message and st.timestamp_s == 4.0
    lps = pose_messages(ip, None, timestamp_s=4.0, coordinates="lps")[0]
    np.testing.assert_array_equal(lps.matrix, T)  # the us frame is LPS: unchanged
    tp2 = TargetPose(status="tracking", timestamp_s=4.0, position_mm=np.zeros(3), us_from_target=np.eye(4))
    both = pose_messages(ip, tp2, timestamp_s=4.0, header_version=2)
    assert [m.device_name for m in both] == [INSTRUMENT_DEVICE, TARGET_DEVICE, STATUS_DEVICE]
    assert both[-1].code == c.StatusCode.OK and both[0].metadata["status"] == "tracking"
    for m in both:  # all encodable
        assert c.decode(c.encode(m)).device_name == m.device_name


def test_pose_sink_posts_to_every_client():
    got = [threading.Event(), threading.Event()]
    with IgtlServer("127.0.0.1", 0) as srv:
        clients = [IgtlClient("127.0.0.1", srv.port, on_message=lambda conn, m, i=i: (
            m.device_name == STATUS_DEVICE and got[i].set())) for i in range(2)]
        try:
            for cl in clients:
                assert cl.wait_connected(TIMEOUT)
            deadline = time.monotonic() + TIMEOUT
            while len(srv.connections) < 2 and time.monotonic() < deadline:
                threading.Event().wait(0.01)
            IgtlPoseSink(srv).send(None, None, timestamp_s=1.0)
            assert all(e.wait(TIMEOUT) for e in got)
        finally:
            for cl in clients:
                cl.close()


def test_recorder_round_trip_and_geometry_skip(tmp_path):
    vols = _volumes(4)
    odd = Volume.from_spacing(np.zeros((2, 2, 2), np.uint8), (1, 1, 1), timestamp_s=99.0)
    path = tmp_path / "rec.seq.nrrd"
    with SequenceRecorder(path, metadata={"who": "test"}) as rec:
        for i, v in enumerate(vols):
            assert rec.add(v, {"n": np.int64(i), "pose": np.eye(2)})
        assert not rec.add(odd)
    r = io.read_sequence(path)
    assert len(r) == 4 and r.metadata["who"] == "test" and r.metadata["n_skipped_geometry"] == 1
    for a, b in zip(r.volumes, vols):
        np.testing.assert_array_equal(a.voxels, b.voxels)
        assert a.timestamp_s == b.timestamp_s and a.frame_index == b.frame_index
    np.testing.assert_array_equal(r.us_from_ijk, vols[0].us_from_ijk)
    assert r.frames[2] == {"n": 2, "pose": [[1.0, 0.0], [0.0, 1.0]]}
    assert sorted(os.listdir(tmp_path)) == ["rec.seq.json", "rec.seq.nrrd"]  # no temporaries left


def test_recorder_keeps_target_untouched_until_finished_and_abort(tmp_path):
    path = tmp_path / "keep.seq.nrrd"
    io.write_sequence(path, _volumes(2))
    before = path.read_bytes()
    rec = SequenceRecorder(path)
    rec.add(_volumes(3)[0])
    assert path.read_bytes() == before
    rec.abort()
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["keep.seq.json", "keep.seq.nrrd"]
    with pytest.raises(ValueError, match="nrrd"):
        SequenceRecorder(tmp_path / "x.txt")


def test_live_record_then_playback(tmp_path):
    vols = _volumes(5)
    path = tmp_path / "live.seq.nrrd"
    src = open_source("igtl://127.0.0.1:0?listen")
    result = {}
    recorded = threading.Semaphore(0)  # released once per volume the recorder has written

    def record():
        result.update(record_source(src, path, n_frames=5, progress=lambda n: recorded.release()))

    t = threading.Thread(target=record)
    t.start()
    cl = IgtlClient("127.0.0.1", src.port)
    try:
        assert cl.wait_connected(TIMEOUT)
        # each volume is recorded before the next is sent, so the newest-value slot drops nothing (waiting
        # only for its arrival was not enough: on a loaded machine the next one replaced it in the slot)
        for v in vols:
            cl.send(c.volume_to_image(v))
            assert recorded.acquire(timeout=TIMEOUT)
        t.join(TIMEOUT)
    finally:
        cl.close()
        src.close()
    assert result["frames"] == 5
    play = PlaybackSource(path, realtime=False)
    assert play.rate_hz == pytest.approx(25.0, rel=1e-6)
    frames = list(play)
    assert [f.volume.timestamp_s for f in frames] == pytest.approx([v.timestamp_s for v in vols], abs=1e-9)
    for f, v in zip(frames, vols):
        np.testing.assert_array_equal(f.volume.voxels, v.voxels)
    assert "received_unix_s" in play.recording.frames[0]
    paced = PlaybackSource(path, realtime=True, speed=4.0)
    t0 = time.monotonic()
    assert len(list(paced)) == 5
    assert time.monotonic() - t0 >= 0.16 / 4.0 * 0.9  # 4 intervals of 40 ms at 4x speed, at least
    looped = PlaybackSource(path, realtime=False, loop=True)
    ts = []
    for f in looped:
        ts.append(f.volume.timestamp_s)
        if len(ts) == 12:
            looped.close()
    assert np.all(np.diff(ts) > 0)


def _read_lines(proc, q):
    for line in proc.stdout:
        q.put(line)


def test_cli_serve_subprocess_answers_images_with_poses(tmp_path):
    """`echoguide serve --port 0` end to end: an IMAGE in, TRANSFORM/STATUS out, clean exit."""
    from echoguide.sim import BeatingHeartScene

    proc = subprocess.Popen([sys.executable, "-m", "echoguide.cli", "serve", "--port", "0", "--max-volumes", "2",
                             "--json", "--quiet"], stdout=subprocess.PIPE, text=True)
    q: queue.Queue = queue.Queue()
    threading.Thread(target=_read_lines, args=(proc, q), daemon=True).start()
    try:
        line = q.get(timeout=60)
        assert "listening on 127.0.0.1:" in line
        port = int(line.rsplit(":", 1)[1])
        statuses = queue.Queue()
        cl = IgtlClient("127.0.0.1", port, on_message=lambda conn, m: statuses.put(m))
        scene = BeatingHeartScene(seed=2)
        try:
            assert cl.wait_connected(TIMEOUT)
            got = []
            for n in range(2):
                cl.send(c.volume_to_image(scene.simulate(0.04 * n, n).volume))
                while True:
                    m = statuses.get(timeout=60)
                    got.append(m)
                    if isinstance(m, c.StatusMessage):
                        break
            names = {m.device_name for m in got}
            assert STATUS_DEVICE in names and INSTRUMENT_DEVICE in names
        finally:
            cl.close()
        assert proc.wait(timeout=60) == 0
        stats = json.loads(q.get(timeout=10))
        assert stats["volumes_tracked"] == 2 and stats["instrument_found"] >= 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_cli_serve_playback_and_record_errors(tmp_path, capsys):
    from echoguide.cli import main

    path = tmp_path / "p.seq.nrrd"
    io.write_sequence(path, _volumes(2, shape=(THESIS_PROBE.shape_xyz[2], 8, 16)))
    assert main(["serve", "--port", "0", "--source", str(path), "--fast", "--no-wait-client", "--max-volumes", "2",
                 "--json", "--quiet"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert json.loads(out[-1])["volumes_tracked"] == 2
    with pytest.raises(SystemExit) as exc:  # arguments are checked by argparse, before anything opens
        main(["record", "--source", "igtl://127.0.0.1:0?listen", "--out", str(tmp_path / "bad.nrrd")])
    assert exc.value.code == 2 and "seq.nrrd" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["serve", "--port", "0", "--source", "ftp://x", "--max-volumes", "1"])
    assert exc.value.code == 2 and "--source must be igtl://HOST:PORT" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_stream_quick_smoke():
    from echoguide.stream_bench import bench_stream

    r = bench_stream(quick=True)
    assert r["benchmark"] == "stream" and r["sustained"]["received"] > 0 and r["sustained"]["lost"] == 0
    assert r["fuzz"]["failures"] == 0 and r["max_rate"]["received"] > 0
    cfg = r["baseline_config"]  # both decoders timed as often, on the same bytes
    assert cfg["same_bytes"] and cfg["repetitions"]["echoguide"] == cfg["repetitions"]["pyigtl"] == 20
    assert all(r["baseline"][k] > 0 for k in ("echoguide_decode_ms_median", "pyigtl_decode_ms_median"))
    assert json.loads(json.dumps(r)) == r
