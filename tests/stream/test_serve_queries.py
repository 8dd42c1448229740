"""``echoguide serve`` follows the protocol's query semantics (issue 21, items 4 and 7).

The rules asserted, from the protocol's query document (``Documents/Protocol/query.md`` in
github.com/openigtlink/OpenIGTLink, "Simple Querying Mechanism"):

- "The receiver of GET_<datatype> message must return a message with type <datatype> and the same
  name as the query message. A GET_<datatype> message without device name requests any available
  data. If data is not available, a returned message must be null body (data size = 0)."
- "The receiver of STT_<datatype> or STP_<datatype> message must return RTS_<datatype> message with
  the same name as the query message"; RTS_ carries "STATUS uint8 0: Success; 1: Error" (image.md,
  transform.md, trackingdata.md).

The trackers are stand-ins (one pose each, no search): these tests are about the protocol, not tracking.
"""

from __future__ import annotations

import socket
import struct
import threading

import numpy as np
import pytest

from echoguide.stream import codec as c
from echoguide.stream.serve import TrackingServer, _Flow
from echoguide.stream.transport import IgtlClient, IgtlServer
from inbox_support import Inbox
from pose_stub import StubPose

WAIT_S = 120.0  # generous: every wait ends as soon as its condition holds




class _Instrument:
    def update(self, volume):
        m = np.eye(4)
        m[:3, 3] = [1.0, 2.0, 3.0]
        return StubPose(True, "tracking", us_from_instr=m)


class _Target:
    def update(self, volume, exclude=None):
        m = np.eye(4)
        m[:3, 3] = [4.0, 5.0, 6.0]
        return StubPose(True, "tracking", us_from_target=m)


def _trackers():
    return _Instrument(), _Target()


def _image(timestamp_s=1.0, header_version=1):
    vox = np.random.default_rng(0).integers(0, 255, (8, 8, 8), dtype=np.uint8)
    return c.ImageMessage(voxels=vox, ijk_to_world=np.diag([0.5, 0.5, 0.5, 1.0]), device_name="Image",
                          timestamp_s=timestamp_s, header_version=header_version)


def _get(data_type, device_name="", header_version=1):
    return c.QueryMessage(prefix="GET", data_type=data_type, device_name=device_name, header_version=header_version)


def _is_null(data_type, device_name=""):
    return lambda m: (isinstance(m, c.EmptyMessage) and m.data_type == data_type
                      and m.device_name == device_name)


def _is_rts(data_type, device_name=""):
    return lambda m: (isinstance(m, c.QueryMessage) and m.prefix == "RTS" and m.data_type == data_type
                      and m.device_name == device_name)


def _is_type(type_name, device_name=None):
    return lambda m: m.TYPE == type_name and (device_name is None or m.device_name == device_name)


@pytest.fixture
def served():
    """A listening TrackingServer with stand-in trackers and a connected client with an inbox."""
    inbox = Inbox()
    with TrackingServer("127.0.0.1", 0, tracker_factory=_trackers) as server:
        client = IgtlClient("127.0.0.1", server.port, on_message=inbox)
        try:
            assert client.wait_connected(WAIT_S)
            yield server, client, inbox
        finally:
            client.close()


def _recv_exact(sock, n):
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        if not chunk:
            raise ConnectionError(f"closed after {len(out)} of {n} bytes")
        out += chunk
    return out


@pytest.mark.parametrize("version", [1, 2])
def test_get_with_nothing_to_return_gets_a_null_body_on_the_wire(version):
    """Raw bytes: the reply to GET_STATUS before any IMAGE is a STATUS whose content is empty."""
    with TrackingServer("127.0.0.1", 0, tracker_factory=_trackers) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=WAIT_S) as sock:
            sock.sendall(c.encode(_get("STATUS", header_version=version)))
            head = c.decode_header(_recv_exact(sock, 58))
            body = _recv_exact(sock, head.body_size)
    assert (head.version, head.type_name, head.device_name) == (version, "STATUS", "")
    if version == 1:
        assert head.body_size == 0  # "null body (data size = 0)"
    else:  # extended header, no content, the metadata table's entry count 0 (header.md)
        assert body == struct.pack(">HHII", 12, 2, 0, 0) + b"\0\0"
    assert head.crc == c.crc64(body)


