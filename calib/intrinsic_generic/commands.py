"""``raxel calib generic``: the raxel model (one ray per pixel) of one camera from its registration file.

``register(cli)`` adds the method to the shared ``raxel calib`` group (``cli.calib``); heavy
libraries are imported inside the body so that ``raxel --help`` stays instant. Every bad input
raises ``ValueError`` naming the registration file (one line, exit 2 by ``cli.main``'s policy),
before anything is written: the model, ``<stem>-report/summary.json`` and the PNG plots are all
computed first, rendered into a temporary folder and moved into place at the end.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["register"]


def register(cli) -> None:
    """Add ``calib generic``."""
    s = cli.calib.add_parser("generic", help="raxel model (one non-central ray per pixel) from a registration.h5")
    s.add_argument("registration", help="registration file of one camera (raxel decode: raxel.registration v1 or v2)")
    s.add_argument("--pitch-mm", type=float, metavar="P", help="screen pixel pitch, mm")
    s.add_argument("--screen", metavar="NAME|TOML", help="shipped screen name or screens TOML (gives the pitch)")
    s.add_argument("--stage-positions-mm", metavar="S0,S1,...",
                   help="linear stage: position of every pose in the registration's order, mm (larger = screen farther)")
    s.add_argument("--stage-axis", metavar="AX,AY,AZ",
                   help="stage direction in the screen frame as measured (default: estimated from the lens's radial symmetry, "
                        "refused when that cannot determine it)")
    s.add_argument("--fit-screen", metavar="LIST", default="auto",
                   help="screen parameters estimated with the poses: auto (default: glass and bow where the poses determine "
                        "them, kept when they differ from the declared values), none, or a comma list of glass, bow, pitch, axis "
                        "(a stage's axis is estimated unless --stage-axis gives it)")
    variant = s.add_mutually_exclusive_group()
    variant.add_argument("--per-pixel", action="store_true",
                         help="write the per-pixel variant (default: the variant the data supports, see the report)")
    variant.add_argument("--central", action="store_true", help="write the central variant (all rays through one point)")
    variant.add_argument("--smooth", action="store_true", help="write the smooth (B-spline) variant")
    s.add_argument("--knot-spacing-px", type=float, metavar="N", help="B-spline knot spacing of the smooth variant (default image width / 40, >= 8)")
    s.add_argument("--outlier-sigma", type=float, default=5.0, help="reject observations beyond this many robust sigmas (default 5)")
    s.add_argument("--keep-biased-poses", action="store_true",
                   help="keep the poses the model-error rule leaves out (a phase-periodic bias above --max-bias-ratio x "
                        "the noise: few shifts alias a display's harmonics into the phase)")
    s.add_argument("--max-bias-ratio", type=float, default=1.0, metavar="R",
                   help="leave out poses whose decoder's model error exceeds R x their noise (default 1)")
    s.add_argument("--no-compare", action="store_true",
                   help="fit only the written variant (no variant comparison; without a variant option: per-pixel)")
    s.add_argument("--cross-validate", type=int, metavar="K",
                   help="K folds over the poses (held-out poses predicted by the others, even vs odd halves compared; "
                        "default 5 with 6 or more poses, at most one per pose; 0 = off)")
    s.add_argument("--working-distance-mm", type=float, default=600.0, metavar="Z",
                   help="depth at which the cross-validation compares the halves' rays (default 600)")
    s.add_argument("-o", "--output", required=True, help="raxel model, HDF5 (.h5)")
    s.add_argument("--plots", metavar="DIR", help="report folder: summary.json and PNGs (default OUTPUT_STEM-report beside the model)")
    s.set_defaults(func=_cmd_calib_generic)


def _numbers(text: str, option: str, source, count: int | None = None) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or (count is not None and len(values) != count):
        what = f"{count} comma-separated numbers" if count else "comma-separated numbers (mm), e.g. 0,30,60"
        raise ValueError(f"{source}: {option} {text!r}: expected {what}")
    return values


def _screen(args, source):
    """The declared screen: (pitch (x, y) mm, ScreenParams or None for a bare --pitch-mm, sub-pixel layout)."""
    if args.pitch_mm is not None and args.screen is not None:
        raise ValueError(f"{source}: give the screen pitch once: --pitch-mm or --screen, not both")
    if args.screen is not None:
        from rigs import load_screen

        from .screen_model import ScreenParams

        try:
            plane = load_screen(args.screen)
        except ValueError as err:
            raise ValueError(f"{source}: --screen: {err}") from None
        return plane.pitch_xy, ScreenParams.from_plane(plane), plane.subpixels
    return _pitch(args, source), None, "none"


def _pitch(args, source) -> float:
    if args.pitch_mm is None:
        raise ValueError(f"{source}: the screen pixel pitch is missing: give --pitch-mm P or --screen NAME|TOML")
    import math

    if not (math.isfinite(args.pitch_mm) and args.pitch_mm > 0):
        raise ValueError(f"{source}: --pitch-mm {args.pitch_mm:g}: the screen pixel pitch must be a positive number of mm")
    return args.pitch_mm


def _options(args, source):
    from .estimate import VARIANTS, GenericOptions

    positions = None if args.stage_positions_mm is None else _numbers(args.stage_positions_mm, "--stage-positions-mm", source)
    if args.stage_axis is not None and positions is None:
        raise ValueError(f"{source}: --stage-axis needs --stage-positions-mm")
    axis = None if args.stage_axis is None else _numbers(args.stage_axis, "--stage-axis", source, 3)
    variant = ("central" if args.central else "smooth" if args.smooth else "per-pixel" if args.per_pixel or args.no_compare
               else "recommended")
    compare = () if args.no_compare else tuple(v for v in VARIANTS if v not in ("per-pixel", variant))
    if args.knot_spacing_px is not None:
        if not args.knot_spacing_px > 0:
            raise ValueError(f"{source}: --knot-spacing-px {args.knot_spacing_px:g}: must be a positive number of pixels")
        if "smooth" not in (variant, *compare) and variant != "recommended":
            raise ValueError(f"{source}: --knot-spacing-px is for the smooth variant, which --no-compare leaves out "
                             "(add --smooth)")
    if not args.outlier_sigma > 0:
        raise ValueError(f"{source}: --outlier-sigma {args.outlier_sigma:g}: must be positive")
    if not args.max_bias_ratio > 0:
        raise ValueError(f"{source}: --max-bias-ratio {args.max_bias_ratio:g}: must be positive")
    try:
        fit = args.fit_screen.strip()
        fit = "auto" if fit == "auto" else () if fit == "none" else tuple(f.strip() for f in fit.split(",") if f.strip())
        return GenericOptions(stage_positions_mm=positions, stage_axis=axis, variant=variant, compare=compare,
                              knot_spacing_px=args.knot_spacing_px, outlier_sigma=args.outlier_sigma, fit_screen=fit,
                              max_bias_ratio=args.max_bias_ratio, keep_biased_poses=args.keep_biased_poses)
    except ValueError as err:
        raise ValueError(f"{source}: {err}") from None


class _Bars:
    """Adapts ``progress(stage, done, total)`` to one progress bar per stage."""

    def __init__(self, factory):
        self.factory, self.stage, self.bar = factory, None, None

    def __call__(self, stage: str, done: int, total: int) -> None:
        if stage != self.stage:
            self.close()
            self.stage, self.bar = stage, self.factory(total=total, desc=stage, unit="px")
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.stage = self.bar = None


def _pose_depths(obs, camera_from_screen):
    """(K,) mm: z in the camera frame of the median screen point each pose shows."""
    import numpy as np

    out = np.full(obs.n_poses, np.nan)
    for k in range(obs.n_poses):
        s = obs.screen_mm[k, ::4, ::4].reshape(-1, 2)
        s = s[np.isfinite(s).all(axis=1)]
        if len(s):
            p = np.array([*np.median(s, axis=0), 0.0])
            out[k] = (camera_from_screen[k, :3, :3] @ p + camera_from_screen[k, :3, 3])[2]
    return out


def _bar(value: float, full: float, width: int = 30) -> str:
    import math

    if not (math.isfinite(value) and full > 0):
        return ""
    return "#" * max(0, min(width, int(round(width * value / full))))


def _print_report(path, obs, result, depths, approx, approx_depths, variant: str, covering=None) -> None:
    import numpy as np

    w, h = obs.image_size
    stage = result.info.get("stage_misfit") is not None
    print(f"{path}: {obs.n_poses} poses of {w}x{h} pixels, screen pitch {' x '.join(f'{p:g}' for p in np.atleast_1d(obs.pitch_mm))} mm, "
          + ("linear stage (poses known from the positions)" if stage else "free (tilted) poses"))
    print(f"seed: OpenCV 12-coefficient pinhole, RMS {result.seed.rms_px:.4f} px")
    info = result.info
    if stage:
        print(f"stage: positions follow the seed's depths within {100 * info['stage_misfit']:.2f} %")
        ax = info.get("stage_axis", {})
        if ax.get("estimated"):
            (a, b), (sa, sb) = ax["angles_deg"], ax["angles_deg_sigma"]
            print(f"stage axis (estimated from the lens's radial symmetry): {a:+.3f} +- {sa:.3f} deg toward +x, "
                  f"{b:+.3f} +- {sb:.3f} deg toward +y from the screen normal (lens fit {ax['lens_fit_rms_px']:.3f} px; "
                  f"{ax['lens_fit_rms_px_along_normal']:.3f} px along the normal)")
        elif ax:
            print("stage axis: as given, (" + ", ".join(f"{v:.4f}" for v in ax["axis"]) + ") in the screen frame")
    else:
        print(f"poses: largest relative tilt {info.get('max_relative_tilt_deg', float('nan')):.1f} deg; "
              f"variable projection {info.get('pose_steps')} steps "
              f"({'converged' if bool(info.get('pose_converged')) else 'NOT converged'}), "
              f"cost {float(info.get('pose_cost_initial', np.nan)):.6g} -> {float(info.get('pose_cost', np.nan)):.6g}")
    scr = info.get("screen")
    if scr is not None:
        if scr["fitted"]:
            parts = []
            if "glass" in scr["fitted"]:
                parts.append(f"cover glass {scr['glass_mm']:.3f} +- {scr['glass_mm_sigma']:.3f} mm (index {scr['glass_index']:g})")
            if "bow" in scr["fitted"]:
                (bx, by), (sx, sy) = scr["bow_mm"], scr["bow_mm_sigma"]
                parts.append(f"bow {bx:.4f} +- {sx:.4f} / {by:.4f} +- {sy:.4f} mm (x / y)")
            print("screen: estimated " + "; ".join(parts))
        else:
            print(f"screen: as declared (glass {scr['glass_mm']:g} mm, bow {scr['bow_mm'][0]:g} / {scr['bow_mm'][1]:g} mm)"
                  + ("; auto tried " + ", ".join(info["screen_auto"]["tried"]) + ": none differs from the declared "
                     "values beyond the noise" if info.get("screen_auto") else ""))
    _print_model_error(info.get("model_error"))
    extra = [f"noise scale {float(info['noise_scale']):.3f}"] if "noise_scale" in info else []
    if "central_pose_steps" in info:
        extra.append(f"central solve {info['central_pose_steps']} steps")
    if "knot_spacing_px" in info:
        extra.append(f"knot spacing {float(info['knot_spacing_px']):g} px")
    if extra:
        print("  " + ", ".join(extra))

    names = list(result.variants)
    pp = result.variants["per-pixel"].per_pose_rms_um
    full = float(np.nanmax(pp)) if np.isfinite(pp).any() else 0.0
    print("per-pose RMS (um), point-to-ray distance:")
    print("  pose            depth (mm)  valid px " + "".join(f"{n:>10s}" for n in names) + "   per-pixel")
    valid = obs.valid.reshape(obs.n_poses, -1).sum(axis=1)
    for k, pose in enumerate(result.pose_names):
        cells = "".join(f"{result.variants[n].per_pose_rms_um[k]:10.3f}" for n in names)
        print(f"  {pose:16s}{depths[k]:10.1f}  {int(valid[k]):8d} {cells}   {_bar(float(pp[k]), full)}")

    best = result.variants["per-pixel"]
    print(f"overall RMS {best.rms_um:.3f} um against {result.predicted_rms_um:.3f} um predicted by the decoder's sigma "
          f"(normalized RMS {best.normalized_rms:.3f}; 1 = fits to the noise)")
    print("  variant      RMS (um)  normalized RMS  valid")
    for n, v in result.variants.items():
        mark = "  <- written" if n == variant else ""
        print(f"  {n:10s} {v.rms_um:10.3f} {v.normalized_rms:15.3f}  {100 * v.valid_fraction:5.1f} %{mark}")
    if len(result.variants) > 1:
        print(f"the data supports: {result.recommended} (the simplest variant within 10 % of the per-pixel normalized RMS)"
              + ("; written" if variant == result.recommended else f"; the {variant} variant is written, as asked"))
    where = ", ".join(f"{d:.0f}" for d in approx_depths)
    print(f"best OpenCV 12-coefficient pinhole of the {variant} model at {where} mm: {_pinhole_line(approx)}")
    if covering is not None:
        print(f"  the best that covers the field: {covering.camera.distortion_model}, {_pinhole_line(covering)}")


def _pinhole_line(fit) -> str:
    """A pinhole approximation's RMS, or that it failed and how much of the field it covers."""
    if fit.failed:
        return (f"FAILED: it projects only {100 * fit.coverage:.1f} % of the valid field (its distortion folds over "
                f"beyond that; RMS {fit.rms_px:.4f} px on the part it covers)")
    return f"RMS {fit.rms_px:.4f} px, max {fit.max_px:.4f} px from the generic field"


