"""OpenIGTLink codec: bytes <-> message objects, no sockets.

Wire format (OpenIGTLink protocol, header versions 1 and 2)
-----------------------------------------------------------
Every message is a 58-byte big-endian header followed by a body::

    version u16 | type char[12] | device name char[20] | timestamp u64 | body size u64 | CRC u64

The timestamp is seconds (u32) and a binary fraction of a second (u32,
``frac / 2**32``). The CRC is CRC-64/ECMA-182 (polynomial
``0x42F0E1EBA9EA3693``, MSB-first, init 0, no final xor) over the whole body;
``crc64(b"123456789") == 0x6C40DF5F0B497347``.

Header version 2 bodies start with an extended header (``size u16`` -- read
from the field, at least 12 --, ``metadata header size u16``, ``metadata size
u32``, ``message id u32``), then the content, then the metadata at the very
end: the metadata header -- ``INDEX_COUNT u16`` and per entry ``key size u16,
value encoding u16, value size u32`` -- followed by the keys and values.
The metadata header size covers the 2-byte entry count, so a message without
metadata still ends with ``00 00`` and declares a metadata header size of 2:
the protocol's header document lists ``INDEX_COUNT`` as the first field of the
metadata, and the reference library (``igtlMessageBase.cxx``:
``GetMetaDataHeaderSize`` returns ``entries * 8 + 2``, ``PackMetaData``
always writes the count, ``UnpackMetaData`` always reads it) writes and reads
it unconditionally. That is the layout written here; on receipt, a metadata
header size of 0 with a metadata size of 0 (no table at all, as echoguide
wrote before) is read as no metadata too.

A message may have a null body (no content: body size 0 in header version 1;
in version 2 only the extended header and the metadata). The query document
requires it as the answer to a ``GET_`` when no data is available; it
decodes to :class:`EmptyMessage` for the types implemented here.

Content formats implemented here: IMAGE (72-byte image header, then the voxels
of the (sub)volume, i fastest), TRANSFORM (12 float32: the upper 3x4 matrix
column by column), POSITION (position and quaternion ``ox oy oz w``), STATUS,
STRING, the query messages ``GET_``/``STT_``/``STP_``/``RTS_``, and a null
body of any type (:class:`EmptyMessage`). Any other
type decodes to :class:`UnknownMessage` (raw body kept) and is skipped by
:class:`MessageReader` without losing the framing.

Why a hand-written codec rather than pyigtl at runtime
------------------------------------------------------
This is the real-time, untrusted-input edge of a surgical system: the body is
received straight into one buffer allocated at its declared size (after the
size cap is checked) and voxels are returned as zero-copy numpy views of it;
the CRC is computed by a C library over that buffer; every length field is
validated before it is used, and nothing here can raise anything but
:class:`IgtlError`. pyigtl (used in the tests as the independent reference
implementation) concatenates bytes, computes the CRC in pure Python (crcmod,
~4 ms per default volume), raises arbitrary exceptions on malformed input and
does not support subvolumes.

Geometry
--------
:class:`ImageMessage` stores ``ijk_to_world``: the 4x4 affine from the voxel
*centre* index ``(i, j, k)`` of the full image to world millimetres in the
numbers written on the wire. On the wire the upper 3x3 columns are the axis
vectors scaled by the spacing, and the translation is the image *centre*,
``ijk_to_world @ ((size - 1) / 2)`` (the convention of 3D Slicer's
OpenIGTLinkIF and of pyigtl). The ``coordinate_system`` field says whether the
numbers are RAS or LPS; Slicer ignores it and reads every IMAGE matrix as RAS
(``igtlioImageConverter``: the matrix becomes the volume's IJK-to-RAS).

Coordinates: one convention end to end
--------------------------------------
echoguide's us frame *is* an LPS world: :mod:`echoguide.io` writes it as a
NRRD's ``left-posterior-superior`` space unchanged, and on the wire

- ``coordinates="ras"`` (the default everywhere) writes RAS numbers,
  ``x`` and ``y`` negated (``wire_from_us = LPS_FROM_RAS``), labelled RAS;
- ``coordinates="lps"`` writes the us numbers unchanged, labelled LPS.

Both labels are true, so a receiver that honours the coordinate field
(:func:`image_to_volume` with ``coordinates="header"``) recovers the same us
frame from either, and one that reads everything as RAS (3D Slicer) places a
``"ras"`` stream exactly where it places the recording of the same volumes
loaded from disk, and where it places that recording's playback
(``echoguide serve --source FILE.seq.nrrd``). A recording of an RAS sender
whose voxel (0, 0, 0) is at RAS (10, 20, 30) therefore says ``space origin:
(-10,-20,30)`` under ``space: left-posterior-superior``: the same point.
(RAS and LPS differ by a rotation of 180 degrees about S, so the frames stay
right-handed.)
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import struct
import sys
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from echoguide.stream._crc import crc64

logger = logging.getLogger(__name__)

__all__ = [
    "HEADER_SIZE", "IMAGE_HEADER_SIZE", "DEFAULT_PORT", "DEFAULT_MAX_BODY_BYTES", "SCALAR_TYPES",
    "IgtlError", "ProtocolError", "MessageTooLarge", "CrcError", "MalformedMessage",
    "StatusCode", "Header", "Message", "ImageMessage", "TransformMessage", "PositionMessage",
    "StatusMessage", "StringMessage", "QueryMessage", "EmptyMessage", "UnknownMessage",
    "encode", "encode_buffers", "decode", "decode_header", "decode_body", "MessageReader", "ReaderStats",
    "crc64", "volume_to_image", "image_to_volume", "LPS_FROM_RAS",
]

#: Size of the fixed message header.
HEADER_SIZE = 58
#: Size of the IMAGE content header.
IMAGE_HEADER_SIZE = 72
#: Minimum (and current) size of the version-2 extended header.
EXT_HEADER_SIZE = 12
#: The OpenIGTLink default TCP port.
DEFAULT_PORT = 18944
#: Default cap on a message body: a 512^3 uint16 volume plus 1 MiB for headers and metadata.
DEFAULT_MAX_BODY_BYTES = 512**3 * 2 + 2**20

#: OpenIGTLink scalar type codes and their numpy types.
SCALAR_TYPES = {2: np.dtype("i1"), 3: np.dtype("u1"), 4: np.dtype("i2"), 5: np.dtype("u2"),
                6: np.dtype("i4"), 7: np.dtype("u4"), 10: np.dtype("f4"), 11: np.dtype("f8")}
_SCALAR_CODES = {dt.newbyteorder("=").str[1:]: code for code, dt in SCALAR_TYPES.items()}

#: Sign flips between RAS and LPS coordinates (its own inverse).
LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])

_HEADER = struct.Struct(">H12s20sIIQQ")
_HEADER_NOCRC = struct.Struct(">H12s20sIIQ")
_EXT = struct.Struct(">HHII")
_META_ENTRY = struct.Struct(">HHI")
_MAX_META_ENTRIES = (0xFFFF - 2) // _META_ENTRY.size
_IMAGE = struct.Struct(">HBBBBHHH12fHHHHHH")
_TRANSFORM = struct.Struct(">12f")
_STATUS_HEAD = struct.Struct(">Hq20s")
_STRING_HEAD = struct.Struct(">HH")
assert _HEADER.size == HEADER_SIZE and _IMAGE.size == IMAGE_HEADER_SIZE

_NATIVE_LITTLE = sys.byteorder == "little"
_ENDIAN_BIG, _ENDIAN_LITTLE = 1, 2
_COORD_CODES = {"ras": 1, "lps": 2}
_MIB_ASCII, _MIB_LATIN1, _MIB_UTF8 = 3, 4, 106
_QUERY_PREFIXES = ("GET", "STT", "STP", "RTS")
# Data types a query may name (protocol v2/v3); used to resolve names truncated to the 12-char type field.
_KNOWN_DATA_TYPES = ("IMAGE", "TRANSFORM", "POSITION", "STATUS", "STRING", "CAPABIL", "CAPABILITY", "TDATA",
                     "QTDATA", "QTRANS", "POINT", "TRAJ", "IMGMETA", "LBMETA", "COLORT", "NDARRAY", "POLYDATA",
                     "SENSOR", "BIND", "COMMAND", "VIDEO", "VIDEOMETA")


# ==========================================================================
# errors
# ==========================================================================


class IgtlError(ValueError):
    """A message cannot be encoded or decoded."""


class ProtocolError(IgtlError):
    """The byte stream cannot be framed any more (bad header); the connection must be closed."""


class MessageTooLarge(ProtocolError):
    """A header declares a body larger than the configured cap (checked before allocating).

    Attributes ``header_version``, ``type_name``, ``device_name``,
    ``body_size`` and ``max_body_bytes`` describe the refused message (the
    header is intact), so that the peer can be told why.
    """

    def __init__(self, message, *, header_version=1, type_name="", device_name="", body_size=0,
                 max_body_bytes=0):
        super().__init__(message)
        self.header_version = header_version
        self.type_name = type_name
        self.device_name = device_name
        self.body_size = body_size
        self.max_body_bytes = max_body_bytes


class CrcError(IgtlError):
    """The body's CRC-64 does not match the header; the message is dropped, the framing is intact."""


