"""Volume sources for the pipeline: OpenIGTLink (client or server) and recording playback.

Source specs accepted by :func:`open_source`:

``igtl://HOST:PORT``
    Connect out to an OpenIGTLink sender (PLUS, a scanner), reconnecting with
    backoff. The port defaults to 18944.
``igtl://HOST:PORT?listen`` (e.g. ``igtl://:18944?listen``)
    Listen for senders; an empty host binds 127.0.0.1 (``0.0.0.0`` to expose
    it to the network). Several senders may connect; their volumes share one
    newest-value slot.
``FILE.seq.nrrd``
    Play a recording back at its recorded rate (``realtime=False``: as fast
    as it is consumed).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import threading
import time
import urllib.parse
from collections.abc import Iterator

import numpy as np

from echoguide import io
from echoguide.devices.volume_source import SourceFrame, VolumeSource
from echoguide.stream.codec import DEFAULT_PORT, ImageMessage, TransformMessage, image_to_volume
from echoguide.stream.transport import Connection, IgtlClient, IgtlServer, LatestSlot
from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = ["ReceivedVolume", "IgtlVolumeSource", "PlaybackSource", "open_source", "parse_igtl_spec",
           "connection_status", "waiting_line"]

_WAIT_S = 0.25


@dataclasses.dataclass(frozen=True)
class ReceivedVolume:
    """A volume received over OpenIGTLink, with where it came from.

    ``received_s`` is ``time.perf_counter()`` when the message's last bytes
    arrived (before CRC check and decoding), ``handed_s`` when the Volume was
    put into the newest-value slot;
    ``transforms`` holds the newest TRANSFORM per device name received from
    the sender before this volume (e.g. PLUS' ``ProbeToTracker``).
    """

    volume: Volume
    message: ImageMessage
    connection: Connection
    received_s: float
    handed_s: float
    transforms: dict


class IgtlVolumeSource(VolumeSource):
    """Volumes from OpenIGTLink IMAGE messages, newest value first.

    Parameters
    ----------
    host : str
        Sender to connect to, or the interface to listen on (``listen=True``).
    port : int
        Default 18944 (0 with ``listen=True``: pick a free port, see
        :attr:`port`).
    listen : bool
        Act as the server (senders connect to us) instead of the client.
    device_name : str, optional
        Accept only IMAGE messages of this device (default: any).
    coordinates : {"header", "ras", "lps"}
        How wire coordinates map to the us frame, see
        :func:`~echoguide.stream.codec.image_to_volume`.
    rate_hz : float
        Nominal rate reported by :attr:`rate_hz` (see :attr:`measured_rate_hz`).
    idle_timeout_s : float, optional
        Stop iterating when no volume arrived for this long (default: never).
    **transport_kw
        Passed to :class:`~echoguide.stream.transport.IgtlServer` /
        :class:`~echoguide.stream.transport.IgtlClient`.

    Notes
    -----
    Decoding and conversion to a Volume happen on the connection's receiving
    thread; the result goes to a :class:`LatestSlot`, so a slow consumer gets
    the newest volume and stale ones are counted in :attr:`dropped`.
    Volumes that cannot be converted (multi-component, int32, sheared axes)
    are counted in :attr:`invalid` and logged.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, listen: bool = False,
                 device_name: str | None = None, coordinates: str = "header", rate_hz: float = 25.0,
                 idle_timeout_s: float | None = None, **transport_kw):
        if coordinates not in ("header", "ras", "lps"):
            raise ValueError(f"coordinates must be 'header', 'ras' or 'lps', got {coordinates!r}")
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
        self.device_name = device_name
        self.coordinates = coordinates
        self._rate_hz = float(rate_hz)
        self.idle_timeout_s = idle_timeout_s
        self._slot = LatestSlot()
        self._lock = threading.Lock()
        self._transforms: dict = {}
        self._count = 0
        self.invalid = 0
        self._times: list[float] = []
        self._closed = False
        self.listen = bool(listen)
        if self.listen:
            self.endpoint = IgtlServer(host, port, on_message=self._on_message, **transport_kw)
        else:
            self.endpoint = IgtlClient(host, port, on_message=self._on_message, **transport_kw)
        self.host = host
        self.port = self.endpoint.port

    @property
    def rate_hz(self) -> float:
        return self._rate_hz

    @property
    def measured_rate_hz(self) -> float | None:
        """Arrival rate over the last volumes (None before two arrived)."""
        with self._lock:
            t = list(self._times)
        if len(t) < 2 or t[-1] <= t[0]:
            return None
        return (len(t) - 1) / (t[-1] - t[0])

    @property
    def received(self) -> int:
        return self._slot.put_count

    @property
    def dropped(self) -> int:
        """Volumes replaced in the slot before the consumer took them."""
        return self._slot.overwritten

    def _on_message(self, conn, msg):
        if isinstance(msg, TransformMessage):
            with self._lock:
                self._transforms[msg.device_name] = msg
            return
        if not isinstance(msg, ImageMessage):
            return
        if self.device_name is not None and msg.device_name != self.device_name:
            return
        t_rx = conn.last_bytes_s or time.perf_counter()
        with self._lock:
            index = self._count
            self._count += 1
            self._times.append(time.monotonic())
            del self._times[:-50]
            transforms = dict(self._transforms)
        try:
            vol = image_to_volume(msg, coordinates=self.coordinates, frame_index=index)
        except (TypeError, ValueError) as exc:
            self.invalid += 1
            logger.warning("IMAGE %r from %s not usable as a volume: %s", msg.device_name, conn.peer, exc)
            return
        self._slot.put(ReceivedVolume(vol, msg, conn, t_rx, time.perf_counter(), transforms))

    def received_volumes(self) -> Iterator[ReceivedVolume]:
        """Iterate over :class:`ReceivedVolume` items (newest value) until closed or idle."""
        idle_since = time.monotonic()
        while not self._closed:
            item = self._slot.get(_WAIT_S)
            if item is None:
                if self.idle_timeout_s is not None and time.monotonic() - idle_since > self.idle_timeout_s:
                    logger.info("no volume for %.1f s; source stops", self.idle_timeout_s)
                    return
                continue
            idle_since = time.monotonic()
            yield item

    def __iter__(self) -> Iterator[SourceFrame]:
        for item in self.received_volumes():
            yield SourceFrame(item.volume, None, received_s=item.received_s)

    def wait_connected(self, timeout: float) -> bool:
        """Client mode: wait until connected. Server mode: wait until a sender connected."""
        if isinstance(self.endpoint, IgtlClient):
            return self.endpoint.wait_connected(timeout)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.endpoint.connections:
                return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        self._closed = True
        self._slot.close()
        self.endpoint.close()


