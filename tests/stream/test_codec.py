"""Codec: CRC, golden byte vectors per message type, v2 metadata, IMAGE details, framing and rejection."""

from __future__ import annotations

import struct
import sys

import numpy as np
import pytest

from echoguide.stream import codec as c
from echoguide.volume import Volume

M = np.array([[0, -1, 0, 10.5], [1, 0, 0, -2.25], [0, 0, 1, 30.0], [0, 0, 0, 1]], float)

# Golden vectors: written once by this encoder and cross-checked byte for byte against pyigtl
# (TRANSFORM v1/v2, IMAGE, STRING in test_interop.py); the header/CRC fields are checked by hand below.
GOLDEN = {
    "transform_v1": (
        c.TransformMessage(matrix=M, device_name="InstrumentToUS", timestamp_s=1700000000.5),
        "00015452414e53464f524d000000496e737472756d656e74546f55530000000000006553f100800000000000000000000030"
        "ee43ac7429c7c489000000003f80000000000000bf800000000000000000000000000000000000003f80000041280000c010"
        "000041f00000"),
    "transform_v2": (
        c.TransformMessage(matrix=M, device_name="TargetToUS", timestamp_s=12.25, header_version=2, message_id=7,
                           metadata={"status": "tracking"}),
        "00025452414e53464f524d000000546172676574546f5553000000000000000000000000000c400000000000000000000054"
        "c9739a219ad4c07d000c000a0000000e00000007000000003f80000000000000bf8000000000000000000000000000000000"
        "00003f80000041280000c010000041f0000000010006000300000008737461747573747261636b696e67"),
    "image_u8": (
        c.ImageMessage(voxels=np.arange(8, dtype=np.uint8).reshape(2, 2, 2), ijk_to_world=np.diag([0.5, 0.25, 2.0, 1]),
                       device_name="Image", timestamp_s=2.0),
        "0001494d41474500000000000000496d616765000000000000000000000000000000000000020000000000000000000000500a"
        "2b3467fbbf60020001010302010002000200023f0000000000000000000000000000003e800000000000000000000000000000"
        "400000003e8000003e0000003f8000000000000000000002000200020001020304050607"),
    "image_u16_big_subvolume": (
        c.ImageMessage(voxels=np.array([[[258, 772]]], dtype=">u2"), ijk_to_world=np.eye(4), coordinate_system="lps",
                       size_xyz=(4, 1, 1), subvolume_offset_xyz=(1, 0, 0), device_name="Sub"),
        "0001494d4147450000000000000053756200000000000000000000000000000000000000000000000000000000000000004c81"
        "5ff60ea8ec73860001010501020004000100013f8000000000000000000000000000003f800000000000000000000000000000"
        "3f8000003fc00000000000000000000000010000000000020001000101020304"),
    "position": (
        c.PositionMessage(position_mm=(1.0, 2.0, 3.0), quaternion=(0.5, 0.5, 0.5, 0.5), device_name="Probe",
                          timestamp_s=0.75),
        "0001504f534954494f4e0000000050726f626500000000000000000000000000000000000000c0000000000000000000001c48"
        "ae23350d8bf4d23f80000040000000404000003f0000003f0000003f0000003f000000"),
    "status": (
        c.StatusMessage(code=4, subcode=1, error_name="TargetLost", status_message="instrument=tracking target=lost",
                        device_name="TrackingStatus", timestamp_s=3.0),
        "0001535441545553000000000000547261636b696e675374617475730000000000000000000300000000000000000000003e7c"
        "c5f3a32cc0f34b000400000000000000015461726765744c6f737400000000000000000000696e737472756d656e743d747261"
        "636b696e67207461726765743d6c6f737400"),
    "string": (
        c.StringMessage(text="hello", device_name="Cmd"),
        "0001535452494e47000000000000436d6400000000000000000000000000000000000000000000000000000000000000000911"
        "bb731ffe0317650003000568656c6c6f"),
    "get_transform": (
        c.QueryMessage(prefix="GET", data_type="TRANSFORM", device_name="Tool"),
        "00014745545f5452414e53464f52546f6f6c00000000000000000000000000000000000000000000000000000000000000000000"
        "000000000000"),
    "rts_tdata": (
        c.QueryMessage(prefix="RTS", data_type="TDATA", body=b"\x01", device_name="Tracker"),
        "00015254535f5444415441000000547261636b6572000000000000000000000000000000000000000000000000000000000142"
        "f0e1eba9ea369301"),
}