class MalformedMessage(IgtlError):
    """The body of a well-framed message is inconsistent; the message is dropped, the framing is intact."""


class StatusCode(enum.IntEnum):
    """STATUS codes of the OpenIGTLink specification."""

    INVALID = 0
    OK = 1
    UNKNOWN_ERROR = 2
    PANIC = 3
    NOT_FOUND = 4
    ACCESS_DENIED = 5
    BUSY = 6
    TIME_OUT = 7
    OVERFLOW = 8
    CHECKSUM_ERROR = 9
    CONFIG_ERROR = 10
    RESOURCE_ERROR = 11
    UNKNOWN_INSTRUCTION = 12
    NOT_READY = 13
    MANUAL_MODE = 14
    DISABLED = 15
    NOT_PRESENT = 16
    UNKNOWN_VERSION = 17
    HARDWARE_FAILURE = 18
    SHUTTING_DOWN = 19


# ==========================================================================
# header
# ==========================================================================


@dataclass(frozen=True)
class Header:
    """A decoded 58-byte message header.

    ``timestamp_s`` is ``seconds + fraction / 2**32``; 0 means unused.
    """

    version: int
    type_name: str
    device_name: str
    timestamp_s: float
    body_size: int
    crc: int


def _check_name(value, name, limit):
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a str, got {type(value).__name__}")
    raw = value.encode("utf-8")
    if len(raw) > limit:
        raise ValueError(f"{name} must be at most {limit} bytes in UTF-8, got {len(raw)} ({value!r})")
    if b"\0" in raw:
        raise ValueError(f"{name} must not contain NUL characters")
    return raw


def _timestamp_fields(t):
    if t == 0.0:
        return 0, 0
    sec = math.floor(t)
    frac = int(round((t - sec) * 4294967296.0))
    if frac >= 4294967296:
        sec, frac = sec + 1, 0
    if sec >= 2**32:
        raise ValueError(f"timestamp_s must be below 2**32 s, got {t}")
    return int(sec), frac


def _decode_name(raw, what):
    raw = raw.split(b"\0", 1)[0]
    return raw.decode("utf-8", "replace")


def decode_header(data, *, max_body_bytes=DEFAULT_MAX_BODY_BYTES) -> Header:
    """Decode and validate a 58-byte header.

    Parameters
    ----------
    data : bytes-like
        At least :data:`HEADER_SIZE` bytes; only the first 58 are read.
    max_body_bytes : int
        Cap on the declared body size.

    Raises
    ------
    ProtocolError
        Unsupported version, a type name that is not printable ASCII, or
        (:class:`MessageTooLarge`) a body size above the cap.
    """
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"a header needs {HEADER_SIZE} bytes, got {len(data)}")
    version, type_raw, device_raw, sec, frac, body_size, crc = _HEADER.unpack_from(data, 0)
    if version not in (1, 2):
        raise ProtocolError(f"unsupported header version {version} (supported: 1, 2)")
    type_raw = type_raw.split(b"\0", 1)[0]
    if not type_raw or any(c < 0x21 or c > 0x7E for c in type_raw):
        raise ProtocolError(f"message type {type_raw!r} is not a printable ASCII name")
    if body_size > max_body_bytes:
        raise MessageTooLarge(f"{type_raw.decode('ascii')} message declares a body of {body_size} bytes, "
                              f"more than the cap of {max_body_bytes} bytes", header_version=version,
                              type_name=type_raw.decode("ascii"), device_name=_decode_name(device_raw, "device name"),
                              body_size=body_size, max_body_bytes=max_body_bytes)
    return Header(version, type_raw.decode("ascii"), _decode_name(device_raw, "device name"),
                  sec + frac / 4294967296.0, body_size, crc)


# ==========================================================================
# messages
# ==========================================================================


