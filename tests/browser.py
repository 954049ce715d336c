"""Headless Chromium for the viewer tests, driven through the DevTools protocol: one browser per
test module, the network disabled, pages loaded from files or loopback, screenshots as arrays.

Debian's ``chromium`` package; a test that needs it is skipped, saying why, where it is missing
(or where websocket-client, the DevTools client, is not installed)."""

from __future__ import annotations

import base64
import io
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = ("chromium", "chromium-browser", "google-chrome")

NO_NETWORK = ("--proxy-server=127.0.0.1:9", "--proxy-bypass-list=127.0.0.1",
              "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1")
"""Every request that is not to 127.0.0.1 goes to a closed port; no name resolves."""


def chromium_path() -> str | None:
    return next((p for p in map(shutil.which, CHROMIUM) if p), None)


def skip_reason() -> str | None:
    """Why the browser tests cannot run here, or None."""
    if chromium_path() is None:
        return "no chromium on PATH: install Debian's chromium package (apt-get install chromium; .ci/run does)"
    try:
        import websocket  # noqa: F401  (the DevTools client; only the browser tests need it)
    except ImportError:
        return "websocket-client is not installed (pip install -e '.[dev]')"
    return None


class Browser:
    """One headless Chromium with one page. ``open(url)`` then ``wait(js)``, ``evaluate(js)``,
    ``screenshot()``; ``errors`` collects every uncaught exception and console error."""

    def __init__(self, width: int = 1000, height: int = 750):
        # websocket-client: only the browser tests import it (an optional test dependency)
        import websocket

        self.profile = Path(tempfile.mkdtemp(prefix="espin-chromium-"))
        args = [chromium_path(), "--headless", "--disable-gpu", "--no-sandbox", "--enable-unsafe-swiftshader",
                "--use-angle=swiftshader", "--no-first-run", "--disable-extensions", "--remote-debugging-port=0",
                f"--user-data-dir={self.profile}", f"--window-size={width},{height}", *NO_NETWORK, "about:blank"]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + 120
        while not (port_file.is_file() and len(port_file.read_text().split()) >= 2):
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.close()
                raise RuntimeError("chromium did not start its DevTools endpoint")
            time.sleep(0.2)
        port = int(port_file.read_text().split()[0])
        self.ws = websocket.create_connection(f"ws://127.0.0.1:{port}{port_file.read_text().split()[1]}",
                                              timeout=300, suppress_origin=True)
        self._id = 0
        self.errors: list[str] = []
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for method in ("Page.enable", "Runtime.enable"):
            self.call(method, session=True)

    def call(self, method: str, session: bool = False, **params) -> dict:
        """Send one DevTools command and return its result (events on the way are scanned for errors)."""
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        self.ws.send(json.dumps(msg))
        while True:
            reply = json.loads(self.ws.recv())
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self._event(reply)

    def _event(self, ev: dict) -> None:
        p = ev.get("params", {})
        if ev.get("method") == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            if d.get("exception", {}).get("type") == "undefined":
                return  # plotly rejects a superseded animation's promise with no reason: not an error
            self.errors.append(d.get("exception", {}).get("description") or d.get("text", "exception"))
        elif ev.get("method") == "Runtime.consoleAPICalled" and p.get("type") == "error":
            self.errors.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))

    def open(self, url: str) -> None:
        self.call("Page.navigate", session=True, url=url)

    def evaluate(self, js: str):
        r = self.call("Runtime.evaluate", session=True, expression=js, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{js}: {r['exceptionDetails'].get('text')}")
        return r.get("result", {}).get("value")

    def wait(self, js: str, timeout_s: float = 240.0):
        """Poll ``js`` until it is truthy; its value (RuntimeError after ``timeout_s``: a page that
        never draws is a failure, however slow the machine)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                value = self.evaluate(js)
            except RuntimeError:
                value = None
            if value:
                return value
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out waiting for {js}")
            time.sleep(0.25)

    def screenshot(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the page as drawn."""
        from PIL import Image  # pillow comes with matplotlib; used only to decode screenshots

        png = base64.b64decode(self.call("Page.captureScreenshot", session=True, format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:  # noqa: BLE001 (closing a browser that is already gone)
            pass
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        shutil.rmtree(self.profile, ignore_errors=True)


@pytest.fixture(scope="module")
def browser():
    reason = skip_reason()
    if reason:
        pytest.skip(reason)
    b = Browser()
    yield b
    b.close()


def colour_pixels(img: np.ndarray, rgb, tol: int = 60) -> np.ndarray:
    """(H, W) bool: pixels within ``tol`` (per channel) of ``rgb`` blended over white at any
    opacity (the line from white to the colour)."""
    c = np.asarray(rgb, float)
    x = img.astype(float)
    # the opacity alpha that best explains each pixel as white * (1 - alpha) + c * alpha
    d = 255.0 - c
    alpha = np.clip(((255.0 - x) @ d) / max(float(d @ d), 1e-9), 0.0, 1.0)
    model = 255.0 - alpha[..., None] * d
    return (np.abs(x - model).max(axis=-1) < tol) & (alpha > 0.15)
