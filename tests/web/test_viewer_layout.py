"""The viewer page's layout, legend and software-rendering notice in headless Chromium (issue 22).

At 1280x800 and 1920x1080 the three slices are whole inside their strip and the window, large enough to read,
and the tracking panel and the legend are in view without scrolling (and the near clip dims the slices' first mm); the legend shows the colours the overlays
are drawn with; with software WebGL (the tests' SwiftShader) a banner says that live rates need a GPU, and with
a hardware renderer it does not. Waits as in test_viewer.py: on page conditions, bounded by web_support.WAIT_MS.
Screenshots go to pytest's tmp dir; to docs/images/viewer-layout-*.png with ECHOGUIDE_UPDATE_DOC_IMAGES=1.
"""

from __future__ import annotations

import numpy as np
import pytest
from echoguide.render import OverlayStyle

from web_support import copy_to_docs, panel_pixels, slice_pixels, wait_rendered

TIP = [-6.0, 2.0, 52.0]


def _inside(inner, outer, tol=0.5):
    return (inner["x"] >= outer["x"] - tol and inner["y"] >= outer["y"] - tol
            and inner["x"] + inner["width"] <= outer["x"] + outer["width"] + tol
            and inner["y"] + inner["height"] <= outer["y"] + outer["height"] + tol)


def _overlap(a, b):
    return (a["x"] < b["x"] + b["width"] and b["x"] < a["x"] + a["width"]
            and a["y"] < b["y"] + b["height"] and b["y"] < a["y"] + a["height"])


@pytest.fixture(scope="module")
def heart_volume():
    from echoguide.sim import make_scene

    return make_scene("beating-heart", seed=3).simulate(0.3, 12).volume


def _publish_heart(hub, volume, frame_index=12):
    hub.publish_volume(volume, frame_index=frame_index)
    hub.publish_state({"frame_index": frame_index,
                       "instrument": {"tip_mm": TIP, "direction": [0.7, 0.0, 0.7], "status": "tracking"},
                       "target": {"position_mm": [-10.0, 0.0, 48.0], "normal": [0, 0, -1], "direction1": [1, 0, 0],
                                  "direction2": [0, 1, 0], "status": "tracking"},
                       "robot": {"port_mm": [25.0, 0.0, 75.0], "error_mm": 1.4, "status": "servo"}})