def _freeze_metadata(metadata):
    if metadata is None:
        return types.MappingProxyType({})
    if not isinstance(metadata, Mapping):
        raise TypeError(f"metadata must be a mapping of str to str, got {type(metadata).__name__}")
    out = {}
    for k, v in metadata.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise TypeError(f"metadata keys and values must be str, got {k!r}: {v!r}")
        if len(k.encode("utf-8")) > 0xFFFF:
            raise ValueError(f"metadata key {k[:20]!r}... is longer than 65535 bytes")
        out[k] = v
    if len(out) > _MAX_META_ENTRIES:
        raise ValueError(f"metadata has more than {_MAX_META_ENTRIES} entries (the metadata header size, "
                         "2 + 8 per entry, is a u16)")
    return types.MappingProxyType(out)


def _readonly(arr):
    view = arr.view()
    view.flags.writeable = False
    return view


def _as_affine(value, name):
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a 4x4 array of real numbers") from exc
    if m.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} must be finite")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    return _readonly(m)


def _as_vector(value, name, n):
    try:
        v = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be {n} real numbers") from exc
    if v.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite")
    return _readonly(v)


def _uint_tuple(value, name, limit=0xFFFF):
    try:
        t = tuple(int(x) for x in value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be 3 integers") from exc
    if len(t) != 3 or any(x < 0 or x > limit for x in t):
        raise ValueError(f"{name} must be 3 integers in [0, {limit}], got {value!r}")
    return t


@dataclass(frozen=True, kw_only=True)
class Message:
    """Fields every OpenIGTLink message has.

    Parameters
    ----------
    device_name : str
        At most 20 bytes (UTF-8; ASCII recommended).
    timestamp_s : float
        Seconds (Unix time or any epoch), ``0 <= t < 2**32``; 0 means unused.
    header_version : {1, 2}
        2 adds the extended header, the message id and metadata.
    message_id : int
        u32, header version 2 only.
    metadata : mapping of str to str
        Header version 2 only (ignored, with a warning, when encoding version 1).
    """

    TYPE: ClassVar[str] = ""

    device_name: str = ""
    timestamp_s: float = 0.0
    header_version: int = 1
    message_id: int = 0
    metadata: Mapping = field(default_factory=dict)

    def __post_init__(self):
        _check_name(self.device_name, "device_name", 20)
        t = self.timestamp_s
        if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)):
            raise TypeError(f"timestamp_s must be a real number, got {type(t).__name__}")
        t = float(t)
        if not (math.isfinite(t) and 0.0 <= t < 2.0**32):
            raise ValueError(f"timestamp_s must be finite and in [0, 2**32), got {t}")
        object.__setattr__(self, "timestamp_s", t)
        if self.header_version not in (1, 2):
            raise ValueError(f"header_version must be 1 or 2, got {self.header_version!r}")
        if not (isinstance(self.message_id, int) and 0 <= self.message_id < 2**32):
            raise ValueError(f"message_id must be an int in [0, 2**32), got {self.message_id!r}")
        object.__setattr__(self, "metadata", _freeze_metadata(self.metadata))

    @property
    def type_name(self) -> str:
        """The 12-character wire type name."""
        return self.TYPE

    def _content(self) -> list:
        """Content as a list of bytes-like buffers (no extended header, no metadata)."""
        return []


@dataclass(frozen=True, kw_only=True, eq=False)
class ImageMessage(Message):
    """IMAGE: a 3-D (optionally multi-component) image and its geometry.

    Parameters
    ----------
    voxels : ndarray, shape (nz, ny, nx) or (nz, ny, nx, c)
        The transmitted (sub)volume, i fastest. Any byte order of a supported
        scalar type (int8/16/32, uint8/16/32, float32/64); decoded messages
        hold native-order arrays, zero-copy views of the receive buffer when
        the data endian is native.
    ijk_to_world : (4, 4) array_like
        Full-image voxel-centre index ``(i, j, k, 1)`` to wire-world mm.
    coordinate_system : {"ras", "lps"}
        What the wire numbers are (the header's coordinate field).
    size_xyz : 3 ints, optional
        Full image size; default: the voxels' size (no subvolume).
    subvolume_offset_xyz : 3 ints, optional
        Index of the first transmitted voxel in the full image.
    """

    TYPE: ClassVar[str] = "IMAGE"

    voxels: np.ndarray
    ijk_to_world: np.ndarray
    coordinate_system: str = "ras"
    size_xyz: tuple | None = None
    subvolume_offset_xyz: tuple = (0, 0, 0)

    def __post_init__(self):
        super().__post_init__()
        v = self.voxels
        if not isinstance(v, np.ndarray):
            raise TypeError(f"voxels must be a numpy.ndarray, got {type(v).__name__}")
        if v.ndim not in (3, 4) or v.size == 0:
            raise ValueError(f"voxels must have shape (nz, ny, nx) or (nz, ny, nx, c), non-empty; got {v.shape}")
        if v.dtype.newbyteorder("=").str[1:] not in _SCALAR_CODES:
            raise ValueError(f"voxels: dtype {v.dtype} has no OpenIGTLink scalar type "
                             f"(supported: {', '.join(str(d) for d in SCALAR_TYPES.values())})")
        if v.ndim == 4 and not 1 <= v.shape[3] <= 255:
            raise ValueError(f"voxels: 1 to 255 components allowed, got {v.shape[3]}")
        sub = (v.shape[2], v.shape[1], v.shape[0])
        if max(sub) > 0xFFFF:
            raise ValueError(f"voxels: each dimension must be at most 65535, got {v.shape}")
        object.__setattr__(self, "voxels", _readonly(v))
        object.__setattr__(self, "ijk_to_world", _as_affine(self.ijk_to_world, "ijk_to_world"))
        if self.coordinate_system not in _COORD_CODES:
            raise ValueError(f"coordinate_system must be 'ras' or 'lps', got {self.coordinate_system!r}")
        offset = _uint_tuple(self.subvolume_offset_xyz, "subvolume_offset_xyz")
        size = sub if self.size_xyz is None else _uint_tuple(self.size_xyz, "size_xyz")
        if any(o + s > n for o, s, n in zip(offset, sub, size)):
            raise ValueError(f"subvolume (offset {offset}, size {sub}) exceeds the image size {size}")
        object.__setattr__(self, "size_xyz", size)
        object.__setattr__(self, "subvolume_offset_xyz", offset)

    @property
    def components(self) -> int:
        return 1 if self.voxels.ndim == 3 else int(self.voxels.shape[3])

    @property
    def subvolume_size_xyz(self) -> tuple:
        v = self.voxels
        return (v.shape[2], v.shape[1], v.shape[0])

    @property
    def is_subvolume(self) -> bool:
        return self.subvolume_offset_xyz != (0, 0, 0) or self.subvolume_size_xyz != self.size_xyz

    @property
    def subvolume_to_world(self) -> np.ndarray:
        """(4, 4): index of the transmitted voxels to wire-world mm."""
        m = np.array(self.ijk_to_world)
        m[:3, 3] = m[:3, 3] + m[:3, :3] @ np.array(self.subvolume_offset_xyz, dtype=np.float64)
        return m

    def __eq__(self, other):
        if not isinstance(other, ImageMessage):
            return NotImplemented
        return (self.device_name == other.device_name and self.timestamp_s == other.timestamp_s
                and self.header_version == other.header_version and self.message_id == other.message_id
                and dict(self.metadata) == dict(other.metadata) and self.coordinate_system == other.coordinate_system
                and self.size_xyz == other.size_xyz and self.subvolume_offset_xyz == other.subvolume_offset_xyz
                and np.array_equal(self.ijk_to_world, other.ijk_to_world)
                and self.voxels.shape == other.voxels.shape
                and self.voxels.dtype.newbyteorder("=") == other.voxels.dtype.newbyteorder("=")
                and np.array_equal(self.voxels, other.voxels))

    __hash__ = None

    def _content(self):
        v = self.voxels
        code = _SCALAR_CODES[v.dtype.newbyteorder("=").str[1:]]
        if v.dtype.byteorder == ">" or (v.dtype.byteorder == "=" and not _NATIVE_LITTLE):
            endian = _ENDIAN_BIG
        elif v.dtype.itemsize == 1:
            endian = _ENDIAN_BIG if not _NATIVE_LITTLE else _ENDIAN_LITTLE
        else:
            endian = _ENDIAN_LITTLE
        size = np.array(self.size_xyz, dtype=np.float64)
        m = self.ijk_to_world
        centre = m[:3, :3] @ ((size - 1.0) / 2.0) + m[:3, 3]
        head = _IMAGE.pack(1, self.components, code, endian, _COORD_CODES[self.coordinate_system],
                           *self.size_xyz, *m[:3, 0], *m[:3, 1], *m[:3, 2], *centre,
                           *self.subvolume_offset_xyz, *self.subvolume_size_xyz)
        data = v if v.flags.c_contiguous else np.ascontiguousarray(v)
        return [head, memoryview(data.reshape(-1).view(np.uint8))]


