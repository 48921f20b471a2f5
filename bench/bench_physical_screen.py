"""The whole chain on a physical monitor (issue 17): rendered captures -> ``raxel decode`` -> ``calibrate_generic`` -> rays vs truth.

The scene is :class:`rigs.chain_scene.ChainScene`: the built-in rig's Pi HQ camera (6 mm lens,
pupil shift) resampled to the chosen size, 10 tilted poses (up to ~30 deg, 220-420 mm) of the
27-inch 4K monitor, 8-bit frames 1,4,16,64 periods x 12 shifts pre-compensated for gamma 2.2, pixel-area
integration (3 x 3 rays), 12-bit sensor with shot and read noise. Cases (``--cases``):

* ``ideal``: flat screen without glass, display gamma 2.2 (matched), no defocus - the baseline;
* ``physical``: 0.9 mm cover glass (n 1.52), 0.4 / 0.2 mm bow, display gamma 2.4, pillbox defocus
  of 1.2 px at 640x480 (scaled with the width), calibrated as if the screen were ideal (the
  declared flat screen with ``fit_screen=()``, to show what an unmodelled screen costs);
* ``optics`` (glass + bow only), ``gamma-defocus`` (gamma 2.4 + defocus only): to tell the
  effects apart.

For every case the captures are written as 16-bit PNGs (``CAPDIR/pose_NN/NNNN.png``), decoded by
``python cli.py decode`` in a child process (``--api``: ``patterns.decode_pose_folder`` in this
process), and calibrated with ``calibrate_generic(read_observations(reg, declared pitch),
GenericOptions(...))``; the per-pixel and smooth models are scored with
``calib.intrinsic_generic.evaluate.ray_errors`` (true points at 450-650 mm after the best rigid
alignment). Printed: rendering, decoding and calibration time; the decode's median sigma (screen
px), valid fraction (of the pixels whose centre ray sees the screen) and its error against the
truth in units of its sigma; the calibration's fit RMS, normalised RMS and the RMS the decoder's
sigma predicts; ray error median / p95 (um).

Screen fitting: ``--fit-screen glass,bow`` (or ``auto``) adds the case ``physical, fit_screen=...``
that calibrates the physical captures with ``GenericOptions(fit_screen=...)``. ``--option NAME=VALUE`` passes any other GenericOptions field the same way.

Usage::

    .venv/bin/python bench/bench_physical_screen.py [--sizes 640x480,320x240] [--cases ideal,physical]
        [--fit-screen glass,bow] [--poses 10] [--shifts 12] [--api] [--keep] [--out DIR] [--json results.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = {
    "ideal": lambda s: s.ideal(),
    "physical": lambda s: s,
    "optics": lambda s: s.without("gamma", "defocus"),
    "gamma-defocus": lambda s: s.without("glass", "bow"),
}


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def _parse_value(text: str):
    """A GenericOptions value from the command line: a number, a comma list (tuple), or text."""
    parts = [p.strip() for p in text.split(",")]
    def one(p):
        for cast in (int, float):
            try:
                return cast(p)
            except ValueError:
                pass
        return {"true": True, "false": False, "none": None}.get(p.lower(), p)
    return tuple(one(p) for p in parts) if len(parts) > 1 or text.endswith(",") else one(parts[0])


def generic_options(extra: dict):
    """``GenericOptions(**extra)`` keeping only the fields this version has; (options, skipped names)."""
    from calib.intrinsic_generic import GenericOptions

    names = {f.name for f in dataclasses.fields(GenericOptions)}
    known = {k: v for k, v in extra.items() if k in names}
    return GenericOptions(**known), sorted(set(extra) - names)


def decode(capdir: Path, out: Path, use_api: bool, threads: int) -> tuple[float, str]:
    """Decode ``capdir`` into ``out`` (registration.h5); (seconds, the CLI's output)."""
    t0 = time.perf_counter()
    if use_api:
        from patterns import DecodeOptions, RegistrationWriter, decode_pose_folder, load_sequence, pose_folders

        seq = load_sequence(capdir / "sequence.json")
        with RegistrationWriter(out, seq) as writer:
            for pose in pose_folders(capdir):
                writer.add(pose.name, decode_pose_folder(pose, seq, DecodeOptions(threads=threads)), source=str(pose))
        return time.perf_counter() - t0, ""
    cmd = [sys.executable, str(ROOT / "cli.py"), "decode", str(capdir), "--sequence", str(capdir / "sequence.json"),
           "--threads", str(threads), "-o", str(out), "--overwrite"]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({run.returncode}):\n{run.stdout}\n{run.stderr}")
    return time.perf_counter() - t0, run.stdout + run.stderr


def decode_stats(registration: Path, truth) -> dict:
    """Median sigma (x, y screen px), valid fraction of the pixels that see the screen, median
    |decoded - truth| / sigma, median |decoded - truth| (screen px), gross errors (> 1 px)."""
    from patterns import read_registration

    _, poses = read_registration(registration, ("screen_xy", "sigma", "valid"))
    sig, z, err, n_valid, n_hit, gross = [], [], [], 0, 0, 0
    for k, name in enumerate(truth.pose_names):
        p = poses[name]
        hit = np.isfinite(truth.screen_xy[k][..., 0])
        ok = p["valid"] & hit
        n_valid += int(ok.sum())
        n_hit += int(hit.sum())
        e = p["screen_xy"][ok] - truth.screen_xy[k][ok]
        sig.append(p["sigma"][ok])
        z.append(np.abs(e) / p["sigma"][ok])
        err.append(np.abs(e))
        gross += int((np.abs(e) > 1.0).any(axis=1).sum())
    sig, z, err = np.concatenate(sig), np.concatenate(z), np.concatenate(err)
    return {"sigma_median_px": np.median(sig, axis=0).tolist(), "valid_fraction": n_valid / max(n_hit, 1),
            "error_over_sigma_median": (np.median(z, axis=0) / 0.6745).tolist(),
            "error_median_px": np.median(err, axis=0).tolist(), "gross": gross}


def glass_bending_um(truth) -> dict | None:
    """Size of the glass displacement a pose cannot absorb, over the pixels that see the screen:
    ``t (tan theta - tan theta') - t (1 - 1/n) tan theta`` (flat-panel closed form), median / max um."""
    from rigs.chain_scene import glass_displacement_mm
    from rigs.simulate import pixel_rays

    plane = truth.plane
    if plane.glass_mm == 0:
        return None
    o, d = pixel_rays(truth.camera).centre
    d = d.reshape(-1, 3)
    vals = []
    for k, T in enumerate(truth.camera_from_screen):
        hit = np.isfinite(truth.screen_xy[k][..., 0]).ravel()
        ds = d[hit] @ T[:3, :3]  # into the screen frame
        full = glass_displacement_mm(ds, plane.glass_mm, plane.glass_index)
        lateral = np.linalg.norm(ds[:, :2], axis=1)
        u = ds[:, :2] / np.maximum(lateral, 1e-300)[:, None]
        linear = -(plane.glass_mm * (1 - 1 / plane.glass_index) * lateral / ds[:, 2])[:, None] * u
        vals.append(np.linalg.norm(full - linear, axis=1) * 1e3)
    v = np.concatenate(vals)
    return {"median_um": float(np.median(v)), "max_um": float(np.max(v))}


def run_case(label: str, scene, capdir: Path, truth, extra: dict, args, registration: Path | None = None) -> dict:
    from calib.intrinsic_generic import calibrate_generic, ray_errors, read_observations

    row: dict = {"case": label, "size": f"{scene.image_size[0]}x{scene.image_size[1]}"}
    options, skipped = generic_options(extra)
    if skipped:
        row["skipped"] = f"GenericOptions has no field(s) {', '.join(skipped)} in this version"
        return row
    row["render_s"] = truth.seconds
    if registration is None:
        registration = capdir.parent / f"{capdir.name}-registration.h5"
        row["decode_s"], row["decode_log"] = decode(capdir, registration, args.api, args.threads)
    row["decode"] = decode_stats(registration, truth)
    obs = read_observations(registration, scene.declared_plane().pitch_mm)
    t0 = time.perf_counter()
    result = calibrate_generic(obs, options)
    row["calibrate_s"] = time.perf_counter() - t0
    pp = result.variants["per-pixel"]
    row.update(fit_rms_um=pp.rms_um, normalized_rms=pp.normalized_rms, predicted_rms_um=result.predicted_rms_um,
               valid_rays=pp.valid_fraction, recommended=result.recommended, options={k: v for k, v in extra.items()})
    screen = getattr(result, "screen", None)
    if screen is not None and getattr(screen, "fitted", ()):
        row["screen_fit"] = screen.to_summary(obs.pitch_mm)
    w, h = scene.image_size
    step = max(1, int(round(np.sqrt(w * h / 30000))))
    for name in ("per-pixel", "smooth", "central"):
        if name in result.variants:
            s = ray_errors(result.variants[name].camera, truth.camera, step_px=step).summary()
            row[f"rays_{name}"] = {"median_um": s["median_um"], "p95_um": s["p95_um"], "n": s["n"]}
    return row


def print_row(row: dict) -> None:
    if "skipped" in row:
        print(f"  {row['size']:8s} {row['case']:34s} skipped: {row['skipped']}", flush=True)
        return
    d = row["decode"]
    dec_s = f"{row['decode_s']:6.1f}" if "decode_s" in row else "  (re)"
    rays = "  ".join(f"{row[k]['median_um']:7.2f} / {row[k]['p95_um']:7.2f}" if k in row else " " * 17
                     for k in ("rays_per-pixel", "rays_smooth", "rays_central"))
    print(f"  {row['size']:8s} {row['case']:34s} {row['render_s']:6.1f} {dec_s} {row['calibrate_s']:6.1f}  "
          f"{d['sigma_median_px'][0]:.4f}/{d['sigma_median_px'][1]:.4f} {100 * d['valid_fraction']:6.2f}  "
          f"{d['error_over_sigma_median'][0]:4.2f}/{d['error_over_sigma_median'][1]:4.2f} {d['gross']:5d}  "
          f"{row['fit_rms_um']:7.2f} {row['normalized_rms']:5.2f} {row['predicted_rms_um']:6.2f}  {rays}", flush=True)
    if "screen_fit" in row:
        print(f"           fitted screen: {json.dumps(row['screen_fit'])}", flush=True)


HEADER = ("  size     case                               render decode  calib  sigma x/y (px)  valid%  |e|/sig x/y  gross  "
          "fit(um) /noise pred(um)  rays per-pixel med/p95   smooth med/p95 (um)   central med/p95")


def main(argv=None) -> int:
    from rigs.chain_scene import ChainScene, render_chain_scene

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="640x480", help="camera image sizes, comma-separated (4:3)")
    p.add_argument("--cases", default="ideal,physical", help=f"comma-separated, of {', '.join(CASES)}")
    p.add_argument("--fit-screen", help="also calibrate the physical captures with GenericOptions(fit_screen=...): "
                                        "'glass,bow', 'auto', ... (only when GenericOptions has the field)")
    p.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                   help="another GenericOptions field for every case (skipped with a note when absent)")
    p.add_argument("--poses", type=int, default=10)
    p.add_argument("--shifts", type=int, default=12)
    p.add_argument("--periods", default="1,4,16,64")
    p.add_argument("--frames-bit-depth", type=int, choices=(8, 16), default=8, help="bits of the displayed frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="decoder threads")
    p.add_argument("--api", action="store_true", help="decode in this process (patterns.decode_pose_folder) instead of cli.py decode")
    p.add_argument("--compare", default="smooth", help="variants fitted beside per-pixel (GenericOptions.compare), e.g. smooth,central or ''")
    p.add_argument("--out", help="work folder (default: a temporary one, removed unless --keep)")
    p.add_argument("--keep", action="store_true")
    p.add_argument("--json", help="write the rows here")
    args = p.parse_args(argv)

    cases = [c for c in args.cases.split(",") if c]
    if bad := [c for c in cases if c not in CASES]:
        p.error(f"unknown case(s) {', '.join(bad)} (known: {', '.join(CASES)})")
    extra = {}
    for item in args.option:
        name, _, value = item.partition("=")
        extra[name.replace("-", "_")] = _parse_value(value)
    extra["compare"] = tuple(c for c in args.compare.split(",") if c)
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-physical-screen-"))
    rows = []
    try:
        print(HEADER, flush=True)
        for size in (_size(s) for s in args.sizes.split(",")):
            base = ChainScene(image_size=size, poses=args.poses, shifts=args.shifts, seed=args.seed,
                              frames_bit_depth=args.frames_bit_depth, periods=tuple(float(v) for v in args.periods.split(",")))
            for case in cases + (["physical+fit"] if args.fit_screen else []):
                scene = CASES["physical" if case == "physical+fit" else case](base)
                capdir = work / f"{size[0]}x{size[1]}" / ("physical" if case == "physical+fit" else case)
                reg = None
                if case == "physical+fit":
                    fit = args.fit_screen if args.fit_screen == "auto" else tuple(v for v in args.fit_screen.split(",") if v)
                    label, opts = f"physical, fit_screen={args.fit_screen}", extra | {"fit_screen": fit}
                    if (capdir.parent / "physical-registration.h5").exists():
                        reg = capdir.parent / "physical-registration.h5"
                else:
                    label = case + (", calibrated as ideal" if case != "ideal" else "")
                    opts = extra if case == "ideal" else extra | {"fit_screen": ()}
                _, skipped = generic_options(opts)
                if skipped:
                    row = {"case": label, "size": f"{size[0]}x{size[1]}",
                           "skipped": f"GenericOptions has no field(s) {', '.join(skipped)} in this version"}
                else:
                    if (capdir / "scene.json").exists():
                        from rigs.chain_scene import read_chain_truth

                        truth = read_chain_truth(capdir)
                        truth = dataclasses.replace(truth, seconds=0.0)
                    else:
                        from patterns import make_sequence, render_frame

                        truth = render_chain_scene(scene, capdir, make_sequence(**scene.sequence_args()), render_frame)
                    row = run_case(label, scene, capdir, truth, opts, args, reg)
                    if case == "physical" and (g := glass_bending_um(truth)):
                        row["glass_bending_um"] = g
                rows.append(row)
                print_row(row)
                if "glass_bending_um" in row:
                    g = row["glass_bending_um"]
                    print(f"           glass displacement beyond what a pose absorbs: median {g['median_um']:.1f} um, "
                          f"max {g['max_um']:.1f} um (0.9 mm, flat-panel closed form)", flush=True)
    finally:
        if args.json:
            Path(args.json).write_text(json.dumps([{k: v for k, v in r.items() if k != "decode_log"} for r in rows], indent=1) + "\n")
        if not args.keep and not args.out:
            shutil.rmtree(work, ignore_errors=True)
        elif args.keep or args.out:
            print(f"work folder: {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