class PlaybackSource(VolumeSource):
    """Play a ``.seq.nrrd`` recording back as a source.

    Parameters
    ----------
    path : str or os.PathLike
    realtime : bool
        True (default): pace volumes at their recorded timestamps (divided by
        ``speed``); False: as fast as they are consumed.
    speed : float
        Playback speed factor for ``realtime``.
    loop : bool
        Start over at the end (timestamps keep increasing by the recording's
        duration plus one frame interval).
    max_voxels : int
        Passed to :func:`echoguide.io.read_sequence`.

    Attributes
    ----------
    recording : Recording
        The loaded recording; ``recording.frames`` holds the sidecar's per-frame
        data (poses, ground truth) -- SourceFrame.truth is None.
    """

    def __init__(self, path, *, realtime: bool = True, speed: float = 1.0, loop: bool = False,
                 max_voxels: int = io.DEFAULT_MAX_VOXELS):
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be positive, got {speed!r}")
        self.path = os.fspath(path)
        self.recording = io.read_sequence(self.path, max_voxels=max_voxels)
        self.realtime = bool(realtime)
        self.speed = float(speed)
        self.loop = bool(loop)
        self._stop = threading.Event()
        t = self.recording.timestamps_s
        steps = np.diff(t)
        steps = steps[steps > 0]
        self._period_s = float(np.median(steps)) if steps.size else 0.04

    @property
    def rate_hz(self) -> float:
        return 1.0 / self._period_s

    def __len__(self) -> int:
        return len(self.recording)

    def __iter__(self) -> Iterator[SourceFrame]:
        vols = self.recording.volumes
        t0 = float(self.recording.timestamps_s[0])
        span = float(self.recording.timestamps_s[-1]) - t0 + self._period_s
        wall0 = time.monotonic()
        n = 0
        lap = 0
        while not self._stop.is_set():
            i = n % len(vols)
            if n and i == 0:
                if not self.loop:
                    return
                lap += 1
            vol = vols[i]
            if lap:
                vol = vol.with_voxels(vol.voxels, timestamp_s=vol.timestamp_s + lap * span,
                                      frame_index=vol.frame_index + lap * len(vols))
            if self.realtime:
                delay = wall0 + (vol.timestamp_s - t0) / self.speed - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return
            yield SourceFrame(vol, None)
            n += 1

    def close(self) -> None:
        self._stop.set()