@dataclass(frozen=True, kw_only=True, eq=False)
class TransformMessage(Message):
    """TRANSFORM: a 4x4 rigid (or affine) transform; the wire carries the upper 3x4 as float32."""

    TYPE: ClassVar[str] = "TRANSFORM"

    matrix: np.ndarray

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "matrix", _as_affine(self.matrix, "matrix"))

    def __eq__(self, other):
        if not isinstance(other, TransformMessage):
            return NotImplemented
        return (_common_eq(self, other) and np.array_equal(self.matrix, other.matrix))

    __hash__ = None

    def _content(self):
        m = self.matrix
        return [_TRANSFORM.pack(*m[:3, 0], *m[:3, 1], *m[:3, 2], *m[:3, 3])]


@dataclass(frozen=True, kw_only=True, eq=False)
class PositionMessage(Message):
    """POSITION: a position (mm) and an orientation quaternion, scalar first ``(w, x, y, z)``.

    The wire order is ``x y z ox oy oz w`` (28 bytes). Bodies of 12 bytes
    (position only: identity orientation) and 24 bytes (``ox oy oz``; ``w``
    recovered as the non-negative root) are accepted on receipt.
    """

    TYPE: ClassVar[str] = "POSITION"

    position_mm: np.ndarray
    quaternion: np.ndarray = (1.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "position_mm", _as_vector(self.position_mm, "position_mm", 3))
        object.__setattr__(self, "quaternion", _as_vector(self.quaternion, "quaternion", 4))

    def __eq__(self, other):
        if not isinstance(other, PositionMessage):
            return NotImplemented
        return (_common_eq(self, other) and np.array_equal(self.position_mm, other.position_mm)
                and np.array_equal(self.quaternion, other.quaternion))

    __hash__ = None

    def _content(self):
        w, x, y, z = self.quaternion
        return [struct.pack(">7f", *self.position_mm, x, y, z, w)]


@dataclass(frozen=True, kw_only=True)
class StatusMessage(Message):
    """STATUS: a status code (:class:`StatusCode`), a device-specific sub code, a name and a message."""

    TYPE: ClassVar[str] = "STATUS"

    code: int = StatusCode.OK
    subcode: int = 0
    error_name: str = ""
    status_message: str = ""

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.code, int) or not 0 <= self.code <= 0xFFFF:
            raise ValueError(f"code must be an int in [0, 65535], got {self.code!r}")
        if not isinstance(self.subcode, int) or not -2**63 <= self.subcode < 2**63:
            raise ValueError(f"subcode must be a signed 64-bit int, got {self.subcode!r}")
        _check_name(self.error_name, "error_name", 20)
        if not isinstance(self.status_message, str) or "\0" in self.status_message:
            raise ValueError("status_message must be a str without NUL characters")

    def _content(self):
        return [_STATUS_HEAD.pack(int(self.code), self.subcode, self.error_name.encode("utf-8")),
                self.status_message.encode("utf-8") + b"\0"]


@dataclass(frozen=True, kw_only=True)
class StringMessage(Message):
    """STRING: text; written as US-ASCII (MIBenum 3) when possible, else UTF-8 (106)."""

    TYPE: ClassVar[str] = "STRING"

    text: str = ""
    encoding: int | None = None

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.text, str):
            raise TypeError(f"text must be a str, got {type(self.text).__name__}")
        enc = self.encoding
        if enc is None:
            enc = _MIB_ASCII if self.text.isascii() else _MIB_UTF8
            object.__setattr__(self, "encoding", enc)
        if enc not in (_MIB_ASCII, _MIB_LATIN1, _MIB_UTF8):
            raise ValueError(f"encoding must be 3 (US-ASCII), 4 (ISO-8859-1) or 106 (UTF-8), got {enc!r}")
        try:
            raw = self.text.encode(_PY_CODECS[enc])
        except UnicodeEncodeError as exc:
            raise ValueError(f"text cannot be encoded with MIBenum {enc}: {exc}") from exc
        if len(raw) > 0xFFFF:
            raise ValueError(f"text must be at most 65535 bytes encoded, got {len(raw)}")

    def _content(self):
        raw = self.text.encode(_PY_CODECS[self.encoding])
        return [_STRING_HEAD.pack(self.encoding, len(raw)), raw]


_PY_CODECS = {_MIB_ASCII: "ascii", _MIB_LATIN1: "latin-1", _MIB_UTF8: "utf-8"}


