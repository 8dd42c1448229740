"""Pose sink: instrument and target poses as OpenIGTLink TRANSFORM messages, tracking status as STATUS.

Device names (following the PLUS ``FromToTo`` convention, i.e. the TRANSFORM
maps coordinates of the first frame into the second):

``InstrumentToUS``
    ``us_from_instr`` of :class:`~echoguide.track.instrument.InstrumentPose`:
    origin at the instrument tip, z along the shaft toward the handle.
``TargetToUS``
    ``us_from_target`` of :class:`~echoguide.track.target.TargetPose`: origin at
    the X crossing, x along the first string, z the normal toward the probe.
``TrackingStatus`` (STATUS)
    ``code`` 1 (OK) when both are tracked, 4 (not found) when either is lost;
    ``subcode`` bit 0 = instrument found, bit 1 = target found; ``error_name``
    ``OK``/``InstrumentLost``/``TargetLost``/``BothLost``; the status message
    is ``instrument=<status> target=<status> frame=<n>``.

A TRANSFORM is sent only for a found pose (a lost pose has no matrix); the
STATUS always is. Every message carries the timestamp of the volume the pose
came from. "US" here means the us frame as written on the wire, by the
convention of :mod:`echoguide.stream.codec` (the us frame is an LPS world):
``coordinates="ras"`` (default) negates x and y (``wire_from_us =
LPS_FROM_RAS``, applied on the left of each pose), which 3D Slicer (reading
everything as RAS) shows on the IMAGE of
:func:`~echoguide.stream.codec.volume_to_image` and on a recording of it;
``coordinates="lps"`` sends us coordinates unchanged, matching IMAGE
messages sent with ``coordinates="lps"``. The instrument's and target's own
frames are not changed (the poses stay rigid: RAS and LPS differ by a
rotation about S).
"""

from __future__ import annotations

import logging

import numpy as np

from echoguide.stream.codec import LPS_FROM_RAS, StatusCode, StatusMessage, TransformMessage

logger = logging.getLogger(__name__)

__all__ = ["INSTRUMENT_DEVICE", "TARGET_DEVICE", "STATUS_DEVICE", "pose_messages", "IgtlPoseSink"]

INSTRUMENT_DEVICE = "InstrumentToUS"
TARGET_DEVICE = "TargetToUS"
STATUS_DEVICE = "TrackingStatus"


def _wire(coordinates):
    if coordinates == "ras":
        return LPS_FROM_RAS
    if coordinates == "lps":
        return np.eye(4)
    raise ValueError(f"coordinates must be 'ras' or 'lps', got {coordinates!r}")


def pose_messages(instrument=None, target=None, *, timestamp_s: float, coordinates: str = "ras",
                  header_version: int = 1, frame_index: int | None = None) -> list:
    """TRANSFORM messages for the found poses and one STATUS message.

    Parameters
    ----------
    instrument : InstrumentPose, optional
    target : TargetPose, optional
    timestamp_s : float
        The volume's acquisition time.
    coordinates : {"ras", "lps"}
    header_version : {1, 2}
        With 2, each message carries metadata ``status`` and ``frame_index``.
    frame_index : int, optional

    Returns
    -------
    list of Message
    """
    w = _wire(coordinates)
    ts = max(0.0, float(timestamp_s))
    out = []
    found = []
    for pose, device, attr in ((instrument, INSTRUMENT_DEVICE, "us_from_instr"),
                               (target, TARGET_DEVICE, "us_from_target")):
        matrix = None if pose is None else getattr(pose, attr, None)
        ok = pose is not None and pose.found and matrix is not None
        found.append(ok)
        if ok:
            meta = {}
            if header_version == 2:
                meta = {"status": str(pose.status)}
                if frame_index is not None:
                    meta["frame_index"] = str(int(frame_index))
            out.append(TransformMessage(matrix=w @ np.asarray(matrix, dtype=np.float64), device_name=device,
                                        timestamp_s=ts, header_version=header_version, metadata=meta))
    i_status = "none" if instrument is None else str(instrument.status)
    t_status = "none" if target is None else str(target.status)
    names = {(True, True): "OK", (False, True): "InstrumentLost", (True, False): "TargetLost",
             (False, False): "BothLost"}
    text = f"instrument={i_status} target={t_status}"
    if frame_index is not None:
        text += f" frame={int(frame_index)}"
    out.append(StatusMessage(code=StatusCode.OK if all(found) else StatusCode.NOT_FOUND,
                             subcode=int(found[0]) | (int(found[1]) << 1), error_name=names[tuple(found)],
                             status_message=text, device_name=STATUS_DEVICE, timestamp_s=ts,
                             header_version=header_version))
    return out


class IgtlPoseSink:
    """Send poses to an OpenIGTLink endpoint (newest value per device, never blocking).

    Parameters
    ----------
    endpoint : IgtlServer, IgtlClient or Connection
        Anything with ``broadcast(message)`` or ``post(message)``. A server
        sends to all its clients.
    coordinates : {"ras", "lps"}
    header_version : {1, 2}
    """

    def __init__(self, endpoint, *, coordinates: str = "ras", header_version: int = 1):
        _wire(coordinates)
        if header_version not in (1, 2):
            raise ValueError(f"header_version must be 1 or 2, got {header_version!r}")
        send = getattr(endpoint, "broadcast", None) or getattr(endpoint, "post", None)
        if send is None:
            raise TypeError(f"endpoint must have broadcast() or post(), got {type(endpoint).__name__}")
        self._send = send
        self.coordinates = coordinates
        self.header_version = header_version
        self.sent = 0

    def send(self, instrument=None, target=None, *, timestamp_s: float, frame_index: int | None = None) -> list:
        """Send the poses and the status; returns the messages sent."""
        msgs = pose_messages(instrument, target, timestamp_s=timestamp_s, coordinates=self.coordinates,
                             header_version=self.header_version, frame_index=frame_index)
        for m in msgs:
            self._send(m)
        self.sent += 1
        return msgs
