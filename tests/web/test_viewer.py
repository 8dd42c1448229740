"""The viewer in a real headless Chromium (system package, software WebGL2), against the CPU reference renderer.

Every wait is on a page condition that must come to hold (frames drawn, settings or state received and drawn,
socket state), bounded by the page fixture's generous timeout (web_support.WAIT_MS) and over as soon as it holds;
nothing sleeps, and nothing depends on rates or durations.
Screenshots go to pytest's tmp dir (``viewer-screenshots*``); representative ones to docs/images/viewer-*.png with ECHOGUIDE_UPDATE_DOC_IMAGES=1.
"""


import json
import urllib.request

import numpy as np
import pytest
from echoguide.render import Camera, project, render, stereo_cameras, to_uint8
from echoguide.web import WebServer

from web_support import (WAIT_MS, capture, copy_to_docs, make_test_volume, panel_pixels, save_shot, slice_pixels,
                         wait_rendered)

SIZE = (320, 240)
FULL_SCALE = 255.0
# WebGL2 (headless Chromium, SwiftShader) against the CPU reference, measured on every comparison in this file
# (issue 20; three fresh browsers, identical to the last bit): mean |difference| 0.0004 to 0.0012 grey levels
# (0.0001 % to 0.0005 % of full scale), 99th percentile 0, max 1 grey level: at most 0.12 % of the pixels
# (71 of 57 552) one step off, where float32 and the reference's float64 compositing round to neighbouring
# uint8 levels. The bounds sit just above that: any pixel 2 or more levels off fails, and so does a mean of
# 0.005 grey levels (0.002 % of full scale, 1 pixel in 200 one step off; about 4x the worst scene), which a
# systematic error (a sampling offset, a step-size or transfer-function slip) exceeds many times over.
MAD_MAX_GREY = 0.005
MAX_DIFF_GREY = 1.0
OVERLAYS_OFF = {"instrument": False, "target": False, "port": False, "slices": False}


def open_viewer(page, server, size=SIZE):
    page.goto(f"{server.url}?size={size[0]}x{size[1]}")
    page.wait_for_function("window.echoguide !== undefined")
    assert page.evaluate("window.echoguide.webgl2"), f"no WebGL2 in the test browser: {page.evaluate('window.echoguide.errors')}"


def cpu_reference(volume, camera, settings):
    """The CPU reference of the page's picture: the viewer's transfer function and depth range, mirrored."""
    r = render(volume, camera, transfer=settings.transfer_lut(), early_termination=True,
               depth_range_mm=settings.depth_range_mm)
    return to_uint8(r.image).astype(np.float64)


def assert_matches_reference(gpu, ref, what, mask=None):
    """The page's pixels ``gpu`` equal the CPU reference ``ref`` (grey levels, 0..255) within the measured bounds."""
    d = np.abs(gpu - ref)
    if mask is not None:
        d = d[mask]
    mad, p99, worst = d.mean(), np.percentile(d, 99), d.max()
    print(f"{what}: WebGL2 vs CPU reference MAD {mad:.4f} grey levels ({100 * mad / FULL_SCALE:.5f} % of full "
          f"scale), 99th percentile {p99:.0f}, max {worst:.0f}, {int((d > 0).sum())} of {d.size} pixels differ")
    assert worst <= MAX_DIFF_GREY and mad < MAD_MAX_GREY, (
        f"{what}: MAD {mad:.4f} grey levels (bound {MAD_MAX_GREY}), max {worst:.0f} (bound {MAX_DIFF_GREY:.0f})")
    return mad


def page_camera(page, name="mono"):
    cams = {c["name"]: c for c in page.evaluate("window.echoguide.cameras()")}
    c = cams[name]["camera"]
    return Camera(tuple(c["eye_mm"]), tuple(c["look_at_mm"]), tuple(c["up"]), c["fov_y_deg"], c["width"], c["height"])