@dataclass(frozen=True, kw_only=True)
class QueryMessage(Message):
    """A query/control message ``GET_<type>``, ``STT_<type>``, ``STP_<type>`` or ``RTS_<type>``.

    ``data_type`` is the full data type name (``"TRANSFORM"``); on the wire the
    type field is truncated to 12 characters (``GET_TRANSFOR``). On receipt,
    truncated names are resolved to the known type they abbreviate, so both
    ``GET_TRANS`` and ``GET_TRANSFOR`` give ``data_type == "TRANSFORM"``.
    ``body`` holds the (type-specific) content raw; for ``RTS_`` messages its
    first byte is the status (0 success, 1 error).
    """

    prefix: str
    data_type: str
    body: bytes = b""

    def __post_init__(self):
        super().__post_init__()
        if self.prefix not in _QUERY_PREFIXES:
            raise ValueError(f"prefix must be one of {_QUERY_PREFIXES}, got {self.prefix!r}")
        if not isinstance(self.data_type, str) or not self.data_type or not all(
                0x21 <= ord(c) <= 0x7E for c in self.data_type):
            raise ValueError(f"data_type must be a non-empty printable ASCII name, got {self.data_type!r}")
        object.__setattr__(self, "body", bytes(self.body))

    @property
    def type_name(self) -> str:
        return f"{self.prefix}_{self.data_type}"[:12]

    @property
    def rts_status(self) -> int | None:
        """For ``RTS_`` messages with a body: the status byte (0 success, 1 error)."""
        return self.body[0] if self.prefix == "RTS" and self.body else None

    def _content(self):
        return [self.body] if self.body else []


@dataclass(frozen=True, kw_only=True)
class EmptyMessage(Message):
    """A message of type ``data_type`` with a null body: no content.

    The protocol's query document: "If data is not available, a returned
    message must be null body (data size = 0)" -- the reply to a
    ``GET_<data_type>`` with nothing to return. In header version 1 the body
    is empty; in version 2 it is the extended header and the metadata (an
    empty table: 14 bytes), which is what the reference library writes for a
    message without content. Decoding gives an EmptyMessage for any type this
    codec implements (IMAGE, TRANSFORM, POSITION, STATUS, STRING) whose
    content is empty.

    Parameters
    ----------
    data_type : str
        The wire type name, printable ASCII, at most 12 characters
        (``"TRANSFORM"``); not a query type (``GET_...``).
    """

    data_type: str

    def __post_init__(self):
        super().__post_init__()
        t = self.data_type
        if not isinstance(t, str) or not 1 <= len(t) <= 12 or not all(0x21 <= ord(ch) <= 0x7E for ch in t):
            raise ValueError(f"data_type must be 1 to 12 printable ASCII characters, got {t!r}")
        if t[:3] in _QUERY_PREFIXES and t[3:4] == "_":
            raise ValueError(f"data_type {t!r} is a query type; use QueryMessage")

    @property
    def type_name(self) -> str:
        return self.data_type


@dataclass(frozen=True, kw_only=True)
class UnknownMessage(Message):
    """A message of a type this codec does not implement; ``body`` is its content, raw."""

    wire_type: str
    body: bytes = b""

    @property
    def type_name(self) -> str:
        return self.wire_type

    def _content(self):
        return [self.body] if self.body else []


def _common_eq(a, b):
    return (a.device_name == b.device_name and a.timestamp_s == b.timestamp_s
            and a.header_version == b.header_version and a.message_id == b.message_id
            and dict(a.metadata) == dict(b.metadata))


# ==========================================================================
# encoding
# ==========================================================================


def encode_buffers(message: Message) -> list:
    """Encode a message as a list of buffers (header first) for ``socket.sendmsg``.

    The voxels of an IMAGE are passed as a memoryview of the array (no copy);
    the CRC is computed incrementally over the body parts.
    """
    if not isinstance(message, Message):
        raise TypeError(f"message must be an echoguide.stream Message, got {type(message).__name__}")
    content = message._content()
    if message.header_version == 2:
        meta_head, meta_body = _pack_metadata(message.metadata)
        body = [b"", *content, meta_head, meta_body]
        body[0] = _EXT.pack(EXT_HEADER_SIZE, len(meta_head), len(meta_body), message.message_id)
    else:
        if message.metadata:
            logger.warning("%s %r: metadata dropped (header version 1 has none)", message.type_name,
                           message.device_name)
        body = content
    body = [b for b in body if len(b)]
    crc = 0
    size = 0
    for part in body:
        crc = crc64(part, crc)
        size += len(part) if not isinstance(part, memoryview) else part.nbytes
    sec, frac = _timestamp_fields(message.timestamp_s)
    head = _HEADER.pack(message.header_version, message.type_name.encode("ascii"),
                        message.device_name.encode("utf-8"), sec, frac, size, crc)
    return [head, *body]


def encode(message: Message) -> bytes:
    """Encode a message to bytes (header and body)."""
    return b"".join(encode_buffers(message))


def _pack_metadata(metadata):
    """The metadata header (entry count, then one entry per key) and the keys and values.

    The count is written even for no entries (the header is then ``00 00``), as
    the reference library writes and expects it (see the module docstring).
    """
    entries, values = [struct.pack(">H", len(metadata))], []
    for key, value in metadata.items():
        k = key.encode("utf-8")
        if value.isascii():
            v, enc = value.encode("ascii"), _MIB_ASCII
        else:
            v, enc = value.encode("utf-8"), _MIB_UTF8
        entries.append(_META_ENTRY.pack(len(k), enc, len(v)))
        values += [k, v]
    return b"".join(entries), b"".join(values)


# ==========================================================================
# decoding
# ==========================================================================


def decode(data, *, max_body_bytes=DEFAULT_MAX_BODY_BYTES, accept_zero_crc=False) -> Message:
    """Decode one complete message (header and body, nothing more).

    Parameters
    ----------
    data : bytes-like
    max_body_bytes : int
    accept_zero_crc : bool
        See :func:`decode_body`.

    Raises
    ------
    IgtlError
    """
    header = decode_header(data, max_body_bytes=max_body_bytes)
    mv = memoryview(data).cast("B")
    if len(mv) != HEADER_SIZE + header.body_size:
        raise MalformedMessage(f"expected {HEADER_SIZE + header.body_size} bytes (header + declared body), "
                               f"got {len(mv)}")
    return decode_body(header, mv[HEADER_SIZE:], accept_zero_crc=accept_zero_crc)