def _print_model_error(report) -> None:
    """The poses with a decoder's model error and what the rule did with them."""
    if not report or not report["poses"]:
        return

    def px(d):
        return " / ".join(f"{a} {v:.3g}" if v is not None else f"{a} ?" for a, v in d.items())

    print(f"model error (a phase-periodic bias the decoder carried in sigma; poses above {report['max_bias_ratio']:g}x "
          "the noise are left out" + (", kept by --keep-biased-poses" if report["keep_biased_poses"] else "") + "):")
    for name, e in report["poses"].items():
        what = "left out" if e["excluded"] else "kept (over the limit)" if e["flagged"] else "kept"
        ratio = f"{e['ratio']:.1f}x" if e["ratio"] is not None else "?"
        print(f"  {name:16s} bias {px(e['bias_px'])} px, noise {px(e['noise_px'])} px ({ratio}"
              + (", derived from a v1 file" if e["derived"] else "") + f"): {what}"
              + (f" - {e['flagged']}" if e["flagged"] else ""))
    if report["excluded"]:
        print(f"  {len(report['excluded'])} pose(s) left out: {', '.join(report['excluded'])} "
              "(their error repeats with the fringes and does not average across neighbouring rays; "
              "--keep-biased-poses keeps them, 8+ shifts or a compensated response avoid it)")


