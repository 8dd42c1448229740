"""OpenIGTLink streaming: codec, transports, sources and sinks, recording and playback.

- :mod:`~echoguide.stream.codec`: pure bytes <-> message objects (header v1/v2
  with metadata, IMAGE, TRANSFORM, POSITION, STATUS, STRING, GET_/STT_/STP_/RTS_,
  null bodies),
  CRC-64/ECMA-182, incremental :class:`MessageReader`.
- :mod:`~echoguide.stream.transport`: :class:`IgtlServer`, :class:`IgtlClient`
  (reconnect with backoff), :class:`LatestSlot`.
- :mod:`~echoguide.stream.sources`: :class:`IgtlVolumeSource`,
  :class:`PlaybackSource`, :func:`open_source` (``igtl://HOST:PORT``,
  ``igtl://HOST:PORT?listen``, ``FILE.seq.nrrd``).
- :mod:`~echoguide.stream.sinks`: poses as TRANSFORM, status as STATUS.
- :mod:`~echoguide.stream.recorder`: :class:`SequenceRecorder` (atomic ``.seq.nrrd`` + sidecar).
- :mod:`~echoguide.stream.serve`: :class:`TrackingServer` (``echoguide serve``).
"""

from echoguide.stream.codec import (DEFAULT_MAX_BODY_BYTES, DEFAULT_PORT, CrcError, EmptyMessage, Header, IgtlError,
                                    ImageMessage, MalformedMessage, Message, MessageReader, MessageTooLarge,
                                    PositionMessage, ProtocolError, QueryMessage, StatusCode, StatusMessage,
                                    StringMessage, TransformMessage, UnknownMessage, crc64, decode, decode_body,
                                    decode_header, encode, encode_buffers, image_to_volume, volume_to_image)
from echoguide.stream.recorder import SequenceRecorder, record_source
from echoguide.stream.sinks import INSTRUMENT_DEVICE, STATUS_DEVICE, TARGET_DEVICE, IgtlPoseSink, pose_messages
from echoguide.stream.sources import IgtlVolumeSource, PlaybackSource, ReceivedVolume, open_source, parse_igtl_spec
from echoguide.stream.transport import Backoff, Connection, IgtlClient, IgtlServer, LatestSlot

__all__ = [
    "DEFAULT_MAX_BODY_BYTES", "DEFAULT_PORT", "CrcError", "EmptyMessage", "Header", "IgtlError", "ImageMessage",
    "MalformedMessage", "Message", "MessageReader", "MessageTooLarge", "PositionMessage", "ProtocolError", "QueryMessage", "StatusCode",
    "StatusMessage", "StringMessage", "TransformMessage", "UnknownMessage", "crc64", "decode", "decode_body",
    "decode_header", "encode", "encode_buffers", "image_to_volume", "volume_to_image",
    "SequenceRecorder", "record_source", "INSTRUMENT_DEVICE", "STATUS_DEVICE", "TARGET_DEVICE", "IgtlPoseSink",
    "pose_messages", "IgtlVolumeSource", "PlaybackSource", "ReceivedVolume", "open_source", "parse_igtl_spec",
    "Backoff", "Connection", "IgtlClient", "IgtlServer", "LatestSlot",
]
