"""Generic calibration speed, peak memory and accuracy against pixel count, and the naive alternation.

For every image size a synthetic registration (``calib.intrinsic_generic.synthetic``: the
``wavy_pupil_lens`` non-central test lens, 10 ``tilted_poses`` of the 27-inch 4K monitor,
0.02 screen px noise) is written to a temporary HDF5 file, then
``calibrate_generic(read_observations(path, pitch), GenericOptions())`` runs on it. Each step
runs in a fresh interpreter, so that its peak memory (VmHWM, polled by the parent as well, so a
run killed for memory still reports its last peak) is its own:

* generation: writing the registration (timed separately, not part of the calibration);
* calibration: reading the observations, then ``calibrate_generic`` (wall time of each, the
  time spent before and in each full-image pass, peak RSS of the process), and the accuracy of
  ``result.camera`` against the true lens (``evaluate.ray_errors``, median / p95 um, on a grid of
  about 30 000 pixels) - the targets of issue 9: 640x480 under 60 s, 4056x3040 under 10 minutes
  and 12 GB on 2 cores.

With ``--against DIR`` (another checkout of the project, e.g. the main branch) every calibration
runs a second time with that checkout's code on the same registration, in the same run, and the
table gives both times and peaks, their ratios, and the largest difference of every variant's rays
(their lateral offset at the canonical plane z = 0 and at 600 mm), so a speed-up is measured
against its baseline on the same machine load and shown not to change the result.

Pose solvers at 640x480, on the subsample that ``calibrate_generic`` solves its poses on
(``GenericOptions.pose_pixels``, the same pixels, weights and pinhole-seed start):

* variable projection (``calib.intrinsic_generic.poses.refine_screen_poses``: lines eliminated in closed
  form, Levenberg-Marquardt on the poses), first call (with jit compilation) and second call;
* naive alternation (here, a baseline): (1) every line in closed form with the poses fixed
  (``lines.fit_lines``), (2) every pose but the first (the gauge) moved separately by a weighted
  6-dof Gauss-Newton fit of its points to their lines; until the cost decreases by less than
  1e-6 relative or ``--naive-iterations``.

Both are scored on the same cost (sum of squared normalized residuals of the best lines) and by
the ray accuracy of the per-pixel lines over the whole image fitted with their poses.

Usage::

    .venv/bin/python bench/bench_generic.py [--sizes 640x480,1014x760,2028x1520] [--full] [--keep] [--out DIR]
        [--reuse] [--against ../main]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FULL = (4056, 3040)
POSES = 10
SIGMA_PX = 0.02
SCREEN = "monitor-27in-4k"
MIN_FREE_BYTES = 8 * 1024**3


# ---------------------------------------------------------------- child side (fresh interpreter)

def _peak_gb() -> float:
    """Peak resident memory (VmHWM) of this process, GB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024 / 1e9
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def _eval_step(w: int, h: int) -> int:
    return max(1, int(round(np.sqrt(w * h / 30000))))


def _accuracy(camera, truth) -> dict:
    from calib.intrinsic_generic.evaluate import ray_errors

    w, h = truth.image_size
    s = ray_errors(camera, truth, step_px=_eval_step(w, h)).summary()
    return {"median_um": s["median_um"], "p95_um": s["p95_um"], "n_points": s["n"]}


def _scene(w: int, h: int):
    from calib.intrinsic_generic.synthetic import tilted_poses, wavy_pupil_lens
    from rigs import load_screen

    plane = load_screen(SCREEN)
    return wavy_pupil_lens((w, h)), plane, tilted_poses(plane, POSES)


def child_generate(w: int, h: int, path: str) -> dict:
    from calib.intrinsic_generic.synthetic import write_registration

    camera, plane, poses = _scene(w, h)
    t0 = time.perf_counter()
    write_registration(path, camera, plane, poses, sigma_px=SIGMA_PX)
    return {"seconds": time.perf_counter() - t0, "peak_gb": _peak_gb(), "file_gb": os.path.getsize(path) / 1e9}


