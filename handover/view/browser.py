"""Headless Chromium driven over the DevTools protocol (CDP): open the view's page, watch what the page
receives on its own connection to the viewer's gRPC server, take a screenshot.

For the browser test and the bench (a browser attached to the view); needs ``chromium`` (Debian's
package) and ``websocket-client`` (the ``test`` extra). :func:`find_chromium` says why not when either
is missing. The page's data arrives as gRPC-web ``fetch`` responses from the gRPC server: the
``Network`` domain's events count their bytes per URL (:attr:`Page.bytes_by_url`).
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-gpu-sandbox",
    "--no-first-run",
    "--mute-audio",
)
"""Software WebGL (SwiftShader): the machine has no GPU; ``--no-sandbox``: CI runs as root."""
DEVTOOLS_WAIT_S = 20.0
CALL_TIMEOUT_S = 120.0
"""The longest wait for one CDP answer (a screenshot waits for the page's next frame)."""


def find_chromium() -> tuple[str | None, str]:
    """(path to a Chromium, "") or (None, why not)."""
    try:
        import websocket  # noqa: F401
    except ImportError:
        return None, "websocket-client is not installed (pip install -e '.[test]')"
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path, ""
    return None, "no Chromium on PATH (apt-get install -y chromium)"


class Page:
    """One headless Chromium with one tab, on DevTools port ``port``; a context manager that always
    ends the browser."""

    def __init__(self, chromium: str, port: int, width: int = 1600, height: int = 1000) -> None:
        import websocket

        self._profile = tempfile.TemporaryDirectory(prefix="handover-chromium-", ignore_cleanup_errors=True)
        self.proc = subprocess.Popen(
            [
                chromium,
                *CHROMIUM_FLAGS,
                f"--remote-debugging-port={port}",
                f"--user-data-dir={self._profile.name}",
                f"--window-size={width},{height}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        target = self._page_target(port)
        self._ws = websocket.create_connection(
            target["webSocketDebuggerUrl"], suppress_origin=True, timeout=CALL_TIMEOUT_S
        )
        self._id = 0
        self._requests: dict[str, str] = {}
        self.bytes_by_url: dict[str, int] = {}
        """Bytes received per URL (without its query), responses still streaming included."""
        self.console: list[str] = []
        for method in ("Page.enable", "Runtime.enable", "Network.enable"):
            self.call(method)
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def _page_target(self, port: int) -> dict[str, Any]:
        t_end = time.monotonic() + DEVTOOLS_WAIT_S
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages:
                    return pages[0]
            except OSError:
                pass
            if time.monotonic() > t_end or self.proc.poll() is not None:
                raise RuntimeError(f"Chromium's DevTools did not answer on port {port}")
            time.sleep(0.1)

    def _event(self, m: dict[str, Any]) -> None:
        method, p = m.get("method"), m.get("params", {})
        if method == "Network.responseReceived":
            self._requests[p["requestId"]] = p["response"]["url"]
        elif method == "Network.dataReceived" and p.get("requestId") in self._requests:
            url = self._requests[p["requestId"]].split("?")[0]
            self.bytes_by_url[url] = self.bytes_by_url.get(url, 0) + int(p.get("dataLength", 0))
        elif method == "Runtime.consoleAPICalled":
            self.console.append(" ".join(str(a.get("value", "")) for a in p.get("args", [])))

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """Send one CDP command and return its result (events that come meanwhile are handled)."""
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            m = json.loads(self._ws.recv())
            if m.get("id") == self._id:
                if "error" in m:
                    raise RuntimeError(f"CDP {method}: {m['error']}")
                return m.get("result", {})
            self._event(m)

    def pump(self, seconds: float) -> None:
        """Handle the browser's events for ``seconds`` (the page loads and streams meanwhile); never
        waits on the page's own thread, which a software renderer keeps busy."""
        import websocket

        t_end = time.monotonic() + seconds
        while (left := t_end - time.monotonic()) > 0:
            self._ws.settimeout(max(0.05, left))
            try:
                self._event(json.loads(self._ws.recv()))
            except websocket.WebSocketTimeoutException:
                break
        self._ws.settimeout(CALL_TIMEOUT_S)

    def bytes_from(self, url_part: str) -> int:
        """Bytes received so far on responses whose URL contains ``url_part``."""
        return sum(n for url, n in self.bytes_by_url.items() if url_part in url)

    def evaluate(self, expression: str) -> Any:
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True).get("result", {}).get("value")

    def click(self, x: float, y: float) -> None:
        """A left click at page pixel (x, y)."""
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

    def key(self, key: str, code: str, key_code: int) -> None:
        """One key press (``key``/``code`` as in a DOM KeyboardEvent, ``key_code`` its virtual key code)."""
        for kind in ("rawKeyDown", "keyUp"):
            self.call("Input.dispatchKeyEvent", type=kind, key=key, code=code, windowsVirtualKeyCode=key_code)

    def screenshot(self, path: Path) -> Path:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        try:
            self._ws.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
            self._profile.cleanup()

    def __enter__(self) -> Page:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
