"""The tracking server behind ``echoguide serve``.

Modes
-----
listen (default)
    An :class:`~echoguide.stream.transport.IgtlServer` on ``host:port``. Every
    connected sender (PLUS, a scanner, pyigtl) gets its own trackers and a
    worker thread fed through a newest-value slot; each IMAGE it sends is
    answered on the same connection with the ``InstrumentToUS`` and
    ``TargetToUS`` TRANSFORMs and a ``TrackingStatus`` STATUS
    (:mod:`echoguide.stream.sinks`).
connect (``source="igtl://HOST:PORT"``)
    The same, as a client of a sender, reconnecting with backoff.
playback (``source="FILE.seq.nrrd"``)
    Volumes come from the recording (at its rate); the server broadcasts
    each IMAGE (``Image``) and its poses to every connected client, e.g.
    3D Slicer. It starts once a first client is connected (``wait_client``,
    default on; ``serve --no-wait-client`` starts at once) and stamps the
    messages with absolute times: the first frame with the time it is played,
    the others at their recorded offsets from it (a recording's own times
    start near 0, which OpenIGTLink reads as "unused"). With ``loop`` it
    starts over at the end, the times going on increasing; without, it
    returns once the last frame's messages were sent. Clients' queries are
    answered (``GET_IMAGE`` with the newest IMAGE played); IMAGEs clients
    send are not tracked.

A sender that is faster than tracking loses stale volumes (counted), never
the link; a misbehaving client is dropped without disturbing the others.

Every IMAGE gets a STATUS. One echoguide cannot track gets a STATUS of its
own, code 12 (``UNKNOWN_INSTRUCTION``: a request this server cannot carry
out), error name ``UntrackableImage`` and the reason as its message, and no
TRANSFORMs; the connection goes on as before. That covers 2-D images (PLUS
streams B-mode slices as 1-slice images: they are refused, not tracked as
degenerate volumes, since a line search needs depth on every axis), volumes
under 4 voxels on an axis, scalar types or component counts a Volume does
not hold (int8, int32, float64 with 3 components...), and grey scales the
trackers cannot map to 0-255 (negative values). A tracker failing on a
volume answers code 2 (``UNKNOWN_ERROR``) and is logged; the next volume is
tracked again.

Queries
-------
As the protocol's query document (``Documents/Protocol/query.md`` of the
reference library) has it. ``GET_<type>`` is answered with the message(s)
of that type among the replies to the stream's newest volume (in playback:
the newest frame's IMAGE and replies) -- with the query's device name only
that device's, without one all of them -- and, when there is none
(before the first IMAGE, an unknown device name, ``GET_POSITION``,
``GET_IMAGE`` in listen and connect modes, any other type), with one message
of that type with a null body (:class:`~echoguide.stream.codec.EmptyMessage`)
and the query's device name: "If data is not available, a returned message
must be null body (data size = 0)".
``GET_TRANSFOR`` and ``GET_TRANS`` both mean TRANSFORM.

Every connection receives TRANSFORMs and STATUS (and, in playback, IMAGEs)
from the start. ``STP_TRANSFORM`` / ``STP_STATUS`` / ``STP_IMAGE`` stop
that type to that connection -- with a device name (``InstrumentToUS``,
``TargetToUS``, ``TrackingStatus``, ``Image``) only that device -- and
``STT_`` starts it again the same way. ``STT_TDATA`` / ``STP_TDATA`` are
accepted as the same control of the TRANSFORMs: this server sends no TDATA
messages; its poses stream as TRANSFORMs, one per device and volume (the
STT_TDATA resolution and coordinate name are ignored). Each is answered
with ``RTS_<type>`` with the query's device name and header version, body
status 0, or 1 for a type (or device) this server does not stream.

Replies to queries have the query's header version.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import numpy as np

from echoguide.stream.codec import (DEFAULT_MAX_BODY_BYTES, DEFAULT_PORT, EmptyMessage, ImageMessage, QueryMessage,
                                    StatusCode, StatusMessage, image_to_volume, volume_to_image)
from echoguide.stream.sinks import INSTRUMENT_DEVICE, STATUS_DEVICE, TARGET_DEVICE, pose_messages
from echoguide.stream.transport import IgtlClient, IgtlServer, LatestSlot

logger = logging.getLogger(__name__)

__all__ = ["TrackingServer", "ServeStats"]


@dataclasses.dataclass
class ServeStats:
    """Counters of a :class:`TrackingServer` (approximate while running)."""

    volumes_received: int = 0
    volumes_tracked: int = 0
    volumes_dropped: int = 0
    invalid_images: int = 0
    untrackable_images: int = 0
    tracker_errors: int = 0
    instrument_found: int = 0
    target_found: int = 0
    replies: int = 0
    queries: int = 0
    latency_ms: list = dataclasses.field(default_factory=list)

    def as_dict(self) -> dict:
        lat = self.latency_ms[-1000:]
        return {"volumes_received": self.volumes_received, "volumes_tracked": self.volumes_tracked,
                "volumes_dropped": self.volumes_dropped, "invalid_images": self.invalid_images,
                "untrackable_images": self.untrackable_images, "tracker_errors": self.tracker_errors,
                "instrument_found": self.instrument_found, "target_found": self.target_found,
                "replies": self.replies, "queries": self.queries,
                "receive_to_reply_ms_median": round(float(np.median(lat)), 2) if lat else None,
                "receive_to_reply_ms_p99": round(float(np.percentile(lat, 99)), 2) if lat else None}


def _default_trackers():
    from echoguide.markers import MarkerLayout
    from echoguide.track import InstrumentModel, InstrumentTracker, TargetTracker

    # the chapter 3 anchor driver (2.1 mm, the thesis' markers), described here, not taken from the simulator:
    # stream/ never imports sim/ (issue 19 item 3 replaces this with the shipped instrument file)
    return InstrumentTracker(InstrumentModel(diameter_mm=2.1, markers=MarkerLayout())), TargetTracker()


_STREAMED = {"TRANSFORM": "TRANSFORM", "TDATA": "TRANSFORM", "STATUS": "STATUS", "IMAGE": "IMAGE"}
"""Data types an ``STT_``/``STP_`` may name -> the message type it starts or stops.