def child_calibrate(w: int, h: int, path: str, profile: str | None, save: str | None = None) -> dict:
    from calib.intrinsic_generic.estimate import GenericOptions, calibrate_generic
    from calib.intrinsic_generic.observations import read_observations

    truth, plane, _ = _scene(w, h)
    import jax  # noqa: F401  (imported by the pose solver anyway; its import is not calibration time)

    base_gb = _peak_gb()
    t0 = time.perf_counter()
    obs = read_observations(path, plane.pitch_mm)
    t_read = time.perf_counter() - t0
    read_gb = _peak_gb()

    stages: dict[str, list[float]] = {}

    def progress(stage, done, total):
        now = time.perf_counter()
        stages.setdefault(stage, [now, now])[1] = now
        if done == total:
            print(f"    [{w}x{h}] {stage}: done at {now - t1:.1f} s, peak {_peak_gb():.2f} GB", file=sys.stderr, flush=True)

    prof = None
    if profile:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
    t1 = time.perf_counter()
    result = calibrate_generic(obs, GenericOptions(), progress=progress)
    t_cal = time.perf_counter() - t1
    if prof is not None:
        prof.disable()
        prof.dump_stats(profile)
    peak = _peak_gb()
    # time line: before the first full-image pass (seed, poses, gauge), then each pass
    marks, prev = {}, t1
    for name, (start, end) in stages.items():
        marks[f"before {name}"] = start - prev
        marks[name] = end - start
        prev = end
    marks["after the passes"] = t1 + t_cal - prev
    acc = _accuracy(result.camera, truth)
    info = {k: v for k, v in result.info.items() if isinstance(v, (int, float, bool, str))}
    if save:
        np.savez(save, **{name: v.camera.lines for name, v in result.variants.items()})
    return {"read_seconds": t_read, "seconds": t_cal, "peak_gb": peak, "import_peak_gb": base_gb, "read_peak_gb": read_gb,
            "stages": marks, "accuracy": acc, "valid_fraction": float(result.camera.valid.mean()),
            "recommended": result.recommended, "info": info}


def _full_field(obs, R, t, chunk=200_000):
    """RaxelCamera of every pixel's closed-form line for poses R, t (no outlier rejection)."""
    from calib.intrinsic_generic.lines import fit_lines, residual_variance, screen_points
    from rigs.raxel_camera import RaxelCamera

    w, h = obs.image_size
    lines = np.full((h * w, 4), np.nan)
    for start in range(0, h * w, chunk):
        idx = np.arange(start, min(h * w, start + chunk))
        S, sig, m = obs.flat(idx)
        P = screen_points(np.nan_to_num(S), R, t)
        fit = fit_lines(P, residual_variance(R, sig, None), m)
        fit = fit_lines(P, residual_variance(R, sig, fit.lines[:, 2:]), m)
        lines[idx] = fit.lines
    return RaxelCamera(lines.reshape(h, w, 4), np.isfinite(lines).all(axis=1).reshape(h, w))


