"""The pattern player's server (``raxel show``): serves the page, the frames, and the driver's API.

Stdlib only (``http.server`` in threads). Three parties speak to it:

- the **page** (``player_page.html`` in a browser, or :class:`capture.headless_page.HeadlessPage`)
  says hello with its display measurements, long-polls for the next command, and reports each
  presentation; the one display check (:func:`check_display`) runs here on what it measured,
  so the browser and the headless page are judged alike;
- the **driver** (``capture.player_client.PlayerClient``) asks for a frame or a flat level and
  gets the answer once the page has presented it;
- anyone reads ``/sequence.json`` and ``/frames/<i>`` (the generator's PNG bytes).

Driver API (JSON; state format ``raxel.player-state`` v1, see :meth:`Player.state`):

``GET /api/state``
    the state.
``POST /api/show`` ``{"index": i, "timeout_s": 10}`` or ``{"level": 0..255, "timeout_s": 10}``
    returns the state once the page has presented it (two animation frames after the draw);
    404 for an index the sequence has not; 409 when no page is connected or the display is not
    one device pixel per frame pixel (the driver must not capture), or when the page went away
    or another request replaced this one while waiting; 504 when the page did not present in time;
    400 for a malformed request. Errors are ``{"error": "..."}``.

Page protocol (the page's side, used by the page and the headless page only):

``GET /sequence.json`` (the page lays its canvas out at the sequence's size), then
``POST /page/hello`` measurements -> ``{"session", "display_ok", "problem"}``;
``POST /page/status`` ``{"session", ...measurements}`` -> ``{"display_ok", "problem"}``;
``GET /page/next?session=S&after=ID`` -> ``{"command": {"id", "index"|"level"} or null}`` (held
up to :data:`POLL_HOLD_S`; HTTP 410 ``{"superseded": bool}`` for a session that is not the current
one); ``POST /page/presented`` ``{"session", "id", "page_time_ms"}``; ``POST /page/bye`` ``{"session"}``.

Measurements (CSS pixels, as the browser reports them): ``screen`` [screen.width, screen.height],
``inner`` [innerWidth, innerHeight], ``device_pixel_ratio``, ``viewport_scale`` (pinch zoom),
``canvas`` [left, top, width, height] of the canvas's bounding box, ``canvas_pixels``
[canvas.width, canvas.height], ``visible`` (document.visibilityState).
"""

from __future__ import annotations

import json
import math
import struct
import threading
import time
import uuid
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from patterns.sequence import load_sequence

__all__ = ["FORMAT", "VERSION", "PlayerFrames", "Player", "PlayerRefused", "check_display", "serve", "PlayerHandle"]

FORMAT = "raxel.player-state"
VERSION = 1
#: seconds a page's long poll is held before it is answered with no command
POLL_HOLD_S = 5.0
#: a page that has not polled for this long (and has no poll open) is no longer connected ...
STALE_S = 3.0
#: ... unless it is presenting a command it took this long ago at most (a first 4K decode takes seconds)
BUSY_S = 30.0
MAX_BODY = 65536
PAGE_FILES = {"/": ("player_page.html", "text/html; charset=utf-8"),
              "/player_page.html": ("player_page.html", "text/html; charset=utf-8"),
              "/player_page.js": ("player_page.js", "text/javascript; charset=utf-8")}


