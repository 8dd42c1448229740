"""OpenIGTLink transports: a multi-client server, a reconnecting client, newest-value slots.

Threads, not asyncio
--------------------
Every connection has a receiving thread (blocking ``recv_into`` straight into
the :class:`~echoguide.stream.codec.MessageReader`'s preallocated buffer,
with a short socket timeout so that stop requests and stalls are noticed)
and a sending thread that drains a newest-value outbox. Reasons:

- the rest of echoguide (pipeline, numba trackers with ``nogil``, robot loop)
  is thread based; handing a decoded volume to it is one lock and a
  reference, with no event loop to cross;
- ``socket.recv_into`` releases the GIL while it waits and copies once, from
  the kernel into the final buffer; asyncio's streams (``readexactly``)
  build intermediate ``bytes`` objects, and a buffered protocol would add a
  loop thread plus a thread hand-off anyway;
- OpenIGTLink links have a handful of peers (a scanner or PLUS, 3D Slicer),
  so a thread per connection is cheap; ``max_clients`` bounds it.

Robustness: a peer is dropped (and only that peer) when it sends a header
that breaks the framing or declares a body over ``max_body_bytes`` (it is
first sent a STATUS saying why, see :func:`refusal_status`, and its
connection is closed gracefully: our side is shut down and what it still
sends is read and discarded for up to ``_LINGER_S``, so that the STATUS is
not lost to a TCP reset), when it stalls mid-message for ``stall_timeout_s``
or takes longer than ``message_timeout_s`` for one message, or when it does
not take our data within ``send_timeout_s``. A peer that is idle *between*
messages is never dropped. Messages with a bad CRC or an inconsistent body
are dropped and counted; the connection stays up. Nothing queues without
bound: incoming messages go to a callback, outgoing ones to a per-connection
outbox keyed by (type, device name) that keeps only the newest of each,
except replies posted with ``coalesce=False`` (queued in order, at most
``_MAX_QUEUED``).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import socket
import threading
import time
from collections.abc import Callable

from echoguide.stream.codec import (DEFAULT_MAX_BODY_BYTES, DEFAULT_PORT, Message, MessageReader, MessageTooLarge,
                                    ProtocolError, StatusCode, StatusMessage, encode_buffers)

from echoguide.runtime.slots import LatestSlot  # noqa: F401  (re-exported: newest-value hand-off)

logger = logging.getLogger(__name__)

__all__ = ["LatestSlot", "Connection", "IgtlServer", "IgtlClient", "Backoff", "ConnectionStats", "refusal_status"]

_POLL_S = 0.2
_MAX_OUTBOX_KEYS = 64  # coalescing (newest-value) entries of one connection's outbox
_MAX_QUEUED = 1024  # non-coalescing entries (replies that must each be sent) of one connection's outbox
_LINGER_S = 2.0  # after refusing a peer: how long what it still sends is read and discarded before closing
_REFUSAL_SEND_S = 1.0


def refusal_status(exc: ProtocolError) -> StatusMessage:
    """The STATUS a peer is sent before it is dropped for ``exc``.

    A body over the cap (:class:`~echoguide.stream.codec.MessageTooLarge`)
    gets code 11 (``RESOURCE_ERROR``: not enough resource), error name
    ``MessageTooLarge``, the refused message's device name and header
    version, and a text naming its size and the cap; any other broken header
    gets code 2 (``UNKNOWN_ERROR``), error name ``ProtocolError``, device
    name ``Connection``. The text ends with "closing the connection".
    """
    if isinstance(exc, MessageTooLarge):
        text = (f"{exc.type_name} message body of {exc.body_size} bytes is over this receiver's cap of "
                f"{exc.max_body_bytes} bytes ({exc.max_body_bytes / 2**20:g} MiB, --max-body-mb); "
                "closing the connection")
        return StatusMessage(code=StatusCode.RESOURCE_ERROR, error_name="MessageTooLarge", status_message=text,
                             device_name=exc.device_name or "Connection",
                             header_version=exc.header_version if exc.header_version in (1, 2) else 1)
    return StatusMessage(code=StatusCode.UNKNOWN_ERROR, error_name="ProtocolError",
                         status_message=f"{exc}; closing the connection"[:1000], device_name="Connection")


@dataclasses.dataclass
class Backoff:
    """Exponential reconnect delay: ``initial_s``, doubling, capped at ``max_s``; reset on success."""

    initial_s: float = 0.1
    max_s: float = 5.0
    _next: float = dataclasses.field(default=0.0, init=False, repr=False)

    def __post_init__(self):
        if not (0 < self.initial_s <= self.max_s):
            raise ValueError(f"need 0 < initial_s <= max_s, got {self.initial_s}, {self.max_s}")
        self._next = self.initial_s

    def next_delay(self) -> float:
        d = self._next
        self._next = min(self.max_s, self._next * 2.0)
        return d

    def reset(self) -> None:
        self._next = self.initial_s


@dataclasses.dataclass
class ConnectionStats:
    """Counters of one connection (reader counters plus transport events)."""

    peer: str
    messages: int = 0
    crc_errors: int = 0
    malformed: int = 0
    unknown_skipped: int = 0
    bytes_received: int = 0
    sent: int = 0
    outbox_replaced: int = 0
    closed_reason: str | None = None


def _send_all(sock, buffers, deadline):
    """Send a list of buffers (sendmsg, partial sends handled) before ``deadline``."""
    views = [memoryview(b).cast("B") for b in buffers if len(b)]
    while views:
        if time.monotonic() > deadline:
            raise TimeoutError("peer did not take the data in time")
        try:
            n = sock.sendmsg(views)
        except (socket.timeout, BlockingIOError, InterruptedError):
            continue
        while n and views:
            if n >= len(views[0]):
                n -= len(views[0])
                views.pop(0)
            else:
                views[0] = views[0][n:]
                n = 0


class Connection:
    """One OpenIGTLink TCP connection: a receiving thread and a sending thread.

    Created by :class:`IgtlServer` and :class:`IgtlClient`; not meant to be
    built directly. ``on_message(connection, message)`` is called from the
    receiving thread for every decoded message; it must return quickly
    (hand the message to a :class:`LatestSlot`).
    """

    def __init__(self, sock: socket.socket, peer: str, *, on_message: Callable, on_close: Callable | None = None,
                 max_body_bytes: int = DEFAULT_MAX_BODY_BYTES, accept_zero_crc: bool = False,
                 stall_timeout_s: float = 5.0, message_timeout_s: float = 30.0, send_timeout_s: float = 5.0):
        self.sock = sock
        self.peer = peer
        self.stats = ConnectionStats(peer)
        self._on_message = on_message
        self._on_close = on_close
        self._reader = MessageReader(max_body_bytes=max_body_bytes, accept_zero_crc=accept_zero_crc)
        self.stall_timeout_s = float(stall_timeout_s)
        self.message_timeout_s = float(message_timeout_s)
        self.send_timeout_s = float(send_timeout_s)
        self._send_lock = threading.Lock()
        self._out_cond = threading.Condition()
        self._outbox: collections.OrderedDict = collections.OrderedDict()
        self._queued = 0  # non-coalescing entries in the outbox
        self._seq = 0
        self._sending = False  # the send loop holds a message taken from the outbox
        self._closed = threading.Event()
        self.last_bytes_s = 0.0
        self._close_lock = threading.Lock()
        sock.settimeout(_POLL_S)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass
        self._rx = threading.Thread(target=self._receive_loop, name=f"igtl-rx {peer}", daemon=True)
        self._tx = threading.Thread(target=self._send_loop, name=f"igtl-tx {peer}", daemon=True)

    def start(self) -> "Connection":
        self._rx.start()
        self._tx.start()
        return self

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def wait_closed(self, timeout: float) -> bool:
        return self._closed.wait(timeout)

    # ---------------------------------------------------------------- sending
    def send(self, message: Message | list, *, timeout_s: float | None = None) -> None:
        """Send now, blocking until the kernel took it (bounded by ``timeout_s``, default ``send_timeout_s``).

        ``message`` is a Message or pre-encoded buffers (:func:`encode_buffers`).

        Raises
        ------
        ConnectionError
            The connection is closed, or the peer did not take the data in time
            (the connection is then closed: a partial message breaks the framing).
        """
        buffers = encode_buffers(message) if isinstance(message, Message) else message
        if self.closed:
            raise ConnectionError(f"connection to {self.peer} is closed")
        deadline = time.monotonic() + (self.send_timeout_s if timeout_s is None else timeout_s)
        with self._send_lock:
            try:
                _send_all(self.sock, buffers, deadline)
            except (OSError, TimeoutError) as exc:
                self.close(f"send failed: {exc}")
                raise ConnectionError(f"send to {self.peer} failed: {exc}") from exc
        self.stats.sent += 1

    def post(self, message: Message, *, coalesce: bool = True) -> None:
        """Queue for sending without blocking, in order.

        With ``coalesce`` (default: the newest value of a stream) the message
        replaces an unsent one of the same type and device name; without, it
        is queued on its own (a reply each request must get, e.g. the STATUS
        answering one IMAGE, or a query's answer), up to ``_MAX_QUEUED``
        such messages (beyond that the oldest is dropped, counted in
        ``stats.outbox_replaced``).
        """
        if self.closed:
            return
        buffers = encode_buffers(message)
        with self._out_cond:
            if coalesce:
                key = (message.type_name, message.device_name)
                if key in self._outbox:
                    self.stats.outbox_replaced += 1
                    del self._outbox[key]
                elif len(self._outbox) - self._queued >= _MAX_OUTBOX_KEYS:
                    self._drop_oldest(queued=False)
            else:
                self._seq += 1
                key = ("", self._seq)  # a key no message type has: never replaced
                if self._queued >= _MAX_QUEUED:
                    self._drop_oldest(queued=True)
                self._queued += 1
            self._outbox[key] = buffers
            self._out_cond.notify_all()  # the send loop, and any flush() waiting

    def _drop_oldest(self, *, queued: bool) -> None:
        for key in self._outbox:
            if (key[0] == "") == queued:
                del self._outbox[key]
                self._queued -= int(queued)
                self.stats.outbox_replaced += 1
                return

    def flush(self, timeout: float) -> bool:
        """Wait (bounded by ``timeout`` seconds) until every posted message was handed to the kernel.

        Returns True when the outbox is empty and nothing is being sent, False
        on timeout or when the connection closed first.
        """
        deadline = time.monotonic() + float(timeout)
        with self._out_cond:
            while self._outbox or self._sending:
                left = deadline - time.monotonic()
                if self.closed or left <= 0:
                    return False
                self._out_cond.wait(min(left, _POLL_S))
        return not self.closed

    def _send_loop(self):
        while not self.closed:
            with self._out_cond:
                if not self._outbox:
                    self._out_cond.wait(_POLL_S)
                    continue
                key, buffers = self._outbox.popitem(last=False)
                self._queued -= int(key[0] == "")
                self._sending = True
            try:
                self.send(buffers)
            except ConnectionError:
                return
            finally:
                with self._out_cond:
                    self._sending = False
                    self._out_cond.notify_all()

    # -------------------------------------------------------------- receiving
    def _receive_loop(self):
        reader, sock = self._reader, self.sock
        reason = "peer closed the connection"
        last_progress = started = time.monotonic()
        try:
            while not self.closed:
                buf = reader.buffer()
                try:
                    n = sock.recv_into(buf)
                except socket.timeout:
                    if reader.in_message:
                        now = time.monotonic()
                        if now - last_progress > self.stall_timeout_s:
                            reason = f"stalled mid-message for {self.stall_timeout_s:g} s"
                            break
                        if now - started > self.message_timeout_s:
                            reason = f"message not complete within {self.message_timeout_s:g} s"
                            break
                    continue
                if n == 0:
                    if reader.in_message:
                        reason = "peer disconnected mid-message"
                    break
                now = time.monotonic()
                if not reader.in_message:
                    started = now
                last_progress = now
                self.last_bytes_s = time.perf_counter()  # when the newest bytes arrived (latency accounting)
                msg = reader.advance(n)
                if msg is not None:
                    self._sync_stats()
                    try:
                        self._on_message(self, msg)
                    except Exception:  # a consumer bug must not kill the link
                        logger.exception("message handler failed for %s from %s", msg.type_name, self.peer)
        except ProtocolError as exc:
            reason = f"protocol error: {exc}"
            self._refuse(exc)
        except OSError as exc:
            reason = f"socket error: {exc}"
        finally:
            self._sync_stats()
            self.close(reason)

    def _refuse(self, exc: ProtocolError) -> None:
        """Tell the peer why it is dropped (a STATUS), then shut our side and discard its bytes, bounded."""
        try:
            self.send(refusal_status(exc), timeout_s=_REFUSAL_SEND_S)
        except (ConnectionError, ValueError, TypeError) as err:
            logger.debug("could not tell %s why it is dropped: %s", self.peer, err)
            return
        try:
            self.sock.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + _LINGER_S
            scratch = bytearray(1 << 16)
            while time.monotonic() < deadline and not self.closed:
                try:
                    if self.sock.recv_into(scratch) == 0:
                        break
                except socket.timeout:
                    continue
        except OSError:
            pass

    def _sync_stats(self):
        r, s = self._reader.stats, self.stats
        s.messages, s.crc_errors, s.malformed = r.messages, r.crc_errors, r.malformed
        s.unknown_skipped, s.bytes_received = r.unknown_skipped, r.bytes_received

    def close(self, reason: str = "closed locally") -> None:
        with self._close_lock:
            if self._closed.is_set():
                return
            self.stats.closed_reason = reason
            self._closed.set()
        (logger.info if reason in ("closed locally", "peer closed the connection") else logger.warning)(
            "OpenIGTLink connection %s closed: %s", self.peer, reason)
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        with self._out_cond:
            self._out_cond.notify_all()
        if self._on_close is not None:
            try:
                self._on_close(self)
            except Exception:
                logger.exception("close handler failed for %s", self.peer)

    def join(self, timeout: float = 2.0) -> None:
        for t in (self._rx, self._tx):
            if t.is_alive() and t is not threading.current_thread():
                t.join(timeout)


class _Endpoint:
    def __init__(self, on_message, on_connect, on_disconnect, conn_kw):
        self._user_on_message = on_message
        self._on_connect = on_connect
        self._on_disconnect = on_disconnect
        self._conn_kw = conn_kw
        self._stop = threading.Event()

    def _handle(self, conn, msg):
        if self._user_on_message is not None:
            self._user_on_message(conn, msg)

    def _closed_conn(self, conn):
        if self._on_disconnect is not None:
            self._on_disconnect(conn)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class IgtlServer(_Endpoint):
    """An OpenIGTLink TCP server for several clients at once.

    Parameters
    ----------
    host : str
        Interface to bind; ``127.0.0.1`` unless told otherwise (``0.0.0.0``
        exposes the server to the network).
    port : int
        TCP port; 0 picks a free one (see :attr:`port`). Default 18944.
    on_message : callable(connection, message), optional
        Called from the connection's receiving thread.
    on_connect, on_disconnect : callable(connection), optional
    max_clients : int
        Further connections are closed at once (logged).
    max_body_bytes, accept_zero_crc, stall_timeout_s, message_timeout_s, send_timeout_s
        See :class:`Connection` and :class:`~echoguide.stream.codec.MessageReader`.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, on_message=None, on_connect=None,
                 on_disconnect=None, max_clients: int = 8, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
                 accept_zero_crc: bool = False, stall_timeout_s: float = 5.0, message_timeout_s: float = 30.0,
                 send_timeout_s: float = 5.0):
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port must be an int in [0, 65535], got {port!r}")
        if not isinstance(max_clients, int) or max_clients < 1:
            raise ValueError(f"max_clients must be a positive int, got {max_clients!r}")
        super().__init__(on_message, on_connect, on_disconnect,
                         dict(max_body_bytes=max_body_bytes, accept_zero_crc=accept_zero_crc,
                              stall_timeout_s=stall_timeout_s, message_timeout_s=message_timeout_s,
                              send_timeout_s=send_timeout_s))
        self.max_clients = max_clients
        self._lock = threading.Lock()
        self._conns: list[Connection] = []
        self.closed_stats: collections.deque = collections.deque(maxlen=256)
        self.rejected = 0
        self._listener = socket.create_server((host, port), reuse_port=False)
        self._listener.settimeout(_POLL_S)
        self.host = host
        self.port = self._listener.getsockname()[1]
        self._thread = threading.Thread(target=self._accept_loop, name=f"igtl-server :{self.port}", daemon=True)
        self._thread.start()
        logger.info("OpenIGTLink server listening on %s:%d", host, self.port)

    @property
    def address(self) -> tuple:
        return (self.host, self.port)

    @property
    def connections(self) -> list:
        """Snapshot of the open connections."""
        with self._lock:
            return list(self._conns)

    def _accept_loop(self):
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                logger.exception("accept failed")
                time.sleep(_POLL_S)
                continue
            peer = f"{addr[0]}:{addr[1]}"
            with self._lock:
                full = len(self._conns) >= self.max_clients
            if full:
                self.rejected += 1
                logger.warning("OpenIGTLink server: refusing %s (max_clients=%d reached)", peer, self.max_clients)
                sock.close()
                continue
            conn = Connection(sock, peer, on_message=self._handle, on_close=self._remove, **self._conn_kw)
            with self._lock:
                self._conns.append(conn)
            logger.info("OpenIGTLink client connected: %s", peer)
            if self._on_connect is not None:
                try:
                    self._on_connect(conn)
                except Exception:
                    logger.exception("connect handler failed for %s", peer)
            conn.start()

    def _remove(self, conn):
        with self._lock:
            if conn in self._conns:
                self._conns.remove(conn)
        self.closed_stats.append(conn.stats)
        self._closed_conn(conn)

    def broadcast(self, message: Message) -> None:
        """Post a message to every connected client (newest-value, non-blocking)."""
        for conn in self.connections:
            conn.post(message)

    def close(self) -> None:
        """Stop accepting, close every connection and join the threads (bounded)."""
        self._stop.set()
        try:
            self._listener.close()
        except OSError:
            pass
        self._thread.join(2.0)
        conns = self.connections
        for conn in conns:
            conn.close()
        for conn in conns:
            conn.join()