def _rotvec(w):
    """(K, 3, 3) rotations of rotation vectors w (K, 3) (Rodrigues)."""
    th = np.linalg.norm(w, axis=1)[:, None, None]
    k = np.zeros((len(w), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(th > 1e-12, np.sin(th) / th, 1.0)
        b = np.where(th > 1e-12, (1 - np.cos(th)) / th**2, 0.5)
    return np.eye(3) + a * k + b * (k @ k)


def _eliminated_cost(S, var, mask, R, t):
    from calib.intrinsic_generic.lines import fit_lines, screen_points

    fit = fit_lines(screen_points(S, R, t), var, mask)
    return float(np.nansum(fit.chi2)), fit


def naive_alternation(S, var, mask, R0, t0, *, max_iterations: int, rtol: float = 1e-6, gn_steps: int = 3):
    """Alternate (1) all lines in closed form, poses fixed, (2) each pose (but pose 0, the gauge)
    by a weighted 6-dof Gauss-Newton fit of its points to the fixed lines.

    The cost is the one variable projection minimises: sum over pixels of the chi2 of their
    best lines (weights 1 / var fixed). Returns R, t, cost history, stop reason.
    """
    from calib.intrinsic_generic.lines import screen_points

    R, t = R0.copy(), t0.copy()
    wts = np.where(mask[..., None], 1.0 / np.where(mask[..., None], var, 1.0), 0.0)  # (K, n, 2)
    sw = np.sqrt(wts)
    cost, fit = _eliminated_cost(S, var, mask, R, t)
    history = [cost]
    reason = f"{max_iterations} iterations"
    for _ in range(max_iterations):
        L = fit.lines                                         # (n, 4), fixed during the pose step
        ok = np.isfinite(L).all(axis=1)
        Lf = np.nan_to_num(L)
        a, b = Lf[:, 2], Lf[:, 3]
        for _ in range(gn_steps):
            P = screen_points(S, R, t)                        # (K, n, 3)
            rx = P[..., 0] - Lf[None, :, 0] - a * P[..., 2]
            ry = P[..., 1] - Lf[None, :, 1] - b * P[..., 2]
            r = np.stack([rx, ry], axis=-1) * sw * ok[None, :, None]   # (K, n, 2) weighted
            # d r / d P: rows (1, 0, -a), (0, 1, -b); d P / d(w, dt) = [-(P - c)x, I] (rotation about c)
            c = (P * mask[..., None]).sum(axis=1) / np.maximum(mask.sum(axis=1), 1)[:, None]
            q = P - c[:, None, :]
            A = np.zeros(P.shape[:2] + (2, 3))
            A[..., 0, 0] = A[..., 1, 1] = 1.0
            A[..., 0, 2], A[..., 1, 2] = -a, -b
            qx = np.zeros(P.shape[:2] + (3, 3))
            qx[..., 0, 1], qx[..., 0, 2], qx[..., 1, 2] = -q[..., 2], q[..., 1], -q[..., 0]
            qx[..., 1, 0], qx[..., 2, 0], qx[..., 2, 1] = q[..., 2], -q[..., 1], q[..., 0]
            J = np.concatenate([-A @ qx, A], axis=-1) * (sw * ok[None, :, None])[..., None]  # (K, n, 2, 6)
            J = J.reshape(len(R), -1, 6)
            Jt = J.transpose(0, 2, 1)
            JtJ = Jt @ J
            g = (Jt @ r.reshape(len(R), -1, 1))[..., 0]
            step = -np.linalg.solve(JtJ[1:], g[1:, :, None])[..., 0]   # pose 0 stays: the gauge
            dR = _rotvec(step[:, :3])
            R[1:] = dR @ R[1:]
            t[1:] = np.einsum("kij,kj->ki", dR, t[1:] - c[1:]) + c[1:] + step[:, 3:]
            if np.abs(step).max() < 1e-12:
                break
        new, fit = _eliminated_cost(S, var, mask, R, t)
        history.append(new)
        if cost - new < rtol * cost:
            reason = "cost decrease < 1e-6 relative"
            break
        cost = new
    return R, t, history, reason


def child_baseline(w: int, h: int, path: str, max_iterations: int) -> dict:
    from calib.intrinsic_generic.estimate import GenericOptions
    from calib.intrinsic_generic.lines import fit_lines, residual_variance, screen_points
    from calib.intrinsic_generic.observations import MIN_POSES, read_observations
    from calib.intrinsic_generic.poses import refine_screen_poses
    from calib.intrinsic_generic.seed import pinhole_seed

    truth, plane, _ = _scene(w, h)
    obs = read_observations(path, plane.pitch_mm)
    opts = GenericOptions()
    seed = pinhole_seed(obs, seed=opts.seed)
    # the subsample, weights and start of calibrate_generic's first pose solve
    rng = np.random.default_rng(opts.seed)
    seen = obs.valid.reshape(obs.n_poses, -1).sum(axis=0)
    idx = np.flatnonzero(seen >= MIN_POSES)
    sub = idx if len(idx) <= opts.pose_pixels else np.sort(rng.choice(idx, opts.pose_pixels, replace=False))
    S, sig, m = obs.flat(sub)
    S = np.nan_to_num(S)
    R0, t0 = seed.R, seed.t
    fit = fit_lines(screen_points(S, R0, t0), residual_variance(R0, sig, None), m)
    var = residual_variance(R0, sig, fit.lines[:, 2:])
    mask = m & (fit.n_obs >= MIN_POSES)[None]
    scale = float(np.median(np.linalg.norm(t0, axis=1)))
    out = {"pixels": int(len(sub)), "seed": {"cost": _eliminated_cost(S, var, mask, R0, t0)[0],
                                             "accuracy": _accuracy(_full_field(obs, R0, t0), truth)}}

    times = []
    for _ in range(2):  # first call compiles (jit), the second is the solve alone
        t_ = time.perf_counter()
        sol = refine_screen_poses(S, var, mask, R0, t0, fixed=0, scale_mm=scale)
        times.append(time.perf_counter() - t_)
    out["varpro"] = {"seconds_first": times[0], "seconds": times[1], "iterations": sol.steps, "cost": sol.cost,
                     "converged": sol.converged, "accuracy": _accuracy(_full_field(obs, sol.R, sol.t), truth)}

    t_ = time.perf_counter()
    R, t, history, reason = naive_alternation(S, var, mask, R0, t0, max_iterations=max_iterations)
    seconds = time.perf_counter() - t_
    out["naive"] = {"seconds": seconds, "iterations": len(history) - 1, "cost": history[-1], "stop": reason,
                    "cost_at": {str(i): history[i] for i in (1, 10, 100, 1000, 10000) if i < len(history)},
                    "accuracy": _accuracy(_full_field(obs, R, t), truth)}
    reached = [i for i, c in enumerate(history) if c <= sol.cost * 1.01]
    out["naive"]["iterations_to_1pct_of_varpro_cost"] = reached[0] if reached else None
    return out


def child_main(spec: dict) -> None:
    if spec.get("root"):  # another checkout's code (--against)
        sys.path.insert(0, spec["root"])
    kind = spec["kind"]
    w, h = spec["size"]
    if kind == "generate":
        res = child_generate(w, h, spec["path"])
    elif kind == "calibrate":
        res = child_calibrate(w, h, spec["path"], spec.get("profile"), spec.get("save"))
    else:
        res = child_baseline(w, h, spec["path"], spec["max_iterations"])
    print("RESULT " + json.dumps(res), flush=True)


# ---------------------------------------------------------------- parent side

def _status_gb(pid: int, key: str) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024 / 1e9
    except (FileNotFoundError, ProcessLookupError, ValueError):
        return None
    return None


def run_child(spec: dict, max_gb: float) -> dict:
    """Run one step in a fresh interpreter; its JSON result, or {'error': ...} with the last polled peak."""
    root = spec.get("root") or str(ROOT)
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, __file__, "--child", json.dumps(spec)], stdout=subprocess.PIPE,
                            text=True, env=env, cwd=root)
    polled = [0.0]
    killed = [False]

    def poll():
        while proc.poll() is None:
            rss = _status_gb(proc.pid, "VmRSS")
            hwm = _status_gb(proc.pid, "VmHWM")
            if hwm is not None:
                polled[0] = max(polled[0], hwm)
            if rss is not None and rss > max_gb:
                killed[0] = True
                proc.kill()
            time.sleep(0.25)

    th = threading.Thread(target=poll, daemon=True)
    th.start()
    t0 = time.perf_counter()
    stdout, _ = proc.communicate()
    wall = time.perf_counter() - t0
    th.join()
    for line in stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:]) | {"wall_seconds": wall}
    why = f"killed: RSS above --max-gb {max_gb:g}" if killed[0] else f"exit code {proc.returncode}"
    return {"error": why, "peak_gb": polled[0], "wall_seconds": wall}