def parse_igtl_spec(spec: str) -> tuple[str, int, bool]:
    """Parse ``igtl://HOST:PORT[?listen]`` into ``(host, port, listen)``.

    An empty host is 127.0.0.1; a missing port is 18944.
    """
    u = urllib.parse.urlsplit(spec)
    if u.scheme != "igtl":
        raise ValueError(f"not an igtl:// source: {spec!r}")
    query = u.query.strip().lower()
    if query not in ("", "listen"):
        raise ValueError(f"{spec!r}: the only option is '?listen', got '?{u.query}'")
    if u.path not in ("", "/"):
        raise ValueError(f"{spec!r}: unexpected path {u.path!r} (expected igtl://HOST:PORT)")
    try:
        port = u.port
    except ValueError as exc:
        raise ValueError(f"{spec!r}: invalid port ({exc})") from exc
    host = u.hostname or "127.0.0.1"
    listen = query == "listen"
    if port is None:
        port = DEFAULT_PORT
    if port == 0 and not listen:
        raise ValueError(f"{spec!r}: port 0 is only valid with ?listen")
    return host, port, listen


def _failure_reason(exc: BaseException) -> str:
    import socket

    if isinstance(exc, ConnectionRefusedError):
        return "refused"
    if isinstance(exc, (socket.timeout, TimeoutError)):
        return "timed out"
    if isinstance(exc, socket.gaierror):
        return f"host not found ({exc.strerror or exc})"
    return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__


def connection_status(spec: str, status, *, min_interval_s: float = 2.0) -> dict:
    """Keyword arguments for :func:`open_source` that report an ``igtl://`` source's connection on ``status(text)``.

    Client: ``connecting to HOST:PORT (OpenIGTLink)...`` at once, then ``connecting to HOST:PORT...
    refused, retrying in 2.0 s`` after failed attempts (at most one such line every ``min_interval_s``
    unless the reason changes) and ``connected to HOST:PORT``. Server: ``sender connected from PEER``
    (the caller prints the ``waiting for a sender`` line once it knows the port, see
    :func:`waiting_line`). ``{}`` for a recording.
    """
    if not spec.startswith("igtl://"):
        return {}
    host, port, listen = parse_igtl_spec(spec)
    if listen:
        return {"on_connect": lambda conn: status(f"sender connected from {conn.peer}")}
    status(f"connecting to {host}:{port} (OpenIGTLink)...")
    last = [-math.inf, None]

    def failed(exc, retry_in_s):
        reason = _failure_reason(exc)
        now = time.monotonic()
        if now - last[0] < min_interval_s and reason == last[1]:
            return
        last[0], last[1] = now, reason
        retry = "" if retry_in_s is None else f", retrying in {retry_in_s:.1f} s"
        status(f"connecting to {host}:{port}... {reason}{retry}")

    return {"on_connect_failed": failed, "on_connect": lambda conn: status(f"connected to {host}:{port}")}


def waiting_line(source) -> str | None:
    """A listening source's first status line, once its port is known (None: not listening)."""
    if not isinstance(source, IgtlVolumeSource) or not source.listen:
        return None
    return f"waiting for a sender on {source.host}:{source.port} (OpenIGTLink)..."


def open_source(spec: str, *, realtime: bool = True, **kw) -> VolumeSource:
    """Open a volume source from a spec string (see the module docstring).

    Parameters
    ----------
    spec : str
        ``igtl://HOST:PORT``, ``igtl://HOST:PORT?listen`` or ``FILE.seq.nrrd``.
    realtime : bool
        Playback pacing (recordings only).
    **kw
        Passed to :class:`IgtlVolumeSource` or :class:`PlaybackSource`.

    Raises
    ------
    ValueError
        An unrecognised spec (the message lists the accepted forms).
    OSError
        A recording that cannot be opened.
    """
    if not isinstance(spec, str):
        raise TypeError(f"spec must be a str, got {type(spec).__name__}")
    if spec.startswith("igtl://"):
        host, port, listen = parse_igtl_spec(spec)
        return IgtlVolumeSource(host, port, listen=listen, **kw)
    if spec.lower().endswith(".nrrd"):
        return PlaybackSource(spec, realtime=realtime, **kw)
    raise ValueError(f"unrecognised source {spec!r}; expected igtl://HOST:PORT (connect), "
                     "igtl://HOST:PORT?listen (listen) or FILE.seq.nrrd (playback)")