def test_crc64_ecma182_check_value():
    assert c.crc64(b"123456789") == 0x6C40DF5F0B497347
    assert c.crc64(b"") == 0
    assert c.crc64(b"\x01") == 0x42F0E1EBA9EA3693  # one bit through MSB-first division gives the polynomial


def test_crc64_matches_bitwise_reference_and_chains():
    def ref(data):  # plain MSB-first CRC-64/ECMA-182
        crc = 0
        for byte in data:
            crc ^= byte << 56
            for _ in range(8):
                crc = ((crc << 1) ^ 0x42F0E1EBA9EA3693) if crc & (1 << 63) else crc << 1
                crc &= (1 << 64) - 1
        return crc
    rng = np.random.default_rng(0)
    data = rng.integers(0, 256, 997, dtype=np.uint8).tobytes()
    assert c.crc64(data) == ref(data)
    assert c.crc64(data[500:], c.crc64(data[:500])) == c.crc64(data)
    assert c.crc64(np.frombuffer(data, np.uint8)) == c.crc64(memoryview(data)) == ref(data)


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_vectors_encode_and_decode(name):
    msg, hexstr = GOLDEN[name]
    golden = bytes.fromhex(hexstr)
    assert c.encode(msg) == golden
    header = c.decode_header(golden)
    assert header.body_size == len(golden) - 58
    assert header.crc == c.crc64(golden[58:])
    back = c.decode(golden)
    assert type(back) is type(msg)
    if name == "image_u16_big_subvolume":  # decoded to native order: re-encodes little-endian
        np.testing.assert_array_equal(back.voxels, [[[258, 772]]])
        assert back.voxels.dtype.isnative and back.subvolume_offset_xyz == (1, 0, 0)
    else:
        assert c.encode(back) == golden  # all golden values are exact in float32


def test_golden_header_fields_by_hand():
    g = bytes.fromhex(GOLDEN["transform_v1"][1])
    assert g[0:2] == b"\x00\x01"
    assert g[2:14] == b"TRANSFORM\0\0\0"
    assert g[14:34] == b"InstrumentToUS" + b"\0" * 6
    assert struct.unpack(">II", g[34:42]) == (1700000000, 0x80000000)  # .5 s = 2**31 / 2**32
    assert struct.unpack(">Q", g[42:50]) == (48,)
    # TRANSFORM: upper 3x4 column by column
    assert struct.unpack(">12f", g[58:]) == (0, 1, 0, -1, 0, 0, 0, 0, 1, 10.5, -2.25, 30.0)
    q = bytes.fromhex(GOLDEN["get_transform"][1])
    assert q[2:14] == b"GET_TRANSFOR" and len(q) == 58


def test_v2_extended_header_metadata_and_message_id():
    msg = GOLDEN["transform_v2"][0]
    b = c.encode(msg)
    ext_size, meta_head, meta_body, mid = struct.unpack(">HHII", b[58:70])
    assert (ext_size, mid) == (12, 7)
    assert meta_head == 2 + 8 and meta_body == len("status") + len("tracking")
    back = c.decode(b)
    assert back.header_version == 2 and back.message_id == 7 and dict(back.metadata) == {"status": "tracking"}
    np.testing.assert_array_equal(back.matrix, M)


def test_v2_reads_extended_header_size_from_field():
    """A future, larger extended header must be skipped by its declared size."""
    content = struct.pack(">12f", 1, 0, 0, 0, 1, 0, 0, 0, 1, 5, 6, 7)
    body = struct.pack(">HHII", 16, 0, 0, 3) + b"\xAA" * 4 + content
    head = struct.pack(">H12s20sIIQQ", 2, b"TRANSFORM", b"X", 0, 0, len(body), c.crc64(body))
    msg = c.decode(head + body)
    assert msg.message_id == 3
    np.testing.assert_array_equal(msg.matrix[:3, 3], [5, 6, 7])


