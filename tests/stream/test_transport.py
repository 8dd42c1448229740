"""Transports: several clients, newest-value slots, reconnect with backoff, and the fault test."""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pytest

from echoguide.stream import codec as c
from echoguide.stream.transport import Backoff, IgtlClient, IgtlServer, LatestSlot

TIMEOUT = 60.0  # generous: every wait on it ends as soon as its condition holds


def _wait(pred, timeout=TIMEOUT):
    deadline = time.monotonic() + timeout
    ev = threading.Event()
    while not pred():
        if time.monotonic() > deadline:
            return False
        ev.wait(0.01)
    return True


def test_latest_slot_keeps_newest_and_counts_overwrites():
    slot = LatestSlot()
    assert slot.get(0.01) is None
    for i in range(5):
        slot.put(i)
    assert slot.get(1.0) == 4 and slot.overwritten == 4
    assert slot.get(0.01) is None
    t = threading.Thread(target=lambda: slot.put("x"))
    t.start()
    assert slot.get(TIMEOUT) == "x"
    t.join()
    slot.close()
    assert slot.get(TIMEOUT) is None


def test_backoff_doubles_and_caps():
    b = Backoff(0.1, 0.5)
    assert [b.next_delay() for _ in range(5)] == [0.1, 0.2, 0.4, 0.5, 0.5]
    b.reset()
    assert b.next_delay() == 0.1
    with pytest.raises(ValueError):
        Backoff(0.0, 1.0)


def test_server_binds_localhost_by_default():
    with IgtlServer(port=0) as srv:
        assert srv.host == "127.0.0.1" and srv.port > 0


def test_several_clients_and_replies():
    received = []
    lock = threading.Lock()

    def on_msg(conn, msg):
        with lock:
            received.append((conn.peer, msg.device_name))
        conn.post(c.StringMessage(text="ack " + msg.device_name, device_name="Ack"))

    acks = {i: threading.Event() for i in range(3)}
    with IgtlServer("127.0.0.1", 0, on_message=on_msg) as srv:
        clients = [IgtlClient("127.0.0.1", srv.port, on_message=lambda conn, m, i=i: acks[i].set())
                   for i in range(3)]
        try:
            for i, cl in enumerate(clients):
                assert cl.wait_connected(TIMEOUT)
                cl.send(c.StatusMessage(device_name=f"client{i}"))
            for i in range(3):
                assert acks[i].wait(TIMEOUT)
            assert sorted(d for _, d in received) == ["client0", "client1", "client2"]
            assert len({p for p, _ in received}) == 3
        finally:
            for cl in clients:
                cl.close()


def test_client_reconnects_with_backoff_after_server_restart():
    with IgtlServer("127.0.0.1", 0) as srv:
        port = srv.port
    got = threading.Event()
    cl = IgtlClient("127.0.0.1", port, backoff=Backoff(0.05, 0.2), on_message=lambda conn, m: got.set())
    try:
        assert _wait(lambda: cl.failed_attempts >= 2)  # nobody listening yet
        with IgtlServer("127.0.0.1", port) as srv2:
            assert cl.wait_connected(TIMEOUT)
            assert _wait(lambda: len(srv2.connections) == 1)
            srv2.broadcast(c.StringMessage(text="hi"))
            assert got.wait(TIMEOUT)
        assert _wait(lambda: cl.connection is None)
        got.clear()
        with IgtlServer("127.0.0.1", port) as srv3:
            assert cl.wait_connected(TIMEOUT) and cl.connects == 2
            assert _wait(lambda: len(srv3.connections) == 1)
            srv3.broadcast(c.StringMessage(text="again"))
            assert got.wait(TIMEOUT)
    finally:
        cl.close()


def test_post_is_newest_value_per_device():
    """A client that does not read gets only the newest pose per device once it does; the server never blocks."""
    with IgtlServer("127.0.0.1", 0) as srv:
        raw = socket.create_connection(("127.0.0.1", srv.port))
        try:
            assert _wait(lambda: len(srv.connections) == 1)
            conn = srv.connections[0]
            # The peer reads nothing until every post is done: were post() to wait for the peer, the
            # posting thread would still be blocked when the bounded join gives up.
            poster = threading.Thread(target=lambda: [
                conn.post(c.TransformMessage(matrix=np.eye(4), device_name="Pose", timestamp_s=float(i)))
                for i in range(2000)], daemon=True)
            poster.start()
            poster.join(TIMEOUT)
            assert not poster.is_alive()  # posting never waited for the peer
            reader = c.MessageReader()
            raw.settimeout(TIMEOUT)
            last = None
            while last is None or last.timestamp_s < 1999:
                for m in reader.feed(raw.recv(65536)):
                    last = m
            assert conn.stats.sent < 2000 and conn.stats.outbox_replaced > 0
        finally:
            raw.close()


