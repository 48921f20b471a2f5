"""Loopback rig for the capture tests: the player (server + headless page) and camera agents, each in a
subprocess (as on a real rig: one process per machine), started on free ports.

``player_process`` skips the test when the player (capture.player_server, capture.headless_page) is
not in this checkout.
"""

import os
import subprocess
import sys
from contextlib import contextmanager
from importlib.util import find_spec

import pytest

from conftest import ROOT

FAKES = ROOT / "tests" / "fakes"
TESTS = ROOT / "tests"

_PLAYER = """
import sys, time
from capture.player_server import serve
from capture.headless_page import HeadlessPage
handle = serve(sys.argv[1], "127.0.0.1", 0)
page = HeadlessPage(handle.url, quiet=True, present_delay_s=float(sys.argv[2])).start()
print(handle.url, flush=True)
try:
    sys.stdin.read()
finally:
    page.close()
    handle.close()
"""


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(FAKES), str(TESTS)])}


def need_player() -> None:
    if find_spec("capture.player_server") is None or find_spec("capture.headless_page") is None:
        pytest.skip("the pattern player (capture.player_server, capture.headless_page: issue 21 item 1) is not in this checkout")


@contextmanager
def player_process(frames_dir, present_delay_s: float = 0.0):
    """A player serving ``frames_dir`` with a headless page, in a subprocess: yields its URL."""
    need_player()
    proc = subprocess.Popen([sys.executable, "-c", _PLAYER, str(frames_dir), str(present_delay_s)], cwd=ROOT, env=_env(),
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        if not url.startswith("http://"):
            raise AssertionError(f"the player did not start: {url!r} {proc.stderr.read()}")
        yield url
    finally:
        proc.stdin.close()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextmanager
def agent_process(backend: str, env_extra: dict | None = None):
    """``raxel camera-agent --backend BACKEND`` on a free loopback port: yields its URL."""
    proc = subprocess.Popen([sys.executable, "-m", "cli", "camera-agent", "--backend", backend, "--host", "127.0.0.1",
                             "--port", "0"], cwd=ROOT, env={**_env(), **(env_extra or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        if " at http://" not in line:
            raise AssertionError(f"camera-agent did not start: {line!r} {proc.stderr.read()}")
        yield line.strip().split(" at ")[-1]
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
