"""Headless Chromium driven over the DevTools protocol: load a page, take PNG screenshots.

Used by the viewer's browser test and by ``scripts/viewer_screenshot.py`` (the README picture). It
needs only a Chromium binary (Debian's ``chromium`` package) and ``websockets`` (a dependency of
viser): no Selenium, no Playwright, no downloaded browser. WebGL runs on SwiftShader (software), so
it works on machines without a GPU or display.
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
import urllib.request

import numpy as np

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
"""Executable names tried, in order, when ``$FOCUSGS_CHROMIUM`` is not set."""

FLAGS = (
    "--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--no-first-run", "--no-default-browser-check",
    "--disable-background-networking", "--disable-extensions", "--hide-scrollbars", "--mute-audio",
    # WebGL2 without a GPU: ANGLE on SwiftShader (Chromium refuses software WebGL unless told it is fine).
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
    # Keep rendering while the page is "hidden" (headless has no visible window).
    "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
    "--disable-backgrounding-occluded-windows",
)


def find_chromium() -> str | None:
    """Path of a Chromium/Chrome executable (``$FOCUSGS_CHROMIUM`` first), or None."""
    env = os.environ.get("FOCUSGS_CHROMIUM")
    if env:
        return env if os.path.isfile(env) else shutil.which(env)
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    """One headless Chromium with one page, controlled through the DevTools protocol.

    Use as a context manager; ``close()`` ends the browser process and removes its profile folder.
    """

    def __init__(self, *, width: int = 1280, height: int = 800, executable: str | None = None,
                 start_timeout: float = 60.0) -> None:
        from websockets.sync.client import connect

        exe = executable or find_chromium()
        if exe is None:
            raise FileNotFoundError("chromium: no Chromium executable found (apt-get install chromium, or set "
                                    "$FOCUSGS_CHROMIUM)")
        self.width, self.height = width, height
        self._profile = tempfile.mkdtemp(prefix="focusgs-chromium-")
        self._log = open(os.path.join(self._profile, "stderr.log"), "w+b")
        self._proc = subprocess.Popen(
            [exe, *FLAGS, f"--window-size={width},{height}", "--remote-debugging-port=0",
             f"--user-data-dir={self._profile}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=self._log)
        self._ids = itertools.count(1)
        try:
            port = self._devtools_port(start_timeout)
            page = self._page_target(port, start_timeout)
            self._ws = connect(page["webSocketDebuggerUrl"], max_size=64 * 1024 * 1024, open_timeout=start_timeout)
            self.send("Page.enable")
            self.send("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                      mobile=False)
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------------------------- start-up
    def _devtools_port(self, timeout: float) -> int:
        """The port Chromium printed in "DevTools listening on ws://127.0.0.1:PORT/..."."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._log.seek(0)
            m = re.search(rb"DevTools listening on ws://[^:]+:(\d+)/", self._log.read())
            if m:
                return int(m.group(1))
            if self._proc.poll() is not None:
                raise RuntimeError(f"chromium: exited with code {self._proc.returncode}: {self.stderr()[-2000:]}")
            time.sleep(0.1)
        raise TimeoutError(f"chromium: no DevTools port after {timeout:.0f} s: {self.stderr()[-2000:]}")

    def _page_target(self, port: int, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                pages = [t for t in json.load(r) if t.get("type") == "page"]
            if pages:
                return pages[0]
            time.sleep(0.1)
        raise TimeoutError("chromium: no page target")

    def stderr(self) -> str:
        """What the browser wrote to stderr so far (for error messages)."""
        self._log.flush()
        self._log.seek(0)
        return self._log.read().decode(errors="replace")

    # ----------------------------------------------------------------------------------- protocol
    def send(self, method: str, timeout: float = 60.0, **params) -> dict:
        """Call a DevTools method and return its result (events that arrive meanwhile are dropped)."""
        msg_id = next(self._ids)
        self._ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            reply = json.loads(self._ws.recv(timeout=max(0.01, deadline - time.monotonic())))
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise RuntimeError(f"chromium: {method} failed: {reply['error']}")
                return reply.get("result", {})

    def goto(self, url: str) -> None:
        """Navigate and wait until the document has loaded."""
        self.send("Page.navigate", url=url)
        deadline = time.monotonic() + 60.0
        while self.evaluate("document.readyState") != "complete":
            if time.monotonic() > deadline:
                raise TimeoutError(f"chromium: {url} did not finish loading")
            time.sleep(0.1)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page."""
        res = self.send("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in res:
            raise RuntimeError(f"chromium: {expression!r} threw {res['exceptionDetails'].get('text')}")
        return res.get("result", {}).get("value")

    def screenshot(self) -> bytes:
        """A PNG of the viewport."""
        return base64.b64decode(self.send("Page.captureScreenshot", format="png")["data"])

    # ----------------------------------------------------------------------------------- shutdown
    def close(self) -> None:
        ws = getattr(self, "_ws", None)
        if ws is not None:
            try:
                ws.close()
            except Exception:  # noqa: BLE001 - the browser may already be gone
                pass
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._log.close()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def dismiss_notifications(browser: Browser) -> int:
    """Close the page's pop-up notices (viser's "Software WebGL rendering detected"); returns how many."""
    return int(browser.evaluate(
        "(() => { const b = document.querySelectorAll('.mantine-Notification-closeButton, "
        "[class*=Notification] button'); b.forEach(x => x.click()); return b.length; })()") or 0)


def mean_abs_diff(a, b) -> float:
    """Mean absolute difference of two uint8 images [H, W, 3] (grey levels, 0..255)."""
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def canvas_region(browser: Browser) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) [px] of the page's largest canvas (viser's 3D view), clipped to the viewport."""
    rect = browser.evaluate(
        "(() => { let best = null; for (const c of document.querySelectorAll('canvas')) {"
        " const r = c.getBoundingClientRect(); if (!best || r.width * r.height > best.width * best.height) best = r; }"
        " return best && [best.left, best.top, best.right, best.bottom]; })()")
    if not rect:
        raise RuntimeError("page has no canvas (did the viewer load?)")
    x0, y0, x1, y1 = (int(round(v)) for v in rect)
    return max(0, x0), max(0, y0), min(browser.width, x1), min(browser.height, y1)


