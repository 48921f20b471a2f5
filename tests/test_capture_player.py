"""The pattern player (``raxel show``): the page in a real headless chromium (Playwright driving the
system browser), the same protocol through the headless page, the display check, and the command.

The browser tests skip only when chromium or Playwright is absent (``make test`` installs both).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from capture.headless_page import HeadlessPage
from capture.player_client import PlayerClient, PlayerError
from capture.player_server import PlayerFrames, check_display, serve
from conftest import ROOT, run_cli
from patterns import make_sequence, write_sequence

W, H = 320, 180


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    """A small sequence as ``raxel patterns generate`` writes it: 3 periods x 4 shifts x 2 axes + white, black."""
    folder = tmp_path_factory.mktemp("frames")
    write_sequence(make_sequence((W, H), periods=(1, 4, 16), shifts=4, white_black=True, gamma=2.2), folder)
    return folder


@pytest.fixture
def player(frames_dir):
    with serve(frames_dir, "127.0.0.1", 0) as handle:
        yield handle


def png(frames_dir, i):
    return cv2.imread(str(frames_dir / f"{i:04d}.png"), cv2.IMREAD_UNCHANGED)


def wait_for(predicate, timeout_s=10.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def page_checked(client):
    """The state once a page has connected and reported its display (ok or with a problem)."""
    return wait_for(lambda: (s := client.state())["page_connected"] and s, what="the page to connect")


# ----------------------------------------------------------------------------------------------
# the real page in headless chromium


@pytest.fixture(scope="module")
def browser():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("chromium is not installed (make test installs Debian's chromium with apt)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install '.[test]')")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True)
        yield b
        b.close()


# records every drawImage / fillRect on a 2D canvas and every animation frame, with the page's clock
OBSERVER = """
window.__obs = {draws: [], frames: []};
for (const name of ["drawImage", "fillRect"]) {
  const original = CanvasRenderingContext2D.prototype[name];
  CanvasRenderingContext2D.prototype[name] = function (...args) {
    window.__obs.draws.push(performance.now());
    return original.apply(this, args);
  };
}
(function tick(frameStart) {
  if (frameStart !== undefined) window.__obs.frames.push([frameStart, performance.now()]);
  requestAnimationFrame(tick);
})();
"""


@pytest.fixture
def open_page(browser, player):
    contexts = []

    def open_(viewport=(W, H), scale=1, screen=None, observe=False):
        screen = screen or viewport
        ctx = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]}, device_scale_factor=scale,
                                  screen={"width": screen[0], "height": screen[1]})
        contexts.append(ctx)
        if observe:
            ctx.add_init_script(OBSERVER)
        page = ctx.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(player.url)
        page.errors = errors
        return page

    yield open_
    for ctx in contexts:
        ctx.close()


def screenshot(page):
    """The page's pixels (device pixels: at ratio 2 twice the CSS size), grey (H, W) uint8 when R = G = B."""
    image = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_UNCHANGED)[..., :3]
    assert np.array_equal(image[..., 0], image[..., 1]) and np.array_equal(image[..., 1], image[..., 2])
    return image[..., 0]


def test_browser_screenshot_is_the_frame_pixel_for_pixel(open_page, player, frames_dir):
    page = open_page()
    client = PlayerClient(player.url)
    state = page_checked(client)
    assert state["display_ok"] and state["problem"] is None, state
    for i in (0, 5, 13, 23, 24, 25):   # x and y fringes, the finest, white, black
        state = client.show(i)
        assert state["index"] == i and state["level"] is None
        assert np.array_equal(screenshot(page), png(frames_dir, i)), f"frame {i} not shown 1:1"
    state = client.show_level(37)
    assert state["level"] == 37 and state["index"] is None
    assert np.all(screenshot(page) == 37)
    assert page.errors == []


