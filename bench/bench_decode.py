"""Decoding speed and accuracy: raxel's decoder against a memory-bound floor and two peers.

One simulated scene (cam0 of the built-in rig in front of the 27-inch 4K monitor, 12-bit sensor
with Poisson-Gaussian noise, display gamma 2.2) is rendered for each method's own patterns and
decoded; every figure is measured in the same run:

* floor: one pass over raxel's 96 captured frames that reads each frame and adds it to a float32
  accumulator - the least any decoder that looks at every sample must do;
* raxel: :class:`patterns.PhaseDecoder` on the same in-memory frames (file decoding excluded;
  ``add(..., copy=False)`` as ``raxel decode`` does with the frames it reads), 1 and 2 threads;
  its numba kernels are compiled (or loaded from numba's cache) on a small image first, and the
  one-time compile time is measured in a child process with an empty cache;
* baseline: the ``patterns`` package of another git revision (``--baseline``, default the
  decoder before the speed work of issue 18), extracted once into the temporary directory and
  imported under its own name; it and raxel run alternately on the same frames (2 threads), the
  median ratio of the pairs is reported with the largest differences of the two results (every
  array of :class:`patterns.PoseDecoding`, NaN patterns and statistics) - "identical" when none;
* scenes: the monitor at ``--distance`` (300 mm: it fills the image) and at
  ``--background-distance`` (615 mm: 36 % of the image sees the dark background, whose pixels
  fail the modulation test), each with its own floor; the files and the peers run on the first;
* fringes (PyPI ``fringes``, run in its own interpreter because it needs a non-headless OpenCV):
  its own 2 x 4 x 12 sequence (periods 1, 4, 16, 64), ``Fringes.decode`` (numba, after warm-up);
* files: the same frames written as 16-bit PNG (and NPY) into a pose folder and decoded with
  :func:`patterns.decode_pose_folder` (what ``raxel decode`` runs), reading ahead on 2 threads
  and in the decoding thread (``--readers 1``, the old behaviour), beside the time to only read
  the PNGs on those threads; each file run is paired with an in-memory decode just before it,
  and the median ratio of the pairs is the cost of the files;
* OpenCV ``cv2.structured_light`` SinusoidalPattern (PSP, 3 shifts, 64 periods per axis, spatial
  unwrapping): its phase is unwrapped spatially, so its constant offset is unknown - we remove
  it with the truth (an advantage no real capture gives it).

Usage::

    .venv/bin/python bench/bench_decode.py [--scale 0.5] [--fringes-python /tmp/bench-venv/bin/python]
    .venv/bin/python bench/bench_decode.py --scale 0.25 --no-peers     # files vs memory at x0.25 (and --scale 1)
    .venv/bin/python bench/bench_decode.py --no-peers --no-files [--scale 1]   # speed against the baseline
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from patterns import (DecodeOptions, PhaseDecoder, ReaderOptions, decode_errors, decode_pose_folder,  # noqa: E402
                      make_sequence, read_frames, render_frame)
from rigs import load_rig, load_screen  # noqa: E402
from rigs.simulate import Sensor, stage_poses, texture_luminance, view_plane  # noqa: E402
from timing import best_of  # noqa: E402  (bench/timing.py, beside this script)

#: the decoder before the speed work of issue 18 (the baseline of the same-run comparison)
BASELINE = "ec34d50"

FRINGES_ENCODE = """
import sys, json, numpy as np, fringes
X, Y, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
f = fringes.Fringes(); f.X = X; f.Y = Y; f.K = 4; f.N = 12; f.v = (1, 4, 16, 64)
I = f.encode()
np.save(out, np.asarray(I)[..., 0])
json.dump({"v": np.asarray(f.v).tolist(), "N": np.asarray(f.N).tolist(), "L": np.asarray(f.L).tolist(),
           "axes": np.asarray(f.axes).tolist(), "version": fringes.__version__}, open(out + ".json", "w"))
