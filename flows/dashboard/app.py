"""The dashboard's web server: read-only, standard library only, loopback by default.

Routes (GET only; every other method gets 405):

* ``/``                                 the batches, newest first; then the captures in no batch
                                        (ingested and pending, refused at ingest, processed alone)
* ``/batch/<name>``                     one tile per sequence (``?state=failed``, ``?object=mug``)
* ``/batch/<name>/capture/<capture_id>`` one sequence: stages, metrics, quality checks, media
* ``/capture/<capture_id>``              one capture in no batch: what ingest recorded, its newest run
* ``/api/batches``, ``/api/batch/<name>``, ``/api/captures`` the same as JSON (pages poll the
                                        batch one to auto-refresh)
* ``/files/<path under HOSTPG_HOME>``    thumbnails, preview videos, exported files

Files are served from the asset store only (``HOSTPG_HOME/assets``): the path is decoded once,
refused if any segment is empty, ``.`` or ``..``, then resolved (symlinks followed) and refused
unless it is a regular file inside the resolved assets folder. The server has no authentication:
keep it on loopback, or put it behind a proxy that has.
"""

from __future__ import annotations

import json
import logging
import mimetypes
import re
import socket
import threading
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

from flows.dashboard.captures import loose_capture, loose_captures
from flows.dashboard.data import DashboardData, NotFound
from flows.dashboard.render import (Links, batch_json, render_batch, render_capture, render_error,
                                    render_index)
from flows.dashboard.render_captures import captures_json, captures_section, render_loose_capture
from storage.settings import Settings

log = logging.getLogger(__name__)

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765
CHUNK = 1 << 16
BATCH = re.compile(r"/batch/([^/]+)/?")
CAPTURE = re.compile(r"/batch/([^/]+)/capture/([^/]+)/?")
API_BATCH = re.compile(r"/api/batch/([^/]+)/?")
LOOSE = re.compile(r"/capture/([^/]+)/?")
HTML, JSON = "text/html; charset=utf-8", "application/json"


@dataclass
class Response:
    """What a route answers: a body, or a file to stream (``file``)."""

    status: int
    body: bytes = b""
    content_type: str = "text/plain; charset=utf-8"
    file: Path | None = None
    headers: dict[str, str] = field(default_factory=dict)


def safe_file(root: Path, rel: str) -> Path | None:
    """The regular file ``rel`` (decoded, '/'-separated) names inside ``root``, or None.

    None for anything that could leave ``root``: '..' or '.' segments, empty segments (so no
    absolute path), NUL or backslash, and symlinks whose target lies outside."""
    if not rel or "\x00" in rel or "\\" in rel:
        return None
    if any(part in ("", ".", "..") for part in rel.split("/")):
        return None
    base = root.resolve()
    try:
        candidate = (base / rel).resolve(strict=True)
    except (OSError, RuntimeError):  # missing, or a symlink loop
        return None
    if not candidate.is_relative_to(base) or not candidate.is_file():
        return None
    return candidate