# Header version 2 STATUS without metadata, written field by field from the protocol's header document
# (Documents/Protocol/header.md in github.com/openigtlink/OpenIGTLink, "Extended Header Fields" and
# "Metadata Fields") and its STATUS document: the metadata starts with INDEX_COUNT (uint16), and
# META_HEADER_SIZE, the "Length of Metadata Header", includes it, also with 0 entries -- the reference
# library writes entries * 8 + 2 (igtlMessageBase.cxx, GetMetaDataHeaderSize) and always reads the
# count (UnpackMetaData), so a message without it makes its Unpack read 2 bytes past the body.
V2_STATUS_NO_METADATA = "".join([
    "0002",                                          # V: header version 2
    "535441545553" "000000000000",                   # TYPE "STATUS", NUL-padded to 12 bytes
    "547261636b696e67537461747573" "000000000000",   # DEVICE_NAME "TrackingStatus", NUL-padded to 20
    "00000003" "40000000",                           # TIME_STAMP: 3 s + 2**30 / 2**32 s = 3.25 s
    "0000000000000040",                              # BODY_SIZE 64 = 12 (ext. header) + 50 (content) + 2
    "e4804f800aadd388",                              # CRC-64/ECMA-182 of the 64 body bytes
    "000c" "0002" "00000000" "00000005",             # EXT_HEADER_SIZE 12, META_HEADER_SIZE 2, META_SIZE 0,
                                                     # MSG_ID 5
    "0001" "0000000000000003",                       # STATUS: C = 1 (OK), SUB_CODE = 3
    "4f4b" "000000000000000000000000000000000000",   # ERROR_NAME "OK", NUL-padded to 20 bytes
    "696e737472756d656e743d747261636b696e67" "00",   # MESSAGE "instrument=tracking", NUL-terminated
    "0000",                                          # metadata: INDEX_COUNT 0, no entries
])


def _v2_status_no_metadata():
    return c.StatusMessage(code=1, subcode=3, error_name="OK", status_message="instrument=tracking",
                           device_name="TrackingStatus", timestamp_s=3.25, header_version=2, message_id=5)


def test_v2_status_without_metadata_matches_the_hand_written_spec_vector():
    vector = bytes.fromhex(V2_STATUS_NO_METADATA)
    assert len(vector) == 58 + 64
    assert c.crc64(vector[58:]) == 0xE4804F800AADD388
    assert c.encode(_v2_status_no_metadata()) == vector
    back = c.decode(vector)
    assert back == _v2_status_no_metadata() and dict(back.metadata) == {}


# Header version 2 TRANSFORM with two metadata entries, as echoguide sends poses to a v2 client, written
# field by field from the protocol's header document (Documents/Protocol/header.md: "Extended Header
# Fields", "Metadata Fields"), its transform document (Documents/Protocol/transform.md: the upper 3 rows,
# column by column) and its timestamp document (seconds, then the fraction in units of 2**-32 s).
# META_SIZE counts the keys and values (the metadata body); META_HEADER_SIZE the count and the entry
# headers, INDEX_COUNT * 8 + 2; BODY_SIZE = EXT_HEADER_SIZE + content + META_HEADER_SIZE + META_SIZE.
V2_TRANSFORM_WITH_METADATA = "".join([
    "0002",                                          # V: header version 2
    "5452414e53464f524d000000",                      # TYPE "TRANSFORM", NUL-padded to 12 bytes
    "496e737472756d656e74546f5553" "000000000000",   # DEVICE_NAME "InstrumentToUS", NUL-padded to 20
    "6553f100" "40000000",                           # TIME_STAMP: 1700000000 s + 2**30 / 2**32 s (.25)
    "0000000000000069",                              # BODY_SIZE 105 = 12 + 48 + 18 + 27
    "77308efd9edecdc9",                              # CRC-64/ECMA-182 of the 105 body bytes
    "000c" "0012" "0000001b" "00000003",             # EXT_HEADER_SIZE 12, META_HEADER_SIZE 18, META_SIZE 27,
                                                     # MSG_ID 3
    "00000000" "3f800000" "00000000",                # R11 R21 R31 = 0 1 0   (first column)
    "bf800000" "00000000" "00000000",                # R12 R22 R32 = -1 0 0  (second column)
    "00000000" "00000000" "3f800000",                # R13 R23 R33 = 0 0 1   (third column)
    "41280000" "c0100000" "41f00000",                # TX TY TZ = 10.5 -2.25 30 mm
    "0002",                                          # INDEX_COUNT 2
    "0006" "0003" "00000008",                        # KEY_SIZE 6, VALUE_ENCODING 3 (US-ASCII), VALUE_SIZE 8
    "000b" "0003" "00000002",                        # KEY_SIZE 11, US-ASCII, VALUE_SIZE 2
    "737461747573" "747261636b696e67",               # "status" = "tracking"
    "6672616d655f696e646578" "3132",                 # "frame_index" = "12"
])