"""

FRINGES_DECODE = """
import sys, time, numpy as np, fringes
X, Y, frames, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
I = np.load(frames)
f = fringes.Fringes(); f.X = X; f.Y = Y; f.K = 4; f.N = 12; f.v = (1, 4, 16, 64)
f.decode(f.encode()[:, :32, :32])                          # warm-up: numba compilation
g = fringes.Fringes(); g.X = X; g.Y = Y; g.K = 4; g.N = 12; g.v = (1, 4, 16, 64)
g.decode(np.zeros((96, 8, 8, 1), I.dtype) + 1)             # warm-up for this instance
t = time.perf_counter()
d = g.decode(I[..., None])
dt = time.perf_counter() - t
np.save(out, np.asarray(d.x)[..., 0])
print("SECONDS", dt)
"""


def render_captures(view, screen, frames, sensor, rng):
    """Captures (list of (H, W) uint16) of ``frames`` ((h, w) screen images) shown on ``screen``."""
    return [sensor.capture(view.sample(texture_luminance(f, screen), 0.02), rng) for f in frames]


def accuracy(xy, truth, valid, fine):
    """Median / p95 |error| (screen px), coverage of the visible screen, gross errors
    (:func:`patterns.decode_errors`, the metric of ``raxel demo``)."""
    return decode_errors(xy, valid, truth, fine).summary()


def _decode(seq, frames, sensor, threads, package=None):
    """Decode in memory with this repository's decoder, or with ``package`` (a baseline's ``patterns``)."""
    mod = package or sys.modules["patterns"]
    dec = mod.PhaseDecoder(seq, frames[0].shape, mod.DecodeOptions(saturation=sensor.max_dn, threads=threads))
    for f, img in zip(seq.frames, frames):
        dec.add(f.index, img, copy=False)
    return dec.result()


COMPILE = """
import time, numpy as np
from patterns import DecodeOptions, PhaseDecoder, make_sequence
seq = make_sequence((640, 480), bit_depth=16)
t = time.perf_counter()
dec = PhaseDecoder(seq, (8, 8), DecodeOptions(saturation=4095))
for f in seq.frames:
    dec.add(f.index, np.full((8, 8), 100 + f.index, np.uint16))
dec.result()
print("SECONDS", time.perf_counter() - t)
"""


def _compile_seconds() -> float:
    """Seconds of the first decode in a fresh interpreter with an empty numba cache (compilation)."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
        run = subprocess.run([sys.executable, "-c", COMPILE], capture_output=True, text=True, env=env, check=True)
    return float(run.stdout.split("SECONDS")[1].split()[0])



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=0.5, help="camera resolution factor (1 = 4056x3040)")
    ap.add_argument("--distance", type=float, default=300.0, help="monitor distance, mm (the screen fills the image)")
    ap.add_argument("--background-distance", type=float, default=615.0,
                    help="monitor distance of the second scene, mm (615: 36 %% of the image off the screen); 0: none")
    ap.add_argument("--baseline", default=BASELINE, help="git revision of the decoder to compare with (same run)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--fringes-python", default="/tmp/bench-venv/bin/python", help="interpreter with `fringes` installed")
    ap.add_argument("--no-peers", action="store_true", help="floor and raxel only (e.g. at full resolution)")
    ap.add_argument("--no-files", action="store_true", help="skip decoding from PNG / NPY files")
    ap.add_argument("--no-compile", action="store_true", help="skip measuring the kernels' compile time")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)

    screen = load_screen("monitor-27in-4k")
    cam = load_rig()["cam0"].model.scaled(args.scale)
    sensor = Sensor()
    fine = np.array(screen.resolution) / 64
    seq = make_sequence(screen.resolution, gamma=screen.gamma, bit_depth=16)
    base, base_sha = load_baseline(args.baseline) if args.baseline else (None, None)
    print(f"baseline: the decoder at {args.baseline} ({base_sha[:10]})" if base else "no baseline")
    compile_s = math.nan if args.no_compile else _compile_seconds()
    out = {"scale": args.scale, "compile_seconds": compile_s, "baseline": base_sha, "scenes": []}
    distances = [args.distance] + ([args.background_distance] if args.background_distance else [])
    for n_scene, distance in enumerate(distances):
        rng = np.random.default_rng(0)
        view = view_plane(cam, stage_poses(screen, [distance])[0], screen)
        truth = view.screen_xy
        h, w = truth.shape[:2]
        off = 1 - np.count_nonzero(np.isfinite(truth[..., 0])) / truth[..., 0].size
        print(f"\nscene: {w}x{h} camera (x{args.scale:g}), {screen.resolution[0]}x{screen.resolution[1]} monitor at "
              f"{distance:g} mm ({100 * off:.0f} % of the image off the screen), 12-bit sensor, gamma 2.2")
        frames = render_captures(view, screen, [render_frame(seq, f) for f in seq.frames], sensor, rng)
        rows = []
        load_start = os.getloadavg()[0]

        def floor():
            acc = np.zeros((h, w), np.float32)
            for img in frames:
                np.add(acc, img, out=acc)
            return acc

        t_floor, _ = best_of(floor, args.repeat + 1)
        rows.append(("floor: read + sum 96 frames", 96, t_floor, None))
        if n_scene == 0:
            t = time.perf_counter()
            _decode(seq, [f[:48, :64].copy() for f in frames], sensor, 2)      # warm-up (cached kernels)
            print(f"numba kernels: compile {compile_s:.1f} s once (empty cache), then {time.perf_counter() - t:.2f} s "
                  "per process to load them from the cache")
            if base:
                _decode(seq, [f[:48, :64].copy() for f in frames], sensor, 2, base)
        rows.append(_timed("raxel probabilistic, 1 thread", lambda: _decode(seq, frames, sensor, 1), truth, fine,
                           args.repeat))
        if base:
            rows.extend(_against_baseline(seq, frames, sensor, truth, fine, args.repeat, base))
        else:
            rows.append(_timed("raxel probabilistic, 2 threads", lambda: _decode(seq, frames, sensor, 2), truth, fine,
                               args.repeat))
        if n_scene == 0 and not args.no_files:
            rows.extend(_from_files(seq, frames, sensor, truth, fine, args.repeat))
        del frames
        if n_scene == 0 and not args.no_peers:
            rows.append(_opencv(view, screen, sensor, rng, truth, fine, args.repeat))
            rows.append(_fringes(args.fringes_python, view, screen, sensor, rng, truth, fine))
        load = [load_start, os.getloadavg()[0]]
        print(f"load average (1 min) {load[0]:.1f} at the start of the scene, {load[1]:.1f} at its end")
        out["scenes"].append({"distance_mm": distance, "image": [w, h], "off_screen": off, "load_average": load,
                              "rows": _print_table(rows, t_floor)})
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


