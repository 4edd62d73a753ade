"""Screenshot a recording in rerun's web viewer, rendered by headless Chromium (how docs/images/ are made).

    python tools/docs/viewer_screenshot.py RECORDING.rrd OUT.png [--step N] [--size 1600x1000] [--wait 80]

Serves the recording with ``rerun --serve-web``, opens the viewer in headless Chromium (software
WebGL: no GPU needed), waits for it to load, pauses it at ``--step`` by typing into the time
panel's time field, and saves a PNG through the DevTools protocol. Needs ``chromium`` on PATH
(Debian: ``apt-get install chromium``); everything else is the standard library.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

VIEWER_PORT, GRPC_PORT, DEVTOOLS_PORT = 9090, 9876, 9333
KEYS = {"Enter": 13, "Backspace": 8, "Space": 32}


class DevTools:
    """A minimal websocket client speaking the Chrome DevTools protocol (text frames, client-masked)."""

    def __init__(self, ws_url: str):
        host_port, path = ws_url.removeprefix("ws://").split("/", 1)
        host, port = host_port.split(":")
        self.sock = socket.create_connection((host, int(port)), timeout=120)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            f"GET /{path} HTTP/1.1\r\nHost: {host_port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise RuntimeError(f"websocket handshake refused: {head[:200]!r}")
        self.next_id = 0

    def _read(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise RuntimeError("DevTools closed the connection")
            data += chunk
        return data

    def _recv(self) -> str:
        message = b""
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            message += self._read(n)
            if b0 & 0x80:
                return message.decode()

    def call(self, method: str, **params) -> dict:
        """Send one command and return its result (events in between are skipped)."""
        self.next_id += 1
        payload = json.dumps({"id": self.next_id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        n = len(payload)
        header = bytes([0x81]) + (
            bytes([0x80 | n])
            if n < 126
            else bytes([0x80 | 126]) + struct.pack(">H", n)
            if n < 65536
            else bytes([0x80 | 127]) + struct.pack(">Q", n)
        )
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
        while True:
            msg = json.loads(self._recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def click(self, x: float, y: float) -> None:
        """Press and release the left button at (x, y)."""
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)
            time.sleep(0.3)

    def key(self, name: str) -> None:
        """Press a named key (Enter, Backspace, Space)."""
        for kind in ("keyDown", "keyUp"):
            self.call(
                "Input.dispatchKeyEvent", type=kind, key=name, code=name, windowsVirtualKeyCode=KEYS[name]
            )
        time.sleep(0.3)

    def type(self, text: str) -> None:
        """Type characters into the focused field."""
        for ch in text:
            self.call("Input.dispatchKeyEvent", type="keyDown", text=ch, key=ch)
            self.call("Input.dispatchKeyEvent", type="keyUp", key=ch)
            time.sleep(0.2)


def rerun_binary() -> str:
    """The viewer binary itself: the ``rerun`` script is a wrapper whose child would outlive a kill."""
    import rerun_cli

    return str(Path(rerun_cli.__file__).parent / "rerun")


def main() -> None:
    """Serve, render, seek, save."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--step", type=int, help="pause the viewer at this step (default: where it opens)")
    parser.add_argument("--size", default="1600x1000", help="window size WxH")
    parser.add_argument("--wait", type=float, default=80, help="seconds for the viewer to load and render")
    args = parser.parse_args()
    if shutil.which("chromium") is None:
        sys.exit("error: chromium not found (Debian: apt-get install chromium)")
    w, h = (int(v) for v in args.size.split("x"))
    profile = tempfile.mkdtemp(prefix="viewer-shot-")
    server = subprocess.Popen(
        [rerun_binary(), "--serve-web", "--web-viewer-port", str(VIEWER_PORT), "--port", str(GRPC_PORT),
         str(args.recording)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    browser = subprocess.Popen(
        ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
         "--use-angle=swiftshader", "--disable-background-networking", "--disable-component-update",
         "--no-first-run", f"--user-data-dir={profile}", f"--window-size={w},{h}",
         f"--remote-debugging-port={DEVTOOLS_PORT}", "--remote-allow-origins=*", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        for _ in range(100):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{DEVTOOLS_PORT}/json"))
                break
            except OSError:
                time.sleep(0.2)
        page = DevTools(next(t for t in tabs if t["type"] == "page")["webSocketDebuggerUrl"])
        page.call("Emulation.setDeviceMetricsOverride", width=w, height=h, deviceScaleFactor=1, mobile=False)
        grpc = f"rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{GRPC_PORT}%2Fproxy"
        page.call("Page.navigate", url=f"http://127.0.0.1:{VIEWER_PORT}/?url={grpc}")
        time.sleep(args.wait)
        if args.step is not None:
            # The time field sits at the right end of the collapsed time panel. Setting it while
            # the viewer follows the data starts playback; Space pauses, and a second entry lands
            # exactly on the step.
            field = (w - 51, h - 14)
            for pause in (True, False):
                page.click(*field)
                page.click(*field)
                for _ in range(10):
                    page.key("Backspace")
                page.type(str(args.step))
                page.key("Enter")
                if pause:
                    page.call("Input.dispatchMouseEvent", type="mouseMoved", x=w / 2, y=h - 100)
                    page.key("Space")
            page.call("Input.dispatchMouseEvent", type="mouseMoved", x=w / 2, y=20)
            time.sleep(3)
        shot = page.call("Page.captureScreenshot", format="png")
        args.out.write_bytes(base64.b64decode(shot["data"]))
        print(f"wrote {args.out}")
    finally:
        browser.terminate()
        server.terminate()
        browser.wait(10)
        server.wait(10)
        shutil.rmtree(profile, ignore_errors=True)


if __name__ == "__main__":
    main()
