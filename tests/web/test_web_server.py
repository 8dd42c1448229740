"""WebServer over real sockets on 127.0.0.1:0 (aiohttp client): page, status, settings, streams, lifecycle."""

import asyncio
import json
import socket
import threading

import aiohttp
import numpy as np
import pytest
from echoguide import Volume
from echoguide.web import LiveHub, WebServer, decode_volume

# Bounds, generous for a loaded 2-core machine; each wait is over as soon as what it waits for arrives.
WAIT_S = 120.0
TIMEOUT = aiohttp.ClientTimeout(total=WAIT_S)


def _vol(n):
    return Volume.from_spacing(np.full((8, 6, 5), n % 256, np.uint8), (1.0, 1.0, 1.0), frame_index=n)


def run(coro):
    """Run a client coroutine to completion in its own thread (the browser tests' sync Playwright keeps
    an event loop on the main thread), bounded by WAIT_S."""
    result = {}

    def target():
        try:
            result["value"] = asyncio.run(asyncio.wait_for(coro, WAIT_S))
        except BaseException as exc:  # re-raised in the test's thread
            result["error"] = exc

    t = threading.Thread(target=target)
    t.start()
    t.join(WAIT_S + 10)
    assert not t.is_alive(), "client coroutine did not finish"
    if "error" in result:
        raise result["error"]
    return result["value"]


def test_page_static_status_and_settings(hub_server):
    hub, server = hub_server
    assert server.url.startswith("http://127.0.0.1:") and server.port > 0

    async def go():
        async with aiohttp.ClientSession(timeout=TIMEOUT) as s:
            async with s.get(server.url) as r:
                assert r.status == 200 and "echoguide" in await r.text()
            for name in ("main.js", "renderer.js", "camera.js", "slices.js", "slices2d.js", "legend.js", "gpuinfo.js",
                         "net.js", "style.css"):
                async with s.get(server.url + f"static/{name}") as r:
                    assert r.status == 200, name
            async with s.get(server.url + "static/../hub.py") as r:
                assert r.status in (403, 404)
            async with s.get(server.url + "api/status") as r:
                st = await r.json()
            assert {"server", "hub", "metrics", "viewer", "tracking", "settings"} <= set(st)
            async with s.post(server.url + "api/settings", json={"stereo_mode": "side-by-side"}) as r:
                assert r.status == 200 and (await r.json())["stereo_mode"] == "side-by-side"
                assert int(r.headers["X-Settings-Seq"]) == hub.seq("settings") == 2  # the settings' number
            async with s.post(server.url + "api/settings", json={"eye_separation_mm": 1000}) as r:
                assert r.status == 400 and "eye_separation_mm" in (await r.json())["error"]
            # the depth range: validated, with the bad limit and the allowed range named
            async with s.post(server.url + "api/settings", json={"depth_range_mm": [4.5, 60]}) as r:
                assert r.status == 200 and (await r.json())["depth_range_mm"] == [4.5, 60.0]
            for bad, words in [([-1, 60], ("depth_range_mm[0]", "near", "[0.0, 500.0]", "-1")),
                               ([10, 900], ("depth_range_mm[1]", "far", "[0.0, 500.0]", "900")),
                               ([30, 20], ("near < far", "30", "20")), ([5], ("[near, far]",)),
                               (["a", 9], ("depth_range_mm[0]", "number")), ([1, True], ("depth_range_mm[1]",))]:
                async with s.post(server.url + "api/settings", json={"depth_range_mm": bad}) as r:
                    err = (await r.json())["error"]
                    assert r.status == 400 and all(w in err for w in words), (bad, err)
            async with s.post(server.url + "api/settings", data="stereo_mode=mono") as r:
                assert r.status == 415
            async with s.post(server.url + "api/settings", data=b"{", headers={"Content-Type": "application/json"}) as r:
                assert r.status == 400
            async with s.post(server.url + "api/settings", json={"stereo_mode": "mono"},
                              headers={"Origin": "http://evil.example"}) as r:
                assert r.status == 403
            async with s.get(server.url + "api/settings") as r:
                assert (await r.json())["stereo_mode"] == "side-by-side"

    run(go())
    assert hub.settings.stereo_mode == "side-by-side" and hub.settings.depth_range_mm == (4.5, 60.0)