def _image(i, rng):
    vox = rng.integers(0, 255, (40, 16, 32), dtype=np.uint8)
    return c.ImageMessage(voxels=vox, ijk_to_world=np.diag([0.5, 0.6, 0.4, 1]), device_name="Good",
                          timestamp_s=float(i)), int(vox.sum())


def test_fault_bad_clients_do_not_disturb_a_streaming_client():
    """Clients that disconnect mid-message, send garbage, bad CRCs, oversized or unknown messages, or stall
    mid-body are dropped; a well-behaved client streaming meanwhile loses nothing; the server keeps running."""
    n_good = 60
    good = []
    closed = []
    lock = threading.Lock()

    def on_msg(conn, msg):
        if isinstance(msg, c.ImageMessage) and msg.device_name == "Good":
            with lock:
                good.append((msg.timestamp_s, int(msg.voxels.sum())))

    srv = IgtlServer("127.0.0.1", 0, on_message=on_msg, on_disconnect=lambda conn: closed.append(conn.stats),
                     stall_timeout_s=0.5, max_body_bytes=4 << 20, max_clients=16)
    rng = np.random.default_rng(0)
    sent = []
    errors = []

    def stream():
        cl = IgtlClient("127.0.0.1", srv.port)
        try:
            assert cl.wait_connected(TIMEOUT)
            for i in range(n_good):
                msg, checksum = _image(i, rng)
                cl.send(msg, timeout_s=TIMEOUT)
                sent.append((float(i), checksum))
        except Exception as exc:  # reported below
            errors.append(exc)
        finally:
            _wait(lambda: len(good) >= n_good)
            cl.close()

    img = c.encode(_image(0, np.random.default_rng(9))[0])
    bad_crc = bytearray(img)
    bad_crc[-1] ^= 0x55
    unknown = struct.pack(">H12s20sIIQQ", 1, b"WEIRD", b"", 0, 0, 5, c.crc64(b"abcde")) + b"abcde"
    huge = struct.pack(">H12s20sIIQQ", 1, b"IMAGE", b"", 0, 0, 2**40, 0)

    def misbehave(kind):
        s = socket.create_connection(("127.0.0.1", srv.port))
        try:
            if kind == "mid-message":
                s.sendall(img[:len(img) // 2])
            elif kind == "garbage":
                s.sendall(np.random.default_rng(5).integers(0, 256, 5000, dtype=np.uint8).tobytes())
            elif kind == "bad-crc+unknown":
                s.sendall(bytes(bad_crc) + unknown + bytes(bad_crc))
            elif kind == "huge":
                s.sendall(huge)
            elif kind == "stall":
                s.sendall(img[:1000])
                s.settimeout(TIMEOUT)
                assert s.recv(1) == b""  # the server drops us after stall_timeout_s
                return
            elif kind == "header-only-stall":
                s.sendall(img[:30])
                s.settimeout(TIMEOUT)
                assert s.recv(1) == b""
                return
        finally:
            s.close()

    try:
        t = threading.Thread(target=stream)
        t.start()
        bad = [threading.Thread(target=misbehave, args=(k,)) for k in
               ("mid-message", "garbage", "bad-crc+unknown", "huge", "stall", "header-only-stall") * 2]
        for b in bad:
            b.start()
        for b in bad:
            b.join(TIMEOUT)
        t.join(3 * TIMEOUT)
        assert not errors, errors
        assert _wait(lambda: len(good) >= n_good)
        assert good == sent  # nothing lost, nothing reordered, voxels intact
        assert _wait(lambda: len(closed) >= 13)
        reasons = " | ".join(str(s.closed_reason) for s in closed)
        assert "stalled mid-message" in reasons and "disconnected mid-message" in reasons
        assert "protocol error" in reasons  # garbage and the oversized header
        assert sum(s.crc_errors for s in closed) == 4 and sum(s.unknown_skipped for s in closed) == 2
        # still serving: a new client gets through
        ok = threading.Event()
        srv._user_on_message = lambda conn, m: ok.set()
        cl = IgtlClient("127.0.0.1", srv.port)
        try:
            assert cl.wait_connected(TIMEOUT)
            cl.send(c.StringMessage(text="still there?"))
            assert ok.wait(TIMEOUT)
        finally:
            cl.close()
    finally:
        srv.close()


def test_max_clients_refuses_extra_connections():
    with IgtlServer("127.0.0.1", 0, max_clients=1) as srv:
        a = socket.create_connection(("127.0.0.1", srv.port))
        assert _wait(lambda: len(srv.connections) == 1)
        b = socket.create_connection(("127.0.0.1", srv.port))
        b.settimeout(TIMEOUT)
        try:
            assert b.recv(1) == b""
            assert srv.rejected == 1
        finally:
            a.close()
            b.close()


def test_wait_connected_waits_through_a_dropped_connection():
    """Right after a drop the client thread may not have noticed it yet (its "connected" flag is stale);
    wait_connected must wait for the reconnection instead of answering False at once (a race seen in CI
    under load). A flag that is slow to clear stands in for a client thread that is slow to be scheduled."""

    class SlowToClear(threading.Event):
        def clear(self):
            threading.Event().wait(0.3)  # a client thread descheduled for 0.3 s (a stand-in, not a sync)
            super().clear()

    class SlowClient(IgtlClient):
        """Its "connected" flag is a SlowToClear from the start: swapping it in after the constructor
        raced with the client thread, which could set the old flag first (seen under load)."""

        @property
        def _connected(self):
            return self.__dict__["_slow_flag"]

        @_connected.setter
        def _connected(self, _event):
            self.__dict__["_slow_flag"] = SlowToClear()

    with IgtlServer("127.0.0.1", 0) as srv:
        cl = SlowClient("127.0.0.1", srv.port, backoff=Backoff(0.05, 0.2))
        assert isinstance(cl._connected, SlowToClear)
        try:
            assert cl.wait_connected(TIMEOUT)
            for n in range(2, 4):
                cl.connection.close("test drop")
                assert cl.wait_connected(TIMEOUT)
                assert cl.connects == n
        finally:
            cl.close()


def _read_all(sock, timeout=TIMEOUT):
    """Everything the peer sends until it closes (bounded by ``timeout`` seconds)."""
    sock.settimeout(timeout)
    out = bytearray()
    while True:
        chunk = sock.recv(1 << 16)
        if not chunk:
            return bytes(out)
        out += chunk


@pytest.mark.parametrize("header_version", [1, 2])
def test_a_body_over_the_cap_is_refused_with_a_status_before_the_drop(header_version):
    """The whole oversized IMAGE is sent (as a sender that does not read would); a STATUS says why, then EOF."""
    cap = 1 << 16
    vox = np.zeros((4, 128, 128), np.uint8)  # 64 KiB of voxels: over the cap with its headers
    img = c.encode(c.ImageMessage(voxels=vox, ijk_to_world=np.eye(4), device_name="Probe",
                                  header_version=header_version))
    assert len(img) - c.HEADER_SIZE > cap
    closed = []
    with IgtlServer("127.0.0.1", 0, max_body_bytes=cap, on_disconnect=lambda conn: closed.append(conn.stats)) as srv:
        s = socket.create_connection(("127.0.0.1", srv.port))
        try:
            s.sendall(img)
            data = _read_all(s)
        finally:
            s.close()
        assert _wait(lambda: closed)
    msgs = list(c.MessageReader().feed(data))
    assert len(msgs) == 1, msgs
    st = msgs[0]
    assert isinstance(st, c.StatusMessage) and st.code == c.StatusCode.RESOURCE_ERROR
    assert st.error_name == "MessageTooLarge" and st.device_name == "Probe" and st.header_version == header_version
    assert f"{len(img) - c.HEADER_SIZE} bytes" in st.status_message and f"cap of {cap} bytes" in st.status_message
    assert "closing the connection" in st.status_message
    assert "protocol error" in closed[0].closed_reason


def test_a_broken_header_is_refused_with_a_status():
    with IgtlServer("127.0.0.1", 0) as srv:
        s = socket.create_connection(("127.0.0.1", srv.port))
        try:
            s.sendall(struct.pack(">H12s20sIIQQ", 7, b"IMAGE", b"", 0, 0, 0, 0))
            data = _read_all(s)
        finally:
            s.close()
    (st,) = list(c.MessageReader().feed(data))
    assert st.code == c.StatusCode.UNKNOWN_ERROR and st.error_name == "ProtocolError"
    assert "unsupported header version 7" in st.status_message