class IgtlClient(_Endpoint):
    """An OpenIGTLink TCP client that reconnects with exponential backoff.

    Parameters
    ----------
    host, port : str, int
    on_message, on_connect, on_disconnect : callables, optional
        As for :class:`IgtlServer`.
    reconnect : bool
        Reconnect after a failure or disconnection (default True).
    backoff : Backoff, optional
        Delays between attempts (default 0.1 s doubling to 5 s).
    connect_timeout_s : float
    on_connect_failed : callable(exception, retry_in_s), optional
        Called from the client's thread after each failed attempt, with the
        delay before the next one (None: no retry), e.g. to show a status line.
    other keyword arguments
        See :class:`Connection`.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, on_message=None, on_connect=None,
                 on_disconnect=None, reconnect: bool = True, backoff: Backoff | None = None,
                 connect_timeout_s: float = 2.0, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
                 accept_zero_crc: bool = False, stall_timeout_s: float = 5.0, message_timeout_s: float = 30.0,
                 send_timeout_s: float = 5.0, on_connect_failed=None):
        if not isinstance(port, int) or not 1 <= port <= 65535:
            raise ValueError(f"port must be an int in [1, 65535], got {port!r}")
        super().__init__(on_message, on_connect, on_disconnect,
                         dict(max_body_bytes=max_body_bytes, accept_zero_crc=accept_zero_crc,
                              stall_timeout_s=stall_timeout_s, message_timeout_s=message_timeout_s,
                              send_timeout_s=send_timeout_s))
        self.host, self.port = host, port
        self.reconnect = bool(reconnect)
        self.backoff = backoff or Backoff()
        self.connect_timeout_s = float(connect_timeout_s)
        self.connects = 0
        self.failed_attempts = 0
        self._on_connect_failed = on_connect_failed
        self._conn: Connection | None = None
        self._connected = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"igtl-client {host}:{port}", daemon=True)
        self._thread.start()

    @property
    def connection(self) -> Connection | None:
        c = self._conn
        return c if c is not None and not c.closed else None

    @property
    def connections(self) -> list:
        c = self.connection
        return [c] if c is not None else []

    def wait_connected(self, timeout: float) -> bool:
        """Wait (bounded by ``timeout`` seconds) until connected; True if connected.

        Right after a drop the "connected" flag can still be set for a moment while the connection is
        already closed; that state is waited through (polled every 10 ms) rather than answered with False.
        """
        deadline = time.monotonic() + float(timeout)
        while True:
            if self.connection is not None and self._connected.is_set():
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            if self._connected.is_set():  # stale: the client thread has not noticed the drop yet
                time.sleep(min(0.01, remaining))
            else:
                self._connected.wait(remaining)

    def send(self, message: Message, *, timeout_s: float | None = None) -> None:
        """Send on the current connection (blocking, bounded); ConnectionError if not connected."""
        conn = self.connection
        if conn is None:
            raise ConnectionError(f"not connected to {self.host}:{self.port}")
        conn.send(message, timeout_s=timeout_s)

    def post(self, message: Message, *, coalesce: bool = True) -> None:
        """Non-blocking send (see :meth:`Connection.post`); silently dropped while disconnected."""
        conn = self.connection
        if conn is not None:
            conn.post(message, coalesce=coalesce)

    broadcast = post

    def _run(self):
        while not self._stop.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
            except OSError as exc:
                self.failed_attempts += 1
                delay = self.backoff.next_delay()
                logger.debug("connect to %s:%d failed (%s); retrying in %.2f s", self.host, self.port, exc, delay)
                if self._on_connect_failed is not None and not self._stop.is_set():
                    try:
                        self._on_connect_failed(exc, delay if self.reconnect else None)
                    except Exception:
                        logger.exception("connect-failed handler failed")
                if not self.reconnect or self._stop.wait(delay):
                    if not self.reconnect:
                        logger.warning("connect to %s:%d failed: %s", self.host, self.port, exc)
                    return
                continue
            self.backoff.reset()
            self.connects += 1
            peer = f"{self.host}:{self.port}"
            conn = Connection(sock, peer, on_message=self._handle, on_close=self._closed_conn, **self._conn_kw)
            self._conn = conn
            logger.info("connected to OpenIGTLink server %s", peer)
            if self._on_connect is not None:
                try:
                    self._on_connect(conn)
                except Exception:
                    logger.exception("connect handler failed")
            conn.start()
            self._connected.set()
            while not conn.closed and not self._stop.is_set():
                conn.wait_closed(_POLL_S)
            self._connected.clear()
            conn.close()
            conn.join()
            if not self.reconnect or self._stop.is_set():
                return
            if self._stop.wait(self.backoff.next_delay()):
                return

    def close(self) -> None:
        """Disconnect and stop reconnecting (bounded join)."""
        self._stop.set()
        conn = self._conn
        if conn is not None:
            conn.close()
        self._thread.join(3.0)