def test_webgl_render_matches_cpu_reference(hub_server, page, test_volume, shots_dir):
    hub, server = hub_server
    hub.update_settings({"stereo_mode": "mono", "overlays": OVERLAYS_OFF})
    hub.publish_volume(test_volume, frame_index=11)
    open_viewer(page, server)
    wait_rendered(page, frame_index=11, mode="mono")
    img = capture(page)
    cam = Camera.for_volume(test_volume, width=SIZE[0], height=SIZE[1])
    # the page built exactly the reference camera
    pc = page_camera(page)
    np.testing.assert_allclose(pc.eye_mm, cam.eye_mm, rtol=0, atol=1e-6)
    np.testing.assert_allclose(pc.look_at_mm, cam.look_at_mm, rtol=0, atol=1e-9)
    assert (pc.width, pc.height, pc.fov_y_deg) == (cam.width, cam.height, cam.fov_y_deg)
    ref = cpu_reference(test_volume, cam, hub.settings)
    gpu = img[:, :, 0].astype(np.float64)
    assert np.array_equal(img[:, :, 0], img[:, :, 1]) and np.array_equal(img[:, :, 0], img[:, :, 2])  # grey
    print(f"mean image {ref.mean():.1f}, {(ref > 0).mean():.0%} non-black")
    assert ref.std() > 10 and (ref > 20).mean() > 0.05  # the reference itself is a real picture
    assert_matches_reference(gpu, ref, "test volume")
    save_shot(page, shots_dir, "cpu-match-webgl")
    # a transfer-function change takes effect live and still matches the reference with the new LUT
    before = page.evaluate("window.echoguide.renderCount")
    hub.update_settings({"tissue_opacity": 0.06, "bright": [0.75, 0.95]})
    wait_rendered(page, after_render=before, condition="window.echoguide.settings.tissue_opacity === 0.06")
    gpu2 = capture(page)[:, :, 0].astype(np.float64)
    ref2 = cpu_reference(test_volume, cam, hub.settings)
    assert np.mean(np.abs(ref2 - ref)) > 2.0  # the new transfer function changes the picture...
    assert_matches_reference(gpu2, ref2, "test volume, new transfer function")  # ...and the page follows it
    from PIL import Image

    side = np.concatenate([gpu, np.full((SIZE[1], 4), 128.0), ref, np.full((SIZE[1], 4), 128.0),
                           np.abs(gpu - ref) * 8], axis=1)
    Image.fromarray(side.clip(0, 255).astype(np.uint8)).save(shots_dir / "cpu-match.png")
    copy_to_docs(shots_dir / "cpu-match.png", "viewer-cpu-match.png")  # WebGL2 | CPU | |diff| x 8


def test_webgl_render_matches_cpu_on_simulated_heart(hub_server, page):
    from echoguide.sim import make_scene

    hub, server = hub_server
    volume = make_scene("beating-heart", seed=3).simulate(0.3, 7).volume
    hub.update_settings({"stereo_mode": "mono", "overlays": OVERLAYS_OFF})
    hub.publish_volume(volume, frame_index=7)
    open_viewer(page, server)
    wait_rendered(page, frame_index=7, mode="mono")
    gpu = capture(page)[:, :, 0].astype(np.float64)
    ref = cpu_reference(volume, Camera.for_volume(volume, width=SIZE[0], height=SIZE[1]), hub.settings)
    inside = ref > 0
    print(f"beating heart: {inside.mean():.0%} non-black pixels")
    assert ref.std() > 10 and inside.mean() > 0.1
    assert_matches_reference(gpu, ref, "beating heart")