class PlayerRefused(Exception):
    """A request the player answers with an HTTP error: ``status`` and a one-line ``message``."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


# ----------------------------------------------------------------------------------------------
# the frames


@dataclass(frozen=True)
class PlayerFrames:
    """The frames a player serves: ``sequence.json`` and ``NNNN.png`` of ``raxel patterns generate``.

    folder : the frames folder
    sequence : the ``patterns.PhaseSequence`` (its ``screen_size`` is the display's, pixels)
    paths : {frame index: PNG path}, in display order
    """

    folder: Path
    sequence: object
    paths: dict

    @classmethod
    def load(cls, folder) -> "PlayerFrames":
        """Read and check a frames folder; ValueError / OSError naming the file and what is wrong."""
        folder = Path(folder)
        if folder.is_file() and folder.suffix == ".json":    # the folder's sequence.json named instead
            folder, file = folder.parent, folder
        elif folder.is_file():
            raise ValueError(f"{folder}: a file, not a frames folder (the folder raxel patterns generate wrote)")
        elif not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no such frames folder (write one with raxel patterns generate)")
        else:
            file = folder / "sequence.json"
        sequence = load_sequence(file)
        paths = {}
        for frame in sequence.frames:
            path = folder / f"{frame.index:04d}.png"
            size = png_size(path)
            if size != sequence.screen_size:
                raise ValueError(f"{path}: frame is {size[0]}x{size[1]} pixels, the sequence's screen is "
                                 f"{sequence.screen_size[0]}x{sequence.screen_size[1]}")
            paths[frame.index] = path
        return cls(folder, sequence, paths)

    @property
    def screen_size(self) -> tuple[int, int]:
        return self.sequence.screen_size


def png_size(path) -> tuple[int, int]:
    """(width, height) of a PNG from its header; ValueError / OSError naming the file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: frame listed by sequence.json is missing") from None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: not a PNG image")
    return struct.unpack(">II", head[16:24])


# ----------------------------------------------------------------------------------------------
# the display check


def check_display(measured: dict, screen_size) -> str | None:
    """Why the page does not show one device pixel per frame pixel, or None when it does.

    measured : the page's measurements (module docstring), CSS pixels
    screen_size : (width, height) of the sequence, pixels
    Device pixels are CSS pixels x devicePixelRatio. The monitor must have the sequence's size in
    device pixels, the window must fill it (full screen), the ratio must be a whole number
    (fractional OS scaling or browser zoom resamples), there is no pinch zoom, and the canvas sits
    at (0, 0) with the sequence's size in device pixels and in canvas pixels.
    """
    W, H = screen_size
    try:
        dpr = float(measured["device_pixel_ratio"])
        sw, sh = (float(v) for v in measured["screen"])
        iw, ih = (float(v) for v in measured["inner"])
        cx, cy, cw, ch = (float(v) for v in measured["canvas"])
        pw, ph = (int(v) for v in measured["canvas_pixels"])
        scale = float(measured.get("viewport_scale", 1.0))
        visible = bool(measured.get("visible", True))
    except (KeyError, TypeError, ValueError):
        return "the page sent incomplete display measurements"
    if not (math.isfinite(dpr) and dpr > 0):
        return f"devicePixelRatio {dpr!r} is not a positive number"

    def dev(a, b):
        return f"{a:g}x{b:g} CSS px x devicePixelRatio {dpr:g} = {a * dpr:g}x{b * dpr:g} device px"

    def off(a, b):
        return abs(a * dpr - W) > 0.01 or abs(b * dpr - H) > 0.01

    problems = []
    if abs(dpr - round(dpr)) > 1e-6:
        problems.append(f"devicePixelRatio {dpr:g} is not a whole number (OS display scaling or browser zoom): "
                        "set the OS scaling to 100 % and the browser zoom to 100 %")
    if off(sw, sh):
        problems.append(f"the screen is {dev(sw, sh)}, the sequence needs {W}x{H}: set the monitor to its "
                        "native resolution, the OS scaling to 100 % and the browser zoom to 100 %, or generate "
                        "the frames for this screen")
    if off(iw, ih):
        problems.append(f"the window is {dev(iw, ih)}, not the full {W}x{H} screen: click the page or press a "
                        "key for full screen")
    if abs(scale - 1) > 1e-6:
        problems.append(f"the page is pinch-zoomed (visualViewport.scale {scale:g}): zoom back to 1")
    if abs(cx) > 0.01 or abs(cy) > 0.01 or off(cw, ch) or (pw, ph) != (W, H):
        problems.append(f"the canvas is {pw}x{ph} pixels drawn at ({cx:g}, {cy:g}) over {dev(cw, ch)}, "
                        f"not {W}x{H} at (0, 0)")
    if not visible:
        problems.append("the page is hidden (another tab or window is in front; hidden pages stop drawing)")
    return "; ".join(problems) if problems else None


# ----------------------------------------------------------------------------------------------
# the state machine (no HTTP)


class _Session:
    def __init__(self, measured, problem):
        self.id = uuid.uuid4().hex
        self.measured = measured
        self.problem = problem
        self.polls = 0
        self.last_seen = time.monotonic()