@pytest.mark.parametrize("width, height", [(1280, 800), (1920, 1080)])
@pytest.mark.slow
def test_slices_whole_and_tracking_in_view(hub_server, page, heart_volume, shots_dir, width, height):
    hub, server = hub_server
    hub.update_settings({"stereo_mode": "anaglyph"})
    _publish_heart(hub, heart_volume)
    page.set_viewport_size({"width": width, "height": height})
    page.goto(server.url)  # the canvas fills the stage, as a user sees it
    wait_rendered(page, frame_index=12, condition="window.echoguide.sliceRenders > 0"
                  " && window.echoguide.projectTip() !== null"
                  " && document.querySelector('#tracking').textContent.includes('servo')")
    viewport = {"x": 0, "y": 0, "width": width, "height": height}
    # no page scrolling: everything is laid out inside the window
    doc = page.evaluate("[document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
    assert doc[0] <= width and doc[1] <= height, doc
    strip, canvas = page.locator("#slices-wrap").bounding_box(), page.locator("#slices").bounding_box()
    assert _inside(canvas, viewport) and _inside(canvas, strip), (canvas, strip)
    rects = page.evaluate("window.echoguide.sliceRects()")
    print(f"{width}x{height}: slice strip {strip['width']:.0f} x {strip['height']:.0f} px, panels "
          f"{[(r['width'], r['height']) for r in rects]}")
    assert len(rects) == 3
    for r in rects:
        assert _inside(r, canvas) and _inside(r, viewport), (r, canvas)
    for i in range(3):
        for j in range(i + 1, 3):
            assert not _overlap(rects[i], rects[j])
    # whole: each panel is the slice's full extent at one scale (px per mm), depth included
    ext = np.array(heart_volume.spacing_mm) * (np.array(heart_volume.voxels.shape[::-1]) - 1)  # x, y, z mm
    scale = rects[0]["height"] / ext[2]
    for r, (u, v) in zip(rects, [(0, 2), (1, 2), (0, 1)]):
        assert r["width"] == pytest.approx(ext[u] * scale, abs=1.5)
        assert r["height"] == pytest.approx(ext[v] * scale, abs=1.5)
    # large enough to read: the depth slices at least 250 px deep (before: 190 px strips), no panel under 90 px
    assert rects[0]["height"] >= 250 and rects[1]["height"] >= 250
    assert min(min(r["width"], r["height"]) for r in rects) >= 90
    # the tip lies inside the lateral-depth panel (the bottom of the slices is where the tip is)
    xz = rects[0]
    tip_col = xz["x"] + (TIP[0] - heart_volume.us_from_ijk[0, 3]) / ext[0] * xz["width"]
    tip_row = xz["y"] + (TIP[2] - heart_volume.us_from_ijk[2, 3]) / ext[2] * xz["height"]
    assert xz["x"] < tip_col < xz["x"] + xz["width"] and xz["y"] < tip_row < xz["y"] + xz["height"]
    # labels above their panels, side by side
    labels = [page.locator("#slice-labels span").nth(n).bounding_box() for n in range(3)]
    for lab, r in zip(labels, rects):
        assert lab["x"] >= r["x"] - 0.5 and lab["x"] + lab["width"] <= r["x"] + r["width"] + 0.5
        assert lab["y"] + lab["height"] <= r["y"] + 0.5
    assert not any(_overlap(labels[i], labels[j]) for i in range(3) for j in range(i + 1, 3))
    # the tracking panel and the legend in view without scrolling; the 3-D view keeps a good share of the window
    for sel in ("#tracking", "#legend"):
        box = page.locator(sel).bounding_box()
        assert box is not None and box["height"] > 40 and _inside(box, viewport), (sel, box)
    assert page.locator("#tracking").inner_text().count("tracking") == 2
    stage = page.locator("#stage").bounding_box()
    assert stage["height"] >= 0.4 * height and _inside(stage, viewport)
    # the near clip at 6 mm cuts the chest wall from the 3-D view; the depth slices dim the first 6 mm
    xz = panel_pixels(slice_pixels(page), rects[0], canvas)
    before = page.evaluate("window.echoguide.sliceRenders")
    page.locator("input[name='depth_range_mm.0']").fill("6")
    wait_rendered(page, condition=f"window.echoguide.sliceRenders > {before}"
                                  " && window.echoguide.settings.depth_range_mm[0] === 6")
    xz2 = panel_pixels(slice_pixels(page), rects[0], canvas)
    row = int(round((6.0 - heart_volume.us_from_ijk[2, 3]) / ext[2] * rects[0]["height"]))
    near, rest = slice(0, row - 2), slice(row + 2, None)
    print(f"x-z slice above the near clip: {xz2[near].mean() / xz[near].mean():.2f} of its grey")
    assert 0.25 < xz2[near].mean() / xz[near].mean() < 0.5
    assert xz2[rest].mean() == pytest.approx(xz[rest].mean(), rel=0.02)
    path = shots_dir / f"layout-{width}x{height}.png"
    page.screenshot(path=str(path))
    copy_to_docs(path, f"viewer-layout-{width}x{height}.png")
    assert not page.errors


def test_legend_shows_the_overlay_colours(hub_server, page, heart_volume):
    hub, server = hub_server
    hub.update_settings({"stereo_mode": "mono", "overlays": {"port": False}})
    _publish_heart(hub, heart_volume)
    page.goto(f"{server.url}?size=320x240")
    wait_rendered(page, frame_index=12, condition="window.echoguide.projectTip() !== null")
    rows = page.evaluate("""[...document.querySelectorAll('#legend li')].map((li) => ({
        text: li.textContent, overlay: li.dataset.overlay, visible: !li.hidden && li.offsetHeight > 0,
        color: li.querySelector('.swatch').dataset.color.split(',').map(Number),
        swatch: li.querySelector('.swatch').getBoundingClientRect().width}))""")
    print("legend:", [(r["text"], r["color"]) for r in rows])
    by_text = {r["text"]: r for r in rows}
    style = OverlayStyle()  # the CPU reference's colours, which the page's overlays are drawn with
    expected = {"instrument axis and tip": style.instrument_color, "target (X fiducial)": style.target_color,
                "target normal": style.normal_color, "robot port": style.port_color}
    for text, color in expected.items():
        assert by_text[text]["color"] == list(color)
        assert by_text[text]["visible"] is (text != "robot port")  # the port overlay is off
        assert by_text[text]["swatch"] > 10 or text == "robot port"
    assert by_text["tip crosshair (slices)"]["visible"] and by_text["faded: behind tissue"]["visible"]
    # an overlay switched on or off on the page joins or leaves the legend
    page.locator("input[name='overlays.target']").uncheck()
    page.locator("input[name='overlays.port']").check()
    page.wait_for_function("window.echoguide.settings.overlays.target === false"
                           " && window.echoguide.settings.overlays.port === true")
    shown = page.evaluate("[...document.querySelectorAll('#legend li')].filter((li) => !li.hidden)"
                          ".map((li) => li.textContent)")
    assert "target (X fiducial)" not in shown and "target normal" not in shown and "robot port" in shown
    assert "instrument axis and tip" in shown
    assert not page.errors


def test_software_rendering_notice(hub_server, page, heart_volume):
    hub, server = hub_server
    _publish_heart(hub, heart_volume)
    page.goto(f"{server.url}?size=160x120")
    wait_rendered(page, frame_index=12)
    gpu = page.evaluate("window.echoguide.gpu")
    print("WebGL renderer:", gpu)
    assert gpu["software"] is True and "swiftshader" in (gpu["renderer"] + gpu["vendor"]).lower()
    notice = page.locator("#gpu-notice")
    assert notice.is_visible()
    text = notice.inner_text()
    assert "Software rendering" in text and "need a GPU" in text and "SwiftShader" in text
    box = notice.bounding_box()
    assert box["y"] < 100 and box["width"] > 500  # a banner across the top of the window
    page.locator("#gpu-notice-close").click()
    page.wait_for_function("document.querySelector('#gpu-notice').hidden")
    assert not page.errors


def test_no_notice_with_a_hardware_renderer(hub_server, page, heart_volume):
    hub, server = hub_server
    # the browser reports a GPU (the page reads the renderer string; rendering itself is unchanged)
    page.add_init_script("""
      const orig = WebGL2RenderingContext.prototype.getParameter;
      WebGL2RenderingContext.prototype.getParameter = function (p) {
        if (p === 0x9246 || p === 0x1F01) return 'ANGLE (NVIDIA, NVIDIA GeForce RTX 4070 (0x00002786) Direct3D11)';
        if (p === 0x9245 || p === 0x1F00) return 'Google Inc. (NVIDIA)';
        return orig.call(this, p);
      };""")
    _publish_heart(hub, heart_volume)
    page.goto(f"{server.url}?size=160x120")
    wait_rendered(page, frame_index=12)
    gpu = page.evaluate("window.echoguide.gpu")
    assert gpu["software"] is False and "NVIDIA" in gpu["renderer"]
    assert not page.locator("#gpu-notice").is_visible()
    assert not page.errors


def test_readout_says_when_the_live_loop_is_below_real_time(hub_server, page, heart_volume):
    """Issue 22 item 11 on screen: the demo's metrics carry ``degraded`` (echoguide.health); the readout says
    "below real time", with the reasons as its tooltip, and says nothing once the run keeps up again."""
    hub, server = hub_server
    _publish_heart(hub, heart_volume)
    reason = "6.0 volumes/s of the scanner's 25.0 (under 80 %: the loop is falling behind)"
    hub.publish_metrics({"degraded": True, "degraded_reasons": [reason]})
    page.goto(server.url)
    page.wait_for_function("document.querySelector('#readout').textContent.startsWith('below real time')")
    assert page.locator("#readout b.degraded").get_attribute("title") == reason
    hub.publish_metrics({"degraded": False, "degraded_reasons": []})
    page.wait_for_function("document.querySelector('#readout').textContent.startsWith('volumes')")
    assert page.locator("#readout b.degraded").count() == 0
    assert not page.errors
