"""Screenshots of a web page (the viewer) in Debian's headless chromium.

    screenshot(url, out_png, *, size=(1280, 800), ready_text=None, timeout=60.0) -> Path
    with BrowserSession(url, ready_text=...) as page: page.capture(out_png)  # several captures

Chromium's own ``--screenshot`` fires on a virtual clock, before a websocket app such as
viser has received its scene, and catches its fade-ins half way. So the page is driven
over the DevTools protocol instead: load, wait until ``ready_text`` is on the page, then
capture until two frames in a row are identical (the scene has settled).
"""

from __future__ import annotations

import base64
import itertools
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--no-first-run", "--hide-scrollbars",
                  "--enable-unsafe-swiftshader")  # software WebGL, for trusted local pages only


class BrowserError(RuntimeError):
    """Chromium is missing, did not start, or the page did not become ready in time."""


def find_chromium() -> str | None:
    """The chromium executable on PATH (Debian's ``chromium`` package), or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


class _Page:
    """A DevTools-protocol session on one page target."""

    def __init__(self, ws_url: str):
        from websockets.sync.client import connect

        self.ws = connect(ws_url, max_size=None, open_timeout=30)
        self.ids = itertools.count(1)

    def call(self, method: str, timeout: float = 30.0, **params):
        i = next(self.ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:  # skip events until our reply
            msg = json.loads(self.ws.recv(timeout=timeout))
            if msg.get("id") == i:
                if "error" in msg:
                    raise BrowserError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def close(self) -> None:
        self.ws.close()


def _devtools_port(profile: Path, proc: subprocess.Popen, deadline: float) -> int:
    marker = profile / "DevToolsActivePort"  # chromium writes its port here with --remote-debugging-port=0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise BrowserError(f"chromium exited with code {proc.returncode} before it listened")
        if marker.is_file() and marker.read_text().strip():
            return int(marker.read_text().split()[0])
        time.sleep(0.1)
    raise BrowserError("chromium did not open its DevTools port in time")


def _page_target(port: int, deadline: float) -> str:
    while time.monotonic() < deadline:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
        if pages:
            return pages[0]["webSocketDebuggerUrl"]
        time.sleep(0.1)
    raise BrowserError("chromium opened no page")


class BrowserSession:
    """One headless chromium page on ``url``, kept open for several captures (the page
    stays connected in between, so a test can change the scene and read the client's
    camera). Use as a context manager; :func:`screenshot` is one capture.

    Args:
        url: the page (a loopback address in tests).
        size: viewport (width, height) in pixels.
        ready_text: wait until the page's text contains this (e.g. a GUI label).
        timeout: seconds for opening the page, and again for each capture.
        poll: seconds between captures while waiting for two identical frames.

    Raises:
        BrowserError: no chromium, or the page was not ready or never settled in time.
    """

    def __init__(self, url: str, *, size: tuple[int, int] = (1280, 800), ready_text: str | None = None,
                 timeout: float = 60.0, poll: float = 0.5):
        self.url, self.size, self.ready_text, self.timeout, self.poll = url, size, ready_text, timeout, poll
        self.proc = self.page = self.profile = None

    def __enter__(self) -> BrowserSession:
        chromium = find_chromium()
        if chromium is None:
            raise BrowserError("chromium is not installed (Debian: apt-get install chromium)")
        deadline = time.monotonic() + self.timeout
        self.profile = Path(tempfile.mkdtemp(prefix="msgbench-chromium-"))
        w, h = self.size
        self.proc = subprocess.Popen([chromium, *CHROMIUM_FLAGS, f"--window-size={w},{h}",
                                      f"--user-data-dir={self.profile}", "--remote-debugging-address=127.0.0.1",
                                      "--remote-debugging-port=0", "about:blank"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            self.page = _Page(_page_target(_devtools_port(self.profile, self.proc, deadline), deadline))
            self.page.call("Emulation.setDeviceMetricsOverride", width=w, height=h, deviceScaleFactor=1,
                           mobile=False)
            self.page.call("Page.navigate", url=self.url)
            text = ""
            while self.ready_text is not None and self.ready_text not in text:
                if time.monotonic() > deadline:
                    raise BrowserError(f"{self.url}: {self.ready_text!r} did not appear on the page in "
                                       f"{self.timeout:.0f} s")
                time.sleep(self.poll)
                res = self.page.call("Runtime.evaluate", expression="document.body ? document.body.innerText : ''")
                text = res.get("result", {}).get("value", "")
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def capture(self, out_png: Path) -> Path:
        """Save a PNG of the page once two captures in a row are identical."""
        deadline = time.monotonic() + self.timeout
        last = None
        while True:
            png = self.page.call("Page.captureScreenshot", format="png")["data"]
            if png == last:
                break
            if time.monotonic() > deadline:
                raise BrowserError(f"{self.url}: the page did not settle in {self.timeout:.0f} s")
            last = png
            time.sleep(self.poll)
        out_png = Path(out_png)
        out_png.parent.mkdir(parents=True, exist_ok=True)
        out_png.write_bytes(base64.b64decode(png))
        return out_png

    def __exit__(self, *exc) -> None:
        if self.page is not None:
            self.page.close()
            self.page = None
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self.proc = None
        if self.profile is not None:
            shutil.rmtree(self.profile, ignore_errors=True)
            self.profile = None


def screenshot(url: str, out_png: Path, *, size: tuple[int, int] = (1280, 800), ready_text: str | None = None,
               timeout: float = 60.0, poll: float = 0.5) -> Path:
    """Load ``url`` in headless chromium and save a PNG of it once it has settled (the
    arguments are :class:`BrowserSession`'s)."""
    with BrowserSession(url, size=size, ready_text=ready_text, timeout=timeout, poll=poll) as page:
        return page.capture(out_png)
