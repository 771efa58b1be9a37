"""A real browser on the monitor's web viewer: a short distributed run (router, ``python -m
monitor --web``, ``platoon run``), then headless Chromium (Debian's ``chromium``) driven over the
DevTools protocol opens the URL the monitor printed, and a screenshot must show the recording's
plots: pixels of the worst-case series colour and of the UAVs' colours, which neither a blank
page nor the viewer's loading screen has. The screenshot is kept in the run folder
(``browser.png``). The monitor's servers must listen on 127.0.0.1 only.

The viewer renders in software where there is no GPU (WebGL2 through SwiftShader), slowly:
``chromium --screenshot`` would catch only the loading screen. Every wait is bounded, every
process is stopped in a ``finally``."""

from __future__ import annotations

import base64
import io
import json
import shutil
import subprocess
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from platoon.monitor import dashboard
from platoon.monitor.viewer import free_port
from test_monitor import children_of, distributed_run, listening_sockets
from waiting import wait_until

pytestmark = pytest.mark.integration
websocket = pytest.importorskip("websocket", reason="websocket-client (the test extra)")
Image = pytest.importorskip("PIL.Image", reason="pillow is not installed")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
WINDOW = (1600, 1000)
RENDER_TIMEOUT_S = 150.0


class DevTools:
    """A headless Chromium and one page, driven over the DevTools protocol (a websocket)."""

    def __init__(self, profile: Path) -> None:
        self.port = free_port()
        self.proc = subprocess.Popen(
            [
                CHROMIUM,
                "--headless",
                "--no-sandbox",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                f"--user-data-dir={profile}",
                f"--remote-debugging-port={self.port}",
                "--remote-debugging-address=127.0.0.1",
                f"--window-size={WINDOW[0]},{WINDOW[1]}",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            targets = wait_until(self._pages, 30.0, "chromium's DevTools endpoint", step=0.2)
        except AssertionError:
            self.close()
            raise
        self.ws = websocket.create_connection(
            targets[0]["webSocketDebuggerUrl"], timeout=60, suppress_origin=True
        )
        self._id = 0
        self.call("Page.enable")

    def _pages(self) -> list[dict] | None:
        """The browser's pages, once its DevTools endpoint answers."""
        assert self.proc.poll() is None, "chromium exited before its DevTools endpoint came up"
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=1) as r:
                return [t for t in json.load(r) if t["type"] == "page"]
        except OSError:
            return None

    def call(self, method: str, **params) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise AssertionError(f"{method}: {msg['error']}")
                return msg["result"]

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        ws = getattr(self, "ws", None)
        if ws is not None:
            ws.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def pixels_near(png: bytes, color, tol: int = 40) -> int:
    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(a - np.array(color)).sum(axis=-1) <= tol).sum())


def n_colors(png: bytes) -> int:
    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    return len(np.unique(a.reshape(-1, 3), axis=0))


def rendered(png: bytes, n_uavs: int) -> tuple[bool, dict]:
    """The page shows the recording's plots: many pixels of the worst-case series' colour and of
    at least two UAV colours, and a page that is not blank."""
    worst = pixels_near(png, dashboard.WORST_COLOR)
    uavs = [pixels_near(png, dashboard.uav_color(j, n_uavs)) for j in range(2, n_uavs + 1)]
    colors = n_colors(png)
    ok = worst >= 400 and sum(u >= 100 for u in uavs) >= 2 and colors >= 200
    return ok, {"worst": worst, "uavs": uavs, "colors": colors}


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium here: apt-get install -y chromium")
def test_a_browser_renders_the_monitors_web_viewer(tmp_path):
    n = 3
    out, mon, url, procs = distributed_run(tmp_path, web=True, n=n, duration=2.0)
    browser = None
    try:
        assert url.startswith("http://127.0.0.1:")
        # every server of the monitor (the rerun web viewer and its gRPC proxy) is on loopback
        pids = {mon.popen.pid} | children_of(mon.popen.pid)
        socks = listening_sockets(pids)
        assert len(socks) >= 2, socks
        assert all(addr == "127.0.0.1" for addr, _ in socks), socks

        browser = DevTools(tmp_path / "chromium-profile")
        blank = browser.screenshot()
        assert not rendered(blank, n)[0]  # the check fails on a page without the recording
        browser.call("Page.navigate", url=url)
        shot: dict = {}

        def shows_the_plots() -> bool:
            try:
                shot["png"] = browser.screenshot()
            except AssertionError as exc:  # the page being replaced by the navigation
                if "Not attached to an active page" in str(exc):
                    return False
                raise
            ok, shot["figures"] = rendered(shot["png"], n)
            return ok

        try:  # a screenshot every 3 s: software rendering is slow, a screenshot costs too
            wait_until(shows_the_plots, RENDER_TIMEOUT_S, "the viewer to render the plots", 3.0)
        except AssertionError as exc:
            raise AssertionError(f"{exc}: {shot.get('figures')}") from None
        finally:
            if "png" in shot:
                (out / "browser.png").write_bytes(shot["png"])
    finally:
        if browser is not None:
            browser.close()
        for p in reversed(procs):
            p.stop()
    assert (out / "monitor.rrd").exists()