def test_get_before_the_first_image_answers_each_type_with_a_null_body(served):
    server, client, inbox = served
    for data_type in ("TDATA", "TRANSFORM", "STATUS", "POSITION", "IMAGE"):
        client.send(_get(data_type))
    # the reader of an echoguide client skips types it does not implement (TDATA); the four others arrive,
    # answered in order, so all five were counted once the last is in
    for data_type in ("TRANSFORM", "STATUS", "POSITION", "IMAGE"):
        assert inbox.wait_for(_is_null(data_type)) is not None, data_type
    assert server.stats.queries == 5


def test_get_after_tracking_returns_the_newest_messages_by_device_name(served):
    server, client, inbox = served
    client.send(_image(timestamp_s=7.0))
    assert inbox.wait_for(_is_type("STATUS")) is not None
    inbox.take()
    client.send(_get("TRANSFORM", "TargetToUS"))
    client.send(_get("STATUS"))
    target = inbox.wait_for(_is_type("TRANSFORM", "TargetToUS"))
    status = inbox.wait_for(_is_type("STATUS", "TrackingStatus"))
    assert target is not None and status is not None
    np.testing.assert_array_equal(target.matrix[:3, 3], [-4.0, -5.0, 6.0])  # us (LPS) (4, 5, 6) sent as RAS
    assert target.timestamp_s == status.timestamp_s == 7.0
    # a named GET_ returns only that device: the STATUS was asked after the TRANSFORM, so it came after it
    assert not [m for m in inbox.messages if _is_type("TRANSFORM", "InstrumentToUS")(m)]
    # an unnamed GET_ returns "any available data": both transforms
    client.send(_get("TRANSFORM"))
    assert inbox.wait_for(_is_type("TRANSFORM", "InstrumentToUS")) is not None
    # a device this server has no data for, and types it never sends: null bodies with the query's name
    client.send(_get("TRANSFORM", "NoSuchTool"))
    client.send(_get("POSITION", "InstrumentToUS"))
    client.send(_get("IMAGE", "Image"))
    assert inbox.wait_for(_is_null("TRANSFORM", "NoSuchTool")) is not None
    assert inbox.wait_for(_is_null("POSITION", "InstrumentToUS")) is not None
    assert inbox.wait_for(_is_null("IMAGE", "Image")) is not None


def test_replies_have_the_header_version_of_the_query(served):
    server, client, inbox = served
    client.send(_image(timestamp_s=2.0, header_version=1))
    assert inbox.wait_for(_is_type("STATUS")) is not None
    inbox.take()
    client.send(_get("STATUS", header_version=2))
    status = inbox.wait_for(_is_type("STATUS"))
    assert status is not None and status.header_version == 2
    client.send(_get("CAPABIL", header_version=2))  # skipped by this reader, but must not stop the others
    client.send(_get("POSITION", header_version=2))
    null = inbox.wait_for(_is_null("POSITION"))
    assert null is not None and null.header_version == 2
    for version in (1, 2):
        client.send(c.QueryMessage(prefix="STP", data_type="STATUS", device_name="TrackingStatus",
                                   header_version=version))
        rts = inbox.wait_for(lambda m, v=version: _is_rts("STATUS", "TrackingStatus")(m) and m.header_version == v)
        assert rts is not None and rts.rts_status == 0


def _control(client, inbox, prefix, data_type, device_name=""):
    inbox.take()
    client.send(c.QueryMessage(prefix=prefix, data_type=data_type, device_name=device_name))
    rts = inbox.wait_for(_is_rts(data_type, device_name))
    assert rts is not None, (prefix, data_type, device_name)
    return rts.rts_status


def _transforms_of_one_volume(client, inbox, timestamp_s):
    """Device names of the TRANSFORMs that arrive for one IMAGE.

    A volume's TRANSFORMs are posted before its STATUS on one ordered connection, and the client delivers
    messages in order: once its STATUS is in, any TRANSFORM of that volume is in too.
    """
    inbox.take()
    client.send(_image(timestamp_s=timestamp_s))
    assert inbox.wait_for(lambda m: _is_type("STATUS")(m) and m.timestamp_s == timestamp_s) is not None
    return sorted(m.device_name for m in inbox.messages if _is_type("TRANSFORM")(m) and m.timestamp_s == timestamp_s)


