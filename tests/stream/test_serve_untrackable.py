"""``echoguide serve`` answers every IMAGE, trackable or not, and keeps the connection working (issue 21).

PLUS and the reference library's ``ImagerClient`` stream 2-D (1-slice) images; other senders use int32,
several components or signed data. Each gets a STATUS saying why it was not tracked, and the same connection
then tracks a 3-D volume and answers ``GET_STATUS``.
"""

from __future__ import annotations


import numpy as np
import pytest

from echoguide.stream.codec import ImageMessage, QueryMessage, StatusCode, volume_to_image
from echoguide.stream.serve import TrackingServer
from echoguide.stream.transport import IgtlClient
from inbox_support import Inbox

WAIT_S = 120.0  # generous: every wait ends as soon as its message is in


def _status(m):
    return m.TYPE == "STATUS"


def _image(voxels, timestamp_s):
    spacing = np.diag([0.5, 0.5, 0.5, 1.0])
    return ImageMessage(voxels=voxels, ijk_to_world=spacing, device_name="Image", timestamp_s=timestamp_s)


def test_untrackable_images_get_a_status_and_the_connection_keeps_tracking():
    from echoguide.sim import BeatingHeartScene

    rng = np.random.default_rng(0)
    bad = [("2-D", _image(rng.integers(0, 255, (1, 256, 256), dtype=np.uint8), 1.0)),
           ("3 slices", _image(rng.integers(0, 255, (3, 20, 20), dtype=np.uint8), 2.0)),
           ("int32", _image(rng.integers(0, 255, (20, 20, 20), dtype=np.int32), 3.0)),
           ("3 components", _image(rng.integers(0, 255, (20, 20, 20, 3), dtype=np.uint8), 4.0)),
           ("negative int16", _image(rng.integers(-50, 50, (20, 20, 20), dtype=np.int16), 5.0))]
    volume = BeatingHeartScene(seed=1, duration_s=5.0).simulate(0.2, 0).volume
    inbox = Inbox()
    with TrackingServer("127.0.0.1", 0) as server:
        client = IgtlClient("127.0.0.1", server.port, on_message=inbox)
        try:
            assert client.wait_connected(WAIT_S)
            for k, (_, msg) in enumerate(bad):  # one at a time: the newest-value slot drops nothing
                client.send(msg)
                assert len(inbox.wait_count(_status, k + 1)) == k + 1, f"no STATUS for image {k}"
            statuses = inbox.wait_count(_status, len(bad))
            for (what, msg), st in zip(bad, statuses):
                assert st.code == StatusCode.UNKNOWN_INSTRUCTION and st.error_name == "UntrackableImage", what
                assert st.status_message.startswith("not tracked: ") and len(st.status_message) > 20, what
                assert st.timestamp_s == pytest.approx(msg.timestamp_s), what
            assert not [m for m in inbox.messages if m.TYPE == "TRANSFORM"]  # nothing was tracked
            assert "shape (1, 256, 256)" in statuses[0].status_message
            assert "negative" in statuses[4].status_message
            # the same connection tracks a 3-D volume, and answers GET_STATUS with its newest STATUS
            client.send(volume_to_image(volume))
            tracked = inbox.wait_count(_status, len(bad) + 1)[-1]
            assert tracked.error_name != "UntrackableImage"
            assert inbox.wait_count(lambda m: m.TYPE == "TRANSFORM", 1)
            client.send(QueryMessage(device_name="", prefix="GET", data_type="STATUS"))
            again = inbox.wait_count(_status, len(bad) + 2)
            assert len(again) == len(bad) + 2 and again[-1].status_message == tracked.status_message
        finally:
            client.close()
        stats = server.stats.as_dict()
    assert stats["untrackable_images"] == len(bad) and stats["tracker_errors"] == 0
    assert stats["volumes_tracked"] == 1 and stats["invalid_images"] == 2  # int32 and 3 components: no Volume


def test_a_tracker_that_raises_is_answered_and_the_next_volume_tracked():
    """A failing tracker (a bug, not a bad image) answers UNKNOWN_ERROR; the stream goes on."""
    from echoguide.sim import BeatingHeartScene

    calls = []

    class _Flaky:
        def update(self, volume, exclude=None):
            calls.append(volume.timestamp_s)
            if len(calls) == 1:
                raise RuntimeError("boom")
            return _Lost()

    class _Lost:
        found = False
        status = "lost"

    volume = BeatingHeartScene(seed=1, duration_s=5.0).simulate(0.2, 0).volume
    inbox = Inbox()
    with TrackingServer("127.0.0.1", 0, tracker_factory=lambda: (_Flaky(), _Flaky())) as server:
        client = IgtlClient("127.0.0.1", server.port, on_message=inbox)
        try:
            assert client.wait_connected(WAIT_S)
            client.send(volume_to_image(volume.with_voxels(volume.voxels, timestamp_s=1.0)))
            first = inbox.wait_count(_status, 1)
            assert first and first[0].code == StatusCode.UNKNOWN_ERROR and "boom" in first[0].status_message
            client.send(volume_to_image(volume.with_voxels(volume.voxels, timestamp_s=2.0)))
            second = inbox.wait_count(_status, 2)
            assert len(second) == 2 and second[1].code != StatusCode.UNKNOWN_ERROR
        finally:
            client.close()
        assert server.stats.tracker_errors == 1


def test_a_burst_of_2d_images_gets_one_status_each():
    """100 slices sent back to back (no waiting between them): 100 STATUS, none replaced in the outbox or
    dropped as stale (refused on the receiving thread, queued as replies), the trackers built meanwhile."""
    rng = np.random.default_rng(2)
    n = 100
    msgs = [_image(rng.integers(0, 255, (1, 64, 64), dtype=np.uint8), 1.0 + k) for k in range(n)]
    inbox = Inbox()
    with TrackingServer("127.0.0.1", 0) as server:
        client = IgtlClient("127.0.0.1", server.port, on_message=inbox)
        try:
            assert client.wait_connected(WAIT_S)
            for msg in msgs:
                client.send(msg)
            statuses = inbox.wait_count(_status, n)
        finally:
            client.close()
    assert len(statuses) == n
    assert [st.timestamp_s for st in statuses] == [m.timestamp_s for m in msgs]  # one each, in order
    assert all(st.error_name == "UntrackableImage" for st in statuses)
    assert server.stats.untrackable_images == n and server.stats.volumes_dropped == 0