def _v2_transform_with_metadata():
    return c.TransformMessage(matrix=M, device_name="InstrumentToUS", timestamp_s=1700000000.25, header_version=2,
                              message_id=3, metadata={"status": "tracking", "frame_index": "12"})


def _crc64_bitwise(data):  # plain MSB-first CRC-64/ECMA-182, independent of echoguide's table-driven one
    crc = 0
    for byte in data:
        crc ^= byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ 0x42F0E1EBA9EA3693) if crc & (1 << 63) else crc << 1
            crc &= (1 << 64) - 1
    return crc


def test_v2_transform_with_metadata_matches_the_hand_written_spec_vector():
    vector = bytes.fromhex(V2_TRANSFORM_WITH_METADATA)
    assert len(vector) == 58 + 105
    assert _crc64_bitwise(vector[58:]) == 0x77308EFD9EDECDC9
    assert c.encode(_v2_transform_with_metadata()) == vector
    back = c.decode(vector)
    assert back == _v2_transform_with_metadata()
    assert dict(back.metadata) == {"status": "tracking", "frame_index": "12"} and back.message_id == 3


@pytest.mark.parametrize("msg", [
    c.TransformMessage(matrix=M, header_version=2), c.StringMessage(text="x", header_version=2),
    c.QueryMessage(prefix="GET", data_type="STATUS", header_version=2),
    c.QueryMessage(prefix="RTS", data_type="TRANSFORM", body=b"\x00", header_version=2),
    c.EmptyMessage(data_type="TRANSFORM", header_version=2),
], ids=lambda m: m.type_name)
def test_v2_without_metadata_always_ends_with_the_entry_count(msg):
    """META_HEADER_SIZE is 2 and the body ends with INDEX_COUNT 0, whatever the type (header.md)."""
    b = c.encode(msg)
    ext_size, meta_head, meta_body, _ = struct.unpack(">HHII", b[58:70])
    content = b"".join(bytes(x) for x in msg._content())
    assert (ext_size, meta_head, meta_body) == (12, 2, 0)
    assert b[-2:] == b"\0\0" and c.decode_header(b).body_size == 12 + len(content) + 2
    assert c.decode(b) == msg


def test_v2_reads_a_metadata_header_without_entry_count_as_no_metadata():
    """The layout echoguide wrote before (META_HEADER_SIZE 0, META_SIZE 0, nothing after the content)."""
    vector = bytes.fromhex(V2_STATUS_NO_METADATA)
    body = vector[58:60] + b"\0\0" + vector[62:-2]  # META_HEADER_SIZE 0 and the count removed
    head = vector[:42] + struct.pack(">QQ", len(body), c.crc64(body))
    assert c.decode(head + body) == _v2_status_no_metadata()