def test_stp_and_stt_with_a_device_name_control_only_that_device(served):
    server, client, inbox = served
    both = ["InstrumentToUS", "TargetToUS"]
    assert _transforms_of_one_volume(client, inbox, 1.0) == both
    assert _control(client, inbox, "STP", "TRANSFORM", "InstrumentToUS") == 0
    assert _transforms_of_one_volume(client, inbox, 2.0) == ["TargetToUS"]
    assert _control(client, inbox, "STT", "TRANSFORM", "InstrumentToUS") == 0
    assert _transforms_of_one_volume(client, inbox, 3.0) == both
    assert _control(client, inbox, "STP", "TRANSFORM") == 0  # no name: every device
    assert _transforms_of_one_volume(client, inbox, 4.0) == []
    assert _control(client, inbox, "STT", "TRANSFORM", "TargetToUS") == 0  # only that one again
    assert _transforms_of_one_volume(client, inbox, 5.0) == ["TargetToUS"]
    assert _control(client, inbox, "STT", "TRANSFORM") == 0
    assert _transforms_of_one_volume(client, inbox, 6.0) == both
    # a device this server does not send, and IMAGE in listen mode (nothing of it streams): RTS_ error
    assert _control(client, inbox, "STP", "TRANSFORM", "NoSuchTool") == 1
    assert _control(client, inbox, "STP", "IMAGE") == 1
    assert _transforms_of_one_volume(client, inbox, 7.0) == both


def test_stt_and_stp_tdata_control_the_transforms(served):
    """This server sends no TDATA: STT_/STP_TDATA are acknowledged and start/stop the TRANSFORMs."""
    server, client, inbox = served
    assert _control(client, inbox, "STP", "TDATA") == 0
    assert _transforms_of_one_volume(client, inbox, 1.0) == []
    assert _control(client, inbox, "STT", "TDATA", "TargetToUS") == 0
    assert _transforms_of_one_volume(client, inbox, 2.0) == ["TargetToUS"]
    assert not [m for m in inbox.messages if m.type_name == "TDATA"]


def test_flow_state_is_per_connection():
    inbox_a, inbox_b = Inbox(), Inbox()
    with TrackingServer("127.0.0.1", 0, tracker_factory=_trackers) as server:
        a = IgtlClient("127.0.0.1", server.port, on_message=inbox_a)
        b = IgtlClient("127.0.0.1", server.port, on_message=inbox_b)
        try:
            assert a.wait_connected(WAIT_S) and b.wait_connected(WAIT_S)
            assert _control(a, inbox_a, "STP", "TRANSFORM") == 0
            assert _transforms_of_one_volume(a, inbox_a, 1.0) == []
            assert _transforms_of_one_volume(b, inbox_b, 1.0) == ["InstrumentToUS", "TargetToUS"]
        finally:
            a.close()
            b.close()


def test_connect_mode_answers_queries_from_the_sender():
    """Connect mode (``--source igtl://HOST:PORT``): the sender is the server; it queries over the same link."""
    inbox = Inbox()
    connected = threading.Event()
    with IgtlServer("127.0.0.1", 0, on_message=inbox, on_connect=lambda conn: connected.set()) as sender:
        with TrackingServer(source=f"igtl://127.0.0.1:{sender.port}", tracker_factory=_trackers):
            assert connected.wait(WAIT_S)
            conn = sender.connections[0]
            conn.send(_get("STATUS"))
            conn.send(_get("TRANSFORM", "InstrumentToUS"))
            assert inbox.wait_for(_is_null("STATUS")) is not None
            assert inbox.wait_for(_is_null("TRANSFORM", "InstrumentToUS")) is not None
            conn.send(_image(timestamp_s=3.0))
            assert inbox.wait_for(_is_type("STATUS")) is not None
            inbox.take()
            conn.send(_get("TRANSFORM", "InstrumentToUS"))
            got = inbox.wait_for(_is_type("TRANSFORM", "InstrumentToUS"))
            assert got is not None and got.timestamp_s == 3.0
            conn.send(c.QueryMessage(prefix="STP", data_type="TRANSFORM", device_name="TargetToUS",
                                     header_version=2))
            rts = inbox.wait_for(_is_rts("TRANSFORM", "TargetToUS"))
            assert rts is not None and rts.rts_status == 0 and rts.header_version == 2


def test_flow_rules():
    flow = _Flow()
    assert flow.allows("A") and flow.allows("B")
    flow.set("A", False)
    assert not flow.allows("A") and flow.allows("B")
    flow.set("", False)
    assert not flow.allows("A") and not flow.allows("B")
    flow.set("B", True)
    assert not flow.allows("A") and flow.allows("B")
    flow.set("", True)
    assert flow.allows("A") and flow.allows("B") and not flow.exceptions


def test_query_replies_without_a_nameable_type_are_skipped():
    # a GET_ whose data type is itself a query name cannot be answered with a message of that type
    assert TrackingServer.query_replies([], _get("GET_X")) == []
