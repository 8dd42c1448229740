"""Interoperability with pyigtl (an implementation nobody here wrote), both directions, and live."""

from __future__ import annotations

import numpy as np
import pytest

from echoguide.stream import codec as c
from echoguide.stream.serve import TrackingServer
from echoguide.volume import Volume

pyigtl = pytest.importorskip("pyigtl")
from pyigtl.messages import MessageBase  # noqa: E402


def _pyigtl_decode(data: bytes):
    fields = MessageBase.parse_header(data[:58])
    msg = MessageBase.create_message(fields["message_type"])
    msg.unpack(fields, data[58:])
    return msg


def _oblique_matrix():
    t = np.radians(25.0)
    rot = np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
    m = np.eye(4)
    m[:3, :3] = rot * [0.55, 0.625, 0.39]
    m[:3, 3] = [-35.0, -15.0, 0.2]
    return m


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32, np.int32])
@pytest.mark.parametrize("world", ["lps", "ras"])
def test_pyigtl_image_decodes_exactly(dtype, world):
    rng = np.random.default_rng(3)
    vox = rng.integers(0, 200, (7, 5, 6)).astype(dtype)
    m = _oblique_matrix()
    data = pyigtl.ImageMessage(vox, ijk_to_world_matrix=m, world_coordinate_system=world, timestamp=1234.5,
                               device_name="Scanner").pack()
    msg = c.decode(data)
    assert isinstance(msg, c.ImageMessage) and msg.device_name == "Scanner" and msg.coordinate_system == world
    assert msg.timestamp_s == pytest.approx(1234.5, abs=1e-9)
    np.testing.assert_array_equal(msg.voxels, vox)
    assert msg.voxels.dtype == np.dtype(dtype)
    ref = _pyigtl_decode(data)  # pyigtl's own reading of its geometry
    np.testing.assert_allclose(msg.ijk_to_world, ref.ijk_to_world_matrix, rtol=0, atol=1e-12)
    np.testing.assert_allclose(msg.ijk_to_world, m, atol=1e-5)  # float32 on the wire
    if dtype in (np.uint8, np.uint16, np.int16, np.float32):
        vol = c.image_to_volume(msg)
        expected = m if world == "lps" else np.diag([-1.0, -1.0, 1.0, 1.0]) @ m  # the us frame is LPS
        np.testing.assert_allclose(vol.us_from_ijk, expected, atol=1e-5)
        np.testing.assert_array_equal(vol.voxels, vox)


@pytest.mark.parametrize("coordinates", ["ras", "lps"])
def test_echoguide_image_decodes_exactly_in_pyigtl(coordinates):
    rng = np.random.default_rng(4)
    m = _oblique_matrix()
    vol = Volume(rng.integers(0, 255, (9, 4, 6), dtype=np.uint8), m, timestamp_s=77.25)
    data = c.encode(c.volume_to_image(vol, device_name="Image", coordinates=coordinates))
    ref = _pyigtl_decode(data)
    assert ref.device_name == "Image" and ref.world_coordinate_system == coordinates
    assert ref.timestamp == pytest.approx(77.25, abs=1e-9)
    np.testing.assert_array_equal(ref.image, vol.voxels)
    expected = m if coordinates == "lps" else np.diag([-1.0, -1.0, 1.0, 1.0]) @ m  # "ras" sends RAS numbers
    np.testing.assert_allclose(ref.ijk_to_world_matrix, expected, atol=1e-5)


def test_echoguide_uint16_and_v2_image_in_pyigtl():
    vox = np.arange(3 * 4 * 5, dtype=np.uint16).reshape(3, 4, 5) * 1000
    data = c.encode(c.ImageMessage(voxels=vox, ijk_to_world=np.eye(4), header_version=2, metadata={"k": "v"}))
    ref = _pyigtl_decode(data)
    np.testing.assert_array_equal(ref.image, vox)
    assert ref.metadata == {"k": "v"}


@pytest.mark.parametrize("version", [1, 2])
def test_transform_both_directions(version):
    m = _oblique_matrix()
    m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0)
    ours = c.encode(c.TransformMessage(matrix=m, device_name="InstrumentToUS", timestamp_s=5.5,
                                       header_version=version, metadata={"a": "b"} if version == 2 else {}))
    ref = _pyigtl_decode(ours)
    np.testing.assert_array_equal(ref.matrix, m.astype(np.float32).astype(np.float64))
    assert ref.device_name == "InstrumentToUS"
    p = pyigtl.TransformMessage(m, timestamp=5.5, device_name="InstrumentToUS")
    p.header_version = version
    if version == 2:
        p.metadata = {"a": "b"}
    assert p.pack() == ours  # byte-identical
    back = c.decode(p.pack())
    np.testing.assert_array_equal(back.matrix, m.astype(np.float32).astype(np.float64))


def test_string_both_directions():
    ours = c.encode(c.StringMessage(text="hello Slicer", device_name="Cmd", timestamp_s=1.0))
    assert _pyigtl_decode(ours).string == "hello Slicer"
    assert c.decode(pyigtl.StringMessage("from pyigtl", timestamp=1.0, device_name="C").pack()).text == "from pyigtl"


