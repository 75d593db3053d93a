"""The recording as a person sees it: served by ``biomill view --web``, loaded in headless
Chromium (Debian's ``chromium``; ``scripts/dev test`` installs it), the 3D view drawn.

Chromium is driven over its DevTools port: ``--screenshot`` fires before the viewer's wasm
has loaded (docs: measured facts). The screenshot stays beside the test's tmp path.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image as PILImage

from biomill_core.runs import free_port

pytestmark = pytest.mark.slow

MAGENTA_BODY = "link"  # the test rig's moving body is drawn magenta, a colour no panel uses
LOAD_S = 240.0  # ~60 s seen on a 2-core machine (software rendering), with margin under load


def _chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:  # CI installs it (scripts/dev test); its absence is a set-up error
        pytest.fail("chromium is not installed: run scripts/dev test, or apt-get install chromium")
    return path


def _get_json(url: str, method: str = "GET") -> Any:
    req = urllib.request.Request(url, method=method)
    with urllib.request.urlopen(req, timeout=5) as r:
        return json.loads(r.read())


class _Page:
    """One Chromium tab over the DevTools protocol (a websocket of JSON commands)."""

    def __init__(self, ws_url: str) -> None:
        from websockets.sync.client import connect

        self._ws = connect(ws_url, max_size=64 * 2**20, open_timeout=10)
        self._id = 0

    def call(self, method: str, timeout_s: float = 60.0, **params: Any) -> dict[str, Any]:
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self._ws.recv(timeout=timeout_s))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                result: dict[str, Any] = msg["result"]
                return result

    def close(self) -> None:
        self._ws.close()


def _magenta_pixels(png: bytes) -> int:
    rgb = np.asarray(PILImage.open(io.BytesIO(png)).convert("RGB")).astype(np.int32)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return int(np.count_nonzero((r > 2 * g + 40) & (b > 2 * g + 40)))


def _wait_http(url: str, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"{proc.args!r} exited with {proc.returncode}")
        try:
            urllib.request.urlopen(url, timeout=2).close()
            return
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"{url} did not answer within {timeout_s} s")


def test_the_web_viewer_draws_the_recorded_scene_in_headless_chromium(tmp_path: Path) -> None:
    from test_recording import _record_plain

    chromium = _chromium()
    recording = tmp_path / "run.rrd"
    _record_plain(recording)
    web_port = free_port()
    biomill = str(Path(sys.executable).with_name("biomill"))
    viewer = subprocess.Popen(
        [biomill, "view", "--web", "--port", str(web_port), str(recording)],
        stdout=subprocess.PIPE,
        start_new_session=True,
    )
    browser: subprocess.Popen[bytes] | None = None
    page: _Page | None = None
    try:
        assert viewer.stdout is not None
        url = viewer.stdout.readline().decode().strip()
        assert url.startswith(f"http://127.0.0.1:{web_port}/?url="), url
        _wait_http(f"http://127.0.0.1:{web_port}/", viewer, 60)
        devtools = free_port()
        browser = subprocess.Popen(
            [
                chromium,
                "--headless=new",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                f"--remote-debugging-port={devtools}",
                f"--user-data-dir={tmp_path / 'chromium'}",
                "--window-size=1600,1000",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        _wait_http(f"http://127.0.0.1:{devtools}/json/version", browser, 60)
        tab = _get_json(f"http://127.0.0.1:{devtools}/json/new?about:blank", method="PUT")
        page = _Page(tab["webSocketDebuggerUrl"])
        page.call("Page.enable")
        page.call("Page.navigate", url=url)
        shot = tmp_path / "viewer.png"
        end = time.monotonic() + LOAD_S
        seen = 0
        while time.monotonic() < end:
            time.sleep(10)
            # a screenshot waits for the software renderer, which the wasm's load can hold
            # past a minute on a loaded machine: it may take what is left of LOAD_S
            wait = max(60.0, end - time.monotonic())
            png = base64.b64decode(page.call("Page.captureScreenshot", timeout_s=wait)["data"])
            shot.write_bytes(png)  # the artefact: the last screenshot taken
            seen = _magenta_pixels(png)
            if seen > 150:
                break
        print(f"screenshot: {shot} ({seen} magenta pixels)")
        # the 3D view is drawn: the rig's magenta body, shaded, covers a visible patch
        assert seen > 150, f"the 3D view looks blank; see {shot}"
    finally:
        if page is not None:
            page.close()
        for proc in (browser, viewer):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(timeout=30)