def test_anaglyph_shows_red_cyan_disparity(hub_server, page, test_volume, shots_dir):
    hub, server = hub_server
    hub.update_settings({"stereo_mode": "anaglyph", "overlays": OVERLAYS_OFF, "eye_separation_mm": 63.0})
    hub.publish_volume(test_volume, frame_index=3)
    open_viewer(page, server)
    wait_rendered(page, frame_index=3, mode="anaglyph")
    img = capture(page).astype(np.float64)
    red, green, blue = img[:, :, 0], img[:, :, 1], img[:, :, 2]
    np.testing.assert_array_equal(green, blue)  # cyan = green + blue from the right eye
    base = Camera.for_volume(test_volume, width=SIZE[0], height=SIZE[1])
    left, right = stereo_cameras(base, viewing_distance_m=0.5, eye_separation_mm=63.0)
    ref_l, ref_r = (cpu_reference(test_volume, c, hub.settings) for c in (left, right))
    mad_l = assert_matches_reference(red, ref_l, "anaglyph, red = left eye")
    mad_r = assert_matches_reference(green, ref_r, "anaglyph, cyan = right eye")
    # there is disparity: the two eyes differ far more than the renderers do, with red and cyan fringes
    eye_diff = np.mean(np.abs(red - green))
    assert eye_diff > 3 * max(mad_l, mad_r, 0.3)
    assert ((red - green) > 40).sum() > 30 and ((green - red) > 40).sum() > 30
    save_shot(page, shots_dir, "anaglyph", docs=True)
    # eye separation and viewing distance apply live: the red channel follows the new left eye
    before = page.evaluate("window.echoguide.renderCount")
    hub.update_settings({"eye_separation_mm": 20.0, "viewing_distance_m": 1.0})
    wait_rendered(page, after_render=before, condition="window.echoguide.settings.eye_separation_mm === 20"
                                                       " && window.echoguide.settings.viewing_distance_m === 1")
    img2 = capture(page).astype(np.float64)
    left2, right2 = stereo_cameras(base, viewing_distance_m=1.0, eye_separation_mm=20.0)
    assert_matches_reference(img2[:, :, 0], cpu_reference(test_volume, left2, hub.settings), "anaglyph 2, left")
    assert_matches_reference(img2[:, :, 1], cpu_reference(test_volume, right2, hub.settings), "anaglyph 2, right")
    assert np.mean(np.abs(img2[:, :, 0] - img2[:, :, 1])) < 0.5 * eye_diff  # less separation, less disparity
    assert not page.errors


def _blob_centroid(rgb, color, tol=40):
    """Centroid [col, row] of the pixels within ``tol`` of an overlay colour (grey volume pixels never match)."""
    d = np.abs(rgb[:, :, :3].astype(int) - np.asarray(color)[None, None, :]).max(axis=2)
    rows, cols = np.nonzero(d <= tol)
    assert rows.size >= 10, f"no overlay pixels of colour {color}"
    return np.array([cols.mean(), rows.mean()]), rows.size


