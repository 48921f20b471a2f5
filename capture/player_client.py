"""The driver's side of the pattern player: :class:`PlayerClient` over the player's HTTP API.

Stdlib HTTP (``urllib``); numpy and OpenCV only in :meth:`PlayerClient.frame`.
"""

from __future__ import annotations

import json
import socket
import urllib.error
import urllib.request

__all__ = ["PlayerClient", "PlayerError"]


class PlayerError(OSError):
    """The player refused or could not be reached: a one-line message naming the URL and the reason.

    status : the HTTP status (404 unknown frame, 409 no page / display not 1:1, 504 not presented
    in time, ...), or None when the player could not be reached.
    """

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status

    def __str__(self):
        return self.args[0]


class PlayerClient:
    """A driver of a running ``raxel show`` at ``url`` (e.g. ``http://127.0.0.1:8765/``).

    Every method raises :class:`PlayerError` on an HTTP error or when the player is unreachable.
    """

    def __init__(self, url: str, timeout_s: float = 10.0):
        self.url = url if url.endswith("/") else url + "/"
        self.timeout_s = timeout_s

    def _request(self, path: str, body: dict | None = None, timeout_s: float | None = None) -> bytes:
        url = self.url + path
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(url, data=data, method="GET" if body is None else "POST",
                                     headers={"Content-Type": "application/json"} if body is not None else {})
        try:
            with urllib.request.urlopen(req, timeout=timeout_s or self.timeout_s) as resp:
                return resp.read()
        except urllib.error.HTTPError as err:
            try:
                reason = json.loads(err.read()).get("error") or err.reason
            except (ValueError, AttributeError, OSError):
                reason = err.reason
            raise PlayerError(f"player {url}: {reason} (HTTP {err.code})", err.code) from None
        except urllib.error.URLError as err:
            raise PlayerError(f"player {url}: cannot reach it ({err.reason})") from None
        except (socket.timeout, TimeoutError):
            raise PlayerError(f"player {url}: no answer within {timeout_s or self.timeout_s:g} s") from None
        except (ConnectionError, OSError) as err:
            raise PlayerError(f"player {url}: connection failed ({err})") from None

    def _json(self, path: str, body: dict | None = None, timeout_s: float | None = None) -> dict:
        raw = self._request(path, body, timeout_s)
        try:
            return json.loads(raw)
        except ValueError:
            raise PlayerError(f"player {self.url + path}: the answer is not JSON") from None

    def state(self) -> dict:
        """The player's state (format ``raxel.player-state`` v1; see ``capture.player_server.Player.state``)."""
        state = self._json("api/state")
        if not isinstance(state, dict) or state.get("format") != "raxel.player-state" or state.get("version") != 1:
            raise PlayerError(f"player {self.url}api/state: not a raxel.player-state v1 answer (is it raxel show?)")
        return state

    def show(self, index: int, timeout_s: float = 10.0) -> dict:
        """Present frame ``index``; returns the state once the page has presented it (``state["index"] == index``)."""
        return self._json("api/show", {"index": int(index), "timeout_s": timeout_s}, timeout_s + 5)

    def show_level(self, level: int, timeout_s: float = 10.0) -> dict:
        """Present a full-screen uniform grey ``level`` (0..255); returns the state once presented."""
        return self._json("api/show", {"level": int(level), "timeout_s": timeout_s}, timeout_s + 5)

    def sequence(self) -> dict:
        """The served ``sequence.json`` (format ``raxel.phase-sequence`` v1) as a dictionary."""
        return self._json("sequence.json")

    def frame(self, index: int):
        """Frame ``index`` as the generator wrote it: (height, width) uint8 or uint16 array."""
        import cv2
        import numpy as np

        raw = self._request(f"frames/{int(index)}")
        image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise PlayerError(f"player {self.url}frames/{index}: not a decodable image")
        return image