def test_volume_stream_is_newest_first_with_credits():
    hub = LiveHub()
    with WebServer(hub, port=0, volume_credits=2) as server:
        _newest_first(hub, server)


def _newest_first(hub, server):
    ws_url = server.url.replace("http", "ws") + "ws/volumes"

    async def go():
        async with aiohttp.ClientSession(timeout=TIMEOUT) as s, s.ws_connect(ws_url) as ws:
            first = []
            for n in range(2):  # the client acknowledges nothing: two volumes use up its two credits
                hub.publish_volume(_vol(n), frame_index=n)
                first.append(decode_volume(await ws.receive_bytes(timeout=WAIT_S)))
            for n in range(2, 10):
                hub.publish_volume(_vol(n), frame_index=n)
            # nothing more without a credit. (A correct server never sends here, so this short wait cannot fail
            # on a slow machine; it only gives a credit-ignoring server time to show itself. The deterministic
            # half is the server's own count: two in flight, two sent.)
            with pytest.raises(asyncio.TimeoutError):
                await ws.receive(timeout=0.5)
            (c,) = [c for c in server.client_stats() if c["kind"] == "volumes"]
            assert (c["sent"], c["in_flight"]) == (2, 2)
            await ws.send_str(json.dumps({"type": "ack", "seq": first[0].header["seq"]}))
            newest = decode_volume(await ws.receive_bytes(timeout=WAIT_S))
            return first, newest

    first, newest = run(go())
    assert [m.frame_index for m in first] == [0, 1]
    assert newest.frame_index == 9 and newest.header["seq"] == 10  # skipped straight to the newest
    np.testing.assert_array_equal(newest.voxels, _vol(9).voxels)


@pytest.mark.parametrize("credits", [1, 2])
def test_skipped_volumes_are_counted(credits):
    hub = LiveHub()
    with WebServer(hub, port=0, volume_credits=credits) as server:
        _count_skipped(hub, server, credits)


def _count_skipped(hub, server, credits):
    ws_url = server.url.replace("http", "ws") + "ws/volumes"

    async def go():
        async with aiohttp.ClientSession(timeout=TIMEOUT) as s, s.ws_connect(ws_url) as ws:
            hub.publish_volume(_vol(0), frame_index=0)
            m = decode_volume(await ws.receive_bytes(timeout=WAIT_S))
            await ws.send_str(json.dumps({"type": "ack", "seq": m.header["seq"]}))
            hub.publish_volume(_vol(1), frame_index=1)
            m = decode_volume(await ws.receive_bytes(timeout=WAIT_S))
            # frame 1 stays unacknowledged: frames 2..5 are published while it is in flight (with 2
            # credits, one of them may go out at once; with 1, none until the ack)
            for n in range(2, 6):
                hub.publish_volume(_vol(n), frame_index=n)
            got = [decode_volume(await ws.receive_bytes(timeout=WAIT_S)).frame_index] if credits == 2 else []
            while not got or got[-1] != 5:
                await ws.send_str(json.dumps({"type": "ack", "seq": 0}))
                got.append(decode_volume(await ws.receive_bytes(timeout=WAIT_S)).frame_index)
            stats = [c for c in server.client_stats() if c["kind"] == "volumes"]
            return got, stats

    got, stats = run(go())
    assert got == sorted(got) and got[-1] == 5
    if credits == 1:
        assert got == [5]  # straight to the newest
    (c,) = stats
    assert c["sent"] == 2 + len(got) and c["skipped"] == 4 - len(got)


