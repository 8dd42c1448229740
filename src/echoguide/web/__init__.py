"""Live stereo browser viewer: a thread-safe hub, an aiohttp HTTP + WebSocket server and a WebGL2 page.

>>> from echoguide.web import LiveHub, WebServer
>>> hub = LiveHub()
>>> with WebServer(hub, port=0) as server:                # doctest: +SKIP
...     print(server.url)                                  # open in a browser
...     hub.publish_volume(volume, frame_index=0)
...     hub.publish_state({"frame_index": 0, "instrument": {"tip_mm": [0, 0, 50], "direction": [0, 0, -1]}})

``python -m echoguide.web --source sim`` serves the beating-heart simulator
with ground-truth overlays (see :mod:`echoguide.web.simulation`).
"""

from echoguide.web.hub import STEREO_MODES, LiveHub, ViewerSettings, VolumeMessage, decode_volume, encode_volume


def __getattr__(name):
    # the server pulls in aiohttp; import it only when used
    if name == "WebServer":
        from echoguide.web.server import WebServer
        return WebServer
    if name in ("SimulationFeed", "serve_simulation", "state_from_truth"):
        from echoguide.web import simulation
        return getattr(simulation, name)
    raise AttributeError(f"module 'echoguide.web' has no attribute {name!r}")


__all__ = [
    "STEREO_MODES",
    "LiveHub",
    "SimulationFeed",
    "ViewerSettings",
    "VolumeMessage",
    "WebServer",
    "decode_volume",
    "encode_volume",
    "serve_simulation",
    "state_from_truth",
]