@pytest.mark.parametrize("meta_head, meta_size, tail", [
    (0, 3, b"abc"),                            # metadata values without a metadata header
    (1, 0, b"\0"),                            # a metadata header too short for its count
    (2, 0, b"\0\1"),                          # count 1, no room for its entry
    (10, 0, b"\0\1" + struct.pack(">HHI", 2, 3, 0)),  # an entry whose key is not there
    (2, 5, b"\0\0" + b"extra"),               # count 0 but metadata bytes declared
])
def test_v2_inconsistent_metadata_is_malformed(meta_head, meta_size, tail):
    content = bytes.fromhex(V2_STATUS_NO_METADATA)[70:-2]
    body = struct.pack(">HHII", 12, meta_head, meta_size, 0) + content + tail
    head = struct.pack(">H12s20sIIQQ", 2, b"STATUS", b"S", 0, 0, len(body), c.crc64(body))
    with pytest.raises(c.MalformedMessage):
        c.decode(head + body)


# A null body (the protocol's query document: "If data is not available, a returned message must be null
# body (data size = 0)"), header version 1: the 58-byte header alone, BODY_SIZE 0 and the CRC of no bytes, 0.
V1_NULL_TRANSFORM = "".join([
    "0001",                                          # V: header version 1
    "5452414e53464f524d000000",                      # TYPE "TRANSFORM", NUL-padded to 12 bytes
    "546f6f6c" "00000000000000000000000000000000",   # DEVICE_NAME "Tool", NUL-padded to 20 bytes
    "0000000000000000",                              # TIME_STAMP 0: unused
    "0000000000000000",                              # BODY_SIZE 0
    "0000000000000000",                              # CRC-64 of an empty body
])


def test_null_body_v1_hand_written_vector():
    vector = bytes.fromhex(V1_NULL_TRANSFORM)
    msg = c.EmptyMessage(data_type="TRANSFORM", device_name="Tool")
    assert len(vector) == 58 and c.encode(msg) == vector
    assert c.decode(vector) == msg


def test_null_body_v2_is_the_extended_header_and_an_empty_metadata_table():
    """The content size is BODY_SIZE - (EXT_HEADER_SIZE + metadata) = 0 (header.md, "Body size")."""
    msg = c.EmptyMessage(data_type="STATUS", device_name="TrackingStatus", header_version=2, message_id=9)
    b = c.encode(msg)
    assert b[58:] == struct.pack(">HHII", 12, 2, 0, 9) + b"\0\0"
    assert c.decode_header(b).body_size == 14 and c.decode(b) == msg


@pytest.mark.parametrize("type_name", ["IMAGE", "TRANSFORM", "POSITION", "STATUS", "STRING"])
@pytest.mark.parametrize("version", [1, 2])
def test_every_implemented_type_with_no_content_decodes_to_a_null_body(type_name, version):
    msg = c.EmptyMessage(data_type=type_name, device_name="D", timestamp_s=1.5, header_version=version)
    back = c.decode(c.encode(msg))
    assert isinstance(back, c.EmptyMessage) and back == msg and back.type_name == type_name
    reader = c.MessageReader()
    assert reader.feed(c.encode(msg)) == [msg] and reader.stats.malformed == 0


@pytest.mark.parametrize("bad", ["", "GET_STATUS", "STP_IMAGE", "A" * 13, "TRANS FORM", "TRANSFORM\0"])
def test_null_body_type_name_validated(bad):
    with pytest.raises(ValueError):
        c.EmptyMessage(data_type=bad)


def test_v2_utf8_metadata_round_trip():
    msg = c.StatusMessage(code=1, device_name="S", header_version=2, metadata={"ключ": "värde", "a": ""})
    back = c.decode(c.encode(msg))
    assert dict(back.metadata) == {"ключ": "värde", "a": ""}


def test_query_names_truncated_and_short_forms():
    for wire in (b"GET_TRANSFOR", b"GET_TRANS"):
        head = struct.pack(">H12s20sIIQQ", 1, wire, b"", 0, 0, 0, 0)
        msg = c.decode(head)
        assert isinstance(msg, c.QueryMessage) and (msg.prefix, msg.data_type) == ("GET", "TRANSFORM")
    for wire, dtype in ((b"STT_TDATA", "TDATA"), (b"STP_IMAGE", "IMAGE"), (b"GET_STATUS", "STATUS")):
        head = struct.pack(">H12s20sIIQQ", 1, wire, b"", 0, 0, 0, 0)
        msg = c.decode(head)
        assert msg.data_type == dtype and msg.prefix == wire[:3].decode()
    rts = c.decode(bytes.fromhex(GOLDEN["rts_tdata"][1]))
    assert rts.rts_status == 1


