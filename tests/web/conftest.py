"""Fixtures of the web tests: a test volume, a hub + server on 127.0.0.1:0, and a headless system Chromium.

The browser tests use the ``playwright`` package with Debian's ``chromium`` (``.ci/run`` installs it with
apt; a test tool's own browser download cannot work here) and software WebGL (SwiftShader). Without
Chromium or playwright they are skipped with the reason.
"""

from __future__ import annotations

import pytest

from web_support import CHROMIUM_ARGS, WAIT_MS, chromium_path, make_test_volume


@pytest.fixture(scope="session")
def test_volume():
    return make_test_volume()


@pytest.fixture
def hub_server():
    from echoguide.web import LiveHub, WebServer

    hub = LiveHub()
    server = WebServer(hub, port=0).start()
    try:
        yield hub, server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def shots_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("viewer-screenshots")


@pytest.fixture(scope="session")
def browser():
    pw_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")
    exe = chromium_path()
    if exe is None:
        pytest.skip("no system Chromium (install Debian's 'chromium' package; .ci/run does) - browser tests skipped")
    with pw_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS, timeout=WAIT_MS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser):
    ctx = browser.new_context(viewport={"width": 1100, "height": 760}, device_scale_factor=1)
    pg = ctx.new_page()
    pg.set_default_timeout(WAIT_MS)  # every wait_for_function, goto, locator action; over once it holds
    errors = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.errors = errors
    try:
        yield pg
    finally:
        ctx.close()
