"""Capture throughput on loopback: what the coordinator (``capture patterns``) adds per frame over the
settle time and the cameras' own capture time.

The player (server + headless page) runs in its own process, every sim camera in a ``raxel
camera-agent`` process (as on a rig: one machine each), the coordinator here. Per frame the loop
is: the player's show answer (the page fetches and presents the frame), the settle time, the
cameras triggered together; checks and writes overlap the next frame. Reported per frame: wall time,
player, settle, cameras (the slowest), and the rest - the coordinator's own overhead - as a share of
settle + cameras (goal: <= 10 %).

    .venv/bin/python bench/bench_capture.py [--cameras 3] [--scale 0.125] [--settle-ms 50] [--capture-ms 20] [--poses 2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from contextlib import ExitStack
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cameras", type=int, default=3)
    p.add_argument("--scale", type=float, default=0.125)
    p.add_argument("--settle-ms", type=float, default=50.0)
    p.add_argument("--capture-ms", type=float, default=20.0)
    p.add_argument("--latency-ms", type=float, default=30.0)
    p.add_argument("--poses", type=int, default=2)
    args = p.parse_args()

    from capture_rig import agent_process, player_process

    from capture.cameras import open_camera
    from capture.pattern_capture import capture_pose
    from capture.player_client import PlayerClient
    from patterns import make_sequence
    from patterns.generate import write_sequence
    from rigs import load_screen

    tmp = Path(tempfile.mkdtemp(prefix="bench-capture-"))
    seq = make_sequence(load_screen("monitor-27in-4k").scaled(0.125).resolution, periods=(1, 4, 16, 64), shifts=12)
    write_sequence(seq, tmp / "frames")
    names = [f"cam{k % 3}" if k < 3 else f"cam{k}" for k in range(args.cameras)]
    opts = f"scale={args.scale}&display_latency_ms={args.latency_ms}&capture_ms={args.capture_ms}"
    print(f"{len(seq.frames)} frames of {seq.screen_size[0]}x{seq.screen_size[1]}; {args.cameras} sim camera(s) at scale "
          f"{args.scale} in camera-agent processes (capture {args.capture_ms:g} ms, display latency {args.latency_ms:g} ms); "
          f"settle {args.settle_ms:g} ms")
    print("pose    per frame   player   settle  cameras  coordinator  (share of settle + cameras)")
    with ExitStack() as stack:
        url = stack.enter_context(player_process(tmp / "frames"))
        cams, specs = {}, {}
        for k, name in enumerate(names):
            agent = stack.enter_context(agent_process(f"sim:{['cam0', 'cam1', 'cam2'][k % 3]}?{opts}"))
            specs[name] = f"remote:{agent}"
            cams[name] = stack.enter_context(open_camera(specs[name]))
        player = PlayerClient(url)
        for k in range(args.poses):
            r = capture_pose(player, cams, specs, seq, tmp / "frames" / "sequence.json", tmp / "cap", f"pose_{k:02d}",
                             settle_s=args.settle_ms / 1000, exposure_us=20000, gain=1.0)
            cam = max(r.camera_seconds.values())
            rest = r.seconds_per_frame - r.show_seconds - r.settle_s - cam
            print(f"pose_{k:02d} {1000 * r.seconds_per_frame:8.1f} {1000 * r.show_seconds:8.1f} {1000 * r.settle_s:8.1f} "
                  f"{1000 * cam:8.1f} {1000 * rest:10.1f}     {100 * rest / (r.settle_s + cam):5.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