@pytest.mark.parametrize("dtype", ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"])
@pytest.mark.parametrize("order", ["<", ">"])
def test_image_all_scalar_types_both_endians_to_native(dtype, order):
    rng = np.random.default_rng(1)
    native = (rng.normal(0, 50, (3, 4, 5)) if dtype[0] == "f" else rng.integers(0, 100, (3, 4, 5))).astype(dtype)
    wire = native.astype(np.dtype(dtype).newbyteorder(order))
    msg = c.ImageMessage(voxels=wire, ijk_to_world=np.diag([0.5, 0.6, 0.7, 1.0]), device_name="I")
    b = c.encode(msg)
    endian_byte = b[58 + 4]
    if np.dtype(dtype).itemsize > 1:
        assert endian_byte == (1 if order == ">" else 2)
    back = c.decode(b)
    assert back.voxels.dtype == np.dtype(dtype) and back.voxels.dtype.isnative
    np.testing.assert_array_equal(back.voxels, native)


def test_image_native_endian_decode_is_zero_copy():
    data = bytearray(c.encode(c.ImageMessage(voxels=np.arange(60, dtype=np.uint16).reshape(3, 4, 5),
                                             ijk_to_world=np.eye(4))))
    header = c.decode_header(data)
    body = np.frombuffer(data, np.uint8, offset=58)
    msg = c.decode_body(header, body)
    assert np.shares_memory(msg.voxels, body)
    swapped = c.decode(c.encode(c.ImageMessage(voxels=np.arange(60, dtype=">u2").reshape(3, 4, 5),
                                               ijk_to_world=np.eye(4))))
    assert swapped.voxels.dtype.isnative


def test_image_multicomponent():
    vox = np.arange(2 * 3 * 4 * 3, dtype=np.uint8).reshape(2, 3, 4, 3)
    back = c.decode(c.encode(c.ImageMessage(voxels=vox, ijk_to_world=np.eye(4))))
    assert back.components == 3
    np.testing.assert_array_equal(back.voxels, vox)


def test_image_centre_convention_and_geometry_round_trip():
    """The wire carries the centre of the voxel grid; decode recovers the voxel-(0,0,0) origin."""
    vol = Volume.from_spacing(np.zeros((204, 48, 128), np.uint8), (70 / 128, 30 / 48, 80 / 204))
    msg = c.volume_to_image(vol)
    b = c.encode(msg)
    f = struct.unpack(">HBBBBHHH12fHHHHHH", b[58:130])
    np.testing.assert_allclose(f[17:20], vol.center_mm, atol=1e-5)
    assert f[5:8] == (128, 48, 204)
    back = c.image_to_volume(c.decode(b))
    np.testing.assert_allclose(back.us_from_ijk, vol.us_from_ijk, atol=2e-5)


def test_ras_lps_mapping_of_volume():
    rot = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    A = np.eye(4)
    A[:3, :3] = rot * [0.5, 0.75, 1.25]
    A[:3, 3] = [-3.0, 4.0, 2.5]
    vol = Volume(np.zeros((3, 4, 5), np.uint8), A)
    ras = c.volume_to_image(vol, coordinates="ras")
    lps = c.volume_to_image(vol, coordinates="lps")
    # the us frame is an LPS world: "lps" writes its numbers unchanged, "ras" the RAS numbers of the same points
    np.testing.assert_array_equal(lps.ijk_to_world, A)
    np.testing.assert_array_equal(ras.ijk_to_world, np.diag([-1, -1, 1, 1]) @ A)
    assert (ras.coordinate_system, lps.coordinate_system) == ("ras", "lps")
    for m in (ras, lps):
        np.testing.assert_array_equal(c.image_to_volume(m).us_from_ijk, A)  # "header" inverts exactly
    # ignoring the field: an LPS message read as RAS (as 3D Slicer reads it) lands rotated 180 degrees about S
    np.testing.assert_array_equal(c.image_to_volume(lps, coordinates="ras").us_from_ijk, np.diag([-1, -1, 1, 1]) @ A)
    np.testing.assert_array_equal(c.image_to_volume(ras, coordinates="ras").us_from_ijk, A)
    np.testing.assert_array_equal(c.image_to_volume(ras, coordinates="lps").us_from_ijk, ras.ijk_to_world)


def test_image_subvolume_to_volume_position():
    vox = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    msg = c.ImageMessage(voxels=vox, ijk_to_world=np.diag([0.5, 0.5, 0.5, 1.0]), size_xyz=(10, 10, 10),
                         subvolume_offset_xyz=(2, 3, 4), coordinate_system="lps")  # LPS: the us frame's numbers
    back = c.decode(c.encode(msg))
    assert back.is_subvolume and back.size_xyz == (10, 10, 10) and back.subvolume_offset_xyz == (2, 3, 4)
    vol = c.image_to_volume(back)
    np.testing.assert_array_equal(vol.voxels, vox)
    np.testing.assert_allclose(vol.origin_mm, [1.0, 1.5, 2.0])


def test_left_handed_image_becomes_right_handed_volume_at_same_points():
    m = np.diag([1.0, 1.0, -2.0, 1.0])
    vox = np.arange(3 * 2 * 2, dtype=np.uint8).reshape(3, 2, 2)
    vol = c.image_to_volume(c.ImageMessage(voxels=vox, ijk_to_world=m, coordinate_system="ras"))
    assert np.linalg.det(vol.us_from_ijk[:3, :3]) > 0
    # voxel value at world z = -4 (k = 2 in the message) must be the same in the volume
    k = vol.ijk_from_us_points([0.0, 0.0, -4.0])[2]
    assert vol.voxels[int(round(k)), 0, 0] == vox[2, 0, 0]


def test_position_short_forms():
    for n, expect_q in ((12, (1, 0, 0, 0)), (24, (np.sqrt(1 - 0.25 - 0.25), 0.5, 0.5, 0.0))):
        content = struct.pack(">7f", 1, 2, 3, 0.5, 0.5, 0.0, 0.0)[:n]
        head = struct.pack(">H12s20sIIQQ", 1, b"POSITION", b"P", 0, 0, n, c.crc64(content))
        msg = c.decode(head + content)
        np.testing.assert_allclose(msg.quaternion, expect_q, atol=1e-7)
        np.testing.assert_array_equal(msg.position_mm, [1, 2, 3])


def test_bad_crc_raises_and_zero_crc_switch():
    g = bytearray(bytes.fromhex(GOLDEN["transform_v1"][1]))
    g[-1] ^= 1
    with pytest.raises(c.CrcError):
        c.decode(bytes(g))
    zero = bytearray(g)
    zero[50:58] = b"\0" * 8
    with pytest.raises(c.CrcError):
        c.decode(bytes(zero))
    assert isinstance(c.decode(bytes(zero), accept_zero_crc=True), c.TransformMessage)


@pytest.mark.parametrize("mutate, error", [
    (lambda b: b[:58 + 20], c.MalformedMessage),                       # truncated body (decode of a whole message)
    (lambda b: b"\x00\x03" + b[2:], c.ProtocolError),                  # unknown header version
    (lambda b: b[:2] + b"TRANS\x01ORM\0\0\0" + b[14:], c.ProtocolError),  # non-printable type name
])
def test_decode_rejects(mutate, error):
    with pytest.raises(error):
        c.decode(mutate(bytes.fromhex(GOLDEN["transform_v1"][1])))


def _image_with_header_fields(**override):
    fields = dict(version=1, comps=1, stype=3, endian=2, coord=1, size=(2, 2, 2), offset=(0, 0, 0), sub=(2, 2, 2))
    fields.update(override)
    head = struct.pack(">HBBBBHHH12fHHHHHH", fields["version"], fields["comps"], fields["stype"], fields["endian"],
                       fields["coord"], *fields["size"], 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, *fields["offset"],
                       *fields["sub"])
    return head + bytes(override.get("data_len", 8))


@pytest.mark.parametrize("override", [
    dict(data_len=7), dict(data_len=9), dict(stype=8), dict(stype=3, comps=2), dict(endian=3), dict(coord=0),
    dict(size=(0, 2, 2)), dict(offset=(1, 0, 0)), dict(version=2), dict(sub=(2, 2, 1)), dict(stype=5),
])
def test_image_inconsistent_sizes_are_malformed(override):
    content = _image_with_header_fields(**override)
    head = struct.pack(">H12s20sIIQQ", 1, b"IMAGE", b"I", 0, 0, len(content), c.crc64(content))
    with pytest.raises(c.MalformedMessage):
        c.decode(head + content)


def test_size_cap_checked_before_allocation():
    head = struct.pack(">H12s20sIIQQ", 1, b"IMAGE", b"I", 0, 0, 2**62, 0)
    reader = c.MessageReader(max_body_bytes=1 << 20)
    with pytest.raises(c.MessageTooLarge):
        reader.feed(head)
    assert reader.stats.largest_allocation_bytes == 0
    assert c.DEFAULT_MAX_BODY_BYTES >= 512**3 * 2 + c.IMAGE_HEADER_SIZE


def test_reader_frames_byte_by_byte_skips_unknown_and_counts_bad_crc():
    msgs = [GOLDEN[k][0] for k in ("image_u8", "transform_v2", "status", "string", "position")]
    unknown_body = b"\x07" * 100_000
    unknown = struct.pack(">H12s20sIIQQ", 1, b"FANCYTYPE", b"U", 0, 0, len(unknown_body),
                          c.crc64(unknown_body)) + unknown_body
    bad = bytearray(c.encode(GOLDEN["transform_v1"][0]))
    bad[-3] ^= 0xFF
    stream = c.encode(msgs[0]) + unknown + c.encode(msgs[1]) + bytes(bad) + b"".join(c.encode(m) for m in msgs[2:])
    reader = c.MessageReader()
    out = []
    for i in range(len(stream)):
        out += reader.feed(stream[i:i + 1])
    assert [type(m) for m in out] == [type(m) for m in msgs]
    assert reader.stats.crc_errors == 1 and reader.stats.unknown_skipped == 1
    assert reader.stats.largest_allocation_bytes < 1000  # the unknown body went to the scratch buffer
    assert not reader.in_message
    # the same stream in one chunk
    assert len(c.MessageReader().feed(stream)) == len(msgs)


def test_reader_malformed_body_keeps_framing():
    content = _image_with_header_fields(data_len=7)
    bad = struct.pack(">H12s20sIIQQ", 1, b"IMAGE", b"I", 0, 0, len(content), c.crc64(content)) + content
    reader = c.MessageReader()
    out = reader.feed(bad + c.encode(GOLDEN["string"][0]))
    assert len(out) == 1 and out[0].text == "hello" and reader.stats.malformed == 1


def test_message_validation_errors_are_clear():
    with pytest.raises(ValueError, match="device_name"):
        c.TransformMessage(matrix=np.eye(4), device_name="x" * 21)
    with pytest.raises(ValueError, match="last row"):
        c.TransformMessage(matrix=np.ones((4, 4)))
    with pytest.raises(ValueError, match="timestamp_s"):
        c.StatusMessage(timestamp_s=-1.0)
    with pytest.raises(ValueError, match="subvolume"):
        c.ImageMessage(voxels=np.zeros((2, 2, 2), np.uint8), ijk_to_world=np.eye(4), size_xyz=(1, 2, 2))
    with pytest.raises(ValueError, match="scalar type"):
        c.ImageMessage(voxels=np.zeros((2, 2, 2), np.int64), ijk_to_world=np.eye(4))


def test_native_byte_order_assumption_documented():
    assert sys.byteorder in ("little", "big")