def _timed(name, run, truth, fine, repeat):
    t, dec = best_of(run, repeat)
    return (name, 96, t, accuracy(dec.screen_xy, truth, dec.valid, fine))


def _against_baseline(seq, frames, sensor, truth, fine, repeat, base):
    """Rows: this decoder and the baseline's (2 threads), run alternately (pairs of neighbouring
    runs: the machine's load changes between minutes, not between neighbouring runs); ``x_old`` is
    the median ratio of the pairs, and ``same`` the largest differences of the two results."""
    old_t, new_t, ratios = [], [], []
    for _ in range(repeat):
        t_old, old = best_of(lambda: _decode(seq, frames, sensor, 2, base), 1)
        t_new, new = best_of(lambda: _decode(seq, frames, sensor, 2), 1)
        old_t.append(t_old)
        new_t.append(t_new)
        ratios.append(t_new / t_old)
    same = compare_decodings(old, new)
    return [("baseline decoder, 2 threads", 96, min(old_t), accuracy(old.screen_xy, truth, old.valid, fine)),
            ("raxel probabilistic, 2 threads", 96, min(new_t),
             accuracy(new.screen_xy, truth, new.valid, fine) | {"x_old": float(np.median(ratios)), "x_old_pairs": ratios,
                                                                 "same": same})]


def _print_table(rows, t_floor) -> list:
    print(f"\n{'method':44s} {'frames':>6s} {'s/pose':>8s} {'x floor':>8s} {'|e| med':>8s} {'|e| p95':>8s} "
          f"{'cover %':>8s} {'gross':>6s} {'off-scr':>7s}")
    results = []
    for name, n, t, acc in rows:
        if t is None:
            print(f"{name:44s} {'-':>6s}  skipped: {acc}")
            results.append({"method": name, "skipped": acc})
            continue
        a = acc or {}
        fmt = (lambda k, f: format(a[k], f) if k in a else "-")
        print(f"{name:44s} {n:6d} {t:8.3f} {t / t_floor:8.1f} {fmt('median_px', '8.4f'):>8s} {fmt('p95_px', '8.4f'):>8s} "
              f"{fmt('coverage_pct', '8.2f'):>8s} {fmt('gross', 'd'):>6s} {fmt('valid_offscreen', 'd'):>7s}")
        results.append({"method": name, "frames": n, "seconds": t, "ratio_to_floor": t / t_floor, **a})
    print("(errors in screen pixels of the 0.1554 mm monitor; gross = more than half the finest period off)")
    for name, _, t, acc in rows:
        if acc and "x_old" in acc:
            pairs = ", ".join(f"{r:.2f}" for r in acc["x_old_pairs"])
            print(f"({name}: {acc['x_old']:.2f}x the baseline's time run just before it; pairs {pairs}; results "
                  f"{_same_text(acc['same'])})")
        if acc and "x_memory" in acc:
            pairs = ", ".join(f"{r:.2f}" for r in acc["x_memory_pairs"])
            print(f"({name}: {acc['x_memory']:.2f}x the in-memory decode (2 threads) run just before it; pairs {pairs})")
        if acc and "wrapped_median_px" in acc:
            print(f"({name}: error modulo its fringe, i.e. before spatial unwrapping: median {acc['wrapped_median_px']:.3f} px; "
                  f"its constant offset was taken from the truth)")
    return results


