"""HTTP + WebSocket server of the browser viewer (aiohttp, in a background thread).

Why aiohttp: one well-kept dependency gives the HTTP server, WebSockets with
per-message flow control (``send_bytes`` awaits the transport's drain, so
backpressure is visible to us) and a client the tests use, with no separate
ASGI server to configure. The event loop runs in one background thread owned
by :class:`WebServer`; producers only touch the thread-safe
:class:`~echoguide.web.hub.LiveHub`.

Routes
------
``GET /``                 the viewer page (``static/index.html``)
``GET /static/...``       its ES modules and stylesheet
``GET /ws/volumes``       WebSocket, binary: newest-first volume stream (format: :mod:`echoguide.web.hub`).
                          The page acknowledges each processed volume with the text message
                          ``{"type": "ack", "seq": n}``; at most ``volume_credits`` (default 1)
                          unacknowledged volumes are in flight per client, and when a client
                          gets a credit back it is sent the *newest* volume: a slow browser skips
                          volumes (counted per client as ``skipped``) and never falls behind.
``GET /ws/state``         WebSocket, JSON: ``{"type": "hello" | "state" | "settings" | "status" |
                          "pong" | "error", ...}`` from the server (newest value of each, status
                          about once a second); from the page: ``{"type": "ping", "t_client": s}``
                          (clock-offset estimate), ``{"type": "display", "frame_index": n,
                          "latency_s": s, "fps": f}`` (end-to-end latency as displayed),
                          ``{"type": "settings", "changes": {...}}``.
``GET /api/status``       JSON: hub metrics (volume rate), the producer's metrics, viewer latency
                          percentiles, per-client stream counters, tracking state, settings.
``GET /api/settings``     current :class:`~echoguide.web.hub.ViewerSettings` as JSON.
``POST /api/settings``    partial JSON update (``Content-Type: application/json``); 400 with
                          ``{"error": ...}`` naming the bad key, else the new settings, with their
                          number in the ``X-Settings-Seq`` header (the ``seq`` of the ``settings``
                          messages on ``/ws/state`` that include the change).

Security: binds 127.0.0.1 by default; requests that carry an ``Origin`` header
from another host:port are refused (403) so a web page elsewhere cannot read
the stream or change settings; request bodies and incoming WebSocket messages
are size-limited and validated.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import json
import logging
import threading
import time
from pathlib import Path

import numpy as np
import yarl
from aiohttp import WSCloseCode, WSMsgType, web

from echoguide.web.hub import LiveHub

logger = logging.getLogger(__name__)

__all__ = ["STATIC_DIR", "WebServer"]

STATIC_DIR = Path(__file__).with_name("static")
_MAX_BODY = 64 * 1024
_STATUS_PERIOD_S = 1.0
_WAIT_S = 1.0  # every wait in the loop is bounded by this, so shutdown is always prompt


def _percentiles(values):
    if not values:
        return None
    a = np.asarray(values, dtype=np.float64)
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "n": int(a.size)}


class _Client:
    """Per-connection counters (touched in the loop thread; read under the server's lock)."""

    _ids = itertools.count(1)

    def __init__(self, kind, remote):
        self.id = next(self._ids)
        self.kind = kind
        self.remote = remote
        self.connected_unix_s = time.time()
        self.sent = 0
        self.skipped = 0
        self.acked = 0
        self.last_seq = 0
        self.last_frame_index = None
        self.in_flight = 0
        self.display_latency_s = collections.deque(maxlen=200)
        self.fps = None
        self.credit_event = asyncio.Event()

    def snapshot(self):
        return {"id": self.id, "kind": self.kind, "remote": self.remote,
                "connected_s": time.time() - self.connected_unix_s, "sent": self.sent, "skipped": self.skipped,
                "acked": self.acked, "in_flight": self.in_flight, "last_frame_index": self.last_frame_index,
                "display_latency_ms": _percentiles([1e3 * x for x in self.display_latency_s]), "fps": self.fps}


class WebServer:
    """The viewer's web server, serving a :class:`LiveHub` from a background thread.

    Parameters
    ----------
    hub : LiveHub
    host : str
        Interface to bind (default 127.0.0.1: this machine only). ``"0.0.0.0"``
        exposes the live ultrasound to the network: only on a trusted one.
    port : int
        TCP port; 0 picks a free one (see :attr:`url` after :meth:`start`).
    volume_credits : int
        Unacknowledged volumes allowed in flight per client (1-8). 1 (default) gives the lowest
        latency: the next volume leaves when the page has drawn the last one, so it is the newest
        at that moment. 2 overlaps transfer and drawing (a remote viewer on a slow link), at the
        price of up to one drawing period of extra age.
    static_dir : path, optional
        Where the page lives (default: the packaged ``static/``).

    Examples
    --------
    >>> with WebServer(LiveHub(), port=0) as server:   # doctest: +SKIP
    ...     print(server.url)
    """

    def __init__(self, hub: LiveHub, *, host: str = "127.0.0.1", port: int = 8000, volume_credits: int = 1,
                 static_dir: str | Path | None = None) -> None:
        if not isinstance(hub, LiveHub):
            raise TypeError(f"hub must be a LiveHub, got {type(hub).__name__}")
        if not isinstance(host, str) or not host:
            raise ValueError(f"host must be a non-empty string, got {host!r}")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port must be an int in [0, 65535], got {port!r}")
        if isinstance(volume_credits, bool) or not isinstance(volume_credits, int) or not 1 <= volume_credits <= 8:
            raise ValueError(f"volume_credits must be an int in [1, 8], got {volume_credits!r}")
        self.hub = hub
        self.host = host
        self._requested_port = port
        self.volume_credits = volume_credits
        self.static_dir = Path(static_dir) if static_dir is not None else STATIC_DIR
        if not (self.static_dir / "index.html").is_file():
            raise FileNotFoundError(f"viewer page not found: {self.static_dir / 'index.html'}")
        self._port = None
        self._thread = None
        self._loop = None
        self._runner = None
        self._ready = threading.Event()
        self._error = None
        self._stopping = False
        self._events = {}
        self._clients = {}
        self._websockets = set()
        self._stats_lock = threading.Lock()
        self._tasks = set()

    # ------------------------------------------------------------------ lifecycle
    @property
    def port(self) -> int:
        """The bound port (after :meth:`start`)."""
        if self._port is None:
            raise RuntimeError("the server is not started")
        return self._port

    @property
    def url(self) -> str:
        """``http://host:port/``, the viewer's address (0.0.0.0 / :: shown as 127.0.0.1)."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else ("[::1]" if self.host == "::" else self.host)
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and self._port is not None

    def start(self, *, timeout_s: float = 10.0) -> WebServer:
        """Start serving in a background thread; returns once listening.

        Raises
        ------
        OSError
            If the address cannot be bound (e.g. the port is in use).
        RuntimeError
            If already started, or the server did not come up within ``timeout_s``.
        """
        if self._thread is not None:
            raise RuntimeError("WebServer.start() called twice; create a new WebServer to restart")
        self._thread = threading.Thread(target=self._run, name=f"echoguide-web-{self.host}:{self._requested_port}",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise RuntimeError(f"web server did not start within {timeout_s} s")
        if self._error is not None:
            self._thread.join(timeout_s)
            err = self._error
            if isinstance(err, OSError):
                raise OSError(err.errno, f"cannot serve the viewer on {self.host}:{self._requested_port}: "
                                         f"{err.strerror or err}") from err
            raise RuntimeError(f"web server failed to start: {err!r}") from err
        self.hub.add_listener(self._on_hub_change)
        logger.info("viewer at %s", self.url)
        return self

    def stop(self, *, timeout_s: float = 10.0) -> None:
        """Close every connection and stop the server (bounded by ``timeout_s``). Idempotent."""
        self.hub.remove_listener(self._on_hub_change)
        loop, thread = self._loop, self._thread
        if loop is not None and thread is not None and thread.is_alive():
            fut = None
            with contextlib.suppress(RuntimeError):  # loop already closed
                fut = asyncio.run_coroutine_threadsafe(self._shutdown(timeout_s * 0.6), loop)
            if fut is not None:
                try:
                    fut.result(timeout_s * 0.8)
                except Exception as exc:  # timeout or error during shutdown: stop the loop anyway
                    logger.warning("web server shutdown incomplete: %r", exc)
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(loop.stop)
            thread.join(timeout_s * 0.2 + 1.0)
            if thread.is_alive():
                logger.warning("web server thread did not exit within %.1f s", timeout_s)

    def __enter__(self) -> WebServer:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def client_stats(self) -> list[dict]:
        """Per-connection counters: sent, skipped, acked volumes, display latency (thread-safe snapshot)."""
        with self._stats_lock:
            return [c.snapshot() for c in self._clients.values()]

    # ------------------------------------------------------------------ loop thread
    def _run(self):
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            asyncio.set_event_loop(loop)
            try:
                loop.run_until_complete(self._startup())
            except BaseException as exc:  # bind failure etc.: report to start()
                self._error = exc
                self._ready.set()
                return
            self._ready.set()
            loop.run_forever()
        finally:
            with contextlib.suppress(Exception):
                pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
                for t in pending:
                    t.cancel()
                if pending:
                    loop.run_until_complete(asyncio.wait(pending, timeout=2.0))
            loop.close()

    async def _startup(self):
        self._events = {name: asyncio.Event() for name in (*LiveHub.SLOTS, "json")}
        app = web.Application(client_max_size=_MAX_BODY)
        app.router.add_get("/", self._index)
        app.router.add_get("/index.html", self._index)
        app.router.add_get("/ws/volumes", self._ws_volumes)
        app.router.add_get("/ws/state", self._ws_state)
        app.router.add_get("/api/status", self._status)
        app.router.add_get("/api/settings", self._get_settings)
        app.router.add_post("/api/settings", self._post_settings)
        app.router.add_static("/static/", self.static_dir, follow_symlinks=False)
        app.on_response_prepare.append(self._headers)
        self._runner = web.AppRunner(app, handle_signals=False, access_log=None, shutdown_timeout=1.0)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self._requested_port)
        await site.start()
        self._port = int(self._runner.addresses[0][1])

    async def _shutdown(self, timeout_s):
        self._stopping = True
        for ev in self._events.values():
            ev.set()
        closing = [ws.close(code=WSCloseCode.GOING_AWAY, message=b"server shutting down")
                   for ws in list(self._websockets)]
        if closing:
            await asyncio.wait([asyncio.ensure_future(c) for c in closing], timeout=min(2.0, timeout_s / 2))
        for t in list(self._tasks):
            t.cancel()
        if self._runner is not None:
            await asyncio.wait_for(self._runner.cleanup(), timeout=max(timeout_s / 2, 1.0))

    def _on_hub_change(self, slot):
        """Hub listener (any thread): wake the loop's waiters for ``slot``."""
        loop = self._loop
        if loop is None or self._stopping:
            return
        with contextlib.suppress(RuntimeError):  # loop closed during shutdown
            loop.call_soon_threadsafe(self._bump, slot)

    def _bump(self, slot):
        for name in (slot, "json") if slot != "volume" else (slot,):
            ev = self._events[name]
            self._events[name] = asyncio.Event()
            ev.set()

    async def _wait(self, event, timeout=_WAIT_S):
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(event.wait(), timeout)

    def _spawn(self, coro):
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # ------------------------------------------------------------------ helpers
    @staticmethod
    async def _headers(request, response):
        response.headers["Cache-Control"] = "no-cache"
        response.headers["X-Content-Type-Options"] = "nosniff"

    @staticmethod
    def _same_origin(request) -> bool:
        origin = request.headers.get("Origin")
        if origin is None:  # not a browser cross-site request (curl, the test client, same-origin GET)
            return True
        try:
            o = yarl.URL(origin)
            h = yarl.URL(f"http://{request.host}")
            return o.host is not None and (o.host.lower(), o.port) == (h.host.lower(), h.port)
        except (ValueError, TypeError):
            return False

    def _forbid(self, request):
        logger.warning("refused cross-origin request from %s to %s", request.headers.get("Origin"), request.path)
        return web.json_response({"error": "cross-origin requests are not allowed"}, status=403)

    def status(self) -> dict:
        """The ``/api/status`` document (callable from any thread)."""
        _, metrics = self.hub.latest("metrics")
        seq, state = self.hub.latest("state")
        clients = self.client_stats()
        with self._stats_lock:
            samples = [1e3 * x for c in self._clients.values() for x in c.display_latency_s]
        tracking = None
        if state:
            tracking = {k: (state.get(k) or {}).get("status") for k in ("instrument", "target", "robot")}
            robot = state.get("robot") or {}
            tracking["robot_error_mm"] = robot.get("error_mm")
        return {"server": {"url": self.url, "time_unix_s": time.time(), "clients": clients},
                "hub": self.hub.hub_metrics(), "metrics": metrics or {},
                "viewer": {"display_latency_ms": _percentiles(samples),
                           "skipped": sum(c["skipped"] for c in clients if c["kind"] == "volumes"),
                           "sent": sum(c["sent"] for c in clients if c["kind"] == "volumes")},
                "tracking": tracking, "state_seq": seq, "settings": self.hub.settings.to_dict()}

    # ------------------------------------------------------------------ HTTP handlers
    async def _index(self, request):
        return web.FileResponse(self.static_dir / "index.html")

    async def _status(self, request):
        if not self._same_origin(request):
            return self._forbid(request)
        return web.json_response(self.status())

    async def _get_settings(self, request):
        if not self._same_origin(request):
            return self._forbid(request)
        return web.json_response(self.hub.settings.to_dict())

    async def _post_settings(self, request):
        if not self._same_origin(request):
            return self._forbid(request)
        if request.content_type != "application/json":
            return web.json_response({"error": "Content-Type must be application/json"}, status=415)
        try:
            changes = await request.json()
        except (ValueError, UnicodeDecodeError) as exc:
            return web.json_response({"error": f"body is not valid JSON: {exc}"}, status=400)
        except web.HTTPRequestEntityTooLarge:
            return web.json_response({"error": f"body larger than {_MAX_BODY} bytes"}, status=413)
        try:
            new = self.hub.update_settings(changes)
        except (TypeError, ValueError) as exc:
            return web.json_response({"error": str(exc)}, status=400)
        # the settings' number (at least this change's): the page keeps its change on the controls until
        # /ws/state pushes settings numbered this or later
        return web.json_response(new.to_dict(), headers={"X-Settings-Seq": str(self.hub.seq("settings"))})

    # ------------------------------------------------------------------ WebSockets
    def _register(self, ws, client):
        self._websockets.add(ws)
        with self._stats_lock:
            self._clients[client.id] = client

    def _unregister(self, ws, client):
        self._websockets.discard(ws)
        with self._stats_lock:
            self._clients.pop(client.id, None)

    async def _ws_volumes(self, request):
        if not self._same_origin(request):
            return self._forbid(request)
        ws = web.WebSocketResponse(compress=False, max_msg_size=4096, heartbeat=10.0)
        await ws.prepare(request)
        client = _Client("volumes", request.remote)
        self._register(ws, client)
        sender = self._spawn(self._volume_sender(ws, client))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    data = json.loads(msg.data)
                    if data.get("type") == "ack":
                        client.acked += 1
                        client.in_flight = max(client.in_flight - 1, 0)
                        client.credit_event.set()
                except (ValueError, AttributeError):
                    logger.debug("ignored malformed message on /ws/volumes")
        finally:
            sender.cancel()
            self._unregister(ws, client)
        return ws

    async def _volume_sender(self, ws, client):
        """Newest-first: whenever the client has a credit, send it the newest volume it has not had."""
        try:
            while not ws.closed and not self._stopping:
                if client.in_flight >= self.volume_credits:
                    client.credit_event.clear()
                    await self._wait(client.credit_event)
                    continue
                seq, data = self.hub.latest("volume")
                if data is None or seq <= client.last_seq:
                    await self._wait(self._events["volume"])
                    continue
                if client.last_seq:
                    client.skipped += seq - client.last_seq - 1
                client.last_seq = seq
                client.in_flight += 1
                client.sent += 1
                client.last_frame_index = int(json.loads(data[12:int.from_bytes(data[8:12], "little")])["frame_index"])
                await ws.send_bytes(data)  # awaits the transport's drain: backpressure
        except (ConnectionResetError, RuntimeError, asyncio.CancelledError):
            pass
        except Exception:
            logger.exception("volume sender failed")

    async def _ws_state(self, request):
        if not self._same_origin(request):
            return self._forbid(request)
        ws = web.WebSocketResponse(max_msg_size=_MAX_BODY, heartbeat=10.0)
        await ws.prepare(request)
        client = _Client("state", request.remote)
        self._register(ws, client)
        sender = self._spawn(self._state_sender(ws, client))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                reply = self._handle_state_message(msg.data, client)
                if reply is not None:
                    await ws.send_str(json.dumps(reply))
        except (ConnectionResetError, RuntimeError):
            pass
        finally:
            sender.cancel()
            self._unregister(ws, client)
        return ws

    def _handle_state_message(self, text, client):
        try:
            data = json.loads(text)
            kind = data.get("type")
        except (ValueError, AttributeError):
            return {"type": "error", "message": "messages must be JSON objects with a 'type'"}
        if kind == "ping":
            t = data.get("t_client")
            return {"type": "pong", "t_client": t if isinstance(t, (int, float)) else None,
                    "t_server": time.time()}
        if kind == "display":
            lat = data.get("latency_s")
            if isinstance(lat, (int, float)) and not isinstance(lat, bool) and -10.0 < lat < 60.0:
                with self._stats_lock:  # status() and client_stats() iterate it from other threads
                    client.display_latency_s.append(float(lat))
            fps = data.get("fps")
            if isinstance(fps, (int, float)) and not isinstance(fps, bool) and 0 <= fps < 1e4:
                client.fps = float(fps)
            return None
        if kind == "settings":
            try:
                self.hub.update_settings(data.get("changes"))
            except (TypeError, ValueError) as exc:
                return {"type": "error", "message": f"settings rejected: {exc}"}
            return None
        return {"type": "error", "message": f"unknown message type {kind!r}"}

    async def _state_sender(self, ws, client):
        """Newest state / settings / metrics-status, each sent once per change (latest value)."""
        sent = {"state": 0, "settings": 0}
        last_status = 0.0
        try:
            await ws.send_str(json.dumps({"type": "hello", "server_time_unix_s": time.time(),
                                          "volume_credits": self.volume_credits}))
            while not ws.closed and not self._stopping:
                ev = self._events["json"]
                for slot in ("settings", "state"):
                    seq, value = self.hub.latest(slot)
                    if seq > sent[slot] and value is not None:
                        sent[slot] = seq
                        msg = {"type": slot, slot: value.to_dict() if slot == "settings" else value}
                        if slot == "settings":
                            msg["seq"] = seq
                        await ws.send_str(json.dumps(msg))
                now = time.monotonic()
                if now - last_status >= _STATUS_PERIOD_S:
                    last_status = now
                    await ws.send_str(json.dumps({"type": "status", "status": self.status()}))
                if self.hub.seq("state") <= sent["state"] and self.hub.seq("settings") <= sent["settings"]:
                    await self._wait(ev, timeout=max(0.05, _STATUS_PERIOD_S - (time.monotonic() - last_status)))
        except (ConnectionResetError, RuntimeError, asyncio.CancelledError):
            pass
        except Exception:
            logger.exception("state sender failed")