def test_tip_overlay_lands_on_projected_tip(hub_server, page, test_volume, shots_dir):
    hub, server = hub_server
    tip = np.array([6.5, -1.0, 20.0])
    hub.update_settings({"stereo_mode": "mono", "overlays": {"instrument": True, "target": False, "port": False,
                                                             "slices": True}})
    hub.publish_volume(test_volume, frame_index=5)
    hub.publish_state({"frame_index": 5, "instrument": {"tip_mm": tip.tolist(), "direction": None,
                                                        "status": "tracking"}})
    open_viewer(page, server)
    # the volume and the state may come in either order (two sockets): wait for a draw with both
    wait_rendered(page, frame_index=5, mode="mono", condition="window.echoguide.projectTip() !== null")
    img = capture(page)
    cam = Camera.for_volume(test_volume, width=SIZE[0], height=SIZE[1])
    (expected,), _ = project(cam, tip)
    js = page.evaluate("window.echoguide.projectTip()")[0]["pixel"]
    np.testing.assert_allclose(js, expected, atol=1e-3)  # the page's projection is the reference's
    centroid, n = _blob_centroid(img, (255, 230, 40))
    print(f"tip overlay centroid {centroid}, projected {expected}, {n} px")
    assert np.linalg.norm(centroid - expected) < 2.0  # within a few pixels (disc of radius 4 px)
    # now with the axis, target and port: the tip pixel itself carries the instrument colour
    hub.update_settings({"overlays": {"target": True, "port": True}})
    hub.publish_state({"frame_index": 5,
                       "instrument": {"tip_mm": tip.tolist(), "direction": [-0.6, 0.0, -0.8], "status": "tracking"},
                       "target": {"position_mm": [-6.0, 0.0, 30.0], "normal": [0, 0, -1], "direction1": [1, 0, 0],
                                  "direction2": [0, 1, 0], "status": "tracking"},
                       "robot": {"port_mm": [-20.0, 0.0, 8.0], "error_mm": 1.2, "status": "servo"}})
    # both reached the page (the robot row shows the new state) and it drew since (idle: a draw follows each)
    wait_rendered(page, condition="window.echoguide.settings.overlays.target === true"
                                  " && window.echoguide.settings.overlays.port === true"
                                  " && document.querySelector('#tracking').textContent.includes('servo')")
    img = capture(page)
    c, r = np.rint(expected).astype(int)
    assert np.abs(img[r, c, :3].astype(int) - [255, 230, 40]).max() <= 40
    save_shot(page, shots_dir, "overlays", docs=True)
    # the settings panel's own controls reach the server and come back applied
    page.locator("input[name='overlays.port']").uncheck()
    page.locator("input[name=tissue_opacity]").fill("0.05")
    page.wait_for_function("window.echoguide.settings.overlays.port === false"
                           " && Math.abs(window.echoguide.settings.tissue_opacity - 0.05) < 1e-9")
    assert hub.settings.overlays["port"] is False and hub.settings.tissue_opacity == pytest.approx(0.05)
    assert page.locator("#tracking").inner_text().count("tracking") == 2 and "1.20 mm" in page.locator("#tracking").inner_text()
    assert not page.errors


def test_switching_stereo_modes(hub_server, page, test_volume, shots_dir):
    hub, server = hub_server
    tip = np.array([6.5, -1.0, 20.0])
    hub.update_settings({"stereo_mode": "mono", "overlays": {"instrument": True, "target": False, "port": False}})
    hub.publish_volume(test_volume, frame_index=8)
    hub.publish_state({"frame_index": 8, "instrument": {"tip_mm": tip.tolist(), "direction": None}})
    open_viewer(page, server, size=(480, 240))
    wait_rendered(page, frame_index=8, mode="mono", condition="window.echoguide.projectTip() !== null")
    mono = capture(page)
    # the page's own control (the radio button) -> POST /api/settings -> broadcast -> applied live
    before = page.evaluate("window.echoguide.renderCount")
    page.locator("input[name=stereo_mode][value=side-by-side]").check()
    wait_rendered(page, mode="side-by-side", after_render=before)
    assert hub.settings.stereo_mode == "side-by-side"
    sbs = capture(page)
    assert np.mean(np.abs(sbs.astype(float) - mono.astype(float))) > 2.0
    # each half is that eye's view, 240 x 240, with the tip where the reference stereo cameras put it
    left, right = stereo_cameras(Camera.for_volume(test_volume, width=240, height=240))
    for name, cam, half in (("left", left, sbs[:, :240]), ("right", right, sbs[:, 240:])):
        (expected,), _ = project(cam, tip)
        centroid, _ = _blob_centroid(half, (255, 230, 40))
        assert np.linalg.norm(centroid - expected) < 2.0
        vol_only = half[:, :, 0].astype(float)
        ref = cpu_reference(test_volume, cam, hub.settings)
        mask = np.abs(half[:, :, :3].astype(int) - [255, 230, 40]).max(axis=2) > 40  # leave out the overlay
        assert_matches_reference(vol_only, ref, f"side by side, {name} half without the tip", mask)
    save_shot(page, shots_dir, "side-by-side", docs=True)
    # the server side (e.g. the pipeline or another viewer) switches to the anaglyph: pushed to the page
    before = page.evaluate("window.echoguide.renderCount")
    hub.update_settings({"stereo_mode": "anaglyph"})
    wait_rendered(page, mode="anaglyph", after_render=before)
    assert page.locator("input[name=stereo_mode][value=anaglyph]").is_checked()
    ana = capture(page)
    assert not np.array_equal(ana[:, :, 0], ana[:, :, 1])
    before = page.evaluate("window.echoguide.renderCount")
    page.evaluate("window.echoguide.setMode('mono')")
    wait_rendered(page, mode="mono", after_render=before)
    np.testing.assert_array_equal(capture(page), mono)  # back to the same mono picture
    assert not page.errors