def _print_cross_validation(cv) -> None:
    from .crossval import describe_estimate

    s = cv.summary()
    print(f"cross-validation ({cv.folds} folds over the poses, {cv.stride}-px grid, {cv.seconds_per_fold:.1f} s per fold):")
    print(f"  held-out poses: normalised RMS {cv.normalised_rms:.3f} (1 = predicted to the noise; "
          f"RMS {cv.held_out_rms_um:.2f} um against {cv.predicted_rms_um:.2f} um predicted)")
    print(f"  even vs odd poses at {cv.working_distance_mm:g} mm: median {s['diff_um_median']:.2f} um, "
          f"p95 {s['diff_um_p95']:.2f} um; their covariances predict a median {s['predicted_um_median']:.2f} um "
          f"(normalised {cv.diff_normalised:.2f})")
    fit = ", ".join(f"{p} {100 * f:.0f} %" for p, f in cv.fractions.items())
    print(f"  screen signatures in the held-out residuals (fraction explained): {fit}")
    if cv.noise_limited:
        print(f"  verdict: noise-limited ({s['rules']['noise_limited']})")
    else:
        best = ("no screen parameter explains half of the held-out residuals" if cv.match == "none" else
                f"best match: {cv.match} (the held-out residuals fit {describe_estimate(cv.match, cv.estimates[cv.match])}"
                " more than the calibration's screen)")
        print(f"  verdict: {cv.verdict} (held-out RMS beyond the noise, at the screens); {best}")