def compare_decodings(a, b) -> dict:
    """How two :class:`patterns.PoseDecoding` differ: per array field the largest |difference| where
    both are finite and whether the NaN patterns agree; per scalar / dict field whether it is equal."""
    out = {}
    for name in ("screen_xy", "sigma", "valid", "modulation", "posterior", "noise"):
        x, y = np.asarray(getattr(a, name), np.float64), np.asarray(getattr(b, name), np.float64)
        both = np.isfinite(x) & np.isfinite(y)
        out[name] = {"max_abs": float(np.max(np.abs(x - y)[both], initial=0.0)),
                     "nan_same": bool(np.array_equal(np.isnan(x), np.isnan(y)))}
    for name in ("agreement", "orientation", "scatter", "bias", "fusion", "model_error", "modulation_ratio",
                 "fringe_px", "blur_radius_px"):
        x, y = getattr(a, name), getattr(b, name)
        out[name] = {"equal": json.dumps(x, sort_keys=True) == json.dumps(y, sort_keys=True)}
    return out


def _same_text(same: dict) -> str:
    arrays = [k for k, v in same.items() if "max_abs" in v]
    if all(same[k]["max_abs"] == 0 and same[k]["nan_same"] for k in arrays) and all(
            v["equal"] for k, v in same.items() if "equal" in v):
        return "identical (every array and statistic)"
    parts = [f"{k} max |d| {v['max_abs']:.3g}{'' if v['nan_same'] else ', NaN pattern differs'}"
             for k, v in same.items() if "max_abs" in v and (v["max_abs"] or not v["nan_same"])]
    parts += [f"{k} differs" for k, v in same.items() if "equal" in v and not v["equal"]]
    return "; ".join(parts)