def _server_settings(server):
    """The server's settings as a client sees them (GET /api/settings)."""
    with urllib.request.urlopen(server.url + "api/settings", timeout=WAIT_MS / 1000) as r:
        return json.load(r)


# the page's controls for the settings the quick-succession test changes, and the checks of their state
_PAGE_CONTROLS = """() => {
  const q = (sel) => document.querySelector(sel);
  const out = (name) => q(`output[data-for="${name}"]`).textContent;
  return {port: q("input[name='overlays.port']").checked, target: q("input[name='overlays.target']").checked,
          tissue: [+q("input[name='tissue.0']").value, +q("input[name='tissue.1']").value],
          tissueShown: [out("tissue.0"), out("tissue.1")],
          mode: q("input[name=stereo_mode]:checked").value,
          near: +q("input[name='depth_range_mm.0']").value, nearShown: out("depth_range_mm.0"),
          error: q("#settings-error").hidden ? null : q("#settings-error").textContent};
}"""


def _assert_all_held(page, server, hub, *, port, target, tissue, mode, near):
    """Every change holds on the server (GET /api/settings, the hub) and on the page (its settings, its controls)."""
    want = {"port": port, "target": target, "tissue": list(tissue), "mode": mode, "near": near}
    page.wait_for_function(
        "([w]) => { const s = window.echoguide.settings; return s && s.overlays.port === w.port"
        " && s.overlays.target === w.target && s.tissue[0] === w.tissue[0] && s.tissue[1] === w.tissue[1]"
        " && s.stereo_mode === w.mode && s.depth_range_mm[0] === w.near; }", arg=[want])
    wait_rendered(page, mode=mode)
    got = _server_settings(server)
    assert got["overlays"]["port"] is port and got["overlays"]["target"] is target
    assert got["tissue"] == pytest.approx(list(tissue)) and got["stereo_mode"] == mode
    assert got["depth_range_mm"][0] == pytest.approx(near)
    s = hub.settings
    assert (s.overlays["port"], s.overlays["target"], s.tissue, s.stereo_mode, s.depth_range_mm[0]) == (
        port, target, pytest.approx(tuple(tissue)), mode, pytest.approx(near))
    c = page.evaluate(_PAGE_CONTROLS)
    assert c["error"] is None, c["error"]
    assert (c["port"], c["target"], c["mode"]) == (port, target, mode)
    assert c["tissue"] == pytest.approx(list(tissue)) and c["near"] == pytest.approx(near)
    assert c["tissueShown"] == [f"{x:g}" for x in tissue] and c["nearShown"] == f"{near:g}"


