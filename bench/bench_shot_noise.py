"""Shot-noise weighting: decoder speed and accuracy, weighted against plain against a baseline commit.

bench_decode's scene (cam0 of the built-in rig in front of the 27-inch 4K monitor at 300 mm,
12-bit Poisson-Gaussian sensor, display gamma 2.2, the default 96-frame sequence), frames in
memory, decoded with ``add(..., copy=False)``:

* ``weighted``: ``DecodeOptions(shot_noise=True)`` (shot-noise weighting where the data allow it);
* ``plain``: the same code with the default ``DecodeOptions(shot_noise=False)``;
* ``baseline`` (optional): the ``patterns`` package of another checkout or commit (e.g.
  ``git archive <commit> patterns | tar -x -C /tmp/base``), run in a child process on the same
  frames (saved to a temporary .npy).

The runs alternate (baseline, weighted, plain, repeated) so that the machine's load hits them alike;
each figure is the fastest of its runs. Errors are against the simulator's truth, in units of the
per-pixel Cramer-Rao bound with each frame's own shot noise (median over the visible screen).

Usage::

    .venv/bin/python bench/bench_shot_noise.py [--scale 1] [--baseline /tmp/base] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import sys, time, numpy as np
sys.path.insert(0, sys.argv[1])
from patterns import DecodeOptions, PhaseDecoder, make_sequence
frames = np.load(sys.argv[2])
seq = make_sequence((3840, 2160), gamma=2.2, bit_depth=16)
def run(images):
    dec = PhaseDecoder(seq, images[0].shape, DecodeOptions(saturation=4095, threads=int(sys.argv[3])))
    for f, img in zip(seq.frames, images):
        dec.add(f.index, img, copy=False)
    return dec.result()
run([f[:64, :64].copy() for f in frames])     # warm-up: compile or load the kernels
t = time.perf_counter()
run(list(frames))
print("SECONDS", time.perf_counter() - t)
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="camera resolution factor (1 = 4056x3040)")
    ap.add_argument("--baseline", help="folder holding a baseline `patterns` package")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)

    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "tests"))
    from patterns import DecodeOptions, PhaseDecoder, make_sequence, render_frame
    from rigs import load_rig, load_screen
    from rigs.simulate import Sensor, stage_poses, texture_luminance, view_plane
    from test_patterns_decode import _fisher_x

    rng = np.random.default_rng(0)
    screen = load_screen("monitor-27in-4k")
    cam = load_rig()["cam0"].model.scaled(args.scale)
    view = view_plane(cam, stage_poses(screen, [300.0])[0], screen)
    sensor = Sensor()
    seq = make_sequence(screen.resolution, gamma=screen.gamma, bit_depth=16)
    t = time.perf_counter()
    frames = np.stack([sensor.capture(view.sample(texture_luminance(render_frame(seq, f), screen), 0.02), rng)
                       for f in seq.frames])
    h, w = frames.shape[1:]
    print(f"scene: {w}x{h} camera (x{args.scale:g}), {len(frames)} frames rendered in {time.perf_counter() - t:.0f} s")

    def decode(shot_noise):
        dec = PhaseDecoder(seq, (h, w), DecodeOptions(saturation=sensor.max_dn, threads=args.threads, shot_noise=shot_noise))
        for f, img in zip(seq.frames, frames):
            dec.add(f.index, img, copy=False)
        return dec.result(), sum(dec.weighted.values())

    decode(True)   # warm-up
    decode(False)
    times = {"weighted": [], "plain": [], "baseline": []}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "frames.npy")
        if args.baseline:
            np.save(path, frames)
        for _ in range(args.rounds):
            if args.baseline:
                run = subprocess.run([sys.executable, "-c", CHILD, args.baseline, path, str(args.threads)],
                                     capture_output=True, text=True, check=True)
                times["baseline"].append(float(run.stdout.split("SECONDS")[1].split()[0]))
            for name, shot in (("weighted", True), ("plain", False)):
                t = time.perf_counter()
                results[name] = decode(shot)
                times[name].append(time.perf_counter() - t)

    hit = view.hit
    print(f"\n{'decoder':10s} {'s/pose':>8s} {'x baseline':>10s} {'groups weighted':>16s} {'e/CRB_shot x':>13s} {'e/CRB_shot y':>13s} {'e/sigma':>8s}")
    base = min(times["baseline"]) if times["baseline"] else None
    if base is not None:
        print(f"{'baseline':10s} {base:8.3f} {1:10.2f}")
    for name in ("weighted", "plain"):
        dec, n_weighted = results[name]
        ok = dec.valid & hit
        cols = []
        for a, axis in enumerate("xy"):
            crb = 1 / np.sqrt(_fisher_x(view, seq, sensor, screen, axis, poisson=True))[ok]
            cols.append(np.median(np.abs(dec.screen_xy[ok, a] - view.screen_xy[ok, a]) / crb) / 0.6745)
        z = np.median(np.abs(dec.screen_xy[ok] - view.screen_xy[ok]) / dec.sigma[ok]) / 0.6745
        t = min(times[name])
        ratio = f"{t / base:10.2f}" if base else f"{'-':>10s}"
        print(f"{name:10s} {t:8.3f} {ratio} {n_weighted:16d} {cols[0]:13.3f} {cols[1]:13.3f} {z:8.3f}")
    print(f"(all runs, s: {', '.join(f'{k} ' + '/'.join(f'{v:.2f}' for v in vs) for k, vs in times.items() if vs)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
