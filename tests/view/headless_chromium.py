"""Screenshots of a page in headless Chromium (Debian's package), driven over the DevTools protocol.

`screenshot(url, out)` opens the page in a fresh headless browser (software WebGL: SwiftShader, so no GPU),
then takes a picture every second until ``ready(picture)`` says the scene is drawn or the deadline passes,
and returns the last one. viser's page builds its scene over a websocket after the page has loaded, so
Chromium's own ``--screenshot`` (taken at the load event) would often catch it empty.

Run as a script to picture a running `mgpp view` (how docs/assets/viewer.png was made):
``python tests/view/headless_chromium.py http://localhost:8080 docs/assets/viewer.png [SECONDS]``
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

import numpy as np

# No sandbox (root), no background connections (the network is closed), a fresh profile; SwiftShader gives
# WebGL without a GPU. No GPU watchdog: software rendering of thousands of large splats is slow, and with
# the watchdog (or with --disable-gpu) dense splats came out dark grey instead of their colour
FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu-watchdog", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--hide-scrollbars", "--mute-audio",
)  # fmt: skip
# viser warns in a corner that WebGL runs in software: true here, and in the way of the picture
HIDE_NOTICES = "document.querySelectorAll('.mantine-Notification-root').forEach(e => e.remove())"


def chromium() -> str | None:
    """The Chromium binary, or None when it is not installed."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


class _Page:
    """One page's DevTools websocket: send a method, wait for its answer."""

    def __init__(self, ws_url: str) -> None:
        from websockets.sync.client import connect

        self.ws = connect(ws_url, max_size=64 * 2**20, open_timeout=30)
        self.next_id = 0

    def call(self, method: str, timeout: float = 60, **params) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        deadline = time.time() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.time())))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def close(self) -> None:
        self.ws.close()


def _devtools_port(profile: Path, proc: subprocess.Popen, timeout: float) -> int:
    deadline = time.time() + timeout
    file = profile / "DevToolsActivePort"
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"chromium exited with {proc.returncode} before it listened")
        if file.is_file() and file.read_text().strip():
            return int(file.read_text().split()[0])
        time.sleep(0.2)
    raise TimeoutError("chromium did not open its DevTools port")


def _page_ws(port: int, timeout: float) -> str:
    deadline = time.time() + timeout
    while time.time() < deadline:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
        if pages:
            return pages[0]["webSocketDebuggerUrl"]
        time.sleep(0.2)
    raise TimeoutError("chromium opened no page")


def screenshot(
    url: str,
    out: Path | str,
    ready: Callable[[np.ndarray], bool] = lambda _: True,
    size: tuple[int, int] = (1280, 800),
    timeout: float = 120.0,
    settle: float = 3.0,
) -> np.ndarray:
    """The page at ``url`` as an RGB array [H, W, 3] (also written to ``out`` as PNG): the first picture,
    ``settle`` seconds after loading, for which ``ready`` is true, else the last one at ``timeout``."""
    import imageio.v3 as iio

    binary = chromium()
    if binary is None:
        raise FileNotFoundError("chromium is not installed (Debian: apt-get install chromium)")
    # chromium's helper processes (crashpad, renderers) can outlive the browser by a moment and still write
    # to the profile: the whole process group is ended, and a file written after that does not fail the test
    with tempfile.TemporaryDirectory(prefix="mgpp-chromium-", ignore_cleanup_errors=True) as profile:
        proc = subprocess.Popen(
            [binary, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
             f"--window-size={size[0]},{size[1]}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        try:
            port = _devtools_port(Path(profile), proc, timeout)
            page = _Page(_page_ws(port, timeout))
            try:
                page.call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1],
                          deviceScaleFactor=1, mobile=False)  # fmt: skip
                page.call("Page.navigate", url=url)
                time.sleep(settle)
                deadline = time.time() + timeout
                while True:
                    page.call("Runtime.evaluate", expression=HIDE_NOTICES)
                    data = page.call("Page.captureScreenshot", format="png")["data"]
                    png = base64.b64decode(data)
                    picture = iio.imread(io.BytesIO(png))[..., :3]
                    if ready(picture) or time.time() > deadline:
                        break
                    time.sleep(1.0)
            finally:
                page.close()
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=20)
            with contextlib.suppress(ProcessLookupError):  # helpers still there: ended now
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_bytes(png)
    return picture


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(f"usage: {os.path.basename(sys.argv[0])} URL OUT.png [SECONDS (default 20)]")
    # no test of the picture here: the last one after SECONDS, once the splats have been sorted and drawn
    seconds = float(sys.argv[3]) if len(sys.argv) == 4 else 20.0
    shot = screenshot(sys.argv[1], sys.argv[2], ready=lambda _: False, timeout=seconds)
    print(f"{sys.argv[2]}: {shot.shape[1]}x{shot.shape[0]}")