def test_quick_successive_changes_all_take_effect(hub_server, page, test_volume):
    """Issue 22: changes made within one frame (and as fast as user input comes) are all sent and all hold."""
    hub, server = hub_server
    hub.update_settings({"stereo_mode": "mono"})
    hub.publish_volume(test_volume, frame_index=2)
    open_viewer(page, server)
    wait_rendered(page, frame_index=2, mode="mono")
    # six changes to five controls in one script run (one frame, well inside 100 ms): the robot port and target
    # checkboxes, tissue from then tissue to, the stereo mode radio button and the near clip
    took_ms = page.evaluate("""() => {
      const change = (sel, f) => { const el = document.querySelector(sel); f(el);
        el.dispatchEvent(new Event("input", {bubbles: true}));
        el.dispatchEvent(new Event("change", {bubbles: true})); };
      const t0 = performance.now();
      change("input[name='overlays.port']", (el) => { el.checked = false; });
      change("input[name='overlays.target']", (el) => { el.checked = false; });
      change("input[name='tissue.0']", (el) => { el.value = "0.4"; });
      change("input[name='tissue.1']", (el) => { el.value = "0.6"; });
      change("input[name=stereo_mode][value=side-by-side]", (el) => { el.checked = true; });
      change("input[name='depth_range_mm.0']", (el) => { el.value = "5"; });
      return performance.now() - t0;
    }""")
    print(f"six changes made in {took_ms:.1f} ms")
    _assert_all_held(page, server, hub, port=False, target=False, tissue=(0.4, 0.6), mode="side-by-side", near=5.0)
    assert hub.settings.tissue_opacity == 0.02 and hub.settings.overlays["instrument"] is True  # the rest unchanged
    # the same through real input events, one right after the other (each a browser input action)
    page.locator("input[name='overlays.port']").check()
    page.locator("input[name='overlays.target']").check()
    page.locator("input[name='tissue.0']").fill("0.45")
    page.locator("input[name='tissue.1']").fill("0.65")
    page.locator("input[name=stereo_mode][value=mono]").check()
    page.locator("input[name='depth_range_mm.0']").fill("2.5")
    _assert_all_held(page, server, hub, port=True, target=True, tissue=(0.45, 0.65), mode="mono", near=2.5)
    assert not page.errors


def test_depth_range_cuts_the_chest_wall_and_matches_cpu(hub_server, page, shots_dir):
    """The near clip removes the bright chest-wall layer under the probe; WebGL2 still equals the CPU reference."""
    from echoguide.sim import make_scene

    hub, server = hub_server
    volume = make_scene("beating-heart", seed=3).simulate(0.3, 9).volume
    hub.update_settings({"stereo_mode": "mono", "overlays": OVERLAYS_OFF})
    hub.publish_volume(volume, frame_index=9)
    open_viewer(page, server)
    wait_rendered(page, frame_index=9, mode="mono")
    cam = Camera.for_volume(volume, width=SIZE[0], height=SIZE[1])
    full = cpu_reference(volume, cam, hub.settings)
    assert_matches_reference(capture(page)[:, :, 0].astype(np.float64), full, "beating heart, default depth range")
    # the chest wall: the layer 0-4 mm under the probe face, the brightest thing in the picture
    top = render(volume, cam, transfer=hub.settings.transfer_lut(), depth_range_mm=(0.0, 5.0)).image
    wall = to_uint8(top).astype(np.float64) > 60
    print(f"chest wall: {wall.mean():.1%} of the pixels, mean {full[wall].mean():.0f} grey levels with it")
    assert wall.mean() > 0.02
    # the page's own control: near clip at 6 mm
    before = page.evaluate("window.echoguide.renderCount")
    page.locator("input[name='depth_range_mm.0']").fill("6")
    wait_rendered(page, after_render=before, condition="window.echoguide.settings.depth_range_mm[0] === 6")
    assert hub.settings.depth_range_mm == (6.0, 500.0)
    gpu = capture(page)[:, :, 0].astype(np.float64)
    cut = cpu_reference(volume, cam, hub.settings)
    assert_matches_reference(gpu, cut, "beating heart, near clip 6 mm")
    print(f"chest-wall pixels: mean {full[wall].mean():.0f} -> {cut[wall].mean():.0f} grey levels")
    assert cut[wall].mean() < 0.5 * full[wall].mean()  # the bright layer is gone...
    assert np.abs(cut - full)[~wall].mean() < np.abs(cut - full)[wall].mean()  # ...and most of the rest stays
    save_shot(page, shots_dir, "depth-range")
    # near and far together, in the anaglyph: both eyes still equal the reference
    before = page.evaluate("window.echoguide.renderCount")
    hub.update_settings({"stereo_mode": "anaglyph", "depth_range_mm": [10.0, 50.0]})
    wait_rendered(page, mode="anaglyph", after_render=before,
                  condition="window.echoguide.settings.depth_range_mm[1] === 50")
    img = capture(page).astype(np.float64)
    left, right = stereo_cameras(cam)
    assert_matches_reference(img[:, :, 0], cpu_reference(volume, left, hub.settings), "anaglyph left, 10-50 mm")
    assert_matches_reference(img[:, :, 1], cpu_reference(volume, right, hub.settings), "anaglyph right, 10-50 mm")
    assert not page.errors