def _size(s: str) -> tuple[int, int]:
    w, h = s.lower().split("x")
    return int(w), int(h)


def ray_differences(a: str, b: str, depth_mm: float = 600.0) -> dict:
    """{variant: (max lateral difference at z = 0, at ``depth_mm``, um; pixels valid in one only)}
    of the rays saved by two calibrations (npz of (H, W, 4) lines per variant)."""
    A, B = np.load(a), np.load(b)
    out = {}
    for name in A.files:
        if name not in B.files:
            continue
        La, Lb = A[name], B[name]
        fa, fb = np.isfinite(La).all(axis=2), np.isfinite(Lb).all(axis=2)
        d = (La - Lb)[fa & fb]
        at0 = np.hypot(d[:, 0], d[:, 1])
        atz = np.hypot(d[:, 0] + depth_mm * d[:, 2], d[:, 1] + depth_mm * d[:, 3])
        out[name] = (float(at0.max(initial=0) * 1e3), float(atz.max(initial=0) * 1e3), int((fa != fb).sum()))
    return out


def _fmt(x, f):
    return "-" if x is None else format(x, f)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--sizes", default="640x480,1014x760,2028x1520", help="comma-separated WxH image sizes")
    ap.add_argument("--full", action="store_true", help="also the full Pi HQ 4056x3040 (~2-3 GB registration)")
    ap.add_argument("--keep", action="store_true", help="keep the registration files")
    ap.add_argument("--reuse", action="store_true", help="use the registration files already in --out (same scene, "
                                                         "written by an earlier --keep run) instead of writing them")
    ap.add_argument("--out", help="directory for the registration files (default a temporary directory)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the naive-alternation / varpro comparison")
    ap.add_argument("--naive-iterations", type=int, default=1000, help="cap of the naive alternation")
    ap.add_argument("--max-gb", type=float, default=20.0, help="kill a step whose RSS exceeds this (GB)")
    ap.add_argument("--profile", help="directory for cProfile dumps of each calibration (calibrate_WxH.prof)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--against", help="another checkout (directory) whose calibration runs on the same data, "
                                      "for the time, peak and ray differences against it")
    args = ap.parse_args(argv)
    if args.child:
        child_main(json.loads(args.child))
        return 0

    sizes = [_size(s) for s in args.sizes.split(",") if s.strip()]
    if args.full and FULL not in sizes:
        sizes.append(FULL)
    out_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_generic_"))
    out_dir.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(out_dir).free
    if free < MIN_FREE_BYTES:
        print(f"refusing: {free / 1e9:.1f} GB free in {out_dir}; the registrations need up to ~3 GB each at full "
              f"resolution and this bench asks for {MIN_FREE_BYTES / 1024**3:.0f} GB free (use --out elsewhere)",
              file=sys.stderr)
        return 2
    if args.profile:
        Path(args.profile).mkdir(parents=True, exist_ok=True)
    print(f"generic calibration: wavy_pupil_lens, {POSES} tilted poses of {SCREEN}, noise {SIGMA_PX} screen px, "
          f"{os.cpu_count()} cores; files in {out_dir}", flush=True)

    rows, baseline = [], None
    try:
        for w, h in sizes:
            path = str(out_dir / f"registration_{w}x{h}.h5")
            if args.reuse and Path(path).exists():
                print(f"  {w}x{h}: reusing {path}", flush=True)
                gen = {"seconds": None, "peak_gb": None, "file_gb": os.path.getsize(path) / 1e9}
            else:
                print(f"  {w}x{h}: writing the registration ...", flush=True)
                gen = run_child({"kind": "generate", "size": [w, h], "path": path}, args.max_gb)
            if "error" in gen:
                rows.append({"size": [w, h], "generate": gen, "calibrate": {"error": "no registration"}})
                continue
            print(f"  {w}x{h}: written in {_fmt(gen['seconds'], '.1f')} s ({gen['file_gb']:.2f} GB); calibrating ...", flush=True)
            prof = str(Path(args.profile) / f"calibrate_{w}x{h}.prof") if args.profile else None
            saves = [str(out_dir / f"lines_{w}x{h}_{tag}.npz") for tag in ("this", "against")] if args.against else [None]
            cal = run_child({"kind": "calibrate", "size": [w, h], "path": path, "profile": prof, "save": saves[0]},
                            args.max_gb)
            print(f"  {w}x{h}: " + (f"calibrated in {cal['seconds']:.1f} s, peak {cal['peak_gb']:.2f} GB" if "error" not in cal
                                    else f"FAILED ({cal['error']}, last peak {cal['peak_gb']:.2f} GB)"), flush=True)
            row = {"size": [w, h], "generate": gen, "calibrate": cal}
            if args.against:
                print(f"  {w}x{h}: calibrating with {args.against} ...", flush=True)
                row["against"] = run_child({"kind": "calibrate", "size": [w, h], "path": path, "save": saves[1],
                                            "root": str(Path(args.against).resolve())}, args.max_gb)
                if "error" not in cal and "error" not in row["against"]:
                    row["ray_differences_um"] = ray_differences(*saves)
                for f in saves:
                    Path(f).unlink(missing_ok=True)
            rows.append(row)
            if (w, h) == (640, 480) and not args.no_baseline:
                print("  640x480: pose solvers (varpro, naive alternation) ...", flush=True)
                baseline = run_child({"kind": "baseline", "size": [w, h], "path": path,
                                      "max_iterations": args.naive_iterations}, args.max_gb)
            if not args.keep:
                Path(path).unlink(missing_ok=True)
    finally:
        if not args.keep and not args.out:
            shutil.rmtree(out_dir, ignore_errors=True)

    print(f"\n{'image':>10s} {'Mpx':>6s} {'gen s':>7s} {'read s':>7s} {'calib s':>8s} {'peak GB':>8s} {'s/Mpx':>6s} "
          f"{'med um':>7s} {'p95 um':>7s} {'valid':>6s}")
    for r in rows:
        w, h = r["size"]
        g, c = r["generate"], r["calibrate"]
        mpx = w * h / 1e6
        if "error" in c:
            print(f"{f'{w}x{h}':>10s} {mpx:6.2f} {_fmt(g.get('seconds'), '7.1f'):>7s}  FAILED: {c['error']} "
                  f"(peak {_fmt(c.get('peak_gb'), '.2f')} GB after {c.get('wall_seconds', 0):.0f} s)")
            continue
        a = c["accuracy"]
        print(f"{f'{w}x{h}':>10s} {mpx:6.2f} {_fmt(g['seconds'], '7.1f'):>7s} {c['read_seconds']:7.1f} {c['seconds']:8.1f} "
              f"{c['peak_gb']:8.2f} {c['seconds'] / mpx:6.1f} {_fmt(a['median_um'], '7.2f'):>7s} {_fmt(a['p95_um'], '7.2f'):>7s} "
              f"{100 * c['valid_fraction']:5.1f}%")
    print("(calib s: calibrate_generic alone, after read s of read_observations; peak GB: VmHWM of the calibrating "
          "process, including the observations and ~0.3 GB of imports; gen s: writing the registration, not counted)")
    if args.against:
        print(f"\nagainst {args.against} (same registrations, same run):")
        print(f"{'image':>10s} {'calib s':>8s} {'theirs s':>8s} {'ratio':>6s} {'peak GB':>8s} {'theirs GB':>9s} {'ratio':>6s}  "
              "largest ray difference (um at z = 0 / 600 mm; pixels valid in one only)")
        for r in rows:
            c, a = r["calibrate"], r.get("against", {})
            if "error" in c or "error" in a or not a:
                print(f"{'x'.join(map(str, r['size'])):>10s}  FAILED: {c.get('error') or a.get('error')}")
                continue
            diffs = "; ".join(f"{n} {d0:.1e} / {dz:.1e} ({k})" for n, (d0, dz, k) in r["ray_differences_um"].items())
            print(f"{'x'.join(map(str, r['size'])):>10s} {c['seconds']:8.1f} {a['seconds']:8.1f} {c['seconds'] / a['seconds']:6.2f} "
                  f"{c['peak_gb']:8.2f} {a['peak_gb']:9.2f} {c['peak_gb'] / a['peak_gb']:6.2f}  {diffs}")
    for r in rows:
        c = r["calibrate"]
        if "stages" in c:
            w, h = r["size"]
            print(f"  {w}x{h} time line: " + ", ".join(f"{k} {v:.1f} s" for k, v in c["stages"].items()))

    if baseline is not None:
        print(f"\npose solvers at 640x480 on the pose subsample ({baseline.get('pixels', '-')} pixels x {POSES} poses), "
              "same start (pinhole seed), weights and cost:")
        if "error" in baseline:
            print(f"  FAILED: {baseline['error']}")
        else:
            print(f"  {'solver':28s} {'seconds':>8s} {'iters':>6s} {'cost':>12s} {'med um':>7s} {'p95 um':>7s}")
            s = baseline["seed"]
            print(f"  {'pinhole seed (start)':28s} {'-':>8s} {'-':>6s} {s['cost']:12.1f} {s['accuracy']['median_um']:7.2f} "
                  f"{s['accuracy']['p95_um']:7.2f}")
            v, n = baseline["varpro"], baseline["naive"]
            print(f"  {'variable projection (LM)':28s} {v['seconds']:8.2f} {v['iterations']:6d} {v['cost']:12.1f} "
                  f"{v['accuracy']['median_um']:7.2f} {v['accuracy']['p95_um']:7.2f}   "
                  f"(first call with jit: {v['seconds_first']:.2f} s)")
            print(f"  {'naive alternation':28s} {n['seconds']:8.2f} {n['iterations']:6d} {n['cost']:12.1f} "
                  f"{n['accuracy']['median_um']:7.2f} {n['accuracy']['p95_um']:7.2f}   (stop: {n['stop']})")
            print("  naive cost after " + ", ".join(f"{k} it: {c:.1f}" for k, c in n["cost_at"].items())
                  + f"; within 1 % of the varpro cost after "
                  + (f"{n['iterations_to_1pct_of_varpro_cost']} iterations" if n["iterations_to_1pct_of_varpro_cost"] is not None
                     else "- (never)"))
            print("  (accuracy: per-pixel lines of the whole image fitted with each solver's poses, no outlier rejection)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "baseline": baseline}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