def decode_body(header: Header, body, *, accept_zero_crc=False, verify_crc=True) -> Message:
    """Decode a message body.

    Parameters
    ----------
    header : Header
    body : bytes-like, exactly ``header.body_size`` bytes
        Arrays in the result (IMAGE voxels) are views of this buffer when
        possible: do not modify it afterwards.
    accept_zero_crc : bool
        Accept a header CRC of 0 without checking (for senders that do not
        compute the CRC). Off by default: every body is checked.
    verify_crc : bool
        False skips the CRC check entirely (only for data already checked).

    Raises
    ------
    CrcError, MalformedMessage
    """
    mv = memoryview(body).cast("B")
    if len(mv) != header.body_size:
        raise MalformedMessage(f"body has {len(mv)} bytes, the header declares {header.body_size}")
    if verify_crc and not (accept_zero_crc and header.crc == 0):
        actual = crc64(mv)
        if actual != header.crc:
            raise CrcError(f"{header.type_name} {header.device_name!r}: CRC mismatch "
                           f"(header {header.crc:#018x}, body {actual:#018x})")
    common = {"device_name": header.device_name, "timestamp_s": header.timestamp_s,
              "header_version": header.version}
    content = mv
    if header.version == 2:
        content, common["message_id"], common["metadata"] = _split_v2(mv)
    try:
        return _decode_content(header.type_name, content, common)
    except IgtlError:
        raise
    except (ValueError, TypeError, struct.error, OverflowError) as exc:  # validation of decoded values
        raise MalformedMessage(f"{header.type_name} {header.device_name!r}: {exc}") from exc


def _split_v2(mv):
    """Content, message id and metadata of a header-version-2 body.

    Reads both layouts of "no metadata": a metadata header of 2 bytes holding
    the count 0 (the reference library's) and no metadata header at all
    (metadata header size 0 and metadata size 0).
    """
    n = len(mv)
    if n < EXT_HEADER_SIZE:
        raise MalformedMessage(f"header version 2 body of {n} bytes has no room for the extended header")
    ext_size, meta_head_size, meta_size, message_id = _EXT.unpack_from(mv, 0)
    if ext_size < EXT_HEADER_SIZE or ext_size > n:
        raise MalformedMessage(f"extended header size {ext_size} is invalid for a body of {n} bytes")
    if ext_size + meta_head_size + meta_size > n:
        raise MalformedMessage(f"extended header ({ext_size}) + metadata ({meta_head_size} + {meta_size} bytes) "
                               f"exceed the body of {n} bytes")
    end = n - meta_head_size - meta_size
    metadata = _parse_metadata(mv[end:end + meta_head_size], mv[end + meta_head_size:]) \
        if meta_head_size or meta_size else {}
    return mv[ext_size:end], message_id, metadata


def _parse_metadata(head, body):
    if len(head) < 2:
        raise MalformedMessage(f"metadata header of {len(head)} bytes has no entry count")
    (count,) = struct.unpack_from(">H", head, 0)
    if len(head) != 2 + 8 * count:
        raise MalformedMessage(f"metadata header is {len(head)} bytes, {count} entries need {2 + 8 * count}")
    out = {}
    pos = 0
    for e in range(count):
        key_size, enc, value_size = _META_ENTRY.unpack_from(head, 2 + 8 * e)
        if pos + key_size + value_size > len(body):
            raise MalformedMessage("metadata entries exceed the metadata size")
        key = bytes(body[pos:pos + key_size])
        value = bytes(body[pos + key_size:pos + key_size + value_size])
        pos += key_size + value_size
        try:
            out[key.decode("utf-8")] = value.decode(_PY_CODECS.get(enc, "utf-8"))
        except UnicodeDecodeError as exc:
            raise MalformedMessage(f"metadata entry {e} is not valid text: {exc}") from exc
    if pos != len(body):
        raise MalformedMessage(f"metadata size is {len(body)} bytes but the entries use {pos}")
    return out


def _resolve_data_type(name):
    if name in _KNOWN_DATA_TYPES:
        return name
    if len(name) >= 5:
        matches = [t for t in _KNOWN_DATA_TYPES if t.startswith(name)]
        if len(matches) == 1:
            return matches[0]
    return name


def _decode_content(type_name, c, common):
    if not len(c) and type_name in _DECODERS:  # a null body: the answer to a GET_ with nothing to return
        return EmptyMessage(data_type=type_name, **common)
    if type_name == "IMAGE":
        return _decode_image(c, common)
    if type_name == "TRANSFORM":
        if len(c) != _TRANSFORM.size:
            raise MalformedMessage(f"TRANSFORM content must be 48 bytes, got {len(c)}")
        v = _TRANSFORM.unpack_from(c, 0)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = v[0:3], v[3:6], v[6:9], v[9:12]
        return TransformMessage(matrix=m, **common)
    if type_name == "POSITION":
        n = len(c)
        if n == 28:
            x, y, z, ox, oy, oz, w = struct.unpack_from(">7f", c, 0)
        elif n == 24:
            x, y, z, ox, oy, oz = struct.unpack_from(">6f", c, 0)
            w = math.sqrt(max(0.0, 1.0 - (ox * ox + oy * oy + oz * oz)))
        elif n == 12:
            x, y, z = struct.unpack_from(">3f", c, 0)
            ox = oy = oz = 0.0
            w = 1.0
        else:
            raise MalformedMessage(f"POSITION content must be 12, 24 or 28 bytes, got {n}")
        return PositionMessage(position_mm=(x, y, z), quaternion=(w, ox, oy, oz), **common)
    if type_name == "STATUS":
        if len(c) < _STATUS_HEAD.size:
            raise MalformedMessage(f"STATUS content must be at least 30 bytes, got {len(c)}")
        code, subcode, name = _STATUS_HEAD.unpack_from(c, 0)
        text = bytes(c[_STATUS_HEAD.size:]).split(b"\0", 1)[0]
        return StatusMessage(code=code, subcode=subcode, error_name=_decode_name(name, "error name"),
                             status_message=text.decode("utf-8", "replace"), **common)
    if type_name == "STRING":
        if len(c) < 4:
            raise MalformedMessage(f"STRING content must be at least 4 bytes, got {len(c)}")
        enc, length = _STRING_HEAD.unpack_from(c, 0)
        if 4 + length > len(c):
            raise MalformedMessage(f"STRING declares {length} bytes, only {len(c) - 4} present")
        raw = bytes(c[4:4 + length])
        try:
            text = raw.decode(_PY_CODECS[enc]) if enc in _PY_CODECS else raw.decode("utf-8", "replace")
        except UnicodeDecodeError as exc:
            raise MalformedMessage(f"STRING is not valid for MIBenum {enc}: {exc}") from exc
        return StringMessage(text=text, encoding=enc if enc in _PY_CODECS else _MIB_UTF8, **common)
    prefix = type_name[:3]
    if prefix in _QUERY_PREFIXES and len(type_name) > 4 and type_name[3] == "_":
        return QueryMessage(prefix=prefix, data_type=_resolve_data_type(type_name[4:]), body=bytes(c), **common)
    return UnknownMessage(wire_type=type_name, body=bytes(c), **common)