``TDATA`` is an alias of ``TRANSFORM``: this server never sends TDATA; the
poses it would carry stream as one TRANSFORM per tracked device and volume.
"""

IMAGE_DEVICE = "Image"
"""Device name of the IMAGEs a playback server broadcasts."""

_DEVICES = {"TRANSFORM": (INSTRUMENT_DEVICE, TARGET_DEVICE), "STATUS": (STATUS_DEVICE,), "IMAGE": (IMAGE_DEVICE,)}
"""Device names this server sends, per streamed message type."""


class _Flow:
    """Which devices of one streamed message type a connection receives, after its ``STT_``/``STP_``.

    Everything streams until stopped. An ``STP_`` without a device name stops
    every device of the type, one with a name stops that device; ``STT_``
    likewise starts them again (an ``STT_`` naming one device after an
    unnamed ``STP_`` starts only that one).
    """

    def __init__(self):
        self.default_on = True
        self.exceptions: set = set()  # devices whose state differs from default_on

    def set(self, device: str, on: bool) -> None:
        """Start (``on``) or stop ``device``; ``""`` means every device."""
        if not device:
            self.default_on, self.exceptions = on, set()
        elif on == self.default_on:
            self.exceptions.discard(device)
        else:
            self.exceptions.add(device)

    def allows(self, device: str) -> bool:
        return self.default_on != (device in self.exceptions)


def _in_version(message, header_version):
    """``message`` with the header version of the query it answers (metadata kept only in version 2)."""
    if message.header_version == header_version:
        return message
    return dataclasses.replace(message, header_version=header_version,
                               metadata=message.metadata if header_version == 2 else {})


class _Peer:
    """One volume stream: its trackers, its newest-value slot, its worker thread, its reply path."""

    def __init__(self, server, reply, name):
        self.server = server
        self.reply = reply  # callable(message); honours the connection's STP_
        self.name = name
        self.slot = LatestSlot()
        self.trackers = server.tracker_factory()
        self.frame = 0
        self.last_messages: list = []
        self.thread = threading.Thread(target=self._run, name=f"track {name}", daemon=True)
        self.thread.start()

    def _run(self):
        from echoguide.track.radon import tracking_problem  # here: importing serve loads no numba

        srv = self.server
        while not self.slot.closed:
            item = self.slot.get(0.25)
            if item is None:
                continue
            vol, t_rx, header_version = item
            problem = tracking_problem(vol)
            if problem is not None:
                msgs = [srv.untrackable(problem, vol.timestamp_s, header_version)]
            else:
                try:
                    msgs = srv.track(vol, self.trackers, header_version=header_version)
                except Exception as exc:  # noqa: BLE001 - a tracker's failure must not end this stream's replies
                    logger.exception("tracking failed on a volume from %s", self.name)
                    msgs = [srv.tracker_failed(exc, vol.timestamp_s, header_version)]
            self.last_messages = msgs
            for m in msgs:
                self.reply(m)
            srv._replied(t_rx)

    def close(self):
        self.slot.close()
        self.thread.join(5.0)


class TrackingServer:
    """Track volumes received over OpenIGTLink (or played back) and send the poses back.

    Parameters
    ----------
    host : str
        Listen interface (default 127.0.0.1).
    port : int
        Listen port (default 18944; 0 picks one, see :attr:`port`).
    source : str, optional
        ``igtl://HOST:PORT`` to connect out to a sender instead of listening,
        or ``FILE.seq.nrrd`` to play a recording back and broadcast it.
    coordinates : {"ras", "lps"}
        Wire convention of the poses (and played-back IMAGEs) sent, see
        :mod:`echoguide.stream.sinks`. Received IMAGEs are read according to
        their own coordinate field (``image_to_volume(coordinates="header")``).
    realtime : bool
        Playback pacing (recordings only).
    wait_client : bool
        Playback: start playing only once a first client is connected
        (default True), so that it receives the recording from its first frame.
    loop : bool
        Playback: start over at the end (default False: :meth:`run` returns
        once the last frame was sent).
    tracker_factory : callable() -> (instrument_tracker, target_tracker), optional
        Default: the anchor-driver instrument model and the X target.
    max_body_bytes, accept_zero_crc, stall_timeout_s, max_clients
        Transport limits, see :class:`~echoguide.stream.transport.IgtlServer`.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, source: str | None = None,
                 coordinates: str = "ras", realtime: bool = True, wait_client: bool = True, loop: bool = False,
                 tracker_factory=None, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES, accept_zero_crc: bool = False,
                 stall_timeout_s: float = 5.0, max_clients: int = 8):
        if coordinates not in ("ras", "lps"):
            raise ValueError(f"coordinates must be 'ras' or 'lps', got {coordinates!r}")
        self.coordinates = coordinates
        self.tracker_factory = tracker_factory or _default_trackers
        self.stats = ServeStats()
        self._lock = threading.Lock()
        self._peers: dict = {}
        self._flows: dict = {}  # connection key -> {message type: _Flow} (STT_/STP_)
        self._stop = threading.Event()
        self._playback = None
        self._played: list = []  # playback: the newest frame's IMAGE and replies, for GET_
        self._client_seen = threading.Event()
        self.waiting_for_client = threading.Event()  # set while playback waits for its first client
        self.wait_client = bool(wait_client)
        self.source = source
        kw = dict(max_body_bytes=max_body_bytes, accept_zero_crc=accept_zero_crc, stall_timeout_s=stall_timeout_s)
        if source is None:
            self.mode = "listen"
            self.endpoint = IgtlServer(host, port, on_message=self._on_message, on_disconnect=self._on_disconnect,
                                       max_clients=max_clients, **kw)
        elif source.startswith("igtl://"):
            from echoguide.stream.sources import parse_igtl_spec

            h, p, listen = parse_igtl_spec(source)
            if listen:
                self.mode = "listen"
                self.endpoint = IgtlServer(h, p, on_message=self._on_message, on_disconnect=self._on_disconnect,
                                           max_clients=max_clients, **kw)
            else:
                self.mode = "connect"
                self.endpoint = IgtlClient(h, p, on_message=self._on_message, on_disconnect=self._on_disconnect,
                                           **kw)
        else:
            from echoguide.stream.sources import open_source

            self.mode = "playback"
            self._playback = open_source(source, realtime=realtime, loop=loop)
            self.endpoint = IgtlServer(host, port, on_message=self._on_message, on_disconnect=self._on_disconnect,
                                       on_connect=lambda conn: self._client_seen.set(), max_clients=max_clients,
                                       **kw)
        self.port = self.endpoint.port
        self.host = getattr(self.endpoint, "host", host)

    # ------------------------------------------------------------- tracking
    def track(self, volume, trackers, *, header_version: int = 1) -> list:
        """Track one volume with the given trackers; return the reply messages."""
        itrack, ttrack = trackers
        ip = itrack.update(volume)
        tp = ttrack.update(volume, exclude=ip)
        with self._lock:
            self.stats.volumes_tracked += 1
            self.stats.instrument_found += int(ip.found)
            self.stats.target_found += int(tp.found)
        return pose_messages(ip, tp, timestamp_s=volume.timestamp_s, coordinates=self.coordinates,
                             header_version=header_version, frame_index=volume.frame_index)

    def untrackable(self, reason: str, timestamp_s: float, header_version: int = 1) -> StatusMessage:
        """The STATUS answering an IMAGE echoguide cannot track (counted in ``untrackable_images``)."""
        with self._lock:
            self.stats.untrackable_images += 1
        return StatusMessage(code=StatusCode.UNKNOWN_INSTRUCTION, error_name="UntrackableImage",
                             status_message=f"not tracked: {reason}"[:1000], device_name=STATUS_DEVICE,
                             timestamp_s=timestamp_s, header_version=header_version)

    def tracker_failed(self, exc: BaseException, timestamp_s: float, header_version: int = 1) -> StatusMessage:
        """The STATUS answering an IMAGE whose tracking raised (counted in ``tracker_errors``)."""
        with self._lock:
            self.stats.tracker_errors += 1
        return StatusMessage(code=StatusCode.UNKNOWN_ERROR, error_name="TrackerError",
                             status_message=f"tracking failed: {type(exc).__name__}: {exc}"[:1000],
                             device_name=STATUS_DEVICE, timestamp_s=timestamp_s, header_version=header_version)

    def _replied(self, t_rx):
        with self._lock:
            self.stats.replies += 1
            self.stats.latency_ms.append(1e3 * (time.perf_counter() - t_rx))
            del self.stats.latency_ms[:-5000]

    def _key(self, conn):
        """Whose trackers and STT_/STP_ state a connection uses: its own, or in connect mode the one sender's."""
        return "client" if self.mode == "connect" else conn

    def _peer_for(self, conn):
        key = self._key(conn)
        with self._lock:
            peer = self._peers.get(key)
            if peer is None and not self._stop.is_set():
                post = self.endpoint.post if self.mode == "connect" else conn.post
                peer = self._peers[key] = _Peer(self, lambda m: self._send(key, m, post), conn.peer)
            return peer

    def _send(self, key, message, post) -> None:
        """``post(message)`` unless connection ``key`` stopped (STP_) that type, or that device of it."""
        with self._lock:
            flow = self._flows.get(key, {}).get(message.type_name)
            allowed = flow is None or flow.allows(message.device_name)
        if allowed:
            post(message)

    def _on_message(self, conn, msg):
        if isinstance(msg, QueryMessage):
            self._answer_query(conn, msg)
            return
        if not isinstance(msg, ImageMessage) or self.mode == "playback":  # playback tracks its recording only
            return
        t_rx = conn.last_bytes_s or time.perf_counter()
        peer = self._peer_for(conn)
        if peer is None:
            return
        with self._lock:
            self.stats.volumes_received += 1
            index = peer.frame
            peer.frame += 1
        try:
            vol = image_to_volume(msg, frame_index=index)
        except (TypeError, ValueError) as exc:
            with self._lock:
                self.stats.invalid_images += 1
            logger.warning("IMAGE %r from %s not usable: %s", msg.device_name, conn.peer, exc)
            status = self.untrackable(str(exc), msg.timestamp_s, msg.header_version)
            peer.last_messages = [status]  # what a GET_ returns now: this answer, no poses
            peer.reply(status)
            return
        before = peer.slot.overwritten
        peer.slot.put((vol, t_rx, msg.header_version))
        if peer.slot.overwritten > before:
            with self._lock:
                self.stats.volumes_dropped += 1

    def _answer_query(self, conn, msg):
        with self._lock:
            self.stats.queries += 1
        if msg.prefix in ("STT", "STP"):
            conn.post(self._control_flow(self._key(conn), msg))
        elif msg.prefix == "GET":
            for m in self.query_replies(self._latest(conn), msg):
                conn.post(m)

    def _control_flow(self, key, msg) -> QueryMessage:
        """Apply an ``STT_``/``STP_`` for connection ``key``; return its ``RTS_`` (0 done, 1 not streamed here).

        The RTS_ has the query's device name ("the same name as the query
        message", the protocol's query document) and header version.
        """
        kind = _STREAMED.get(msg.data_type)
        ok = (kind is not None and (kind != "IMAGE" or self.mode == "playback")
              and (not msg.device_name or msg.device_name in _DEVICES[kind]))
        if ok:
            with self._lock:
                self._flows.setdefault(key, {}).setdefault(kind, _Flow()).set(msg.device_name, msg.prefix == "STT")
        return QueryMessage(device_name=msg.device_name, prefix="RTS", data_type=msg.data_type,
                            body=b"\x00" if ok else b"\x01", header_version=msg.header_version)

    def _latest(self, conn) -> list:
        """The newest messages of ``conn``'s stream: the replies to its newest volume, or the newest played frame."""
        with self._lock:
            if self.mode == "playback":
                return list(self._played)
            peer = self._peers.get(self._key(conn))
        return list(peer.last_messages) if peer is not None else []

    @staticmethod
    def query_replies(latest, query) -> list:
        """The reply to a ``GET_``: the newest messages of its type (and device name, if it has one).

        Per the protocol's query document, the receiver of a ``GET_<datatype>``
        "must return a message with type <datatype> and the same name as the
        query message", a query without a device name "requests any available
        data", and "if data is not available, a returned message must be null
        body (data size = 0)": one :class:`EmptyMessage` of the type, with the
        query's device name. Replies have the query's header version.

        Parameters
        ----------
        latest : list of Message
            The newest messages available to the querying connection.
        query : QueryMessage
            A ``GET_`` query.

        Returns
        -------
        list of Message
            Empty only for a data type no message can be named after: one
            that is itself a query name (``GET_GET_X``) or longer than the
            12-character type field.
        """
        found = [m for m in latest if m.type_name == query.data_type
                 and (not query.device_name or m.device_name == query.device_name)]
        if found:
            return [_in_version(m, query.header_version) for m in found]
        try:
            return [EmptyMessage(data_type=query.data_type, device_name=query.device_name,
                                 header_version=query.header_version)]
        except ValueError:
            logger.warning("GET_%s: no message type can carry that name; not answered", query.data_type)
            return []

    def _on_disconnect(self, conn):
        key = self._key(conn)
        with self._lock:
            self._flows.pop(key, None)  # a new connection (or reconnection) starts with everything streaming
            peer = self._peers.pop(key, None) if key is conn else None
        if peer is not None:
            threading.Thread(target=peer.close, daemon=True).start()

    # ------------------------------------------------------------- running
    def run(self, *, max_volumes: int | None = None, duration_s: float | None = None) -> ServeStats:
        """Serve until :meth:`stop`, ``max_volumes`` tracked, ``duration_s`` elapsed, or Ctrl-C."""
        t0 = time.monotonic()
        try:
            if self.mode == "playback":
                self._run_playback(max_volumes, duration_s, t0)
            else:
                while not self._stop.wait(0.1):
                    if max_volumes is not None and self.stats.volumes_tracked >= max_volumes:
                        break
                    if duration_s is not None and time.monotonic() - t0 >= duration_s:
                        break
        except KeyboardInterrupt:
            logger.info("interrupted")
        finally:
            self.close()
        return self.stats

    def _run_playback(self, max_volumes, duration_s, t0):
        if self.wait_client and not self._wait_first_client(duration_s, t0):
            return
        trackers = self.tracker_factory()
        epoch = None
        for frame in self._playback:
            if self._stop.is_set():
                break
            if epoch is None:  # absolute time: the recording's first frame is stamped now
                epoch = time.time() - float(frame.volume.timestamp_s)
            vol = frame.volume.with_voxels(frame.volume.voxels, timestamp_s=epoch + frame.volume.timestamp_s)
            self._play(vol, trackers)
            if max_volumes is not None and self.stats.volumes_tracked >= max_volumes:
                break
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                break
        for conn in self.endpoint.connections:  # what was played reaches the clients before they are closed
            conn.flush(5.0)

    def _wait_first_client(self, duration_s, t0) -> bool:
        """Wait until a client connects; False when stopped or ``duration_s`` ran out first."""
        logger.info("playback: waiting for a first client on %s:%d", self.host, self.port)
        self.waiting_for_client.set()
        try:
            while not self._client_seen.wait(0.1):
                if self._stop.is_set() or (duration_s is not None and time.monotonic() - t0 >= duration_s):
                    return False
            return not self._stop.is_set()
        finally:
            self.waiting_for_client.clear()

    def _play(self, vol, trackers) -> None:
        """Track one recorded volume and broadcast its IMAGE and replies (honouring each client's STP_)."""
        t_rx = time.perf_counter()
        with self._lock:
            self.stats.volumes_received += 1
        image = volume_to_image(vol, device_name=IMAGE_DEVICE, coordinates=self.coordinates)
        msgs = [image, *self.track(vol, trackers)]
        with self._lock:
            self._played = msgs
        for conn in self.endpoint.connections:
            for m in msgs:
                self._send(conn, m, conn.post)
        self._replied(t_rx)

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe)."""
        self._stop.set()
        if self._playback is not None:
            self._playback.close()

    def close(self) -> None:
        """Stop and release everything (bounded)."""
        self.stop()
        with self._lock:
            peers = list(self._peers.values())
            self._peers.clear()
        for p in peers:
            p.close()
        self.endpoint.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