def test_browser_integer_device_pixel_ratio_at_the_native_size_is_1_to_1(open_page, player, frames_dir):
    # a HiDPI monitor at 200 %: 160x90 CSS px x 2 = the sequence's 320x180 device pixels
    page = open_page(viewport=(W // 2, H // 2), scale=2)
    client = PlayerClient(player.url)
    assert page_checked(client)["display_ok"]
    for i in (3, 17):
        client.show(i)
        assert np.array_equal(screenshot(page), png(frames_dir, i))


def test_browser_device_scale_factor_2_is_refused(open_page, player):
    page = open_page(scale=2)          # 320x180 CSS px x 2 = 640x360 device px
    client = PlayerClient(player.url)
    state = page_checked(client)
    assert not state["display_ok"]
    assert "devicePixelRatio 2 = 640x360 device px" in state["problem"], state["problem"]
    with pytest.raises(PlayerError) as err:
        client.show(0)
    assert err.value.status == 409 and "640x360" in str(err.value) and player.url in str(err.value)
    assert "\n" not in str(err.value)
    assert "not 1:1" in page.inner_text("#message") and "640x360" in page.inner_text("#message")


def test_browser_window_not_full_screen_is_refused_and_resizes_are_followed(open_page, player, frames_dir):
    page = open_page(viewport=(300, H), screen=(W, H))
    client = PlayerClient(player.url)
    state = page_checked(client)
    assert not state["display_ok"] and "the window is 300x180" in state["problem"]
    with pytest.raises(PlayerError, match="window is 300x180"):
        client.show(1)
    page.set_viewport_size({"width": W, "height": H})          # full screen now
    wait_for(lambda: client.state()["display_ok"], what="the resize to be reported")
    client.show(1)
    assert np.array_equal(screenshot(page), png(frames_dir, 1))
    page.set_viewport_size({"width": W, "height": H - 20})     # the window shrinks while a frame is shown
    state = wait_for(lambda: (s := client.state())["problem"] and s, what="the shrink to be reported")
    assert not state["display_ok"] and state["index"] is None and "320x160" in state["problem"]
    with pytest.raises(PlayerError) as err:
        client.show(2)
    assert err.value.status == 409


def test_browser_pinch_zoom_is_refused(open_page, player):
    page = open_page()
    client = PlayerClient(player.url)
    assert page_checked(client)["display_ok"]
    cdp = page.context.new_cdp_session(page)
    cdp.send("Emulation.setPageScaleFactor", {"pageScaleFactor": 2})
    state = wait_for(lambda: (s := client.state())["problem"] and s, what="the zoom to be reported")
    assert "pinch-zoomed (visualViewport.scale 2)" in state["problem"]
    with pytest.raises(PlayerError, match="pinch-zoomed"):
        client.show(0)


def test_browser_page_reconnects_to_a_restarted_server(browser, frames_dir):
    handle = serve(frames_dir, "127.0.0.1", 0)
    port = int(handle.url.rsplit(":", 1)[1].strip("/"))
    ctx = browser.new_context(viewport={"width": W, "height": H}, screen={"width": W, "height": H})
    try:
        page = ctx.new_page()
        page.goto(handle.url)
        client = PlayerClient(handle.url)
        assert page_checked(client)["display_ok"] and client.show(8)["index"] == 8
        handle.close()
        handle = serve(frames_dir, "127.0.0.1", port)
        wait_for(lambda: client.state()["display_ok"], what="the page to reconnect")
        assert client.show(3)["index"] == 3
        assert np.array_equal(screenshot(page), png(frames_dir, 3))
    finally:
        ctx.close()
        handle.close()


def test_browser_answers_after_two_animation_frames_following_the_draw(open_page, player, frames_dir):
    page = open_page(observe=True)
    client = PlayerClient(player.url)
    assert page_checked(client)["display_ok"]
    for i in (2, 9, 16, 6, 24):
        state = client.show(i)
        shot = screenshot(page)          # taken right after the answer: the new frame is on screen
        assert np.array_equal(shot, png(frames_dir, i)), f"frame {i}: the screen did not show it when show() returned"
        obs = page.evaluate("window.__obs")
        drawn = obs["draws"][-1]
        t = state["page_time_ms"]
        assert t > drawn
        # animation frames whose callbacks ran after the draw and that began before the report
        frames = {start for start, ran in obs["frames"] if ran > drawn and start <= t}
        assert len(frames) >= 2, f"frame {i}: reported after {len(frames)} animation frame(s) since the draw"
        assert state["presented_at"] <= time.time()


# ----------------------------------------------------------------------------------------------
# the same protocol without a browser


@pytest.fixture
def headless(player):
    pages = []

    def open_(**kwargs):
        page = HeadlessPage(player.url, quiet=True, **kwargs).start()
        pages.append(page)
        return page

    yield open_
    for page in pages:
        page.close()


def test_headless_page_presents_after_its_delay(headless, player, frames_dir, capsys):
    client = PlayerClient(player.url)
    page = headless(present_delay_s=0.2)
    assert client.state()["display_ok"]
    for i in (0, 7, 25):
        t0 = time.time()
        state = client.show(i)
        t1 = time.time()
        assert state["index"] == i and 0.2 <= state["presented_at"] - t0 <= t1 - t0 < 1.5
        assert page.shown == {"index": i}
        assert np.array_equal(page.image(), png(frames_dir, i))
        assert np.array_equal(client.frame(i), png(frames_dir, i))
    state = client.show_level(200)
    assert state["level"] == 200 and np.all(page.image() == 200)
    assert client.sequence() == json.loads((frames_dir / "sequence.json").read_text())
    assert state["screen"] == [W, H] and state["frames"] == 26


@pytest.mark.parametrize("protocol", ["HTTP/1.0", "HTTP/1.1"])
def test_requests_answer_without_the_delayed_ack_stall(frames_dir, monkeypatch, protocol):
    """The server writes headers and body separately: on a kept-alive connection (HTTP/1.1) without
    TCP_NODELAY, Nagle and the client's delayed ACK hold every answer ~40 ms (the camera agent's old
    stall). Median of 30 requests on one client connection well under that, whatever the version."""
    import http.client

    from capture.player_server import _Handler

    monkeypatch.setattr(_Handler, "protocol_version", protocol)
    with serve(frames_dir, "127.0.0.1", 0) as handle:
        host, port = handle.url.split("//")[1].rstrip("/").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=5)   # reconnects when the server closes
        times = []
        for _ in range(30):
            t0 = time.perf_counter()
            conn.request("GET", "/api/state")
            assert json.loads(conn.getresponse().read())["format"] == "raxel.player-state"
            times.append(time.perf_counter() - t0)
        conn.close()
    assert np.median(times) < 0.02, f"median {1e3 * np.median(times):.1f} ms"


def test_headless_page_says_it_runs_without_a_browser(player, capsys):
    page = HeadlessPage(player.url).start()
    page.close()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no browser" in err and player.url in err


def test_headless_page_display_checks(headless, player):
    client = PlayerClient(player.url)
    page = headless(device_pixel_ratio=2)
    state = client.state()
    assert not state["display_ok"] and "640x360" in state["problem"] and page.problem == state["problem"]
    with pytest.raises(PlayerError) as err:
        client.show(0)
    assert err.value.status == 409
    page.resize(screen_size=(W // 2, H // 2))                      # HiDPI at its native size: 1:1
    assert client.state()["display_ok"] and client.show(0)["index"] == 0
    page.resize(window_size=(W // 2, H // 2 - 10))                 # a window, not full screen
    state = client.state()
    assert state["index"] is None and "window is 160x80 CSS px x devicePixelRatio 2 = 320x160" in state["problem"]
    page.resize(device_pixel_ratio=1.5, screen_size=(W / 1.5, H / 1.5), window_size=(W / 1.5, H / 1.5))
    assert "devicePixelRatio 1.5 is not a whole number" in client.state()["problem"]


def test_driver_errors(headless, player):
    client = PlayerClient(player.url)
    with pytest.raises(PlayerError) as err:                      # no page yet
        client.show(0)
    assert err.value.status == 409 and "no page connected" in str(err.value)
    headless()
    with pytest.raises(PlayerError) as err:
        client.show(26)
    assert err.value.status == 404 and "frame 26 is not in the sequence" in str(err.value)
    with pytest.raises(PlayerError) as err:
        client.show_level(256)
    assert err.value.status == 400
    with pytest.raises(PlayerError) as err:
        client.frame(99)
    assert err.value.status == 404
    down = PlayerClient("http://127.0.0.1:9/")
    with pytest.raises(PlayerError) as err:
        down.state()
    assert err.value.status is None and "http://127.0.0.1:9/api/state: cannot reach it" in str(err.value)


def test_not_presented_in_time_is_504(headless, player):
    headless(present_delay_s=1.0)
    with pytest.raises(PlayerError) as err:
        PlayerClient(player.url).show(3, timeout_s=0.3)
    assert err.value.status == 504 and "within 0.3 s" in str(err.value)


def test_a_page_busy_presenting_longer_than_the_poll_staleness_stays_connected(headless, player):
    from capture.player_server import STALE_S

    headless(present_delay_s=STALE_S + 1.0)       # e.g. the first decode of a 4K frame on a slow machine
    client = PlayerClient(player.url)
    busy = []
    t = threading.Thread(target=lambda: (time.sleep(STALE_S + 0.5), busy.append(client.state()["page_connected"])))
    t.start()
    assert client.show(3)["index"] == 3
    t.join()
    assert busy == [True]


def test_a_later_request_replaces_a_waiting_one(headless, player):
    headless(present_delay_s=0.4)
    client = PlayerClient(player.url)
    out = {}

    def first():
        try:
            out["first"] = client.show(1)
        except PlayerError as err:
            out["first"] = err

    t = threading.Thread(target=first)
    t.start()
    time.sleep(0.1)
    out["second"] = client.show(2)
    t.join()
    assert isinstance(out["first"], PlayerError) and out["first"].status == 409 and "replaced" in str(out["first"])
    assert out["second"]["index"] == 2 and client.state()["index"] == 2


def test_a_new_page_takes_over_and_a_closed_page_disconnects(headless, player):
    client = PlayerClient(player.url)
    old = headless()
    assert client.show(4)["index"] == 4
    new = headless()
    assert client.state()["index"] is None                       # the new page shows nothing yet
    assert client.show(5)["index"] == 5 and new.shown == {"index": 5} and old.shown == {"index": 4}
    wait_for(lambda: old.error, what="the old page to be told")
    assert "another page took over" in old.error
    new.close()
    state = client.state()
    assert not state["page_connected"] and state["index"] is None and not state["display_ok"]
    with pytest.raises(PlayerError, match="no page connected"):
        client.show(5)


def test_headless_page_reconnects_to_a_restarted_server(frames_dir):
    handle = serve(frames_dir, "127.0.0.1", 0)
    port = int(handle.url.rsplit(":", 1)[1].strip("/"))
    page = HeadlessPage(handle.url, quiet=True).start()
    try:
        client = PlayerClient(handle.url)
        assert client.show(6)["index"] == 6
        handle.close()
        with pytest.raises(PlayerError) as err:
            client.state()
        assert err.value.status is None
        handle = serve(frames_dir, "127.0.0.1", port)
        wait_for(lambda: client.state()["display_ok"], what="the page to reconnect")
        assert client.show(2)["index"] == 2 and page.shown == {"index": 2}
    finally:
        page.close()
        handle.close()


def test_served_files_are_the_generators_bytes(player, frames_dir):
    for path, file in (("frames/7", "0007.png"), ("sequence.json", "sequence.json")):
        with urllib.request.urlopen(player.url + path) as resp:
            assert resp.read() == (frames_dir / file).read_bytes()
    with urllib.request.urlopen(player.url) as resp:
        page = resp.read().decode()
    assert "player_page.js" in page and "http" not in page.replace(player.url, "")   # no external resources


# ----------------------------------------------------------------------------------------------
# the display check and the frames folder


def measured(screen, dpr, inner=None, canvas=None, pixels=(W, H), scale=1.0, visible=True):
    inner = inner or screen
    canvas = canvas or [0, 0, W / dpr, H / dpr]
    return {"screen": list(screen), "inner": list(inner), "device_pixel_ratio": dpr, "viewport_scale": scale,
            "canvas": list(canvas), "canvas_pixels": list(pixels), "visible": visible}


@given(k=st.integers(1, 4), w=st.integers(2, 5000), h=st.integers(2, 5000))
def test_display_check_accepts_exactly_one_device_pixel_per_frame_pixel(k, w, h):
    global_size = (w * k, h * k)
    ok = {"screen": [w, h], "inner": [w, h], "device_pixel_ratio": k, "viewport_scale": 1,
          "canvas": [0, 0, w, h], "canvas_pixels": list(global_size), "visible": True}
    assert check_display(ok, global_size) is None
    assert f"{w * k + k}x{h * k}" in check_display({**ok, "screen": [w + 1, h]}, global_size)
    assert "not the full" in check_display({**ok, "inner": [w, h - 1]}, global_size)
    assert "canvas" in check_display({**ok, "canvas_pixels": [w * k, h * k - 1]}, global_size)
    assert "canvas" in check_display({**ok, "canvas": [1, 0, w, h]}, global_size)


def test_display_check_names_each_problem():
    assert check_display(measured((W, H), 1), (W, H)) is None
    assert "devicePixelRatio 1.25 is not a whole number" in check_display(
        measured((W / 1.25, H / 1.25), 1.25), (W, H))
    assert "the screen is 1920x1080" in check_display(measured((1920, 1080), 1, inner=(W, H)), (W, H))
    assert "hidden" in check_display(measured((W, H), 1, visible=False), (W, H))
    assert "incomplete" in check_display({"screen": [W, H]}, (W, H))


def test_frames_folder_errors_name_the_file(frames_dir, tmp_path):
    assert PlayerFrames.load(frames_dir).screen_size == (W, H)
    bad = tmp_path / "frames"
    shutil.copytree(frames_dir, bad)
    (bad / "0003.png").unlink()
    with pytest.raises(FileNotFoundError, match="0003.png: frame listed by sequence.json is missing"):
        PlayerFrames.load(bad)
    cv2.imwrite(str(bad / "0003.png"), np.zeros((H, W + 2), np.uint8))
    with pytest.raises(ValueError, match=r"0003.png: frame is 322x180 pixels, the sequence's screen is 320x180"):
        PlayerFrames.load(bad)
    (bad / "0003.png").write_bytes(b"not an image at all, really not")
    with pytest.raises(ValueError, match="0003.png: not a PNG image"):
        PlayerFrames.load(bad)


# ----------------------------------------------------------------------------------------------
# raxel show


def test_show_help_and_bad_folder(tmp_path):
    with pytest.raises(SystemExit) as exit_:
        run_cli(["show", "--help"])
    assert exit_.value.code == 0
    code, out, err = run_cli(["show", str(tmp_path / "nowhere")])
    assert code == 2 and err.count("\n") == 1 and str(tmp_path / "nowhere") in err
    code, out, err = run_cli(["show", str(tmp_path)])
    assert code == 2 and err.count("\n") == 1 and str(tmp_path / "sequence.json") in err
    code, out, err = run_cli(["show", str(tmp_path), "--present-delay-s", "0.1"])
    assert code == 2 and "--present-delay-s: only with --headless" in err


def test_show_command_serves_until_terminated(frames_dir):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "cli", "show", str(frames_dir), "--port", "0", "--headless"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        url = line[line.index("http://"):].split()[0]
        client = PlayerClient(url)
        wait_for(lambda: client.state()["display_ok"], what="the headless page")
        assert client.show(11)["index"] == 11
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 143 and "no browser" in err
