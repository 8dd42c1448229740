"""Helpers of the web tests (imported by conftest.py and the tests; a unique module name, so it cannot clash
with other test folders' conftest modules)."""

from __future__ import annotations

import base64
import os
import shutil
from pathlib import Path

import numpy as np
from echoguide import Volume

DOCS_IMAGES = Path(__file__).resolve().parents[2] / "docs" / "images"
# A test run leaves the checkout as it found it: the README's screenshots are refreshed only on request,
# ECHOGUIDE_UPDATE_DOC_IMAGES=1 pytest tests/web
UPDATE_DOC_IMAGES = os.environ.get("ECHOGUIDE_UPDATE_DOC_IMAGES") == "1"


def copy_to_docs(path, name) -> None:
    """Copy a screenshot to docs/images/NAME when ECHOGUIDE_UPDATE_DOC_IMAGES=1 (else nothing)."""
    if UPDATE_DOC_IMAGES:
        DOCS_IMAGES.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, DOCS_IMAGES / name)
# The bound of every wait on the browser or the server: generous, for a loaded 2-core machine (each wait is over as
# soon as its condition holds, so a healthy run never waits for it).
WAIT_MS = 120_000
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                 "--use-gl=angle", "--disable-gpu-sandbox", "--no-sandbox"]


def chromium_path():
    for p in (os.environ.get("ECHOGUIDE_CHROMIUM"), shutil.which("chromium"), "/usr/bin/chromium",
              shutil.which("chromium-browser")):
        if p and os.path.isfile(p) and os.access(p, os.X_OK):
            return p
    return None


def make_test_volume(frame_index=0, shape_xyz=(96, 40, 120), spacing=(0.55, 0.6, 0.45)):
    """A deterministic phantom in the thesis' geometry style (probe face at z = 0, depth along +z).

    An ellipsoidal "tissue" shell (values in the tissue ramp of the default transfer function), a bright
    oblique rod and a bright ball nearer the probe than the volume centre (for stereo disparity), a dim
    textured background, and mild noise so trilinear interpolation matters.
    """
    nx, ny, nz = shape_xyz
    rng = np.random.default_rng(7)
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    x = (i - (nx - 1) / 2) * spacing[0]
    y = (j - (ny - 1) / 2) * spacing[1]
    z = (k + 0.5) * spacing[2]
    zc = z.max() / 2
    r = np.sqrt((x / 20.0) ** 2 + (y / 9.0) ** 2 + ((z - zc) / 19.0) ** 2)
    v = 60.0 + 25.0 * np.sin(x / 3.0) * np.cos(z / 4.0)
    v = np.where(np.abs(r - 1.0) < 0.12, 160.0 + 25.0 * np.cos(x / 2.5 + y / 3.0), v)  # tissue shell
    # rod from (-15, 0, 12) along (1, 0.1, 1.2)
    p0, d = np.array([-15.0, 0.0, 12.0]), np.array([1.0, 0.1, 1.2])
    d /= np.linalg.norm(d)
    rel = np.stack([x - p0[0], y - p0[1], z - p0[2]], axis=-1)
    t = np.clip(rel @ d, 0.0, 30.0)
    dist = np.linalg.norm(rel - t[..., None] * d, axis=-1)
    v = np.where(dist < 1.3, 235.0, v)
    ball = np.sqrt((x - 8.0) ** 2 + (y + 2.0) ** 2 + (z - 16.0) ** 2) < 3.5
    v = np.where(ball, 220.0, v)
    v = v + rng.normal(0.0, 6.0, v.shape)
    vox = np.clip(np.rint(v), 0, 255).astype(np.uint8)
    return Volume.from_spacing(vox, spacing, frame_index=frame_index, timestamp_s=frame_index / 25.0)


def capture(page):
    """The volume canvas' RGBA pixels (H, W, 4) uint8, top row first, read with gl.readPixels."""
    d = page.evaluate("window.echoguide.capture()")
    assert d is not None, "the page has no WebGL2 context"
    return np.frombuffer(base64.b64decode(d["rgba"]), dtype=np.uint8).reshape(d["height"], d["width"], 4)


def slice_pixels(page):
    """The slice canvas' RGB pixels (H, W, 3) int, top row first (WebGL2 or Canvas 2D alike, via toDataURL)."""
    import io

    from PIL import Image

    url = page.evaluate("document.querySelector('#slices').toDataURL('image/png')")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB")).astype(int)


def panel_pixels(img, rect, canvas_box):
    """The part of ``slice_pixels`` inside one panel of ``window.echoguide.sliceRects()``."""
    x0, y0 = int(round(rect["x"] - canvas_box["x"])), int(round(rect["y"] - canvas_box["y"]))
    return img[y0:y0 + int(rect["height"]), x0:x0 + int(rect["width"])]


def wait_rendered(page, *, frame_index=None, min_frames=1, mode=None, after_render=None, condition=None,
                  timeout=WAIT_MS):
    """Wait until the page drew the wanted frame (and mode) and has nothing pending.

    ``condition`` (a JS expression) must hold too. Every settings message, and every state message for the
    shown frame, that reaches the page marks it for a redraw, so "received them (``condition``) and idle"
    means it drew since it received them.
    """
    cond = ["window.echoguide", f"window.echoguide.frames >= {min_frames}", "window.echoguide.idle"]
    if condition is not None:
        cond.append(f"({condition})")
    if frame_index is not None:
        cond.append(f"window.echoguide.lastFrameIndex === {frame_index}")
    if mode is not None:
        cond.append(f"window.echoguide.mode === '{mode}'")
    if after_render is not None:
        cond.append(f"window.echoguide.renderCount > {after_render}")
    page.wait_for_function(" && ".join(cond), timeout=timeout)


def save_shot(page, shots_dir, name, *, docs=False, full_page=False, locator="#volume"):
    path = shots_dir / f"{name}.png"
    if full_page:
        page.screenshot(path=str(path))
    else:
        page.locator(locator).screenshot(path=str(path))
    if docs:
        copy_to_docs(path, f"viewer-{name}.png")
    return path


def inside(inner, outer, tol=0.5) -> bool:
    """Whether box ``inner`` ({x, y, width, height}) lies inside box ``outer`` (within ``tol`` px)."""
    return (inner["x"] >= outer["x"] - tol and inner["y"] >= outer["y"] - tol
            and inner["x"] + inner["width"] <= outer["x"] + outer["width"] + tol
            and inner["y"] + inner["height"] <= outer["y"] + outer["height"] + tol)


def check_slices_whole(page, extent_mm, viewport) -> list:
    """Assert that the three slice panels lie whole inside the slice canvas and the window, each showing its
    slice's full extent (``extent_mm``: x, y, z of the volume) at one scale; returns the panels' boxes."""
    import pytest

    canvas = page.locator("#slices").bounding_box()
    assert inside(canvas, viewport), (canvas, viewport)
    rects = page.evaluate("window.echoguide.sliceRects()")
    assert len(rects) == 3
    for r in rects:
        assert inside(r, canvas) and inside(r, viewport), (r, canvas)
    scale = rects[0]["height"] / extent_mm[2]
    for r, (u, v) in zip(rects, [(0, 2), (1, 2), (0, 1)]):
        assert r["width"] == pytest.approx(extent_mm[u] * scale, abs=1.5)
        assert r["height"] == pytest.approx(extent_mm[v] * scale, abs=1.5)
    return rects