def generic_verdict(result, variant: str, cv=None) -> dict:
    """The one line a person acts on (:func:`rigs.verdict.noise_verdict`): the written variant's fit
    and, when cross-validated, the held-out poses and the two halves of the poses against what the
    decoder's sigma predicts (the limits of :mod:`.crossval`), and the likeliest cause beyond it.
    The record adds ``normalized_rms_fit`` and ``normalized_rms_held_out`` (None without
    cross-validation)."""
    import numpy as np

    from rigs.verdict import noise_verdict

    from .crossval import NOISE_DIFF, NOISE_RMS

    fit = float(result.variants[variant].normalized_rms)
    held = None if cv is None else float(cv.normalised_rms)
    halves = None if cv is None or not np.isfinite(cv.diff_normalised) else float(cv.diff_normalised)
    figures = {} if cv is None else {"held-out poses": (held, NOISE_RMS), "even vs odd poses": (halves, NOISE_DIFF)}
    if cv is not None and cv.match != "none":
        cause = f"the screen is not as declared: {cv.match} explains the held-out residuals (see cross-validation)"
    elif held is not None and held > NOISE_RMS >= fit:
        cause = "the model follows each pose but does not predict held-out ones: too few or too similar poses"
    elif variant != "per-pixel" and result.variants["per-pixel"].normalized_rms <= NOISE_RMS:
        cause = f"the {variant} variant cannot follow this lens (the per-pixel variant fits to the noise)"
    else:
        cause = ("the decoder's sigma is too small for these captures (lossy files, a changing exposure, a moving "
                 "screen) or the poses moved during a sequence")
    notes = [] if cv is not None else ["not cross-validated: a model error that fits every pose alike is not seen "
                                       "(--cross-validate)"]
    excluded = (result.info.get("model_error") or {}).get("excluded") or []
    if excluded:
        notes.append(f"{len(excluded)} biased pose(s) left out")
    v = noise_verdict(fit, NOISE_RMS, cause=cause, predicted_by="the decoder's sigma", note="; ".join(notes),
                      figures=figures)
    return dict(v, normalized_rms_fit=fit, normalized_rms_held_out=held)


