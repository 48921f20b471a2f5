"""``remote`` backend: a camera served by ``raxel camera-agent`` on another machine (spec
``remote:http://HOST:PORT``); the protocol is in :mod:`capture.camera_agent`.

One keep-alive HTTP connection per camera (stdlib ``http.client``), 30 s timeout per request
(a lost agent is a :class:`~capture.cameras.CameraError` naming it). At open the agent's clock
offset is measured from the ``/health`` round trips (NTP's midpoint rule, the shortest of 5), so
that its capture's ``trigger_time`` is also given in this host's clock (``trigger_time_local``). The frame's bytes are stored as the agent sent them (PNG
or DNG, no re-encoding); the image is decoded only for the coordinator's checks.
"""

from __future__ import annotations

import http.client
import json
import socket
import time
from urllib.parse import urlsplit

import numpy as np

from .cameras import Camera, CameraError, EncodedFrame, decode_image

__all__ = ["RemoteCamera"]


class RemoteCamera(Camera):
    backend = "remote"
    timeout_s = 30.0

    def __init__(self, target: str, options: dict[str, str]):
        super().__init__(target, options)
        url = urlsplit(target)
        if url.scheme != "http" or not url.hostname:
            raise ValueError(f"camera spec 'remote:{target}': expected remote:http://HOST:PORT (a raxel camera-agent)")
        self.host, self.port = url.hostname, url.port or 80
        self._conn = None
        self.health = None

    @property
    def camera_id(self) -> str:
        inner = (self.health or {}).get("camera_id")
        return f"remote:{self.target}" + (f" ({inner})" if inner else "")

    def _request(self, method: str, path: str, body: dict | None = None):
        data = None if body is None else json.dumps(body).encode()
        headers = {"Content-Type": "application/json"} if data is not None else {}
        for attempt in (0, 1):   # one reconnect: a keep-alive connection the agent closed
            if self._conn is None:
                self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
            try:
                if self._conn.sock is None:
                    self._conn.connect()
                    self._conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._conn.request(method, path, body=data, headers=headers)
                resp = self._conn.getresponse()
                payload = resp.read()
                return resp, payload
            except (OSError, http.client.HTTPException) as err:
                self._conn.close()
                self._conn = None
                if attempt:
                    raise CameraError(f"camera agent {self.target}: {method} {path} failed ({err})") from None

    @staticmethod
    def _error(resp, payload) -> str:
        try:
            return json.loads(payload)["error"]
        except (ValueError, KeyError, TypeError):
            return f"HTTP {resp.status}"

    def open(self) -> "RemoteCamera":
        resp, payload = self._request("GET", "/health")
        try:
            health = json.loads(payload)
        except ValueError:
            health = {}
        if resp.status != 200 or health.get("format") != "raxel.camera-agent" or health.get("version") != 1:
            raise CameraError(f"{self.target}: not a raxel camera-agent v1 (GET /health answered {resp.status})")
        self.health = health
        self.extension = health.get("extension", "png")
        self.clock_offset_s = self._clock_offset()
        return self

    def _clock_offset(self, probes: int = 5) -> float:
        """The agent's clock minus this host's (s), from the /health answer of the shortest round trip
        (its time is taken half way, as NTP does); 0 when the agent does not say its time."""
        best = None
        for _ in range(probes):
            t0 = time.time()
            resp, payload = self._request("GET", "/health")
            t1 = time.time()
            try:
                agent = float(json.loads(payload)["time"])
            except (ValueError, KeyError, TypeError):
                return 0.0
            if best is None or t1 - t0 < best[0]:
                best = (t1 - t0, agent - (t0 + t1) / 2)
        return best[1]

    def configure(self, exposure_us: float, gain: float, **extra) -> dict:
        if self.health is None:
            self.open()
        resp, payload = self._request("POST", "/configure", {"exposure_us": exposure_us, "gain": gain, "extra": extra})
        if resp.status == 400:
            raise ValueError(f"camera agent {self.target}: {self._error(resp, payload)}")
        if resp.status != 200:
            raise CameraError(f"camera agent {self.target}: {self._error(resp, payload)}")
        return json.loads(payload)["settings"]

    def capture_encoded(self) -> EncodedFrame:
        asked = time.time()
        resp, payload = self._request("POST", "/capture", {})
        if resp.status != 200:
            raise CameraError(f"camera agent {self.target}: {self._error(resp, payload)}")
        try:
            meta = json.loads(resp.getheader("X-Raxel-Metadata") or "")
        except ValueError:
            raise CameraError(f"camera agent {self.target}: capture without X-Raxel-Metadata JSON") from None
        ext = resp.getheader("X-Raxel-Extension") or self.extension
        meta["requested_time"] = asked
        if "trigger_time" in meta:   # the agent's trigger in this host's clock (latency measurement)
            meta["trigger_time_local"] = float(meta["trigger_time"]) - getattr(self, "clock_offset_s", 0.0)
        return EncodedFrame(payload, ext, decode_image(payload, ext), meta)

    def capture(self) -> tuple[np.ndarray, dict]:
        frame = self.capture_encoded()
        return frame.image, frame.metadata

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
