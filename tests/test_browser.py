"""A real browser on the monitor's web viewer: a short distributed run (router, ``python -m
monitor --web``, ``platoon run``), then headless Chromium (Debian's ``chromium``) driven over the
DevTools protocol opens the URL the monitor printed, and a screenshot must show the recording's
plots: pixels of the worst-case series colour and of the UAVs' colours, which neither a blank
page nor the viewer's loading screen has. The screenshot is kept in the run folder
(``browser.png``). The monitor's servers must listen on 127.0.0.1 only. A second test watches a
live 25-UAV flight in one process (``platoon sim --pace realtime --web``) from its start: at its
end the plots must reach its last seconds and the 3D view show the platoon
(``browser-live.png``); it prints the viewer's lag at the end.

The viewer renders in software where there is no GPU (WebGL2 through SwiftShader), slowly:
``chromium --screenshot`` would catch only the loading screen. Every wait is bounded, every
process is stopped in a ``finally``."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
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
    out, mon_out, mon, url, procs = distributed_run(tmp_path, web=True, n=n, duration=2.0)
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
    assert (mon_out / "monitor.rrd").exists()


# ---------------------------------------------------------------------------------------------
# A live flight of 25 UAVs in one process, watched from its start: the viewer keeps up

LIVE_N, LIVE_S = 25, 20.0  # UAVs, simulated seconds at real-time pace
CATCH_UP_S = 60.0  # [s] after the run's end for the plots to reach it (software rendering)
PLOT_COLUMN = (0.4, 0.7)  # the plots' column of the layout (column_shares 4, 3, 3)
VIEW_3D = (0.0, 0.4, 0.06, 0.7)  # x0, x1, y0, y1 of the 3D view (over the events)


def plot_reach(png: bytes) -> float | None:
    """How far the |h| plot's worst-case curve reaches along its time axis (0 to the run's
    duration, fixed by the blueprint): the span of its pixels from the left end (t = 0) to the
    right edge of the plots' column; None if it is not drawn."""
    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    h, w = a.shape[:2]
    x0, x1 = int(PLOT_COLUMN[0] * w), int(PLOT_COLUMN[1] * w)
    top = a[int(0.04 * h) : int(0.36 * h), x0:x1]  # the first of three plots: |h|
    near = np.abs(top - np.array(dashboard.WORST_COLOR)).sum(axis=-1) <= 60
    cols = np.flatnonzero(near.sum(axis=0) > 0)
    if len(cols) < 10:
        return None
    right = (x1 - x0) - 0.005 * w  # the plot's right end, inside the column's margin
    return float((cols[-1] - cols[0]) / (right - cols[0]))


def platoon_pixels(png: bytes, n: int) -> dict[int, int]:
    """Pixels of each UAV's colour (its label and trail) in the 3D view."""
    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    h, w = a.shape[:2]
    x0, x1, y0, y1 = VIEW_3D
    view = a[int(y0 * h) : int(y1 * h), int(x0 * w) : int(x1 * w)]
    return {
        j: int((np.abs(view - np.array(dashboard.uav_color(j, n))).sum(axis=-1) <= 30).sum())
        for j in range(1, n + 1)
    }


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium here: apt-get install -y chromium")
def test_the_web_viewer_keeps_up_with_a_live_flight_of_25_uavs(tmp_path):
    """``platoon sim paper --pace realtime --web`` with 25 UAVs for 20 s, the browser on its URL
    from the start: within CATCH_UP_S of the run's end the plots reach its last seconds (the
    time axis spans the run, so a plot that lags ends short of the right), and the 3D view,
    which follows the leader, shows the platoon (the colours of a third of the UAVs at least,
    their labels and trails: a view that lost the platoon shows none)."""
    out = tmp_path / "live"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "platoon.tools",
            "sim",
            "paper",
            "--set",
            f"n_uavs={LIVE_N}",
            "--set",
            f"duration={LIVE_S}",
            "--pace",
            "realtime",
            "--web",
            "--no-plots",
            "-q",
            "--out",
            str(out),
        ],  # fmt: skip
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    browser = None
    shot: dict = {}
    try:
        url = wait_until(
            lambda: next((ln.split()[-1] for ln in lines if ln.startswith("web viewer: ")), None),
            60.0,
            "the web viewer's URL",
            step=0.1,
        )
        assert url.startswith("http://127.0.0.1:")
        browser = DevTools(tmp_path / "chromium-profile")
        browser.call("Page.navigate", url=url)
        wait_until(lambda: any(ln.startswith("live: ") for ln in lines), LIVE_S + 90.0,
                   "the run's end", step=0.5)  # fmt: skip
        ended = time.monotonic()

        def caught_up() -> bool:
            shot["png"] = browser.screenshot()
            shot["reach"] = plot_reach(shot["png"])
            shot["lag_s"] = time.monotonic() - ended
            return shot["reach"] is not None and shot["reach"] >= 1.0 - 1.5 / LIVE_S

        try:
            wait_until(caught_up, CATCH_UP_S, "the plots to reach the run's last seconds", 2.0)
        except AssertionError as exc:
            raise AssertionError(f"{exc}: reach {shot.get('reach')}") from None
        finally:
            if "png" in shot:
                (out / "browser-live.png").write_bytes(shot["png"])
        print(f"\nFIGURES web viewer lag at the end of the run: {shot['lag_s']:.1f} s")
        seen = platoon_pixels(shot["png"], LIVE_N)
        assert sum(v >= 5 for v in seen.values()) >= LIVE_N // 3, seen
    finally:
        if browser is not None:
            browser.close()
        proc.stdin.close()  # the viewer serves until Enter or the end of stdin
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        reader.join(5)
        proc.stdout.close()
    assert proc.returncode == 0, "\n".join(lines[-30:])
    assert (out / "monitor.rrd").exists()