class Player:
    """The player's state between one page and any number of drivers (thread-safe).

    The latest page to say hello is the page; an earlier one is told it was superseded.
    """

    def __init__(self, frames: PlayerFrames):
        self.frames = frames
        self._cv = threading.Condition()
        self._session: _Session | None = None
        self._superseded: set[str] = set()
        self._last_id = 0
        self._command: dict | None = None
        self._presented: dict | None = None
        self._delivered: tuple[int, float] | None = None    # (command id, monotonic time) the page took
        self._closed = False

    # -- the page's side ---------------------------------------------------------------------

    def hello(self, measured: dict) -> dict:
        with self._cv:
            if self._session is not None:
                self._superseded.add(self._session.id)
            self._session = _Session(measured, check_display(measured, self.frames.screen_size))
            self._command = self._presented = None
            self._cv.notify_all()
            return {"session": self._session.id, **self._display()}

    def status(self, session: str, measured: dict) -> dict:
        with self._cv:
            s = self._current(session)
            s.measured, s.problem = measured, check_display(measured, self.frames.screen_size)
            if s.problem is not None:
                self._presented = None      # the page shows its message, not the frame
            self._cv.notify_all()
            return self._display()

    def next_command(self, session: str, after: int, hold_s: float = POLL_HOLD_S) -> dict | None:
        """The command newer than ``after`` for ``session``, waiting up to ``hold_s``; None if none came."""
        deadline = time.monotonic() + hold_s
        with self._cv:
            s = self._current(session)
            s.polls += 1
            try:
                while True:
                    s = self._current(session)
                    if self._command is not None and self._command["id"] > after:
                        self._delivered = (self._command["id"], time.monotonic())
                        return dict(self._command)
                    remaining = deadline - time.monotonic()
                    if remaining <= 0 or self._closed:
                        return None
                    self._cv.wait(remaining)
            finally:
                s.polls -= 1
                s.last_seen = time.monotonic()

    def presented(self, session: str, command_id: int, page_time_ms: float) -> None:
        with self._cv:
            s = self._current(session)
            s.last_seen = time.monotonic()
            if self._command is not None and self._command["id"] == command_id and s.problem is None:
                self._presented = {**self._command, "presented_at": time.time(), "page_time_ms": float(page_time_ms)}
                self._cv.notify_all()

    def bye(self, session: str) -> None:
        with self._cv:
            if self._session is not None and self._session.id == session:
                self._session = None
                self._command = self._presented = None
                self._cv.notify_all()

    def _current(self, session) -> _Session:
        if self._session is None or self._session.id != session:
            raise PlayerRefused(410, "superseded" if session in self._superseded else "unknown session")
        return self._session

    def _display(self) -> dict:
        problem = self._session.problem if self._session else None
        return {"display_ok": self._session is not None and problem is None, "problem": problem}

    # -- the driver's side -------------------------------------------------------------------

    def _connected(self) -> bool:
        s, now = self._session, time.monotonic()
        if s is None:
            return False
        busy = (self._delivered is not None and self._command is not None and self._delivered[0] == self._command["id"]
                and (self._presented is None or self._presented["id"] != self._delivered[0])
                and now - self._delivered[1] < BUSY_S)
        return s.polls > 0 or now - s.last_seen < STALE_S or busy

    def state(self) -> dict:
        """The state JSON (format ``raxel.player-state`` v1).

        index / level : what the page presents now (one of them, or both None); presented_at :
        server ``time.time()`` when the page reported it; page_time_ms : the page's
        ``performance.now()`` at the second animation frame after the draw; display_ok / problem :
        the display check of the connected page (problem says why it is not 1:1, or that no page
        is connected); screen : the sequence's [width, height]; frames : how many it has.
        """
        with self._cv:
            connected = self._connected()
            p = self._presented if connected else None
            if connected:
                display_ok, problem = self._session.problem is None, self._session.problem
            else:
                display_ok, problem = False, "no page connected: open the player's URL in a browser on the monitor's computer"
            return {"format": FORMAT, "version": VERSION,
                    "index": p.get("index") if p else None, "level": p.get("level") if p else None,
                    "presented_at": p["presented_at"] if p else None, "page_time_ms": p["page_time_ms"] if p else None,
                    "display_ok": display_ok, "problem": problem,
                    "screen": list(self.frames.screen_size), "page_connected": connected,
                    "frames": len(self.frames.paths)}

    def show(self, index: int | None = None, level: int | None = None, timeout_s: float = 10.0) -> dict:
        """Present frame ``index`` (or the flat grey ``level``) and return the state once the page has.

        PlayerRefused: 400 bad request, 404 unknown index, 409 no page / display not 1:1 / the page
        went away or another request replaced this one, 504 not presented within ``timeout_s``.
        """
        if (index is None) == (level is None):
            raise PlayerRefused(400, "give exactly one of index and level")
        for name, value in (("index", index), ("level", level)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                raise PlayerRefused(400, f"{name} must be an integer, got {value!r}")
        if index is not None and index not in self.frames.paths:
            raise PlayerRefused(404, f"frame {index} is not in the sequence (indices {min(self.frames.paths)}.."
                                     f"{max(self.frames.paths)})")
        if level is not None and not 0 <= level <= 255:
            raise PlayerRefused(400, f"level must be in 0..255, got {level}")
        if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) or not 0 < timeout_s <= 3600:
            raise PlayerRefused(400, f"timeout_s must be a number of seconds in (0, 3600], got {timeout_s!r}")
        what = f"frame {index}" if index is not None else f"level {level}"
        deadline = time.monotonic() + timeout_s
        with self._cv:
            self._refuse_unless_ready()
            session = self._session
            self._last_id += 1
            command_id = self._last_id
            self._command = {"id": command_id, "index": index, "level": level}
            self._cv.notify_all()
            while True:
                if self._presented is not None and self._presented["id"] == command_id:
                    break
                if self._session is not session:
                    raise PlayerRefused(409, f"the page went away while presenting {what}")
                if self._command is None or self._command["id"] != command_id:
                    raise PlayerRefused(409, f"another request replaced {what} before it was presented")
                self._refuse_unless_ready()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise PlayerRefused(504, f"the page did not present {what} within {timeout_s:g} s")
                self._cv.wait(min(remaining, 0.5))
        return self.state()

    def _refuse_unless_ready(self) -> None:
        if self._closed:
            raise PlayerRefused(409, "the player is closing")
        if not self._connected():
            raise PlayerRefused(409, "no page connected: open the player's URL in a browser on the monitor's computer")
        if self._session.problem is not None:
            raise PlayerRefused(409, f"the display is not 1:1, refusing to capture: {self._session.problem}")

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()


