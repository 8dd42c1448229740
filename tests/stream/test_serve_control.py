"""``echoguide serve`` honours STP_/STT_: a client can stop and restart the poses it receives."""

from __future__ import annotations


from echoguide.stream.codec import QueryMessage, volume_to_image
from echoguide.stream.serve import TrackingServer
from echoguide.stream.transport import IgtlClient
from inbox_support import Inbox


def test_stp_mutes_and_stt_restores_transforms():
    from echoguide.sim import BeatingHeartScene

    vol = BeatingHeartScene(seed=1, duration_s=5.0).simulate(0.2, 0).volume
    inbox = Inbox()
    with TrackingServer("127.0.0.1", 0) as server:
        client = IgtlClient("127.0.0.1", server.port, on_message=inbox)
        try:
            assert client.wait_connected(10.0)
            client.send(QueryMessage(device_name="", prefix="STP", data_type="TRANSFORM"))
            rts = inbox.wait_for(lambda m: isinstance(m, QueryMessage) and m.prefix == "RTS")
            assert rts is not None and rts.data_type == "TRANSFORM" and rts.rts_status == 0
            inbox.clear()
            client.send(volume_to_image(vol))
            assert inbox.wait_for(lambda m: m.TYPE == "STATUS") is not None  # still tracked and answered
            # A volume's TRANSFORMs are posted before its STATUS on the same ordered connection, and the
            # client delivers messages in order: with the STATUS here, any TRANSFORM would be here too.
            assert not [m for m in inbox.messages if m.TYPE == "TRANSFORM"]  # but no poses
            client.send(QueryMessage(device_name="", prefix="STT", data_type="TRANSFORM"))
            assert inbox.wait_for(lambda m: isinstance(m, QueryMessage) and m.prefix == "RTS") is not None
            inbox.clear()
            client.send(volume_to_image(vol))
            assert inbox.wait_for(lambda m: m.TYPE == "TRANSFORM") is not None
            # a type this server never streams: RTS_ with the error status
            inbox.clear()
            client.send(QueryMessage(device_name="", prefix="STT", data_type="POSITION"))
            rts = inbox.wait_for(lambda m: isinstance(m, QueryMessage) and m.prefix == "RTS")
            assert rts is not None and rts.data_type == "POSITION" and rts.rts_status == 1
        finally:
            client.close()
