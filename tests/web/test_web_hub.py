"""LiveHub: latest-value slots, the binary volume message, state validation, settings (no browser, no sockets)."""

import json
import struct
import threading

import numpy as np
import pytest
from echoguide import Volume
from echoguide.render import ultrasound_transfer
from echoguide.web import LiveHub, ViewerSettings, decode_volume, encode_volume
from echoguide.web.hub import DEPTH_MAX_MM, MAGIC


def _vol(frame_index=0, shape=(6, 5, 4)):
    vox = (np.arange(np.prod(shape)) % 251).astype(np.uint8).reshape(shape)
    aff = np.eye(4)
    aff[:3, :3] = np.diag([0.5, 0.6, 0.4])
    aff[:3, 3] = [-1.0, 2.0, 0.2]
    return Volume(vox, aff, timestamp_s=1.25, frame_index=frame_index)


def test_volume_message_round_trip_and_layout():
    v = _vol(3)
    data = encode_volume(v, frame_index=7, acquired_unix_s=100.5, seq=9)
    magic, version, flags, header_length = struct.unpack_from("<4sHHI", data)
    assert (magic, version, flags) == (MAGIC, 1, 0)
    assert header_length % 8 == 0 and len(data) == header_length + v.voxels.size
    header = json.loads(data[12:header_length])
    assert header["shape"] == [6, 5, 4] and header["frame_index"] == 7 and header["seq"] == 9
    assert header["acquired_unix_s"] == 100.5 and header["timestamp_s"] == 1.25
    msg = decode_volume(data)
    np.testing.assert_array_equal(msg.voxels, v.voxels)  # i fastest, C order
    back = msg.to_volume()
    np.testing.assert_allclose(back.us_from_ijk, v.us_from_ijk)
    assert back.frame_index == 7


@pytest.mark.parametrize("mutate, match", [
    (lambda d: b"XXXX" + d[4:], "magic"),
    (lambda d: d[:4] + struct.pack("<H", 2) + d[6:], "version"),
    (lambda d: d[:-1], "payload"),
    (lambda d: d[:8] + struct.pack("<I", 10 ** 9) + d[12:], "header_length"),
    (lambda d: d[:5], "too short"),
])
def test_decode_rejects_malformed(mutate, match):
    with pytest.raises(ValueError, match=match):
        decode_volume(mutate(encode_volume(_vol())))


def test_only_uint8_volumes_are_streamed():
    v = Volume(np.zeros((3, 3, 3), np.float32), np.eye(4))
    with pytest.raises(TypeError, match="uint8"):
        LiveHub().publish_volume(v, frame_index=0)


def test_latest_value_semantics_and_listeners():
    hub = LiveHub()
    seen = []
    hub.add_listener(seen.append)
    assert hub.latest("volume") == (0, None)
    for n in range(5):
        hub.publish_volume(_vol(), frame_index=n)
    seq, data = hub.latest("volume")
    assert seq == 5 and decode_volume(data).frame_index == 4  # only the newest is kept
    hub.publish_state({"frame_index": 4, "instrument": {"tip_mm": np.array([1.0, 2.0, 3.0])}})
    s_seq, state = hub.latest("state")
    assert s_seq == 1 and state["instrument"]["tip_mm"] == [1.0, 2.0, 3.0] and state["seq"] == 1
    hub.publish_metrics({"volume_rate_hz": np.float64(25.0)})
    assert hub.latest("metrics")[1] == {"volume_rate_hz": 25.0}
    assert seen == ["volume"] * 5 + ["state", "metrics"]
    m = hub.hub_metrics()
    assert m["volumes_published"] == 5 and m["volume_message_bytes"] == len(data)


def test_a_failing_listener_does_not_break_the_producer():
    hub = LiveHub()

    def bad(slot):
        raise RuntimeError("boom")

    hub.add_listener(bad)
    assert hub.publish_state({"frame_index": 1}) == 1


def test_concurrent_publishers_keep_sequence_consistent():
    hub = LiveHub()

    def run(offset):
        for n in range(50):
            hub.publish_volume(_vol(), frame_index=offset + n)

    threads = [threading.Thread(target=run, args=(k * 1000,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not any(t.is_alive() for t in threads)
    seq, data = hub.latest("volume")
    assert seq == 200 and decode_volume(data).header["seq"] == 200


@pytest.mark.parametrize("state, exc, match", [
    ({"instrument": {"tip_mm": [1.0, 2.0]}}, ValueError, r"instrument.tip_mm"),
    ({"robot": {"port_mm": [1.0, float("nan"), 2.0]}}, ValueError, r"robot.port_mm"),
    ({"target": "here"}, TypeError, "target"),
    ({"x": object()}, TypeError, "x"),
    ([1, 2], TypeError, "dict"),
    ({"latency_s": {"tracked": float("inf")}}, ValueError, "latency_s.tracked"),
])
def test_state_validation_names_the_key(state, exc, match):
    with pytest.raises(exc, match=match):
        LiveHub().publish_state(state)


def test_settings_defaults_updates_and_errors():
    hub = LiveHub()
    s = hub.settings
    assert s.stereo_mode == "anaglyph" and s.eye_separation_mm == 63.0 and s.viewing_distance_m == 0.5
    np.testing.assert_allclose(s.transfer_lut(), ultrasound_transfer())
    new = hub.update_settings({"stereo_mode": "mono", "overlays": {"port": False}, "tissue_opacity": 0.05})
    assert new.stereo_mode == "mono" and new.overlays["port"] is False and new.overlays["instrument"] is True
    assert hub.settings is new and hub.seq("settings") == 2
    d = new.to_dict()
    assert len(d["transfer_lut"]) == 256 and json.dumps(d)
    np.testing.assert_allclose(d["transfer_lut"], ultrasound_transfer(tissue_opacity=0.05), atol=1e-7)
    for bad, match in [({"stereo_mode": "3d"}, "stereo_mode"), ({"eye_separation_mm": -1}, "eye_separation_mm"),
                       ({"colour": 1}, "unknown settings"), ({"overlays": {"tip": True}}, "unknown overlays"),
                       ({"tissue": [0.8, 0.9]}, "tissue"), ({"viewing_distance_m": "far"}, "viewing_distance_m"),
                       ({"depth_range_mm": [20, 10]}, "near < far"),
                       ({"depth_range_mm": [0, 501]}, r"depth_range_mm\[1\]"),
                       ({"depth_range_mm": [-0.5, 10]}, r"depth_range_mm\[0\]"), ({"depth_range_mm": 5}, "pair"),
                       ({"depth_range_mm": [0, float("nan")]}, r"depth_range_mm\[1\]")]:
        with pytest.raises((TypeError, ValueError), match=match):
            hub.update_settings(bad)
    assert hub.settings is new  # a rejected change leaves the settings as they were
    # the depth range: default clips nothing, a change is kept as a (near, far) pair of floats
    assert new.depth_range_mm == (0.0, DEPTH_MAX_MM) and d["depth_range_mm"] == [0.0, DEPTH_MAX_MM]
    clipped = hub.update_settings({"depth_range_mm": [6, 70.5]})
    assert clipped.depth_range_mm == (6.0, 70.5) and clipped.to_dict()["depth_range_mm"] == [6.0, 70.5]
    with pytest.raises(ValueError):
        ViewerSettings(stereo_mode="top-bottom")
