"""``echoguide demo`` in the browser: the live beating-heart servo, with its overlays (the README screenshot)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from web_support import WAIT_MS, capture, check_slices_whole, save_shot


@pytest.fixture
def live_demo():
    from echoguide.demo import run_demo

    started, stop = threading.Event(), threading.Event()
    box: dict = {}

    def run():
        try:
            box["metrics"] = run_demo(scene="beating-heart", port=0, stop_event=stop, print_metrics=False,
                                      on_started=lambda url: (box.update(url=url), started.set()))
        except BaseException as exc:  # reported by the test, not lost in a thread
            box["error"] = exc
            started.set()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    assert started.wait(WAIT_MS / 1000), "the demo did not start"
    try:
        yield box
    finally:
        stop.set()
        th.join(WAIT_MS / 1000)
    assert not th.is_alive(), "the demo did not stop"
    assert "error" not in box, box.get("error")


@pytest.mark.slow
@pytest.mark.realtime
def test_demo_page_shows_the_beating_heart_with_overlays(live_demo, page, shots_dir):
    assert live_demo.get("url", "").startswith("http://127.0.0.1:")
    page.set_viewport_size({"width": 1280, "height": 800})
    page.goto(live_demo["url"])
    page.wait_for_function("window.echoguide && window.echoguide.frames >= 5")  # the page fixture's WAIT_MS bound
    # the registration filter converged: the robot's port and tip are drawn too
    page.wait_for_function("window.echoguide.status && window.echoguide.status.metrics"
                           " && window.echoguide.status.metrics.registered === true")
    page.wait_for_function("window.echoguide.projectTip() !== null")
    img = capture(page)
    grey = img[:, :, :3].astype(float).mean(axis=2)
    assert grey.std() > 10 and (grey > 30).mean() > 0.03  # a real ray-cast image, not a blank canvas
    tracking = page.locator("#tracking").inner_text()
    assert "instrument" in tracking and "target" in tracking
    # the README's screenshots, at two common window sizes, each with the slices whole
    from echoguide.pipeline import servo_heart_rig

    vol = servo_heart_rig().scene.simulate(0.0, 0).volume
    extent = np.array(vol.spacing_mm) * (np.array(vol.voxels.shape[::-1]) - 1)  # x, y, z mm
    for width, height in ((1280, 800), (1920, 1080)):
        before = page.evaluate("[window.echoguide.renderCount, window.echoguide.sliceRenders]")
        page.set_viewport_size({"width": width, "height": height})
        page.wait_for_function(f"window.echoguide.renderCount > {before[0]} + 1"
                               f" && window.echoguide.sliceRenders > {before[1]} + 1")  # drawn at the new size
        check_slices_whole(page, extent, {"x": 0, "y": 0, "width": width, "height": height})
        save_shot(page, shots_dir, f"demo-heart-{width}x{height}", docs=True, full_page=True)
    assert not page.errors