def load_baseline(ref: str):
    """(the ``patterns`` package at git revision ``ref`` of this repository, imported under its own
    name, its sha): extracted once into the temporary directory, where numba caches its kernels."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{ref}^{{commit}}"], capture_output=True,
                         text=True, check=True).stdout.strip()
    name = f"patterns_{sha[:10]}"
    root = Path(tempfile.gettempdir()) / "raxel-bench-baseline"
    if not (root / name / "decode.py").exists():
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=root) as tmp:
            archive = subprocess.run(["git", "-C", str(ROOT), "archive", sha, "patterns"], capture_output=True,
                                     check=True).stdout
            subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
            os.replace(Path(tmp) / "patterns", root / name)
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return importlib.import_module(name), sha


def _from_files(seq, frames, sensor, truth, fine, repeat):
    """Rows: the in-memory frames written to a pose folder (16-bit PNG, NPY) and decoded from there
    as ``raxel decode`` does, with 2 reader threads and with 1 (reading in the decoding thread), and
    only reading the PNGs. Each timing is paired with an in-memory decode run just before it (the
    machine's load changes between minutes, not between neighbouring runs): ``x_memory`` is the
    median ratio of the pairs, ``seconds`` the fastest file run."""
    import cv2

    from patterns import frame_files

    options = DecodeOptions(saturation=sensor.max_dn, threads=2)
    rows = []

    def paired(name, run):
        times, ratios, out = [], [], None
        for _ in range(repeat):
            t_memory, _ = best_of(lambda: _decode(seq, frames, sensor, 2), 1)
            t, out = best_of(run, 1)
            times.append(t)
            ratios.append(t / t_memory)
        acc = accuracy(out.screen_xy, truth, out.valid, fine) if hasattr(out, "screen_xy") else {}
        rows.append((name, 96, min(times), acc | {"x_memory": float(np.median(ratios)), "x_memory_pairs": ratios}))

    with tempfile.TemporaryDirectory(prefix="bench-decode-") as tmp:
        for ext in ("png", "npy"):
            pose = Path(tmp) / ext / "pose_00"
            pose.mkdir(parents=True)
            for f, img in zip(seq.frames, frames):
                if ext == "png":
                    cv2.imwrite(str(pose / f"{f.index:04d}.png"), img)
                else:
                    np.save(pose / f"{f.index:04d}.npy", img)
            for readers in ((2, 1) if ext == "png" else (2,)):
                reader = ReaderOptions(threads=readers)
                paired(f"raxel from {ext.upper()} files, {readers} reader{'s' if readers > 1 else ''}",
                       lambda: decode_pose_folder(pose, seq, options, reader=reader))
            if ext == "png":
                files = frame_files(pose, seq)
                paired("only reading the PNGs, 2 readers", lambda: sum(1 for _ in read_frames(files, ReaderOptions(threads=2))))
    return rows


def _opencv(view, screen, sensor, rng, truth, fine, repeat):
    import cv2

    sl = cv2.structured_light
    W, H = screen.resolution
    maps, masks, wrapped_err = [], [], []
    total = 0.0
    for a, horizontal in enumerate((False, True)):
        p = sl.SinusoidalPattern.Params()
        p.width, p.height, p.nbrOfPeriods, p.methodId, p.horizontal, p.setMarkers = W, H, 64, sl.PSP, horizontal, False
        ok, pats = sl.SinusoidalPattern.create(p).generate()
        caps = [(c >> 4).astype(np.uint8) for c in render_captures(view, screen, list(pats), sensor, rng)]
        # it decodes at the camera's size, which must be a DFT size (else ROI assertions or a skewed
        # phase): pad the captures by replication and crop the result
        h, w = caps[0].shape
        ph, pw = cv2.getOptimalDFTSize(h), cv2.getOptimalDFTSize(w)
        caps = [cv2.copyMakeBorder(c, 0, ph - h, 0, pw - w, cv2.BORDER_REPLICATE) for c in caps]
        p.width, p.height = pw, ph
        pattern = sl.SinusoidalPattern.create(p)

        def run():
            wrapped, mask = pattern.computePhaseMap(caps)
            return pattern.unwrapPhaseMap(wrapped, (pw, ph), shadowMask=mask), mask

        t, (unwrapped, mask) = best_of(run, repeat)
        unwrapped, mask = unwrapped[:h, :w], mask[:h, :w]
        total += t
        lam = float((W if a == 0 else H) // 64)                 # OpenCV's fringe: a whole number of pixels
        coord = unwrapped * lam / (2 * np.pi)
        d = coord - truth[..., a]
        offset = np.nanmedian(d[np.isfinite(d) & (mask > 0)])   # spatial unwrapping: unknown constant, from truth
        maps.append(coord - offset)
        masks.append(mask > 0)
        wrapped_err.append(np.abs((d - offset + lam / 2) % lam - lam / 2))
    xy = np.stack(maps, axis=-1)
    acc = accuracy(xy, truth, masks[0] & masks[1], fine)
    both = masks[0] & masks[1] & np.isfinite(truth[..., 0])
    acc["wrapped_median_px"] = float(np.median(np.hypot(wrapped_err[0][both], wrapped_err[1][both])))
    return ("OpenCV structured_light PSP (3-step)", 6, total, acc)


def _fringes(python, view, screen, sensor, rng, truth, fine):
    name = "fringes (PyPI) decode"
    if not Path(python).exists():
        return (name, 0, None, f"no interpreter {python} (pip install fringes into a separate venv)")
    probe = subprocess.run([python, "-c", "import fringes"], capture_output=True, text=True)
    if probe.returncode:
        return (name, 0, None, f"{python} cannot import fringes")
    W, H = screen.resolution
    with tempfile.TemporaryDirectory() as tmp:
        enc = os.path.join(tmp, "patterns.npy")
        subprocess.run([python, "-c", FRINGES_ENCODE, str(W), str(H), enc], check=True, capture_output=True)
        meta = json.loads(Path(enc + ".json").read_text())
        shown = np.load(enc, mmap_mode="r")
        caps = np.stack(render_captures(view, screen, [np.asarray(f) for f in shown], sensor, rng))
        cap_path = os.path.join(tmp, "captures.npy")
        np.save(cap_path, caps)
        del caps, shown
        out = os.path.join(tmp, "x.npy")
        run = subprocess.run([python, "-c", FRINGES_DECODE, str(W), str(H), cap_path, out], capture_output=True, text=True)
        if run.returncode:
            return (name, 0, None, f"fringes failed: {run.stderr.strip().splitlines()[-1]}")
        seconds = float(run.stdout.split("SECONDS")[1].split()[0])
        x = np.load(out)                                   # (2, H, W): x then y registration
    xy = np.stack([x[0], x[1]], axis=-1).astype(np.float64)
    valid = np.isfinite(xy).all(axis=-1)
    label = f"fringes {meta['version']} (periods {','.join(f'{v:g}' for v in meta['v'])})"
    return (label, 96, seconds, accuracy(xy, truth, valid, fine))


if __name__ == "__main__":
    sys.exit(main())
