"""The pattern player's presentation time: ``PlayerClient.show(i)`` from request to answer, frame after
frame in display order (what ``raxel capture patterns`` does), in headless chromium (Playwright with
the system browser) and with the headless page.

The answer comes two animation frames after the draw, so at 60 Hz it cannot be under ~17-33 ms;
the rest is the page fetching and decoding the frame (prefetched in display order) and HTTP.
Headless chromium composites in software, so a browser on a real GPU is not slower.

    .venv/bin/python bench/bench_player.py [--screen 3840x2160] [--frames 24] [--gap-s 0.3]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from capture.headless_page import HeadlessPage  # noqa: E402
from capture.player_client import PlayerClient  # noqa: E402
from capture.player_server import serve  # noqa: E402
from patterns import make_sequence, write_sequence  # noqa: E402


def timings(client, indices, gap_s) -> np.ndarray:
    out = []
    for i in indices:
        t0 = time.perf_counter()
        client.show(i, timeout_s=30)
        out.append(time.perf_counter() - t0)
        time.sleep(gap_s)     # the cameras' settle and capture time
    return np.array(out) * 1000


def report(name, ms):
    print(f"{name:34s} first {ms[0]:7.1f} ms   then median {np.median(ms[1:]):6.1f} ms, "
          f"max {ms[1:].max():6.1f} ms over {len(ms) - 1} frames")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--screen", default="3840x2160")
    p.add_argument("--frames", type=int, default=24, help="frames shown (of 2 axes x 4 periods x 12 shifts)")
    p.add_argument("--gap-s", type=float, default=0.0,
                   help="seconds between an answer and the next request (the cameras' settle + capture time)")
    args = p.parse_args()
    w, h = (int(v) for v in args.screen.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        seq = make_sequence((w, h), periods=(1, 4, 16, 64), shifts=12)
        write_sequence(seq, tmp)
        print(f"{len(seq.frames)} frames {w}x{h} written in {time.perf_counter() - t0:.1f} s")
        indices = list(seq.indices[: args.frames])
        with serve(tmp, "127.0.0.1", 0) as player:
            client = PlayerClient(player.url)
            with HeadlessPage(player.url, quiet=True):
                report("headless page", timings(client, indices, args.gap_s))
            exe = shutil.which("chromium")
            if exe is None:
                print("chromium is not installed: no browser figures")
                return 0
            from playwright.sync_api import sync_playwright

            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=exe, headless=True)
                page = browser.new_page(viewport={"width": w, "height": h}, screen={"width": w, "height": h})
                page.goto(player.url)
                deadline = time.monotonic() + 30
                while not client.state()["display_ok"] and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(2.0)   # let the page fetch the frames, as a user opening it before the capture does
                report(f"headless chromium {chromium_version(exe)}", timings(client, indices, args.gap_s))
                browser.close()
    return 0


def chromium_version(exe) -> str:
    import subprocess

    out = subprocess.run([exe, "--version"], capture_output=True, text=True).stdout.split()
    return out[1] if len(out) > 1 else "?"


if __name__ == "__main__":
    sys.exit(main())
