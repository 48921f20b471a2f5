"""``raxel camera-agent``: one camera served over HTTP, so that one coordinator drives the cameras of
several machines (a Raspberry Pi each); the ``remote:`` backend is its client.

Protocol (``raxel.camera-agent`` v1, docs/FORMATS.md), JSON unless said otherwise:

    GET  /health     -> {"format": "raxel.camera-agent", "version": 1, "ok": true, "backend": ...,
                         "camera_id": ..., "extension": "png"|"dng", "configured": {...}|null, "time": agent time.time()}
    POST /configure  {"exposure_us": float, "gain": float, "extra": {...}} -> {"settings": what the camera applied}
    POST /capture    -> 200, body: the frame file's bytes (Content-Type image/png or image/x-adobe-dng),
                        header X-Raxel-Metadata: the capture's metadata as one-line JSON (cameras.METADATA_KEYS)

Errors are ``{"error": "one line"}`` with 400 (bad request, bad settings) or 500 (the camera failed).
Requests are served one at a time per camera (a lock); the camera is opened at start and closed at exit.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from .cameras import Camera, open_camera

__all__ = ["AgentServer", "serve_camera", "AGENT_FORMAT", "CONTENT_TYPES"]

AGENT_FORMAT = "raxel.camera-agent"
CONTENT_TYPES = {"png": "image/png", "dng": "image/x-adobe-dng", "tif": "image/tiff"}
MAX_BODY = 1 << 20


class AgentServer:
    """A running agent: ``url``, ``close()``. Serves on a daemon thread."""

    def __init__(self, camera: Camera, host: str, port: int):
        self.camera = camera
        self.lock = threading.Lock()
        self.configured = None
        handler = type("Handler", (_Handler,), {"agent": self})
        self.httpd = ThreadingHTTPServer((host, port), handler)
        self.httpd.daemon_threads = True
        self.url = f"http://{host}:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="camera-agent", daemon=True)

    def start(self) -> "AgentServer":
        self.thread.start()
        return self

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.camera.close()


def serve_camera(spec: str, host: str = "127.0.0.1", port: int = 8766) -> AgentServer:
    """Open the camera of ``spec`` and serve it (started); ``port=0`` picks a free port."""
    camera = open_camera(spec)
    if spec.startswith("remote:"):
        raise ValueError(f"--backend {spec}: an agent serves a local camera, not another agent")
    camera.open()
    return AgentServer(camera, host, port).start()


class _Handler(BaseHTTPRequestHandler):
    agent: AgentServer
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):  # quiet: the coordinator reports
        pass

    def setup(self):
        super().setup()
        import socket

        # headers and body are two writes: without this, Nagle + the client's delayed ACK hold the body ~40 ms
        self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def _json(self, code: int, data: dict) -> None:
        body = json.dumps(data).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _body(self) -> dict:
        n = int(self.headers.get("Content-Length") or 0)
        if n > MAX_BODY:
            raise ValueError(f"request body of {n} bytes is too large")
        raw = self.rfile.read(n) if n else b"{}"
        data = json.loads(raw or b"{}")
        if not isinstance(data, dict):
            raise ValueError("expected a JSON object")
        return data

    def do_GET(self):
        a = self.agent
        if self.path.split("?")[0] != "/health":
            return self._json(404, {"error": f"no such endpoint {self.path} (GET /health, POST /configure, POST /capture)"})
        import time

        self._json(200, {"format": AGENT_FORMAT, "version": 1, "ok": True, "backend": a.camera.backend,
                         "camera_id": a.camera.camera_id, "extension": a.camera.extension, "configured": a.configured,
                         "time": time.time()})

    def do_POST(self):
        a = self.agent
        path = self.path.split("?")[0]
        try:
            body = self._body()
        except (ValueError, json.JSONDecodeError) as err:
            return self._json(400, {"error": f"bad request: {err}"})
        if path == "/configure":
            try:
                exposure, gain = float(body["exposure_us"]), float(body["gain"])
                extra = dict(body.get("extra") or {})
            except (KeyError, TypeError, ValueError):
                return self._json(400, {"error": "configure needs exposure_us and gain (numbers) and optional extra {}"})
            try:
                with a.lock:
                    settings = a.camera.configure(exposure, gain, **extra)
                    a.configured = settings
            except ValueError as err:
                return self._json(400, {"error": str(err)})
            except (OSError, RuntimeError) as err:
                return self._json(500, {"error": str(err)})
            return self._json(200, {"settings": settings})
        if path == "/capture":
            try:
                with a.lock:
                    frame = a.camera.capture_encoded()
            except (OSError, RuntimeError, ValueError) as err:
                return self._json(500, {"error": str(err)})
            from rigs.fileio import json_default

            self.send_response(200)
            self.send_header("Content-Type", CONTENT_TYPES.get(frame.ext, "application/octet-stream"))
            self.send_header("X-Raxel-Extension", frame.ext)
            self.send_header("X-Raxel-Metadata", json.dumps(frame.metadata, default=json_default))
            self.send_header("Content-Length", str(len(frame.data)))
            self.end_headers()
            self.wfile.write(frame.data)
            return None
        return self._json(404, {"error": f"no such endpoint {self.path} (GET /health, POST /configure, POST /capture)"})