def test_page_reconnects_after_server_restart(page, test_volume):
    from echoguide.web import LiveHub

    hub = LiveHub()
    hub.update_settings({"stereo_mode": "mono", "overlays": OVERLAYS_OFF})
    server = WebServer(hub, port=0).start()
    port = server.port
    try:
        hub.publish_volume(test_volume, frame_index=1)
        open_viewer(page, server, size=(160, 120))
        wait_rendered(page, frame_index=1)
    finally:
        server.stop()
    page.wait_for_function("!window.echoguide.connected.volumes && !window.echoguide.connected.state")
    assert "reconnecting" in page.locator("#connection").inner_text()
    hub2 = LiveHub()
    hub2.update_settings({"stereo_mode": "mono", "overlays": OVERLAYS_OFF})
    hub2.publish_volume(make_test_volume(frame_index=0), frame_index=777)
    with WebServer(hub2, port=port):
        page.wait_for_function("window.echoguide.lastFrameIndex === 777")
        page.wait_for_function("window.echoguide.connected.volumes && window.echoguide.connected.state")
        assert page.locator("#connection").inner_text() == "live"
        assert page.evaluate("window.echoguide.connects.volumes") == 2


@pytest.mark.slow
@pytest.mark.realtime
def test_live_simulation_renders_beating_heart(hub_server, page, shots_dir):
    from echoguide.web import SimulationFeed

    hub, server = hub_server
    hub.update_settings({"stereo_mode": "anaglyph"})
    with SimulationFeed(hub, seed=1) as feed:
        page.set_viewport_size({"width": 1280, "height": 820})
        page.goto(server.url)
        page.wait_for_function("window.echoguide && window.echoguide.frames >= 2")
        first = page.evaluate("window.echoguide.lastFrameIndex")
        page.wait_for_function(f"window.echoguide.frames >= 4 && window.echoguide.lastFrameIndex > {first}")
        page.wait_for_function("window.echoguide.status && window.echoguide.status.viewer.sent > 0"
                               " && window.echoguide.projectTip() !== null")
        img = capture(page)
        grey = img[:, :, :3].astype(float).mean(axis=2)
        assert grey.std() > 10 and (grey > 30).mean() > 0.03  # a real, non-blank ray-cast image
        save_shot(page, shots_dir, "demo", docs=True, full_page=True)
        assert feed.error is None and feed.frames_published >= 4
    st = server.status()
    assert st["viewer"]["display_latency_ms"] is not None and st["hub"]["volumes_published"] >= 4
    assert not page.errors


def _box_inside(inner, outer, tol=0.5):
    return (inner["x"] >= outer["x"] - tol and inner["y"] >= outer["y"] - tol
            and inner["x"] + inner["width"] <= outer["x"] + outer["width"] + tol
            and inner["y"] + inner["height"] <= outer["y"] + outer["height"] + tol)


def _boxes_overlap(a, b):
    return (a["x"] < b["x"] + b["width"] and b["x"] < a["x"] + a["width"]
            and a["y"] < b["y"] + b["height"] and b["y"] < a["y"] + a["height"])