class Dashboard:
    """Routing and rendering without sockets (the server and the tests call ``get``)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.data = DashboardData(settings)
        self.links = Links(settings.home)

    def get(self, target: str) -> Response:
        """Answer ``GET target`` (path and query string)."""
        parts = urlsplit(target)
        path, query = parts.path, parse_qs(parts.query)
        try:
            if path == "/":
                loose = loose_captures(self.data)
                return self._html(render_index(self.data.batches(), self.links, captures_section(loose, self.links),
                                               captures_move=any(e.state == "running" for e in loose)))
            if path.startswith("/files/"):
                return self._file(path[len("/files/"):])
            if path == "/api/batches":
                return self._json(self.data.batches())
            if path == "/api/captures":
                return self._json([captures_json(e, self.links) for e in loose_captures(self.data)])
            if m := LOOSE.fullmatch(path):
                return self._html(render_loose_capture(loose_capture(self.data, unquote(m[1])), self.links))
            if m := API_BATCH.fullmatch(path):
                return self._json(batch_json(self.data.batch(unquote(m[1])), self.links))
            if m := CAPTURE.fullmatch(path):
                name, cid = unquote(m[1]), unquote(m[2])
                view = self.data.batch(name, checks_of=(cid,))
                return self._html(render_capture(view, self.data.sequence(view, cid), self.links))
            if m := BATCH.fullmatch(path):
                view = self.data.batch(unquote(m[1]))
                return self._html(render_batch(view, self.links, state=_first(query, "state") or
                                               ("failed" if _first(query, "failed") in ("1", "true") else None),
                                               obj=_first(query, "object")))
        except NotFound as exc:
            return self._html(render_error(404, str(exc)), 404)
        return self._html(render_error(404, f"no page {path}"), 404)

    def warm(self) -> None:
        """Read the manifest and the newest batch once, so that the first visitor does not pay for
        the cold read (hundreds of manifest fragments: about a second on a busy 2-core machine)."""
        try:
            self.data.manifest.rows()
            newest = self.data.batches()[:1]
            if newest:
                self.data.batch(newest[0]["name"])
        except Exception as exc:  # the pages report problems themselves
            log.debug("dashboard warm-up: %s", exc)

    def _file(self, relative: str) -> Response:
        # URLs name files relative to the data root; only the asset store is served. Decoded
        # exactly once: "%2e%2e" is "..", and "%252e" stays a harmless literal "%2e".
        home_rel = unquote(relative)
        prefix = self.settings.assets_dir.relative_to(self.settings.home).as_posix() + "/"
        path = safe_file(self.settings.assets_dir, home_rel[len(prefix):]) if home_rel.startswith(prefix) else None
        if path is None:
            return self._html(render_error(404, "no such file under the asset store"), 404)
        kind = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        return Response(200, content_type=kind, file=path)

    @staticmethod
    def _html(text: str, status: int = 200) -> Response:
        return Response(status, text.encode("utf-8"), HTML, headers={"Cache-Control": "no-store"})

    @staticmethod
    def _json(value: Any, status: int = 200) -> Response:
        return Response(status, json.dumps(value, default=str).encode("utf-8"), JSON,
                        headers={"Cache-Control": "no-store"})


def _first(query: dict[str, list[str]], key: str) -> str | None:
    values = query.get(key)
    return values[0] if values else None


def make_app(settings: Settings) -> Dashboard:
    return Dashboard(settings)


class _Handler(BaseHTTPRequestHandler):
    server: "DashboardServer"
    server_version = "hostpg-dashboard"

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        self._answer(send_body=True)

    def do_HEAD(self) -> None:  # noqa: N802
        self._answer(send_body=False)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("do_"):  # POST, PUT, DELETE, ... : read-only server
            return self._not_allowed
        raise AttributeError(name)

    def _not_allowed(self) -> None:
        body = b"405 method not allowed: this dashboard is read-only\n"
        self.send_response(405)
        self.send_header("Allow", "GET, HEAD")
        self.send_header("Content-Type", "text/plain; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _answer(self, send_body: bool) -> None:
        try:
            response = self.server.app.get(self.path)
        except Exception as exc:  # a bug in one page must not stop the server
            log.exception("dashboard: %s failed", self.path)
            response = Dashboard._html(render_error(500, f"{type(exc).__name__}: {exc}"), 500)
        try:
            if response.file is not None:
                self._send_file(response, send_body)
                return
            self.send_response(response.status)
            self.send_header("Content-Type", response.content_type)
            self.send_header("Content-Length", str(len(response.body)))
            for key, value in response.headers.items():
                self.send_header(key, value)
            self.end_headers()
            if send_body:
                self.wfile.write(response.body)
        except (BrokenPipeError, ConnectionResetError):  # the browser went away (e.g. a reload)
            pass

    def _send_file(self, response: Response, send_body: bool) -> None:
        """Stream a file; one byte range if asked (video players seek with Range requests)."""
        path = response.file
        assert path is not None
        size = path.stat().st_size
        start, end = 0, size - 1
        status = 200
        ranged = re.fullmatch(r"bytes=(\d*)-(\d*)", self.headers.get("Range", "").strip())
        if ranged and size and (ranged[1] or ranged[2]):
            if ranged[1]:
                start, end = int(ranged[1]), min(int(ranged[2]) if ranged[2] else size - 1, size - 1)
            else:  # the last N bytes
                start = max(size - int(ranged[2]), 0)
            if start > end:
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{size}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            status = 206
        self.send_response(status)
        self.send_header("Content-Type", response.content_type)
        self.send_header("Content-Length", str(end - start + 1 if size else 0))
        self.send_header("Accept-Ranges", "bytes")
        if status == 206:
            self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.end_headers()
        if not send_body or not size:
            return
        with path.open("rb") as handle:
            handle.seek(start)
            left = end - start + 1
            while left > 0:
                chunk = handle.read(min(CHUNK, left))
                if not chunk:
                    break
                self.wfile.write(chunk)
                left -= len(chunk)

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (http.server's signature)
        log.debug("dashboard %s: " + format, self.address_string(), *args)


class DashboardServer(ThreadingHTTPServer):
    """The HTTP server around a :class:`Dashboard`; ``start()`` serves in a thread, ``stop()`` ends it."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, app: Dashboard, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
        self.address_family = socket.AF_INET6 if ":" in host else socket.AF_INET
        super().__init__((host, port), _Handler)
        self.app = app
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        host = f"[{host}]" if ":" in str(host) else host
        return f"http://{host}:{port}"

    def warm_in_background(self) -> None:
        threading.Thread(target=self.app.warm, name="hostpg-dashboard-warm", daemon=True).start()

    def start(self) -> "DashboardServer":
        """Serve in a daemon thread (tests, notebooks); ``stop()`` ends it."""
        self.warm_in_background()
        self._thread = threading.Thread(target=self.serve_forever, name="hostpg-dashboard", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self.shutdown()
        self.server_close()
        self.app.data.close()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> "DashboardServer":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def make_server(settings: Settings, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> DashboardServer:
    """A server bound to (host, port) (port 0: a free one), not yet serving."""
    return DashboardServer(make_app(settings), host, port)


def serve(settings: Settings, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
    """Serve the dashboard until interrupted (``hostpg dashboard``)."""
    server = make_server(settings, host, port)
    if host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("dashboard on %s: it has no authentication; anyone who reaches the port sees the data", host)
    print(f"hostpg dashboard on {server.url} (data root {settings.home}); Ctrl-C stops it", flush=True)
    server.warm_in_background()
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        server.app.data.close()


__all__ = ["Dashboard", "DashboardServer", "Response", "make_app", "make_server", "serve", "safe_file"]