def _decode_image(c, common):
    if len(c) < IMAGE_HEADER_SIZE:
        raise MalformedMessage(f"IMAGE content must be at least {IMAGE_HEADER_SIZE} bytes, got {len(c)}")
    f = _IMAGE.unpack_from(c, 0)
    version, comps, stype, endian, coord = f[0:5]
    size, axes, centre = f[5:8], f[8:17], f[17:20]
    offset, sub = f[20:23], f[23:26]
    if version != 1:
        raise MalformedMessage(f"IMAGE header version {version} is not supported (1)")
    if stype not in SCALAR_TYPES:
        raise MalformedMessage(f"IMAGE scalar type {stype} is not defined")
    if endian not in (_ENDIAN_BIG, _ENDIAN_LITTLE):
        raise MalformedMessage(f"IMAGE data endian {endian} is not 1 (big) or 2 (little)")
    if coord not in (1, 2):
        raise MalformedMessage(f"IMAGE coordinate system {coord} is not 1 (RAS) or 2 (LPS)")
    if comps < 1:
        raise MalformedMessage("IMAGE has 0 components")
    if min(size) < 1 or min(sub) < 1:
        raise MalformedMessage(f"IMAGE size {size} / subvolume size {sub} must be positive")
    if any(o + s > n for o, s, n in zip(offset, sub, size)):
        raise MalformedMessage(f"IMAGE subvolume (offset {offset}, size {sub}) exceeds the image size {size}")
    dtype = SCALAR_TYPES[stype]
    n_bytes = sub[0] * sub[1] * sub[2] * comps * dtype.itemsize
    data = c[IMAGE_HEADER_SIZE:]
    if len(data) != n_bytes:
        raise MalformedMessage(f"IMAGE subvolume {sub[0]}x{sub[1]}x{sub[2]} x {comps} component(s) x "
                               f"{dtype.itemsize} bytes = {n_bytes} data bytes, got {len(data)}")
    if not all(math.isfinite(a) for a in f[8:20]):
        raise MalformedMessage("IMAGE matrix has non-finite values")
    wire_little = endian == _ENDIAN_LITTLE
    arr = np.frombuffer(data, dtype=dtype.newbyteorder("<" if wire_little else ">"))
    if dtype.itemsize > 1 and wire_little != _NATIVE_LITTLE:
        arr = arr.byteswap().view(dtype)  # one copy, to native order
    else:
        arr = arr.view(dtype)  # zero copy
    shape = (sub[2], sub[1], sub[0]) + ((comps,) if comps > 1 else ())
    arr = arr.reshape(shape)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = axes[0:3], axes[3:6], axes[6:9]
    half = (np.array(size, dtype=np.float64) - 1.0) / 2.0
    m[:3, 3] = np.array(centre, dtype=np.float64) - m[:3, :3] @ half
    return ImageMessage(voxels=arr, ijk_to_world=m, coordinate_system="ras" if coord == 1 else "lps",
                        size_xyz=size, subvolume_offset_xyz=offset, **common)


# ==========================================================================
# incremental framing
# ==========================================================================


@dataclass
class ReaderStats:
    """Counters of a :class:`MessageReader` (mutable, owned by the reader)."""

    messages: int = 0
    bytes_received: int = 0
    crc_errors: int = 0
    malformed: int = 0
    unknown_skipped: int = 0
    largest_allocation_bytes: int = 0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


_SCRATCH_BYTES = 1 << 16


class MessageReader:
    """Frame and decode a byte stream incrementally, into preallocated buffers.

    Use either :meth:`feed` (any chunks of bytes) or, for zero-copy socket
    reads, :meth:`buffer` + :meth:`advance`::

        n = sock.recv_into(reader.buffer())
        message = reader.advance(n)   # a Message when one completed, else None

    The header goes into a fixed 58-byte buffer. Once it is validated (version,
    type name, body size <= ``max_body_bytes`` -- before anything is
    allocated), the body is received into one buffer allocated at exactly the
    declared size: no concatenation, and decoded voxels are views of that
    buffer (a new one per message, so a consumer holding a view is never
    overwritten). Bodies of unknown types are read into a small scratch
    buffer and discarded.

    Messages with a bad CRC or an inconsistent body are dropped and counted
    (:attr:`stats`); the stream stays framed. A bad header raises
    :class:`ProtocolError`: the framing is lost and the caller must close
    the connection.

    Parameters
    ----------
    max_body_bytes : int
        Cap on a declared body size (default: a 512^3 uint16 volume + 1 MiB).
    accept_zero_crc : bool
        Accept bodies whose header CRC is 0 without checking (senders that do
        not compute it). Default False.
    keep_unknown : bool
        Return :class:`UnknownMessage` for unknown types instead of skipping.
    """

    def __init__(self, *, max_body_bytes=DEFAULT_MAX_BODY_BYTES, accept_zero_crc=False, keep_unknown=False):
        if isinstance(max_body_bytes, bool) or not isinstance(max_body_bytes, int) or max_body_bytes < 0:
            raise ValueError(f"max_body_bytes must be a non-negative int, got {max_body_bytes!r}")
        self.max_body_bytes = max_body_bytes
        self.accept_zero_crc = bool(accept_zero_crc)
        self.keep_unknown = bool(keep_unknown)
        self.stats = ReaderStats()
        self._head = bytearray(HEADER_SIZE)
        self._head_mv = memoryview(self._head)
        self._scratch: memoryview | None = None  # allocated on the first unknown body
        self._header: Header | None = None
        self._body: np.ndarray | None = None
        self._body_mv: memoryview | None = None
        self._discard = False
        self._pos = 0
        self.last_error: str | None = None  # text only: keeping the exception would keep its frames alive

    @property
    def in_message(self) -> bool:
        """True when part of a message has been received."""
        return self._header is not None or self._pos > 0

    @property
    def header(self) -> Header | None:
        """Header of the message being received, if its header is complete."""
        return self._header

    def buffer(self) -> memoryview:
        """The writable memory the next received bytes go into (never empty)."""
        if self._header is None:
            return self._head_mv[self._pos:]
        remaining = self._header.body_size - self._pos
        if self._discard:
            if self._scratch is None:
                self._scratch = memoryview(bytearray(_SCRATCH_BYTES))
            return self._scratch[:min(remaining, _SCRATCH_BYTES)]
        return self._body_mv[self._pos:]

    def advance(self, n: int) -> Message | None:
        """Account for ``n`` bytes written into :meth:`buffer`; return a completed message or None.

        Raises
        ------
        ProtocolError
            The header just completed is invalid.
        """
        if n <= 0:
            return None
        self.stats.bytes_received += n
        self._pos += n
        if self._header is None:
            if self._pos < HEADER_SIZE:
                return None
            header = decode_header(self._head, max_body_bytes=self.max_body_bytes)
            self._header, self._pos = header, 0
            known = header.type_name in _DECODERS or (
                header.type_name[:3] in _QUERY_PREFIXES and header.type_name[3:4] == "_")
            self._discard = not known and not self.keep_unknown
            if not self._discard:
                self._body = np.empty(header.body_size, dtype=np.uint8)
                self._body_mv = memoryview(self._body)
                if header.body_size > self.stats.largest_allocation_bytes:
                    self.stats.largest_allocation_bytes = header.body_size
            if header.body_size > 0:
                return None
        elif self._pos < self._header.body_size:
            return None
        return self._finish()

    def _finish(self):
        header, body, discard = self._header, self._body, self._discard
        self._header, self._body, self._body_mv, self._pos, self._discard = None, None, None, 0, False
        if discard:
            self.stats.unknown_skipped += 1
            return None
        try:
            msg = decode_body(header, body, accept_zero_crc=self.accept_zero_crc)
        except CrcError as exc:
            self.stats.crc_errors += 1
            self.last_error = str(exc)
            logger.debug("dropped: %s", exc)
            return None
        except MalformedMessage as exc:
            self.stats.malformed += 1
            self.last_error = str(exc)
            logger.debug("dropped: %s", exc)
            return None
        self.stats.messages += 1
        if isinstance(msg, UnknownMessage) and not self.keep_unknown:
            self.stats.unknown_skipped += 1
            return None
        return msg

    def feed(self, data) -> list:
        """Consume a chunk of bytes; return the messages it completed (may raise :class:`ProtocolError`)."""
        src = memoryview(data).cast("B")
        out = []
        while len(src):
            buf = self.buffer()
            n = min(len(buf), len(src))
            buf[:n] = src[:n]
            src = src[n:]
            msg = self.advance(n)
            if msg is not None:
                out.append(msg)
        return out