def test_clear_message_without_webgl2(hub_server, page, test_volume, shots_dir):
    hub, server = hub_server
    page.add_init_script("""
      const orig = HTMLCanvasElement.prototype.getContext;
      HTMLCanvasElement.prototype.getContext = function (kind, ...rest) {
        return kind === 'webgl2' ? null : orig.call(this, kind, ...rest);
      };""")
    tip = [6.5, -1.0, 20.0]
    hub.publish_volume(test_volume, frame_index=3)
    hub.publish_state({"frame_index": 3, "instrument": {"tip_mm": tip, "direction": [-0.6, 0.0, -0.8],
                                                        "status": "searching"},
                       "target": {"position_mm": [-6.0, 0.0, 30.0]}})
    page.goto(server.url)
    page.wait_for_function("window.echoguide !== undefined && window.echoguide.connected.state")
    msg = page.locator("#message")
    assert msg.is_visible() and "WebGL2 is not available" in msg.inner_text()
    assert page.evaluate("window.echoguide.webgl2") is False
    page.wait_for_function("document.querySelector('#tracking').textContent.includes('searching')")
    # the 2-D slices are still drawn (Canvas 2D), whole, with their labels side by side over them
    page.wait_for_function("window.echoguide.sliceRenders > 0 && window.echoguide.lastFrameIndex === 3"
                           " && window.echoguide.idle")
    assert page.evaluate("window.echoguide.sliceKind") == "canvas2d"
    assert page.locator("#slices").is_visible()
    canvas = page.locator("#slices").bounding_box()
    viewport = {"x": 0, "y": 0, **page.viewport_size}
    rects = page.evaluate("window.echoguide.sliceRects()")
    assert len(rects) == 3
    labels = [page.locator("#slice-labels span").nth(n) for n in range(3)]
    boxes = [lab.bounding_box() for lab in labels]
    for rect, box, lab in zip(rects, boxes, labels):
        assert _box_inside(rect, canvas) and _box_inside(rect, viewport), (rect, canvas)
        assert rect["height"] >= 100 and rect["width"] >= 40
        assert lab.is_visible() and box is not None and box["width"] > 5
        assert rect["x"] - 0.5 <= box["x"] and box["x"] + box["width"] <= rect["x"] + rect["width"] + 0.5
        assert box["y"] + box["height"] <= rect["y"] + 0.5  # in the row above its panel, not over the image
    for i in range(3):
        for j in range(i + 1, 3):
            assert not _boxes_overlap(boxes[i], boxes[j]) and not _boxes_overlap(rects[i], rects[j])
    # a real picture in each panel, and the tip's crosshair (green) drawn in the lateral-depth slice
    img = slice_pixels(page)
    for rect in rects:
        assert panel_pixels(img, rect, canvas).std() > 10, rect
    xz = panel_pixels(img, rects[0], canvas)
    green = (np.abs(xz - [51, 255, 102]).max(axis=2) < 30).sum()
    print(f"Canvas 2D slices: panels {[(r['width'], r['height']) for r in rects]}, {green} crosshair pixels")
    assert green >= 10
    page.screenshot(path=str(shots_dir / "no-webgl2.png"))
    # the depth range dims, in the depth slices, what the 3-D view would leave out (here: deeper than 30 mm)
    before = page.evaluate("window.echoguide.sliceRenders")
    hub.update_settings({"depth_range_mm": [0.0, 30.0]})
    page.wait_for_function(f"window.echoguide.sliceRenders > {before} && window.echoguide.idle"
                           " && window.echoguide.settings.depth_range_mm[1] === 30")
    xz2 = panel_pixels(slice_pixels(page), rects[0], canvas)
    depth_mm = test_volume.spacing_mm[2] * (test_volume.voxels.shape[0] - 1)  # the panel's depth extent
    cut_row = int(round((30.0 - test_volume.us_from_ijk[2, 3]) / depth_mm * rects[0]["height"]))
    deep, shallow = slice(cut_row + 3, None), slice(0, cut_row - 3)
    ratio = xz2[deep].mean() / xz[deep].mean()
    print(f"x-z slice beyond the far clip: {ratio:.2f} of its grey, above it "
          f"{xz2[shallow].mean() / xz[shallow].mean():.2f}")
    assert 0.25 < ratio < 0.5 and xz2[shallow].mean() == pytest.approx(xz[shallow].mean(), rel=0.02)
    assert not page.errors
