"""A screenshot of Rerun's viewer on a recording from ``hostpg view`` (docs/viewer.png), headless.

Rerun's own CLI (from rerun-sdk) serves its web viewer on a free loopback port, and a small HTTP
server the recording (with CORS, so the viewer may fetch it). Headless Debian chromium opens the viewer with WebGL on its software rasteriser
(SwiftShader: no GPU needed), waits while it loads the whole recording (the timeline then rests on
the last frame), and saves a PNG.

    python docs/viewer_screenshot.py RECORDING.rrd --out docs/viewer.png --settle 240
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote

CHROMIUM = Path("/usr/bin/chromium")
GL_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(port: int, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on port {port} after {seconds:g} s")


def serve_file(path: Path) -> ThreadingHTTPServer:
    """Serve ``path``'s folder on a free loopback port, readable from the viewer's origin (CORS)."""

    class Handler(SimpleHTTPRequestHandler):
        def __init__(self, *a, **kw) -> None:
            super().__init__(*a, directory=str(path.parent), **kw)

        def end_headers(self) -> None:
            self.send_header("Access-Control-Allow-Origin", "*")
            super().end_headers()

        def log_message(self, *a) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recording", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--settle", type=float, default=60.0, help="seconds to let the software renderer load and draw")
    parser.add_argument("--size", default="1600x1000")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    web, grpc = free_port(), free_port()
    # its own session: `python -m rerun` runs the viewer binary as a child, which must end with it
    server = subprocess.Popen([sys.executable, "-m", "rerun", "--web-viewer", "--bind", "127.0.0.1",
                               "--web-viewer-port", str(web), "--port", str(grpc)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    files = serve_file(args.recording.resolve())  # fetched whole over HTTP: much faster than the gRPC stream
    try:
        wait_for(web, 60)
        source = quote(f"http://127.0.0.1:{files.server_address[1]}/{args.recording.name}", safe="")
        width, height = (int(v) for v in args.size.split("x"))
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=GL_ARGS)
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(f"http://127.0.0.1:{web}/?url={source}&renderer=webgl")
            time.sleep(args.settle)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            browser.close()
    finally:
        files.shutdown()
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)
    print(args.out)


if __name__ == "__main__":
    main()