_DECODERS = ("IMAGE", "TRANSFORM", "POSITION", "STATUS", "STRING")


# ==========================================================================
# Volume <-> IMAGE
# ==========================================================================


def _world_from_us(coordinates):
    """``wire_from_us`` for a wire labelled ``coordinates``: the us frame is an LPS world (module docstring)."""
    if coordinates == "ras":
        return LPS_FROM_RAS
    if coordinates == "lps":
        return np.eye(4)
    raise ValueError(f"coordinates must be 'ras' or 'lps', got {coordinates!r}")


def volume_to_image(volume, *, device_name="Image", coordinates="ras", header_version=1, message_id=0,
                    metadata=None, timestamp_s=None) -> ImageMessage:
    """An IMAGE message of a :class:`~echoguide.volume.Volume` (zero copy of the voxels).

    The us frame is an LPS world (as :mod:`echoguide.io` writes it to NRRD
    files); ``coordinates`` says how that world is written on the wire:

    - ``"ras"`` (default): RAS numbers, x and y negated
      (``wire_from_us = LPS_FROM_RAS``), labelled RAS. 3D Slicer reads every
      IMAGE and TRANSFORM as RAS, so it shows the volume, the poses of
      :mod:`echoguide.stream.sinks` and a ``.seq.nrrd`` recording of the same
      volumes in one place.
    - ``"lps"``: the us numbers unchanged, labelled LPS, for receivers that
      honour the coordinate field (a receiver that ignores it, like Slicer,
      then shows the volume rotated 180 degrees about S).

    Parameters
    ----------
    volume : Volume
    device_name : str
    coordinates : {"ras", "lps"}
    header_version : {1, 2}
    message_id : int
    metadata : dict of str to str, optional
    timestamp_s : float, optional
        Default: the volume's acquisition time.
    """
    from echoguide.volume import Volume

    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a Volume, got {type(volume).__name__}")
    m = _world_from_us(coordinates) @ volume.us_from_ijk
    return ImageMessage(voxels=volume.voxels, ijk_to_world=m, coordinate_system=coordinates,
                        device_name=device_name, timestamp_s=volume.timestamp_s if timestamp_s is None
                        else timestamp_s, header_version=header_version, message_id=message_id,
                        metadata=metadata or {})


def image_to_volume(message: ImageMessage, *, coordinates="header", frame_index=0):
    """A :class:`~echoguide.volume.Volume` (us frame) from an IMAGE message.

    Parameters
    ----------
    message : ImageMessage
        Scalar (1 component). uint8, uint16, int16 and float32 are kept
        (zero copy); int8 is widened to int16 and float64 narrowed to float32.
    coordinates : {"header", "ras", "lps"}
        How to read the wire numbers as us (LPS) coordinates: ``"header"``
        (default) follows the message's coordinate field (RAS: x and y
        negated, LPS: unchanged) and inverts :func:`volume_to_image` exactly;
        ``"ras"`` ignores the field and reads RAS, like 3D Slicer does;
        ``"lps"`` ignores it and reads LPS.
    frame_index : int

    Returns
    -------
    Volume
        A subvolume becomes a Volume of the transmitted voxels, positioned at
        its offset. Left-handed axes are made right-handed by reversing the
        k axis (one copy).

    Raises
    ------
    ValueError
        Multi-component images, int32/uint32 data, or a matrix that is not a
        rotation times a positive scaling.
    """
    from echoguide.volume import Volume

    if not isinstance(message, ImageMessage):
        raise TypeError(f"message must be an ImageMessage, got {type(message).__name__}")
    if coordinates == "header":
        coordinates = message.coordinate_system
    us_from_wire = _world_from_us(coordinates)  # its own inverse
    if message.components != 1:
        raise ValueError(f"IMAGE {message.device_name!r} has {message.components} components; a Volume is scalar")
    vox = message.voxels
    if not vox.dtype.isnative:  # a hand-built message; decoded ones are always native
        vox = vox.astype(vox.dtype.newbyteorder("="))
    if vox.dtype == np.int8:
        vox = vox.astype(np.int16)
    elif vox.dtype == np.float64:
        vox = vox.astype(np.float32)
    elif vox.dtype.kind in "iu" and vox.dtype.itemsize == 4:
        raise ValueError(f"IMAGE {message.device_name!r}: {vox.dtype} voxels are not supported by Volume")
    m = us_from_wire @ message.subvolume_to_world
    if np.linalg.det(m[:3, :3]) < 0:
        nz = vox.shape[0]
        m[:3, 3] = m[:3, 3] + m[:3, 2] * (nz - 1)
        m[:3, 2] = -m[:3, 2]
        vox = vox[::-1]
    return Volume(vox, m, timestamp_s=message.timestamp_s, frame_index=frame_index)
