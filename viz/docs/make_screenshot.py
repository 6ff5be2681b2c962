"""Take the README's picture of the default layout from the real Rerun web viewer.

Serves a sample log with ``joint-calib viz LOG --serve``, opens the served web viewer in headless
Chromium (software WebGL through SwiftShader, no GPU needed), waits for it to load the recording
and saves a screenshot through the DevTools protocol::

    python viz/docs/make_screenshot.py [recordings/faulty.mcap] [viz/docs/default-layout.png]

Needs ``chromium`` (Debian: ``apt-get install chromium``) and the ``websockets`` package (dev
extra).
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import websockets

WIDTH, HEIGHT = 1600, 1000
LOAD_WAIT_S = 45.0  # compiling the viewer's wasm under software rendering takes a while


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def capture(ws_url: str, url: str, out: Path) -> None:
    async with websockets.connect(ws_url, max_size=1 << 28) as ws:
        counter = 0

        async def call(method: str, **params: object) -> dict:
            nonlocal counter
            counter += 1
            await ws.send(json.dumps({"id": counter, "method": method, "params": params}))
            while True:
                msg = json.loads(await ws.recv())
                if msg.get("id") == counter:
                    return msg

        await call(
            "Emulation.setDeviceMetricsOverride",
            width=WIDTH,
            height=HEIGHT,
            deviceScaleFactor=1,
            mobile=False,
        )
        await call("Page.navigate", url=url)
        end = time.time() + LOAD_WAIT_S
        while time.time() < end:  # real time: the viewer needs it, virtual time would not do
            try:
                await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                pass
        shot = await call("Page.captureScreenshot", format="png")
        out.write_bytes(base64.b64decode(shot["result"]["data"]))


def main() -> None:
    log = Path(sys.argv[1] if len(sys.argv) > 1 else "recordings/faulty.mcap")
    out = Path(sys.argv[2] if len(sys.argv) > 2 else "viz/docs/default-layout.png")
    grpc_port, web_port, debug_port = free_port(), free_port(), free_port()
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "joint_calib",
            "viz",
            str(log),
            "--serve",
            "--host",
            "localhost",
            "--grpc-port",
            str(grpc_port),
            "--web-port",
            str(web_port),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert server.stdout is not None  # stdout=PIPE
    chrome = None
    try:
        line = ""
        while "open http" not in line:
            line = server.stdout.readline()
            if not line:
                sys.exit("joint-calib viz --serve did not start")
        url = line.split("open ", 1)[1].strip()
        chrome = subprocess.Popen(
            [
                "chromium",
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                f"--user-data-dir={tempfile.mkdtemp()}",
                f"--window-size={WIDTH},{HEIGHT}",
                f"--remote-debugging-port={debug_port}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for _ in range(100):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{debug_port}/json"))
                break
            except OSError:
                time.sleep(0.2)
        else:
            sys.exit("chromium's DevTools endpoint did not come up")
        page = next(t for t in tabs if t["type"] == "page")
        asyncio.run(capture(page["webSocketDebuggerUrl"], url, out))
        print(f"wrote {out} ({WIDTH}x{HEIGHT}) from {url}")
    finally:
        if chrome is not None:
            chrome.terminate()
            chrome.wait(10)
        os.kill(server.pid, signal.SIGTERM)
        server.wait(20)


if __name__ == "__main__":
    main()