# ----------------------------------------------------------------------------------------------
# HTTP


class _Handler(BaseHTTPRequestHandler):
    server_version = "raxel-player/1"
    protocol_version = "HTTP/1.0"

    @property
    def player(self) -> Player:
        return self.server.player

    def log_message(self, format, *args):  # quiet: the command prints what matters
        pass

    def setup(self):
        super().setup()
        import socket

        # headers and body are two writes: on a kept-alive connection Nagle + the client's delayed ACK
        # hold the body ~40 ms (measured on loopback: 44 ms median with HTTP/1.1, 0.4 ms with this).
        # HTTP/1.0 closes after each answer, which flushes (1.0 ms either way); this keeps it so.
        self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def _send(self, status: int, body: bytes, content_type: str, cache: str = "no-store") -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", cache)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, data) -> None:
        self._send(status, json.dumps(data).encode(), "application/json")

    def _body(self) -> dict:
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            raise PlayerRefused(400, "bad Content-Length") from None
        if n > MAX_BODY:
            raise PlayerRefused(413, f"request body over {MAX_BODY} bytes")
        try:
            data = json.loads(self.rfile.read(n) or b"{}")
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise PlayerRefused(400, f"the body is not JSON ({err})") from None
        if not isinstance(data, dict):
            raise PlayerRefused(400, "the body must be a JSON object")
        return data

    def _dispatch(self, routes) -> None:
        url = urlsplit(self.path)
        try:
            handler = routes.get(url.path)
            if handler is None and url.path.startswith("/frames/") and self.command in ("GET", "HEAD"):
                return self._frame(url.path[len("/frames/"):])
            if handler is None:
                raise PlayerRefused(404, f"no such resource {url.path}")
            handler(parse_qs(url.query))
        except PlayerRefused as err:
            if err.status == 410:
                self._json(410, {"error": err.message, "superseded": err.message == "superseded"})
            else:
                self._json(err.status, {"error": err.message})
        except (BrokenPipeError, ConnectionResetError):
            pass

    def do_GET(self):
        routes = {"/api/state": lambda q: self._json(200, self.player.state()),
                  "/sequence.json": lambda q: self._file(self.player.frames.folder / "sequence.json", "application/json"),
                  "/page/next": self._next,
                  "/favicon.ico": lambda q: self._send(204, b"", "image/x-icon", "max-age=86400")}
        for path, (name, ctype) in PAGE_FILES.items():
            routes[path] = lambda q, name=name, ctype=ctype: self._file(Path(__file__).with_name(name), ctype)
        self._dispatch(routes)

    do_HEAD = do_GET

    def do_POST(self):
        p = self.player
        self._dispatch({
            "/api/show": self._show,
            "/page/hello": lambda q: self._json(200, p.hello(self._measured(self._body()))),
            "/page/status": lambda q: self._page(lambda b: p.status(b["session"], self._measured(b))),
            "/page/presented": lambda q: self._page(lambda b: p.presented(b["session"], int(b["id"]),
                                                                          float(b["page_time_ms"])) or {}),
            "/page/bye": lambda q: self._page(lambda b: p.bye(b["session"]) or {}),
        })

    @staticmethod
    def _measured(body: dict) -> dict:
        return {k: v for k, v in body.items() if k != "session"}

    def _page(self, action) -> None:
        body = self._body()
        try:
            out = action(body)
        except (KeyError, TypeError, ValueError) as err:
            raise PlayerRefused(400, f"bad page request ({err!r})") from None
        self._json(200, out)

    def _next(self, query) -> None:
        try:
            session, after = query["session"][0], int(query.get("after", ["0"])[0])
        except (KeyError, ValueError):
            raise PlayerRefused(400, "page/next needs session and an integer after") from None
        self._json(200, {"command": self.player.next_command(session, after)})

    def _show(self, query) -> None:
        body = self._body()
        if unknown := set(body) - {"index", "level", "timeout_s"}:
            raise PlayerRefused(400, f"unknown field(s) {sorted(unknown)} (expected index or level, timeout_s)")
        self._json(200, self.player.show(body.get("index"), body.get("level"), body.get("timeout_s", 10.0)))

    def _frame(self, name: str) -> None:
        try:
            index = int(name)
        except ValueError:
            raise PlayerRefused(404, f"no such frame {name!r}") from None
        path = self.player.frames.paths.get(index)
        if path is None:
            raise PlayerRefused(404, f"frame {index} is not in the sequence")
        self._file(path, "image/png", cache="no-cache")

    def _file(self, path: Path, content_type: str, cache: str = "no-cache") -> None:
        try:
            body = path.read_bytes()
        except OSError as err:
            raise PlayerRefused(404, f"{path.name}: {err.strerror}") from None
        self._send(200, body, content_type, cache)


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True


class PlayerHandle:
    """A running player server: ``url`` (ends with "/"), ``player`` (the :class:`Player`), ``close()``.

    Also a context manager (closes on exit).
    """

    def __init__(self, server: _Server, thread: threading.Thread):
        self._server, self._thread = server, thread
        self.player: Player = server.player
        host, port = server.server_address[:2]
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        self.url = f"http://{host}:{port}/"

    def close(self) -> None:
        self.player.close()
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def serve(frames_dir, host: str = "127.0.0.1", port: int = 8765) -> PlayerHandle:
    """Serve the player for the frames in ``frames_dir`` in a background thread (port 0: a free one).

    ValueError / OSError naming the folder or file when the frames are not a raxel sequence, or
    the address cannot be bound.
    """
    frames = PlayerFrames.load(frames_dir)
    try:
        server = _Server((host, int(port)), _Handler)
    except OSError as err:
        raise OSError(f"--host {host} --port {port}: cannot listen there ({err.strerror or err})") from None
    server.player = Player(frames)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                              name="raxel-player", daemon=True)
    thread.start()
    return PlayerHandle(server, thread)