def test_golden_vectors_match_pyigtl_bytes():
    from test_codec import GOLDEN, M

    assert pyigtl.TransformMessage(M, timestamp=1700000000.5, device_name="InstrumentToUS").pack() == \
        bytes.fromhex(GOLDEN["transform_v1"][1])
    img = pyigtl.ImageMessage(np.arange(8, dtype=np.uint8).reshape(2, 2, 2),
                              ijk_to_world_matrix=np.diag([0.5, 0.25, 2.0, 1.0]), world_coordinate_system="ras",
                              timestamp=2.0, device_name="Image")
    assert img.pack() == bytes.fromhex(GOLDEN["image_u8"][1])
    assert pyigtl.StringMessage("hello", timestamp=0, device_name="Cmd").pack() == bytes.fromhex(GOLDEN["string"][1])


class _ContentOf(MessageBase):
    """pyigtl's generic reading of any message: header, extended header and metadata; the content kept raw."""

    def _unpack_content(self, content):
        self.content = bytes(content)


def test_pyigtl_reads_the_hand_written_v2_status_vector():
    """pyigtl has no STATUS class; its MessageBase splits off the extended header and metadata by their sizes."""
    from test_codec import V2_STATUS_NO_METADATA

    vector = bytes.fromhex(V2_STATUS_NO_METADATA)
    msg = _ContentOf()
    msg.unpack(MessageBase.parse_header(vector[:58]), vector[58:])
    assert (msg.header_version, msg.message_id, msg.metadata) == (2, 5, {})
    assert msg.device_name == "TrackingStatus" and msg.timestamp == pytest.approx(3.25)
    assert msg.content == vector[70:-2]  # the 50 STATUS bytes, without the 2-byte entry count


def test_pyigtl_reads_the_hand_written_v2_transform_vector_with_metadata():
    """pyigtl's TransformMessage reads the spec vector: matrix, message id and both metadata entries."""
    from test_codec import M, V2_TRANSFORM_WITH_METADATA

    vector = bytes.fromhex(V2_TRANSFORM_WITH_METADATA)
    msg = pyigtl.TransformMessage()
    msg.unpack(MessageBase.parse_header(vector[:58]), vector[58:])
    assert (msg.header_version, msg.message_id) == (2, 3)
    assert msg.metadata == {"status": "tracking", "frame_index": "12"}
    assert msg.device_name == "InstrumentToUS" and msg.timestamp == pytest.approx(1700000000.25, abs=1e-6)
    np.testing.assert_array_equal(msg.matrix, M)


def test_v2_without_metadata_is_byte_identical_to_pyigtl():
    """pyigtl, written independently, also writes INDEX_COUNT 0 and META_HEADER_SIZE 2 for no metadata."""
    p = pyigtl.StringMessage("hello Slicer", timestamp=1.0, device_name="Cmd")
    p.header_version = 2
    ours = c.StringMessage(text="hello Slicer", device_name="Cmd", timestamp_s=1.0, header_version=2)
    assert c.encode(ours) == p.pack()
    assert c.decode(p.pack()) == ours
    t = pyigtl.TransformMessage(np.eye(4), timestamp=2.0, device_name="InstrumentToUS")
    t.header_version = 2
    assert c.encode(c.TransformMessage(matrix=np.eye(4), device_name="InstrumentToUS", timestamp_s=2.0,
                                       header_version=2)) == t.pack()
    assert _pyigtl_decode(t.pack()).metadata == {}


def test_pyigtl_client_receives_live_poses_from_tracking_server():
    """pyigtl streams simulated volumes to the tracking server and receives TRANSFORMs back."""
    from echoguide.sim import BeatingHeartScene

    scene = BeatingHeartScene(seed=1)
    with TrackingServer("127.0.0.1", 0) as server:
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", server.port)
        try:
            got = {}
            for n in range(6):
                sim = scene.simulate(0.04 * n, n)
                vol = sim.volume
                client.send_message(pyigtl.ImageMessage(np.asarray(vol.voxels), ijk_to_world_matrix=vol.us_from_ijk,
                                                        world_coordinate_system="ras", timestamp=vol.timestamp_s + 1,
                                                        device_name="Image"), wait=True)
                msg = client.wait_for_message("InstrumentToUS", timeout=20)
                assert msg is not None, "no InstrumentToUS pose within 20 s"
                got[n] = (msg, sim.truth)
        finally:
            client.stop()
    assert server.stats.volumes_tracked >= 6
    for n, (msg, truth) in got.items():
        assert msg.timestamp == pytest.approx(0.04 * n + 1, abs=1e-6)  # the pose carries its volume's time
        tip = msg.matrix[:3, 3]
        assert np.linalg.norm(tip - truth.instrument_tip_mm) < 3.0, (n, tip, truth.instrument_tip_mm)
        assert abs(np.linalg.det(msg.matrix[:3, :3]) - 1.0) < 1e-4
