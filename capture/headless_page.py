"""The player's page logic without a browser: :class:`HeadlessPage` (tests, the demo, machines without one).

It speaks the page's protocol to the server exactly as ``player_page.js`` does (capture/player_server.py's
docstring): reads ``sequence.json``, says hello with the display measurements a browser would report
for its screen, long-polls for commands, fetches each frame's bytes from ``/frames/<i>``, and reports
it presented after ``present_delay_s`` with its own clock (``page_time_ms``: ``time.perf_counter()``
in milliseconds). Nothing is displayed, and it says so on stderr when it starts.
"""

from __future__ import annotations

import json
import sys
import threading
import time
import urllib.error
import urllib.request

__all__ = ["HeadlessPage"]


class HeadlessPage:
    """A page without a browser, on a screen of ``screen_size`` CSS pixels at ``device_pixel_ratio``.

    url : the player's URL (``raxel show``'s, or ``capture.player_server.serve(...).url``)
    screen_size : (width, height) in CSS pixels, what a browser reports as ``screen.width/height``
        (device pixels = CSS pixels x ratio); None: the sequence's size (its screen exactly at ratio 1,
        twice it at ratio 2 - as a browser whose viewport is the sequence's size)
    device_pixel_ratio : the browser's ``devicePixelRatio`` (2: a HiDPI screen or 200 % zoom)
    window_size : (width, height) CSS pixels of the window; None: full screen
    present_delay_s : seconds between receiving a command and reporting it presented (display latency)
    quiet : do not print the one-line notice on start

    ``start()`` connects (and returns once the hello is answered), ``close()`` says goodbye.
    ``shown`` is what the page presents now: ``{"index": i}`` or ``{"level": l}`` or None;
    :meth:`image` the presented image (the frame's bytes as fetched, decoded) as an array.
    """

    def __init__(self, url: str, screen_size=None, device_pixel_ratio: float = 1.0, present_delay_s: float = 0.0,
                 window_size=None, quiet: bool = False):
        self.url = url if url.endswith("/") else url + "/"
        self.screen_size = screen_size
        self.device_pixel_ratio = float(device_pixel_ratio)
        self.window_size = window_size
        self.present_delay_s = float(present_delay_s)
        self.quiet = quiet
        self.display_ok: bool | None = None
        self.problem: str | None = None
        self.shown: dict | None = None
        self.presented = 0
        self._session = None
        self._sequence = None
        self._bytes: dict[int, bytes] = {}
        self._current_bytes: bytes | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: str | None = None

    # -- HTTP --------------------------------------------------------------------------------

    def _call(self, path: str, body: dict | None = None, timeout: float = 15.0):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method="GET" if body is None else "POST",
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                return resp.status, resp.read()
        except urllib.error.HTTPError as err:
            return err.code, err.read()

    def _post(self, path: str, body: dict) -> dict:
        status, raw = self._call(path, body)
        if status != 200:
            raise OSError(f"headless page: {self.url}{path} answered HTTP {status}: {raw[:200]!r}")
        return json.loads(raw)

    # -- what a browser would measure ---------------------------------------------------------

    def measure(self) -> dict:
        """The measurements ``player_page.js`` reports, for this page's screen and window."""
        W, H = self._sequence["screen_size"]
        r = self.device_pixel_ratio
        screen = list(self.screen_size) if self.screen_size is not None else [W, H]
        inner = list(self.window_size) if self.window_size is not None else screen
        return {"screen": screen, "inner": inner, "device_pixel_ratio": r, "viewport_scale": 1.0,
                "canvas": [0, 0, W / r, H / r], "canvas_pixels": [W, H], "visible": True, "fullscreen": True}

    # -- life cycle --------------------------------------------------------------------------

    def start(self) -> "HeadlessPage":
        if not self.quiet:
            print(f"raxel: no browser - the player's page logic runs in Python (capture.headless_page) for "
                  f"{self.url}; nothing is displayed", file=sys.stderr)
        status, raw = self._call("sequence.json")
        if status != 200:
            raise OSError(f"headless page: {self.url}sequence.json answered HTTP {status}")
        self._sequence = json.loads(raw)
        self._hello()
        self._thread = threading.Thread(target=self._run, name="raxel-headless-page", daemon=True)
        self._thread.start()
        return self

    def _hello(self) -> None:
        answer = self._post("page/hello", self.measure())
        self._session = answer["session"]
        self.display_ok, self.problem = answer["display_ok"], answer["problem"]

    def resize(self, screen_size=None, device_pixel_ratio=None, window_size=None) -> None:
        """Change the screen, ratio or window (None: keep) and report it, as a browser's resize event does."""
        if screen_size is not None:
            self.screen_size = screen_size
        if device_pixel_ratio is not None:
            self.device_pixel_ratio = float(device_pixel_ratio)
        if window_size is not None:
            self.window_size = window_size
        answer = self._post("page/status", {"session": self._session, **self.measure()})
        self.display_ok, self.problem = answer["display_ok"], answer["problem"]
        if self.problem:
            self.shown, self._current_bytes = None, None

    def _run(self) -> None:
        last = 0
        while not self._stop.is_set():
            try:
                status, raw = self._call(f"page/next?session={self._session}&after={last}")
                if self._stop.is_set():
                    return
                if status == 410:
                    if json.loads(raw).get("superseded"):
                        self.error = "another page took over the player"
                        return
                    self._hello()      # the server restarted: a new session, its own command ids
                    last = 0
                    continue
                if status != 200:
                    time.sleep(0.2)
                    continue
                command = json.loads(raw)["command"]
                if command is None or self._stop.is_set():
                    continue
                last = command["id"]
                self._present(command)
            except (OSError, ValueError) as err:
                if self._stop.is_set():
                    return
                self.error = str(err)
                time.sleep(0.5)

    def _present(self, command: dict) -> None:
        index = command.get("index")
        data = None
        if index is not None:
            data = self._bytes.get(index)
            if data is None:
                status, data = self._call(f"frames/{index}")
                if status != 200:
                    raise OSError(f"headless page: {self.url}frames/{index} answered HTTP {status}")
                self._bytes[index] = data
        if self.present_delay_s > 0:
            time.sleep(self.present_delay_s)
        self.shown = {"index": index} if index is not None else {"level": command["level"]}
        self._current_bytes = data
        self.presented += 1
        self._post("page/presented", {"session": self._session, "id": command["id"],
                                      "page_time_ms": time.perf_counter() * 1000.0})

    def image(self):
        """What the page presents now: the frame as served ((H, W) uint8 / uint16), a flat level, or None."""
        import numpy as np

        shown, data = self.shown, self._current_bytes
        if shown is None:
            return None
        if "level" in shown:
            W, H = self._sequence["screen_size"]
            return np.full((H, W), shown["level"], np.uint8)
        import cv2

        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)

    def close(self) -> None:
        self._stop.set()
        if self._session is not None:
            try:
                self._call("page/bye", {"session": self._session}, timeout=2.0)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=POLL_JOIN_S)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


#: how long close() waits for the polling thread (bye wakes its poll at once)
POLL_JOIN_S = 6.0