def _cmd_calib_generic(args, cli) -> int:
    import os
    import shutil
    import tempfile

    import numpy as np

    from calib import check_outputs
    from calib.pinhole import ApproximationOptions, best_covering_fit
    from rigs.fileio import write_json

    import math

    from .crossval import PLOTS as CV_PLOTS
    from .crossval import cross_validate, default_folds
    from .crossval import write_plots as write_cv_plots
    from .estimate import calibrate_generic
    from .observations import read_observations
    from .plots import plot_pinhole_difference, plot_pose_rms, plot_rms_histogram, plot_rms_map

    source = Path(args.registration)
    out = Path(args.output)
    if out.suffix.lower() not in (".h5", ".hdf5"):
        raise ValueError(f"{out}: the raxel model is an HDF5 file: give -o NAME.h5")
    report = Path(args.plots) if args.plots else out.with_name(out.stem + "-report")
    check_outputs((out, "-o", "file"), (report, "--plots" if args.plots else "-o (its report folder)", "folder"))
    pitch, declared, subpixels = _screen(args, source)
    options = _options(args, source)
    if not source.is_file():
        raise FileNotFoundError(f"{source}: no such registration file")

    if args.cross_validate is not None and (args.cross_validate < 0 or args.cross_validate == 1):
        raise ValueError(f"{source}: --cross-validate {args.cross_validate}: give the number of folds (>= 2), or 0 for none")
    if not (math.isfinite(args.working_distance_mm) and args.working_distance_mm > 0):
        raise ValueError(f"{source}: --working-distance-mm {args.working_distance_mm:g}: must be a positive number of mm")

    obs = read_observations(source, pitch, subpixels)
    if declared is not None:
        from dataclasses import replace

        plane = args.screen
        size = tuple(int(round(2 * h / p)) for h, p in zip(declared.half_size_mm, pitch))
        if obs.screen_size is not None and size != tuple(obs.screen_size):
            raise ValueError(f"{source}: --screen {plane}: a {size[0]}x{size[1]} screen, but the registration was "
                             f"decoded from a {obs.screen_size[0]}x{obs.screen_size[1]} sequence")
        options = replace(options, screen=declared)
    folds = default_folds(obs.n_poses, args.cross_validate)
    if folds and obs.n_poses < 4:
        raise ValueError(f"{source}: --cross-validate needs at least 4 poses, the registration has {obs.n_poses}")
    bars = _Bars(cli.progress)
    try:
        result = calibrate_generic(obs, options, progress=bars)
    finally:
        bars.close()
    if result.pose_names != obs.pose_names:   # the model-error rule left poses out: the rest goes on
        from dataclasses import replace

        from .observations import pose_subset

        keep = [obs.pose_names.index(n) for n in result.pose_names]
        obs = pose_subset(obs, keep)
        if options.stage_positions_mm is not None:
            options = replace(options, stage_positions_mm=tuple(options.stage_positions_mm[k] for k in keep))
        folds = default_folds(obs.n_poses, args.cross_validate) if obs.n_poses >= 4 else 0
    depths = _pose_depths(obs, result.camera_from_screen)
    good = depths[np.isfinite(depths) & (depths > 0)]
    approx_depths = (float(np.median(good)),) if good.size else (500.0,)
    if good.size and np.ptp(good) > 0.05 * np.median(good):
        approx_depths = (float(good.min()), float(np.median(good)), float(good.max()))
    approx, covering = best_covering_fit(result.camera, ApproximationOptions(model="opencv12", depths_mm=approx_depths,
                                                                             fit_centre=len(approx_depths) > 1))
    _print_report(source, obs, result, depths, approx, approx_depths, result.variant, covering)
    cv = cv_error = None
    if folds:
        geometry = None
        if args.screen is not None:
            from rigs import load_screen

            from .screen_model import ScreenParams

            geometry = ScreenParams.from_plane(load_screen(args.screen))
        bar = _Bars(lambda **kw: cli.progress(**dict(kw, unit="fit")))
        try:
            cv = cross_validate(obs, result, options, folds=folds, working_distance_mm=args.working_distance_mm,
                                screen=geometry, progress=bar)
        except ValueError as err:  # e.g. a fold's poses are too few or parallel: the model itself is fine
            cv_error = str(err)
            print(f"cross-validation not possible: {cv_error}")
        finally:
            bar.close()
        if cv is not None:
            _print_cross_validation(cv)

    verdict = generic_verdict(result, result.variant, cv)
    summary = dict(result.summary(), registration=str(source), model=str(out), variant=result.variant,
                   image_size=list(obs.image_size), pitch_mm=obs.pitch_mm,
                   stage_positions_mm=None if options.stage_positions_mm is None else list(options.stage_positions_mm),
                   stage_axis=result.info.get("stage_axis"),
                   pose_depths_mm=[float(d) for d in depths],
                   pose_valid_pixels=[int(v) for v in obs.valid.reshape(obs.n_poses, -1).sum(axis=1)],
                   camera_from_screen=result.camera_from_screen.tolist(),
                   best_pinhole=dict(approx.summary(), depths_mm=list(approx_depths),
                                     covering=None if covering is None else covering.summary()),
                   cross_validation=cv.summary() if cv is not None else
                   None if cv_error is None else {"folds": folds, "error": cv_error},
                   verdict=verdict)
    del obs

    # everything into a temporary folder first: a failure leaves neither the model nor a partial report
    report.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{report.name}.", suffix=".part", dir=report.parent))
    try:
        write_json(tmp / "summary.json", summary)
        rms_um = result.camera.rms_mm.astype(float) * 1e3
        plot_rms_map(rms_um, tmp / "rms.png", f"{result.variant} model: per-ray fit RMS (overall "
                     f"{result.variants[result.variant].rms_um:.2f} um, predicted {result.predicted_rms_um:.2f} um)")
        plot_pose_rms(result.pose_names, {n: v.per_pose_rms_um for n, v in result.variants.items()},
                      tmp / "pose_rms.png", result.predicted_rms_um)
        plot_rms_histogram(rms_um, tmp / "rms_histogram.png", result.predicted_rms_um, f"{result.variant} model: per-ray fit RMS")
        shown = covering if covering is not None else approx
        pin_text = (f"FAILED (covers {100 * approx.coverage:.1f} % of the field)" if shown.failed else
                   f"RMS {shown.rms_px:.3f} px, max {shown.max_px:.3f} px")
        plot_pinhole_difference(shown.uv, shown.error_px, result.camera.image_size, tmp / "pinhole_difference.png",
                                f"best OpenCV {shown.camera.distortion_model} pinhole vs the {result.variant} field\nat "
                                + ", ".join(f"{d:.0f}" for d in approx_depths) + f" mm: {pin_text}")
        if cv is not None:
            write_cv_plots(cv, tmp)
        result.camera.save(out)
        report.mkdir(parents=True, exist_ok=True)
        for f in sorted(tmp.iterdir()):
            os.replace(f, report / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    extra = "" if cv is None else ", " + ", ".join(CV_PLOTS)
    print(f"raxel model ({result.variant}) -> {out}; report (summary.json, rms.png, pose_rms.png, "
          f"rms_histogram.png, pinhole_difference.png{extra}) in {report}/")
    print(f"verdict: {verdict['text']}")
    return 0
