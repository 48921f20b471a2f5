"""``raxel patterns generate`` and ``raxel decode``: each command's options beside its body.

``register(cli)`` adds them to the command line (see ``cli.CommandLine``). As a command module it
may use ``rigs`` (shipped screens by name); the rest of ``patterns`` imports nothing of raxel.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["register"]


def register(cli) -> None:
    """Add ``patterns generate`` and ``decode`` to ``cli.commands``."""
    s = cli.commands.add_parser("patterns", help="phase-shift patterns to show on the monitor")
    actions = s.add_subparsers(dest="patterns_command", required=True, metavar="ACTION")
    t = actions.add_parser("generate", help="write sequence.json and one PNG per frame (0000.png, ... in display order)")
    t.add_argument("--screen", required=True, help="WIDTHxHEIGHT pixels, or a shipped screen name")
    t.add_argument("--periods", default="1,4,16,64", help="period counts across the screen, comma-separated")
    t.add_argument("--shifts", type=int, default=12, help="phase shifts per frequency")
    t.add_argument("--axes", default="x,y", help="x, y or x,y")
    t.add_argument("--white-black", action="store_true", help="append a white and a black frame")
    t.add_argument("--gamma", type=float, default=2.2,
                   help="display gamma the frames pre-compensate (values v ** (1 / gamma), so that a standard "
                        "monitor shows sinusoidal luminance; default 2.2, the sRGB standard); 1 for a linear display "
                        "(it is recorded in sequence.json)")
    t.add_argument("--bit-depth", type=int, choices=(8, 16), default=8)
    t.add_argument("-o", "--output",
                   help="output folder: new, empty, or one raxel wrote (its previous frames are replaced); "
                        "required unless --plan")
    t.add_argument("--plan", action="store_true",
                   help="write nothing: print per axis and period whether its fringes survive a defocus blur "
                        "(--blur-radius-px) at the camera's magnification (--camera-px-per-screen-px)")
    t.add_argument("--blur-radius-px", type=float, default=0.0, metavar="R",
                   help="--plan: radius of the disk (defocus) blur, camera pixels (raxel decode warns with the "
                        "radius it measured; geometric optics: the disk's diameter on the sensor is (f / N) f "
                        "|d_screen - d_focus| / (d_screen (d_focus - f)), N the f-number; default 0)")
    t.add_argument("--camera-px-per-screen-px", type=float, default=1.0, metavar="M",
                   help="--plan: camera pixels one screen pixel spans at the working distance (screen pitch x f / "
                        "((distance - f) x camera pixel pitch); default 1)")
    t.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty folder raxel did not create (only the files raxel writes are replaced)")
    t.set_defaults(func=_cmd_patterns_generate)

    s = cli.commands.add_parser("decode", help="decode captures of a phase-shift sequence into registration.h5")
    s.add_argument("capture", help="capture folder holding pose_*/NNNN.{png,tif,bmp,jpg,dng,npy,...} folders, or the "
                                   "frames of one pose directly")
    s.add_argument("--sequence", required=True, help="sequence.json of the displayed frames")
    s.add_argument("--poses", metavar="GLOB", help="pose folders inside the capture folder (default pose_*, or the "
                                                   "capture folder itself when it has none)")
    s.add_argument("--files", metavar="PATTERN",
                   help="file names of the frames in a pose folder, a pattern over the fields index, kind, axis, "
                        "periods, step (0-based in its frequency), e.g. '{axis}_p{periods:g}_s{step+1}.bmp' or "
                        "'I{index}.bmp' (default: the sequence's \"files\", else {index:04d} with any image "
                        "extension); files it does not name are ignored")
    s.add_argument("--channel", choices=("grey", "r", "g", "b"), default="grey",
                   help="colour frames: one channel instead of the luminance; DNG: that colour's photosites only "
                        "(the others invalid, same image size); default grey (colour: --weights or Rec. 709 "
                        "0.2126,0.7152,0.0722; DNG: every photosite)")
    s.add_argument("--weights", metavar="R,G,B", help="colour frames: channel weights, e.g. 0.299,0.587,0.114")
    s.add_argument("--readers", type=int, help="threads reading frames ahead of the decoder (default: the machine's "
                                                "cores, at most 4)")
    s.add_argument("--method", choices=("probabilistic", "hierarchical"), default="probabilistic",
                   help="temporal unwrapping: the exact joint posterior of the fringe orders (any period set, "
                        "heterodyne included), or the classical chain (only when the coarsest fringe spans the screen)")
    s.add_argument("--fuse", choices=("auto", "all", "finest"), default="auto",
                   help="frequencies behind the reported coordinate and sigma: all (inverse-variance fusion), finest "
                        "(the finest alone), auto (all unless the coarser ones are biased against the finest over the "
                        "image, then finest); the fringe orders use all in every mode")
    s.add_argument("--min-posterior", type=float, default=0.99, help="minimum fringe-order posterior probability")
    s.add_argument("--max-phase-sigma", type=float, default=0.3, help="maximum phase noise of any frequency, radians")
    s.add_argument("--saturation", type=float, help="clipping level in image units (default: detected, pixels piled up at the top value)")
    s.add_argument("--noise", type=float, help="intensity noise sigma, image units (default: from the data's photon-transfer curve)")
    s.add_argument("--shot-noise", action="store_true",
                   help="weight the finest groups' fits for shot noise where the data show it (error 1.04x the "
                        "shot-noise bound instead of 1.34x; about 1.3x the decoding time at full resolution)")
    s.add_argument("--no-model-error", action="store_true",
                   help="do not add a systematic phase error to sigma when the frequencies disagree beyond the noise "
                        "(harmonics aliased by few shifts); such pixels then fail the consistency test")
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("-o", "--output", required=True, help="registration.h5 to write (a new file, unless --overwrite)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing -o/--output file")
    s.add_argument("--plots", help="folder for one PNG per pose (screen x, y, sigma, modulation per camera pixel)")
    s.add_argument("--allow-mirrored", action="store_true",
                   help="accept decoded coordinates that are mirrored against the image (a camera that sees the "
                        "screen through a mirror, or flipped images); without it they stop the decode as a sign "
                        "of captures whose axes are swapped against the sequence")
    s.set_defaults(func=_cmd_decode)


MAX_SCREEN_PX = 16384   # per side (an 8K monitor is 7680 x 4320)
MIN_FRINGE_PX = 2       # screen pixels per fringe period below which the frames alias


def _screen_size(text: str, cli) -> tuple[int, int]:
    """WIDTHxHEIGHT or a shipped screen name."""
    import argparse

    if "x" in text.lower() and text.lower().replace("x", "").isdigit():
        try:   # cli.parse_size is an argparse type: its error is no user error outside argparse
            w, h = cli.parse_size(text)
        except argparse.ArgumentTypeError:
            raise ValueError(f"--screen: expected WIDTHxHEIGHT pixels (e.g. 3840x2160) or a shipped screen name, "
                             f"got {text!r}") from None
        if not (2 <= w <= MAX_SCREEN_PX and 2 <= h <= MAX_SCREEN_PX):
            raise ValueError(f"--screen: width and height must be 2-{MAX_SCREEN_PX} pixels, got {text!r}")
        return w, h
    from rigs import load_screen

    return load_screen(text).resolution


def _cmd_patterns_generate(args, cli) -> int:
    import math

    from . import make_sequence, write_sequence

    try:
        periods = [float(v) for v in args.periods.split(",")]
    except ValueError:
        raise ValueError(f"--periods: expected comma-separated numbers, got {args.periods!r}") from None
    if not (math.isfinite(args.gamma) and args.gamma > 0):
        raise ValueError(f"--gamma: expected a display gamma > 0 (1: linear), got {args.gamma}")
    size = _screen_size(args.screen, cli)
    axes = tuple(args.axes.split(","))
    for p in periods:
        if not (math.isfinite(p) and p > 0):
            raise ValueError(f"--periods: expected positive period counts, got {p:g}")
        for axis in (a for a in "xy" if a in axes):
            extent = size["xy".index(axis)]
            if extent / p < MIN_FRINGE_PX:
                raise ValueError(f"--periods: {p:g} periods over the {extent} screen pixels of {axis} are "
                                 f"{extent / p:.2f} px per fringe, below {MIN_FRINGE_PX} (aliased frames); "
                                 f"use at most {extent // MIN_FRINGE_PX}")
    seq = make_sequence(size, periods=periods, shifts=args.shifts, axes=axes,
                        white_black=args.white_black, gamma=args.gamma, bit_depth=args.bit_depth)
    if args.plan:   # the options are checked as for writing; nothing is written
        return _print_plan(size, periods, [a for a in "xy" if a in seq.axes], args)
    if args.output is None:
        raise ValueError("-o/--output: required (the folder to write the frames into), unless --plan")
    with cli.progress(total=len(seq.frames), desc="frames", unit="frame") as bar:
        path = write_sequence(seq, args.output, progress=bar.update, overwrite=args.overwrite)
    w, h = seq.screen_size
    print(f"{len(seq.frames)} frames {w}x{h} ({len(seq.groups())} groups, gamma {seq.gamma:g}) -> {path}")
    return 0


def _print_plan(size, periods, axes, args) -> int:
    """``patterns generate --plan``: the table of :func:`patterns.defocus.plan` and a line naming the
    periods that do not survive (nothing is written; exit 0: it is a report)."""
    from .defocus import DEAD_MODULATION, MIN_MODULATION, plan

    import math

    if not (math.isfinite(args.blur_radius_px) and args.blur_radius_px >= 0):
        raise ValueError(f"--blur-radius-px: expected a finite radius >= 0 camera px, got {args.blur_radius_px}")
    if not (math.isfinite(args.camera_px_per_screen_px) and args.camera_px_per_screen_px > 0):
        raise ValueError(f"--camera-px-per-screen-px: expected a finite number > 0, got {args.camera_px_per_screen_px}")
    rows = plan(size, periods, args.blur_radius_px, args.camera_px_per_screen_px, axes)
    print(f"disk blur of radius {args.blur_radius_px:g} camera px, {args.camera_px_per_screen_px:g} camera px per screen "
          f"px, screen {size[0]}x{size[1]} (nothing written)")
    print("axis  periods  screen px/fringe  camera px/fringe  modulation  status")
    for r in rows:
        print(f"{r.axis:>4}  {r.periods:7g}  {r.screen_px:16.2f}  {r.camera_px:16.2f}  {r.modulation:+10.3f}  {r.status}")
    bad = [r for r in rows if r.status != "ok"]
    print(f"ok: modulation >= {MIN_MODULATION:g} of the sharp contrast; weak: below (phase noise > "
          f"{1 / MIN_MODULATION:g}x); dead: below {DEAD_MODULATION:g}; inverted: past the disk MTF's first zero "
          f"(fringe < 1.64 x the radius: the phase flips by pi)")
    if bad:
        lost = ", ".join(f"{r.axis} {r.periods:g} ({r.status})" for r in bad)
        print(f"not surviving: {lost}; use fewer periods on that axis, focus on the screen or stop the lens down")
    return 0


def _cmd_decode(args, cli) -> int:
    import sys

    import numpy as np

    from rigs.fileio import check_output_file

    from . import DecodeOptions, RegistrationWriter, decode_pose_folder, frame_files, load_sequence, pose_folders

    import math

    checks = [("--min-posterior", args.min_posterior, lambda v: 0 <= v <= 1, "a probability in [0, 1]"),
              ("--max-phase-sigma", args.max_phase_sigma, lambda v: 0 < v < math.inf, "radians > 0"),
              ("--saturation", args.saturation, lambda v: 0 <= v < math.inf, "a finite level >= 0 in image units"),
              ("--noise", args.noise, lambda v: 0 < v < math.inf, "a finite sigma > 0 in image units"),
              ("--threads", args.threads, lambda v: v >= 1, "at least 1"),
              ("--readers", args.readers, lambda v: v >= 1, "at least 1")]
    for option, value, ok, expected in checks:
        if value is not None and not ok(value):
            raise ValueError(f"{option}: expected {expected}, got {value}")
    check_output_file(args.output, args.overwrite)
    seq = load_sequence(args.sequence)
    _check_method(args.method, seq)
    options = DecodeOptions(method=args.method, fuse=args.fuse, min_posterior=args.min_posterior,
                            max_phase_sigma=args.max_phase_sigma, saturation=args.saturation, noise=args.noise,
                            shot_noise=args.shot_noise, model_error=not args.no_model_error,
                            threads=args.threads)
    reader = _reader_options(args)
    poses = pose_folders(args.capture, args.poses)
    names = [pose.resolve().name or "pose" for pose in poses]   # a flat capture folder: its own name
    for pose, name in zip(poses, names):  # check every folder before decoding any (strict, and no half-written output)
        frame_files(pose, seq, args.files)
        if names.count(name) > 1:
            raise ValueError(f"{pose}: another pose folder is also named {name!r} (--poses {args.poses!r})")
    provenance = {"channel": reader.channel, "weights": list(reader.colour_weights()),
                  "files": args.files if args.files is not None else seq.files}
    if args.plots:
        from .plots import plot_pose
    with RegistrationWriter(args.output, seq) as out, cli.progress(total=len(poses) * len(seq.frames), desc="decode", unit="frame") as bar:
        for pose, name in zip(poses, names):
            bar.set_postfix_str(name)
            dec = decode_pose_folder(pose, seq, options, progress=bar.update, reader=reader, files=args.files)
            _check_pose(dec, pose, seq, args)
            out.add(name, dec, source=str(pose), reader=provenance)
            if args.plots:
                plot_pose(dec, Path(args.plots) / f"{name}.png", title=str(pose))
            if warning := _lossy_warning(pose, seq, args.files):
                bar.write(f"raxel: warning: {pose}: {warning}", file=sys.stderr)
            if warning := _harmonics_warning(dec, seq):
                bar.write(f"raxel: warning: {pose}: {warning}", file=sys.stderr)
            if warning := _bias_warning(dec, seq):
                bar.write(f"raxel: warning: {pose}: {warning}", file=sys.stderr)
            if warning := _defocus_warning(dec):
                bar.write(f"raxel: warning: {pose}: {warning}", file=sys.stderr)
            sigmas = " / ".join(f"{np.nanmedian(dec.sigma[..., 'xy'.index(a)][dec.valid]):.3f}" for a in seq.axes)
            bar.write(f"{name}: {100 * dec.valid.mean():5.1f} % valid, median sigma {sigmas} screen px ({'/'.join(seq.axes)})"
                      f"{_contrast_summary(dec)}")
    print(f"{len(poses)} poses -> {args.output}")
    return 0


def _lossy_warning(pose, seq, files) -> str | None:
    """A warning when the pose's captures went through lossy compression (one frame checked: the
    camera's output format is the same for all)."""
    from rigs.images import lossy_compression

    from . import frame_files

    index, path = frame_files(pose, seq, files)[len(seq.frames) // 2]
    why = lossy_compression(path)
    if why is None:
        return None
    return (f"{path.name}: {why}: lossy compression adds an error that the decoder's noise model does not see, so "
            f"sigma is too small (measured: 1.3-1.9x at JPEG quality 85, 1.2-1.4x at 95, the more the cleaner the "
            f"capture; docs/PATTERNS.md); capture lossless (16-bit PNG or TIFF, DNG)")


def _reader_options(args):
    """ReaderOptions from --channel, --weights and --readers (ValueError naming the option)."""
    from . import ReaderOptions

    weights = None
    if args.weights is not None:
        try:
            weights = tuple(float(v) for v in args.weights.split(","))
        except ValueError:
            raise ValueError(f"--weights: expected three numbers R,G,B (e.g. 0.299,0.587,0.114), got {args.weights!r}") from None
        if args.channel != "grey":
            raise ValueError(f"--weights: give --channel {args.channel} or --weights, not both")
    readers = {} if args.readers is None else {"threads": args.readers, "ahead": max(8, 2 * args.readers)}
    try:
        return ReaderOptions(channel=args.channel, weights=weights, **readers)
    except ValueError as err:
        raise ValueError(f"--weights: {err}") from None


#: a pose needs this fraction of valid pixels (an honest partial view of the screen has far more)
MIN_VALID = 0.01
#: below this fraction of agreeing frequencies (0.99 predicted by the noise; measured >= 0.93 on
#: honest low-modulation, blurred, partial and gamma-distorted decodes, <= 0.08 with other
#: periods) the captures are not those of the sequence
MIN_AGREEMENT = 0.5
#: below this fraction of cells with the image's handedness (honest >= 0.9997, swapped axes 0)
MIN_ORIENTATION = 0.5


#: below this median chi-square / expected (honest decodes >= 0.80, 12 shifts with an uncompensated
#: gamma 0.80-0.85) the residuals hold more than noise; above MAX_SCATTER (honest <= 1.25; 4 shifts
#: with an uncompensated gamma 2.6: its 3rd harmonic aliases into the phase) the phases are biased
MIN_SCATTER = 0.1
MAX_SCATTER = 1.6


def _harmonics_warning(dec, seq) -> str | None:
    """A warning when the frequencies agree far better (sigma pessimistic, pixels lost) or far worse
    (systematic phase errors) than the noise estimate predicts."""
    import math

    if not (math.isfinite(dec.scatter) and not MIN_SCATTER <= dec.scatter <= MAX_SCATTER):
        return None
    from .phase import aliased_harmonics, shift_design

    counts = sorted({len(frames) for frames in seq.groups().values()})
    shifts = "/".join(map(str, counts))
    gamma = "not pre-compensated" if seq.gamma in (None, 1.0) else f"pre-compensated for {seq.gamma:g}"
    fix = (f"(display gamma {gamma} in the sequence?); generate the frames for the display's gamma "
           f"(raxel patterns generate --gamma 2.2, the default) or with 12 shifts")
    if dec.scatter < MIN_SCATTER:
        return (f"the frequencies agree {1 / math.sqrt(max(dec.scatter, 1e-12)):.0f}x better than the noise estimate "
                f"predicts: the fit residuals hold more than noise, so the sigmas are pessimistic and pixels are lost {fix}")
    eps = max(dec.model_error.values(), default=0.0)
    held = (f"sigma includes the systematic phase error this implies ({eps:.3f} rad, PoseDecoding.model_error)" if eps > 0
            else "sigma does not hold it")
    orders = sorted({h for frames in seq.groups().values() for h in aliased_harmonics(shift_design([f.shift for f in frames]))})
    more = counts[0] + 4   # N equally spaced shifts alias the orders N -+ 1: 4 more shifts push them 4 orders up
    return (f"the frequencies agree {math.sqrt(dec.scatter):.1f}x worse than the noise predicts: harmonics of the "
            f"fringe profile (an S-shaped camera or display response?) that {shifts} shifts alias into the phase "
            f"(orders {', '.join(map(str, orders))}) bias it; {held}; compensate the response (raxel's own frames: "
            f"raxel patterns generate --gamma 2.2, the default; this sequence is {gamma}) or capture with {more} or "
            f"more equally spaced shifts (they alias orders {more - 1} and {more + 1}, weaker in a smooth response)")


def _check_method(method: str, seq) -> None:
    """Refuse ``--method hierarchical`` for period sets it cannot unwrap, before any pose is read."""
    from .unwrapping import check_method

    for axis in seq.axes:
        try:
            check_method(method, [p for a, p in seq.groups() if a == axis], seq.length[axis], seq.extent(axis), axis)
        except ValueError as err:
            raise ValueError(f"--method {method}: {err}") from None


def _bias_warning(dec, seq) -> str | None:
    """A warning when coarser frequencies are systematically biased against the finest one."""
    biased = dec.biased()
    if not biased:
        return None
    parts, fused = [], []
    for axis, row in biased.items():
        finest = max(p for a, p in seq.groups() if a == axis)
        values = ", ".join(f"{p:g} vs {finest:g} periods {v:+.2f}" for p, v in row.items())
        parts.append(f"{axis}: {values}")
        if dec.fusion.get(axis) == "all":
            fused.append(axis)
    what = (f"fusing them shifts the coordinates of {'/'.join(fused)}; use --fuse finest (or auto, the default)" if fused
            else "the coordinates come from the finest frequency alone (--fuse auto/finest), with its sigma")
    return (f"the coarser frequencies are biased against the finest (median normalised difference {'; '.join(parts)}; "
            f"noise alone gives 0): defocus, a display or camera nonlinearity or sharpening bias coarse fringes; {what}")


def _contrast_summary(dec) -> str:
    """``, finest fringes 0.94 (x: 64 periods) / 0.84 (y: 64) of the coarse contrast`` for the
    axes whose finest period's ``modulation_ratio`` was measured; empty otherwise."""
    import math

    parts = [f"{row[max(row)]:.2f} ({axis}: {max(row):g})" for axis, row in dec.modulation_ratio.items()
             if len(row) > 1 and math.isfinite(row[max(row)])]
    return f", finest fringes keep {' / '.join(parts)} of the coarse contrast" if parts else ""


def _defocus_warning(dec) -> str | None:
    """A warning when an axis's finest fringes keep less than ``MIN_MODULATION`` of the coarse
    contrast (``PoseDecoding.modulation_ratio``): defocus, with the disk radius it implies."""
    import math

    from .defocus import MIN_MODULATION

    lost = []
    for axis, row in dec.modulation_ratio.items():
        if len(row) < 2:
            continue
        finest = max(row)
        if row[finest] < MIN_MODULATION:   # NaN: not measured
            fringe = dec.fringe_px.get(axis, {}).get(finest, math.nan)
            at = f" ({fringe:.1f} camera px per fringe)" if math.isfinite(fringe) else ""
            lost.append(f"{axis}: {finest:g} periods{at}: {row[finest]:.2f} of the coarse contrast")
    if not lost:
        return None
    r = dec.blur_radius_px
    radius = (f"a disk blur of radius ~{r:.1f} camera px fits the modulation of every period (PoseDecoding.blur_radius_px)"
              if math.isfinite(r) else "the blur radius could not be measured")
    return (f"the finest fringes lost their contrast ({'; '.join(lost)}; below {MIN_MODULATION:g} the phase noise "
            f"more than doubles): likely defocus - {radius}; focus on the screen, stop the lens down, or use "
            f"coarser fringes (raxel patterns generate --plan --blur-radius-px R --camera-px-per-screen-px M shows "
            f"which periods survive)")


def _check_pose(dec, pose, seq, args) -> None:
    """Stop (ValueError naming the pose folder and the sequence file) when a pose cannot be trusted."""
    import math

    periods = ",".join(f"{p:g}" for p in sorted({k[1] for k in seq.groups()}))
    shown = ",".join(dict.fromkeys(f.axis for f in seq.frames if f.kind == "phase"))   # in display order
    described = f"{args.sequence} ({len(seq.frames)} frames, axes {shown}, periods {periods}, screen {seq.screen_size[0]}x{seq.screen_size[1]})"
    # fringes blurred past the disk MTF's zero disagree like captures of another sequence: say so
    defocus = _defocus_warning(dec)
    defocus = f"; or {defocus}" if defocus else ""
    if math.isfinite(dec.agreement) and dec.agreement < MIN_AGREEMENT:
        if dec.joint_agreement >= MIN_AGREEMENT:   # the frequencies agree; the method's chain does not (NaN: no)
            raise ValueError(f"{pose}: the fringe orders of --method {args.method} failed: the frequencies admit one "
                             f"screen coordinate at {100 * dec.joint_agreement:.1f} % of the modulated pixels (the joint "
                             f"orders of --method probabilistic; the noise predicts 99 %), so the captures match the "
                             f"sequence {described}, but the {args.method} chain's orders agree at only "
                             f"{100 * dec.agreement:.1f} %: the chain takes each frequency's order from the previous "
                             f"frequency alone, and one noisy frequency (low modulation, moire) derails it; use "
                             f"--method probabilistic")
        joint = (f" (with the joint fringe orders of --method probabilistic {100 * dec.joint_agreement:.1f} %)"
                 if args.method != "probabilistic" and math.isfinite(dec.joint_agreement) else "")
        raise ValueError(f"{pose}: the captures do not match the sequence {described}: the frequencies agree at only "
                         f"{100 * dec.agreement:.1f} % of the modulated pixels{joint} where the noise predicts 99 % "
                         f"(captured with other periods, shifts or screen size, or in another order?){defocus}")
    if dec.valid.mean() < MIN_VALID:
        hint = (f"--saturation {args.saturation:g} marks pixels at or above it clipped" if args.saturation is not None
                else "the screen is out of view, too dark or clipped")
        raise ValueError(f"{pose}: only {100 * dec.valid.mean():.2f} % of the pixels decoded valid (at least "
                         f"{100 * MIN_VALID:g} % needed): {hint}, or the captures do not match the sequence {described}"
                         f"{defocus}")
    if math.isfinite(dec.orientation) and dec.orientation < MIN_ORIENTATION and not args.allow_mirrored:
        raise ValueError(f"{pose}: the captures do not match the sequence {described}: the decoded screen coordinates "
                         f"are mirrored against the image in {100 * (1 - dec.orientation):.0f} % of it (captured with "
                         f"the axes swapped?); if the camera sees the screen mirrored, pass --allow-mirrored")