def test_state_stream_hello_settings_state_pong_and_errors(hub_server):
    hub, server = hub_server
    ws_url = server.url.replace("http", "ws") + "ws/state"

    async def until(ws, kind):
        while True:
            m = json.loads(await ws.receive_str(timeout=WAIT_S))
            if m["type"] == kind:
                return m

    async def go():
        async with aiohttp.ClientSession(timeout=TIMEOUT) as s, s.ws_connect(ws_url) as ws:
            assert (await until(ws, "hello"))["server_time_unix_s"] > 0
            first = await until(ws, "settings")
            assert first["settings"]["stereo_mode"] == "anaglyph" and first["seq"] == hub.seq("settings")
            hub.publish_state({"frame_index": 3, "instrument": {"tip_mm": [1, 2, 3], "status": "tracking"}})
            st = (await until(ws, "state"))["state"]
            assert st["frame_index"] == 3 and st["instrument"]["tip_mm"] == [1, 2, 3]
            await ws.send_str(json.dumps({"type": "ping", "t_client": 12.5}))
            pong = await until(ws, "pong")
            assert pong["t_client"] == 12.5 and pong["t_server"] > 0
            await ws.send_str(json.dumps({"type": "settings", "changes": {"stereo_mode": "mono"}}))
            second = await until(ws, "settings")
            assert second["settings"]["stereo_mode"] == "mono" and second["seq"] == first["seq"] + 1
            await ws.send_str(json.dumps({"type": "settings", "changes": {"stereo_mode": "holo"}}))
            assert "stereo_mode" in (await until(ws, "error"))["message"]
            await ws.send_str("not json")
            await until(ws, "error")
            await ws.send_str(json.dumps({"type": "display", "frame_index": 3, "latency_s": 0.05, "fps": 30}))
            status = (await until(ws, "status"))["status"]
            return status

    status = run(go())
    assert status["tracking"]["instrument"] == "tracking"
    assert hub.settings.stereo_mode == "mono"


def test_cross_origin_websocket_is_refused(hub_server):
    _, server = hub_server

    async def go():
        async with aiohttp.ClientSession(timeout=TIMEOUT) as s:
            with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                await s.ws_connect(server.url.replace("http", "ws") + "ws/volumes",
                                   headers={"Origin": "http://evil.example:8000"})
            return info.value.status

    assert run(go()) == 403


def test_lifecycle_port_in_use_stop_and_restart_on_same_port():
    hub = LiveHub()
    with WebServer(hub, port=0) as a:
        port = a.port
        with pytest.raises(OSError, match=f"{port}"):
            WebServer(hub, port=port).start()
    a.stop()  # idempotent
    with socket.socket() as probe:  # the port is free again
        probe.bind(("127.0.0.1", port))
    with WebServer(hub, port=port) as b:
        assert b.port == port


@pytest.mark.parametrize("kw, exc", [({"port": -1}, ValueError), ({"port": "80"}, ValueError),
                                     ({"host": ""}, ValueError), ({"volume_credits": 0}, ValueError)])
def test_bad_arguments(kw, exc):
    with pytest.raises(exc):
        WebServer(LiveHub(), **kw)
    with pytest.raises(TypeError):
        WebServer(object())


@pytest.mark.realtime
def test_module_entry_point_serves_the_simulation(capsys):
    from echoguide.web.__main__ import main

    assert main(["--source", "sim", "--port", "0", "--duration", "1.5"]) == 0
    err = capsys.readouterr().err
    assert "echoguide viewer: http://127.0.0.1:" in err and "rate" in err


def test_module_entry_point_reports_a_busy_port(capsys):
    from echoguide.web.__main__ import main

    with WebServer(LiveHub(), port=0) as busy:
        assert main(["--port", str(busy.port), "--duration", "1", "--quiet"]) == 2
    assert "cannot serve the viewer" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--scene", "moon"], "--scene must be one of beating-heart, servo-tank, tank (or heart = beating-heart), got moon"),
    (["--port", "70000"], "--port must be an integer in [0, 65535], got 70000"),
    (["--seed", "-1"], "--seed must be an integer >= 0, got -1"),
    (["--duration", "0"], "--duration must be > 0 (s), got 0"),
])
def test_module_entry_point_checks_its_arguments_as_echoguide_does(argv, message, capsys):
    from echoguide.web.__main__ import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and message in err


def test_module_entry_point_takes_the_same_scene_names_as_simulate():
    from echoguide import _cli_args as A
    from echoguide.web.__main__ import build_parser

    parse = build_parser().parse_args
    assert [parse(["--scene", name]).scene for name in A.SCENE_NAMES] == list(A.SCENE_NAMES)
    assert parse(["--scene", "heart"]).scene == "beating-heart" and parse([]).scene == "beating-heart"


@pytest.mark.parametrize("scene", ["beating-heart", "servo-tank", "tank"])
def test_every_scene_name_streams_in_the_viewer(scene):
    """Each name --scene accepts gives a feed that renders a frame (the feed's own scene construction)."""
    from echoguide.web import SimulationFeed

    feed = SimulationFeed(LiveHub(), scene=scene, seed=0)
    assert feed.scene.name == scene
    sim = feed.scene.simulate(0.0, 0)
    assert sim.volume.voxels.size > 0
