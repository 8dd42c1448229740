"""``echoguide serve --source FILE.seq.nrrd``: playback answers queries, waits for a client, loops, and stamps
absolute times (issue 21, item 3).

Timestamps: the protocol's timestamp field is "Timestamp or 0 if unused" (header.md), so a recording's own
times, which start at 0, cannot be sent as they are; the played frames are stamped with the wall-clock time of
the first played frame plus their recorded offsets. Queries follow the query document, as in listen mode
(test_serve_queries.py). The trackers are stand-ins.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from echoguide import io
from echoguide.stream import codec as c
from echoguide.stream.serve import TrackingServer
from echoguide.stream.transport import IgtlClient
from echoguide.volume import Volume
from inbox_support import Inbox
from test_serve_queries import WAIT_S, _is_null, _is_rts, _trackers

DT_S = 0.05


def _recording(tmp_path, n=4):
    rng = np.random.default_rng(3)
    vols = [Volume.from_spacing(rng.integers(0, 255, (8, 8, 8), dtype=np.uint8), (0.5, 0.5, 0.5),
                                timestamp_s=DT_S * i, frame_index=i) for i in range(n)]
    path = tmp_path / "rec.seq.nrrd"
    io.write_sequence(path, vols)
    return str(path), vols


class _Running:
    """``server.run()`` on a thread; stopped and joined (bounded) on exit."""

    def __init__(self, server):
        self.server = server
        self.thread = threading.Thread(target=server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self.server

    def __exit__(self, *exc):
        self.server.stop()
        self.thread.join(WAIT_S)
        assert not self.thread.is_alive()


def _frame_of(image, vols):
    hits = [i for i, v in enumerate(vols) if np.array_equal(image.voxels, v.voxels)]
    assert len(hits) == 1
    return hits[0]


def _after(inbox, index, pred):
    """The first message matching ``pred`` that arrived after position ``index`` (None after WAIT_S)."""
    deadline = time.monotonic() + WAIT_S
    with inbox.cond:
        while True:
            hit = next((m for m in inbox.messages[index + 1:] if pred(m)), None)
            left = deadline - time.monotonic()
            if hit is not None or left <= 0:
                return hit
            inbox.cond.wait(left)


def _position(inbox, m):
    with inbox.cond:
        return next(i for i, x in enumerate(inbox.messages) if x is m)


def _status(m):
    return m.TYPE == "STATUS"


def _image(m):
    return m.TYPE == "IMAGE"


def test_playback_waits_for_a_client_then_sends_every_frame_with_absolute_times(tmp_path):
    path, vols = _recording(tmp_path)
    inbox = Inbox()
    server = TrackingServer("127.0.0.1", 0, source=path, tracker_factory=_trackers)
    runner = _Running(server)
    with runner:
        assert server.waiting_for_client.wait(WAIT_S)
        assert server.stats.volumes_received == 0  # nothing is played while no client is there
        connected_at = time.time()
        client = IgtlClient("127.0.0.1", server.port, on_message=inbox)
        try:
            assert client.wait_connected(WAIT_S)
            first = inbox.wait_for(_image)
            assert first is not None
            epoch = first.timestamp_s - vols[_frame_of(first, vols)].timestamp_s
            runner.thread.join(WAIT_S)  # without --loop, run() returns at the end of the file
            assert not runner.thread.is_alive()
            # the last frame's messages were flushed before the server closed the connection
            last = inbox.wait_for(lambda m: _status(m) and abs(m.timestamp_s - epoch - vols[-1].timestamp_s) < 1e-6)
            assert last is not None
        finally:
            client.close()
    images = [m for m in inbox.messages if _image(m)]
    epochs = [m.timestamp_s - vols[_frame_of(m, vols)].timestamp_s for m in images]
    # one anchor for all frames (timestamps have 2**-32 s resolution, float64 about 2e-7 s at 1.8e9 s) ...
    np.testing.assert_allclose(epochs, epoch, atol=1e-6, rtol=0)
    # ... taken when the first frame was played: after the client connected, so it got the file from the start
    assert epoch >= connected_at - 1e-6
    assert server.stats.volumes_tracked == len(vols)


def test_playback_answers_queries_and_honours_stp_and_stt(tmp_path):
    path, vols = _recording(tmp_path)
    inbox = Inbox()
    server = TrackingServer("127.0.0.1", 0, source=path, tracker_factory=_trackers, loop=True)
    with _Running(server):
        client = IgtlClient("127.0.0.1", server.port, on_message=inbox)
        try:
            assert client.wait_connected(WAIT_S)
            first = inbox.wait_for(_status)
            assert first is not None
            # --loop: the times go on past the recording's end (one lap is len(vols) * DT_S)
            assert inbox.wait_for(lambda m: _status(m) and m.timestamp_s >= first.timestamp_s + len(vols) * DT_S)

            client.send(c.QueryMessage(prefix="STP", data_type="IMAGE", device_name="Image", header_version=2))
            rts = inbox.wait_for(_is_rts("IMAGE", "Image"))
            assert rts is not None and rts.rts_status == 0 and rts.header_version == 2
            # A frame whose STATUS arrived after the RTS_ was posted after the STP_ was applied (one ordered
            # connection), so the next frame was played after it too: it must come without its IMAGE.
            k = _after(inbox, _position(inbox, rts), _status)
            assert k is not None
            assert inbox.wait_for(lambda m: _status(m) and m.timestamp_s > k.timestamp_s) is not None
            assert not [m for m in inbox.messages if _image(m) and m.timestamp_s > k.timestamp_s]

            # GET_IMAGE is answered although the IMAGE stream is stopped: the newest frame played
            mark = len(inbox.messages) - 1
            client.send(c.QueryMessage(prefix="GET", data_type="IMAGE"))
            got = _after(inbox, mark, _image)
            assert got is not None and got.device_name == "Image" and got.timestamp_s > k.timestamp_s
            _frame_of(got, vols)
            client.send(c.QueryMessage(prefix="GET", data_type="POSITION"))  # never played: a null body
            assert inbox.wait_for(_is_null("POSITION")) is not None

            client.send(c.QueryMessage(prefix="STT", data_type="IMAGE"))
            rts = inbox.wait_for(_is_rts("IMAGE", ""))
            assert rts is not None and rts.rts_status == 0
            assert _after(inbox, _position(inbox, rts), _image) is not None  # streaming again
        finally:
            client.close()


def test_playback_without_wait_client_plays_at_once_and_a_deadline_ends_the_wait(tmp_path):
    path, vols = _recording(tmp_path, n=3)
    with TrackingServer("127.0.0.1", 0, source=path, tracker_factory=_trackers, realtime=False,
                        wait_client=False) as server:
        assert server.run().volumes_tracked == 3
    with TrackingServer("127.0.0.1", 0, source=path, tracker_factory=_trackers) as server:
        assert server.run(duration_s=0.2).volumes_received == 0  # nobody came: nothing played