def crop(img, region):
    """``img`` [H, W, 3] cut to ``region`` (x0, y0, x1, y1), or ``img`` itself when region is None."""
    if region is None:
        return img
    x0, y0, x1, y1 = region
    return img[y0:y1, x0:x1]


def settled_screenshot(browser: Browser, *, differs_from=None, region=None, min_change: float = 1.0,
                       tolerance: float = 0.2, timeout: float = 120.0,
                       interval: float = 1.0) -> tuple[bytes, "object"]:
    """A screenshot once the page stops changing: (PNG bytes, RGB uint8 [H, W, 3]).

    Splats arrive over the websocket and are sorted in a web worker, so the picture changes for a few
    seconds after a scene update. This waits until two screenshots ``interval`` apart differ by less than
    ``tolerance`` (mean grey levels) and, with ``differs_from``, the picture differs from that image by
    more than ``min_change`` (so an update that has not arrived yet is not taken for a settled page).
    ``region`` (x0, y0, x1, y1) limits both comparisons to part of the page (e.g. the 3D canvas).
    Raises TimeoutError with the last differences after ``timeout`` seconds.
    """
    deadline = time.monotonic() + timeout
    png = browser.screenshot()
    img = decode_png(png)
    step = change = float("nan")
    while time.monotonic() < deadline:
        time.sleep(interval)
        png2 = browser.screenshot()
        img2 = decode_png(png2)
        step = mean_abs_diff(crop(img, region), crop(img2, region))
        change = (mean_abs_diff(crop(img2, region), crop(differs_from, region)) if differs_from is not None
                  else float("inf"))
        png, img = png2, img2
        if step < tolerance and change > min_change:
            return png, img
    raise TimeoutError(f"page did not settle in {timeout:.0f} s (last step {step:.2f}, change {change:.2f})")


def open_viewer(browser: Browser, server, *, timeout: float = 60.0) -> tuple[bytes, "object"]:
    """Load a ViewerServer's page, wait for it to connect, close pop-ups; the first settled screenshot."""
    browser.goto(server.url)
    deadline = time.monotonic() + timeout
    while not server.server.get_clients():
        if time.monotonic() > deadline:
            raise TimeoutError(f"the page at {server.url} did not connect in {timeout:.0f} s")
        time.sleep(0.2)
    time.sleep(1.0)  # the notices appear shortly after the page connects
    dismiss_notifications(browser)
    return settled_screenshot(browser)  # the whole page: the panel has docked


def decode_png(data: bytes):
    """A PNG's pixels as uint8 [H, W, 3] (RGB)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a PNG image")
    return img[..., ::-1].copy()


__all__ = ["Browser", "canvas_region", "crop", "decode_png", "dismiss_notifications", "find_chromium", "mean_abs_diff",
           "open_viewer", "settled_screenshot"]
