"""The stages of ``raxel demo``: the chain on the built-in simulated Pi HQ rig, against its truth.

``cli.py`` runs the stages of :data:`DEMO_STAGES` in order; each stage is a short story of
library calls that logs a table and fills ``ctx.report["stages"][name]`` (written to
``report.json``). This module may import every package; nothing but ``cli`` imports it. A new
capability adds its stage as a function ``stage(ctx: DemoContext) -> None`` here and appends
``(name, function)`` to :data:`DEMO_STAGES` (later stages may use what earlier ones wrote in ``ctx``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["DemoContext", "DEMO_STAGES"]


class DemoContext:
    """What the demo stages share: the simulated rig (ground truth), the report folder, results."""

    def __init__(self, out: Path, scale: float, seed: int):
        from rigs import load_rig

        self.out = out
        self.scale = scale
        self.rng = np.random.default_rng(seed)
        self.truth_rig = load_rig().scaled(scale)
        self.report: dict = {"scale": scale, "seed": seed, "stages": {}}

    def log(self, text: str = "") -> None:
        print(text, flush=True)


def _demo_scene(ctx: DemoContext) -> None:
    """Stage 1: the simulated rig and screen, with a geometric self-check of the simulator."""
    from rigs import load_screen
    from rigs.capture import write_sensor_image
    from rigs.simulate import Sensor, render, stage_poses, view_plane

    screen = load_screen("monitor-27in-4k")
    ctx.log(f"rig: {len(ctx.truth_rig.cameras)} cameras (simulated truth, {ctx.scale:g} x 4056x3040); "
            f"screen: {screen.name} {screen.resolution[0]}x{screen.resolution[1]} @ {screen.pitch_mm} mm")
    checker = ((np.add.outer(np.arange(screen.resolution[1]) // 120, np.arange(screen.resolution[0]) // 120) % 2) * 255).astype(np.uint8)
    rows = []
    for name, cam in ctx.truth_rig.cameras.items():
        view = view_plane(cam.model, stage_poses(screen, [300.0])[0], screen)
        sensor = Sensor()
        write_sensor_image(ctx.out / "scene" / f"{name}_screen_300mm.png", render(view, checker, sensor, ctx.rng), sensor.bit_depth)
        rows.append((name, 100 * view.hit.mean(), float(view.reprojection_error_px(cam.model).max())))
    ctx.log("  camera  sees screen at 300 mm  max |project(ray hit) - pixel|")
    for name, cover, err in rows:
        ctx.log(f"  {name:6s}  {cover:6.1f} %               {err:.2e} px")
    ctx.report["stages"]["scene"] = {n: {"screen_coverage_pct": c, "max_reprojection_px": e} for n, c, e in rows}


def _demo_pinhole(ctx: DemoContext) -> None:
    """Stage 2: the Pi HQ datasheet model (the seed of later stages) against each truth camera,
    and a simulated ChArUco calibration of the first camera."""
    from calib.pinhole import (ApproximationOptions, CalibrationOptions, calibrate_camera, fit_pinhole, parse_board,
                               pi_hq_camera, ray_errors_px)
    from calib.pinhole.synthetic import board_poses, render_boards

    def error_px(model, truth):
        """RMS and max |model - truth| over every 7th pixel at 600 mm."""
        err = ray_errors_px(model, truth, truth.pixel_grid()[::7], 600.0)
        return float(np.sqrt(np.nanmean(err**2))), float(np.nanmax(err))

    seed = pi_hq_camera(6.0).scaled(ctx.scale)
    fx, cx, cy = seed.K[0, 0], seed.K[0, 2], seed.K[1, 2]
    ctx.log(f"datasheet seed: Raspberry Pi HQ 4056x3040, 1.55 um, 6 mm lens, x{ctx.scale:g} -> "
            f"{seed.image_size[0]}x{seed.image_size[1]}: f = {fx:.2f} px, c = ({cx:.2f}, {cy:.2f}) px, no distortion")
    ctx.log("  camera  dfx (px)  dfy (px)  dcx (px)  dcy (px)  |seed - truth| over the image at 600 mm: RMS / max (px)")
    report = {"K": seed.K.tolist(), "image_size": list(seed.image_size), "cameras": {}}
    for name, cam in ctx.truth_rig.cameras.items():
        d = seed.K - cam.model.pinhole.K  # the truth lenses are pupil-shift cameras around a pinhole
        rms, worst = error_px(seed, cam.model)
        ctx.log(f"  {name:6s}  {d[0, 0]:8.2f}  {d[1, 1]:8.2f}  {d[0, 2]:8.2f}  {d[1, 2]:8.2f}  {rms:8.2f} / {worst:.2f}")
        report["cameras"][name] = {"dfx_px": d[0, 0], "dfy_px": d[1, 1], "dcx_px": d[0, 2], "dcy_px": d[1, 2],
                                   "rms_px": rms, "max_px": worst}
    # the board path on one camera: simulated ChArUco prints -> calibrated pinhole, against the
    # truth and against the best pinhole any calibration could reach (fit to the truth's rays)
    name = ctx.truth_rig.names[0]
    truth = ctx.truth_rig[name].model
    board = parse_board("charuco:9x7:30mm:22mm:DICT_5X5_100")
    poses = board_poses(truth, board, 10, distance_mm=550.0, rng=ctx.rng, spread=0.7, max_tilt_deg=45.0)
    found = {f"view{k}": det for k, img in enumerate(render_boards(truth, board, poses, rng=ctx.rng))
             if (det := board.detect(img)) is not None}
    calibrated = calibrate_camera(found, truth.image_size, CalibrationOptions(model="opencv5", initial=seed))
    best = fit_pinhole(truth, ApproximationOptions(model="opencv5", grid=(64, 48), depths_mm=(600.0,)))
    sd = calibrated.std
    ctx.log(f"  {name}: {board.spec} x {len(found)} views: board RMS {calibrated.rms_px:.3f} px, "
            f"fx {calibrated.camera.K[0, 0]:.2f} +- {sd['fx']:.2f}, cx {calibrated.camera.K[0, 2]:.2f} +- {sd['cx']:.2f} px "
            f"(truth {truth.pinhole.K[0, 0]:.2f}, {truth.pinhole.K[0, 2]:.2f})")
    ctx.log("    pinhole model vs truth (rays at 600 mm)   RMS (px)  max (px)")
    board_report = {"views": len(found), "board_rms_px": calibrated.rms_px}
    for label, model in [("datasheet seed", seed), ("board calibration (opencv5)", calibrated.camera),
                         ("best opencv5 fit to the truth's rays", best.camera)]:
        rms, worst = error_px(model, truth)
        ctx.log(f"    {label:38s} {rms:9.3f} {worst:9.3f}")
        board_report[label] = {"rms_px": rms, "max_px": worst}
    report["board_calibration"] = {name: board_report}
    ctx.board_camera = {name: calibrated.camera}
    ctx.report["stages"]["pinhole"] = report


def _demo_patterns(ctx: DemoContext) -> None:
    """Stage: phase-shift patterns on the monitor on a linear stage, captured through the pattern
    player and ``sim`` cameras, decoded per camera from the capture folders against truth.

    The player (``capture.player_server``) serves the frames in this process to a headless page
    (the page's logic without a browser); the three cameras (``capture.camera_sim`` with the demo's
    stage poses and sensor) see what it presents and ``capture.pattern_capture.capture_pose``
    triggers them together frame after frame, writing ``captures/<camera>/pose_NN/NNNN.png`` as
    ``raxel capture patterns`` does; each pose folder is decoded as ``raxel decode`` does. The 4K
    monitor is simulated through a quarter-resolution texture of the same physical size (960x540
    at 0.6216 mm), which keeps the rendering within the demo's budget.
    """
    from capture.camera_sim import SimCamera
    from capture.headless_page import HeadlessPage
    from capture.pattern_capture import capture_pose
    from capture.player_client import PlayerClient
    from capture.player_server import serve
    from patterns import DecodeErrors, DecodeOptions, RegistrationWriter, decode_errors, make_sequence, write_sequence
    from patterns.captures import decode_pose_folder
    from patterns.plots import plot_pose
    from rigs import load_screen
    from rigs.fileio import atomic_dir
    from rigs.simulate import Sensor, pixel_rays, stage_poses, view_plane

    out = ctx.out / "patterns"
    screen = load_screen("monitor-27in-4k").scaled(0.25)
    seq = make_sequence(screen.resolution, periods=(1, 4, 16, 64), shifts=12, gamma=screen.gamma, bit_depth=16)
    seq.save(out / "sequence.json")
    frames = write_sequence(seq, out / "frames")   # what the player serves
    distances = np.linspace(220.0, 420.0, 8)
    poses = stage_poses(screen, distances)  # camera_from_screen: the same stage in front of every camera
    pose_names = [f"pose_{i:02d}" for i in range(len(poses))]
    sensor = Sensor()
    ctx.log(f"{len(seq.frames)} frames (x, y) x periods 1,4,16,64 x 12 shifts, gamma-2.2 pre-compensated; screen texture "
            f"{screen.resolution[0]}x{screen.resolution[1]} @ {screen.pitch_mm:.4f} mm; {len(distances)} stage poses "
            f"{distances[0]:.0f}-{distances[-1]:.0f} mm; 12-bit sensor with Poisson-Gaussian noise")
    cams = {name: SimCamera.of_scene(name, cam.model, screen, poses, sensor, np.random.default_rng(ctx.rng.integers(1 << 62)),
                                     png_compression=0)   # stored: noise barely compresses, and 20 x faster
            for name, cam in ctx.truth_rig.cameras.items()}
    capdir = out / "captures"
    options = DecodeOptions(saturation=sensor.max_dn << (16 - sensor.bit_depth))   # the captures are left-aligned
    decoded = {name: [] for name in cams}   # per camera, per pose: the decoding
    with serve(frames.parent, "127.0.0.1", 0) as player, HeadlessPage(player.url, quiet=True), atomic_dir(capdir) as tmp:
        ctx.log(f"captured through the pattern player at {player.url} with a headless page (no browser: the page's "
                f"logic runs in Python, nothing is displayed) and {len(cams)} sim cameras -> "
                f"{capdir.relative_to(ctx.out)}/<camera>/pose_NN")
        client = PlayerClient(player.url)
        for pose_name in pose_names:
            capture_pose(client, cams, {n: c.camera_id for n, c in cams.items()}, seq, frames, tmp, pose_name, settle_s=0.0,
                         exposure_us=cams[ctx.truth_rig.names[0]].ref_exposure_us, gain=1.0)
            # decoded as raxel decode does, on this thread: numba's parallel kernels started from another
            # thread leave its TBB pool unable to finish at interpreter exit (the demo then never exits)
            for name in cams:
                decoded[name].append(decode_pose_folder(tmp / name / pose_name, seq, options))
    ctx.log("  camera  poses  coverage  |e| med (px / um)  |e| p95 (px / um)  sigma med (px)  med|e/sigma| / 0.674  gross  valid off-screen")
    report = {}
    fine = np.array(seq.screen_size) / 64.0
    um = 1000 * screen.pitch_mm
    for name, cam in ctx.truth_rig.cameras.items():
        path = out / name / "registration.h5"
        rays = pixel_rays(cam.model)
        errors = []
        with RegistrationWriter(path, seq) as writer:
            for i, (pose, pose_name, dec) in enumerate(zip(poses, pose_names, decoded[name])):
                view = view_plane(rays, pose, screen)
                writer.add(pose_name, dec, source=f"demo {name} stage {distances[i]:.0f} mm")
                if i == 0:
                    plot_pose(dec, out / name / "pose_00.png", title=f"{name} at {distances[0]:.0f} mm", truth_xy=view.screen_xy)
                errors.append(decode_errors(dec.screen_xy, dec.valid, view.screen_xy, fine, dec.sigma))
        acc = DecodeErrors.merge(errors)
        s, zr = acc.summary(), acc.z_ratio_xy
        row = {"poses": len(poses), "coverage_pct": s["coverage_pct"], "error_median_px": s["median_px"],
               "error_p95_px": s["p95_px"], "sigma_median_px": s["sigma_median_px"], "z_ratio_xy": zr.tolist(),
               "gross_errors": acc.gross, "valid_off_screen": acc.valid_off_screen, "registration": str(path.relative_to(ctx.out))}
        report[name] = row
        ctx.log(f"  {name:6s} {len(poses):5d}  {row['coverage_pct']:7.2f} %  {s['median_px']:6.4f} / {s['median_px'] * um:5.2f}"
                f"      {row['error_p95_px']:6.4f} / {row['error_p95_px'] * um:5.2f}       {row['sigma_median_px']:6.4f}"
                f"          {zr[0]:.2f} / {zr[1]:.2f}            {acc.gross:5d}  {acc.valid_off_screen:5d}")
    ctx.log("  (|e/sigma| ratio 1 = honest sigma; y exceeds it slightly: the simulator interpolates the 8.4 px fine "
            "fringes of the reduced texture linearly, a deterministic error the noise model does not know)")
    ctx.monitor = (screen, distances, poses)
    ctx.report["stages"]["patterns"] = {"sequence": str((out / "sequence.json").relative_to(ctx.out)),
                                        "captures": str(capdir.relative_to(ctx.out)), "player": "headless page",
                                        "distances_mm": distances.tolist(), "cameras": report}


def _demo_generic(ctx: DemoContext) -> None:
    """Stage: the raxel model of every camera from the registrations of the patterns stage (the
    monitor on a linear stage with known positions and axis), against the truth lenses."""
    from calib.intrinsic_generic import GenericOptions, calibrate_generic, ray_errors, read_observations
    from rigs import Rig, RigCamera, save_rig

    screen, distances, poses = ctx.monitor
    # what the user of a stage knows: the positions along the rail and its direction in the screen frame
    shift = np.array([T[:3, 3] - poses[0][:3, 3] for T in poses])
    positions = np.linalg.norm(shift, axis=1)
    axis = poses[0][:3, :3].T @ (shift[-1] / positions[-1])
    options = GenericOptions(stage_positions_mm=tuple(positions), stage_axis=tuple(axis), variant="recommended")
    out = ctx.out / "generic"
    ctx.log(f"stage: {len(poses)} positions 0-{positions[-1]:.0f} mm along ({axis[0]:.4f}, {axis[1]:.4f}, {axis[2]:.4f}) "
            f"in the screen frame; rays vs truth: true points at 450-650 mm, after the best rigid alignment")
    ctx.log("  camera  model                       fit RMS (um)  /noise   rays vs truth: median   p95    max (um)")
    report, cameras = {}, {}
    for name, cam in ctx.truth_rig.cameras.items():
        obs = read_observations(ctx.out / "patterns" / name / "registration.h5", screen.pitch_mm)
        result = calibrate_generic(obs, options)
        result.camera.save(out / f"{name}.h5")
        models = {v: (result.variants[v].camera, result.variants[v]) for v in ("per-pixel", "smooth", "central")}
        models["OpenCV 12-coef, same data"] = (result.seed.camera, None)
        if name in getattr(ctx, "board_camera", {}):
            models["board pinhole (opencv5)"] = (ctx.board_camera[name], None)
        rows = {}
        for label, (model, fit) in models.items():
            err = ray_errors(model, cam.model, step_px=4)
            e = err.summary()
            rows[label] = e | ({"fit_rms_um": fit.rms_um, "normalized_rms": fit.normalized_rms} if fit else {})
            fit_text = f"{fit.rms_um:12.2f}  {fit.normalized_rms:6.2f}" if fit else " " * 20
            ctx.log(f"  {name:6s}  {label:26s} {fit_text}   {e['median_um']:18.2f} {e['p95_um']:7.2f} {e['max_um']:8.1f}")
            if label == result.variant:  # the written model's frame (the central variant's is its own)
                truth_from_est = err.truth_from_estimated
        per_pose = " ".join(f"{v:.2f}" for v in result.variants["per-pixel"].per_pose_rms_um)
        ctx.log(f"          per-pose RMS (um): {per_pose}; predicted from the decoder's sigma {result.predicted_rms_um:.2f}; "
                f"the data supports: {result.recommended} (written: {out / f'{name}.h5'})")
        # extrinsics: the truth's until the ICP extrinsics land, composed with the model's own frame
        cameras[name] = RigCamera(name, result.camera, cam.rig_from_camera @ truth_from_est, out / f"{name}.h5")
        report[name] = {"models": rows, "per_pose_rms_um": result.variants["per-pixel"].per_pose_rms_um.tolist(),
                        "predicted_rms_um": result.predicted_rms_um, "recommended": result.recommended,
                        "written": result.variant,
                        "model": str((out / f"{name}.h5").relative_to(ctx.out))}
    ctx.generic_rig = Rig(cameras, "The demo's Pi HQ rig with the raxel models of its generic stage (extrinsics: the simulator's "
                               "truth, expressed in each model's own camera frame)")
    save_rig(ctx.generic_rig, out / "rig.toml")  # the rig file any command takes: models = cam*.h5
    ctx.report["stages"]["generic"] = {"stage_positions_mm": positions.tolist(), "stage_axis": axis.tolist(),
                                       "rig": str((out / "rig.toml").relative_to(ctx.out)), "cameras": report}


def _demo_extrinsic(ctx: DemoContext) -> None:
    """Stage: extrinsics (harness paper Table 1) - a robot holds a 4x3 grid of 40 mm ArUco markers
    at 14 poses over the bin; every camera is placed in the robot base frame by a PnP seed,
    point-to-line ICP and a joint robust refinement, with its own calibrated model (the generic
    stage's raxel model when it ran, else the truth), against the truth."""
    from calib.extrinsic_icp import extrinsic_study

    models = getattr(ctx, "generic_rig", None)
    study = extrinsic_study(ctx.out / "extrinsic", ctx.truth_rig, calibration_rig=models, reference_rig=models,
                            n_poses=14, seed=int(ctx.rng.integers(1 << 30)), supersample=1)
    kind = "raxel models of the generic stage" if models is not None else "true models"
    ctx.log(f"{len(study.result.cameras)} cameras x 14 robot poses, {kind}; errors against the true camera poses "
            "(in each model's own camera frame)")
    for line in study.table():
        ctx.log("  " + line)
    ctx.calibrated_rig = study.rig
    ctx.report["stages"]["extrinsic"] = {"cameras": study.rows, "rig": str((ctx.out / "extrinsic" / "rig.toml").relative_to(ctx.out)),
                                         "models": kind}


def _demo_validation(ctx: DemoContext) -> None:
    """Stage: metrology validation (harness paper Sec. 3.1) - a robot-held 40 mm ArUco grid in the
    bin, seen by the demo rig; lengths measured with the true rig and with two deliberately wrong ones."""
    from calib.pinhole import pi_hq_camera
    from rigs import RigCamera
    from rigs.target import Target, render_target, save_target
    from triangulate.shots import simulate_validation_shots, target_poses_in_bin
    from triangulate.stereo import focal_length_px
    from triangulate.validation import detect_shots, validate_target, write_validation_report

    out = ctx.out / "validation"
    target = Target(type="aruco-grid", dictionary="DICT_4X4_50", markers=(4, 3), marker_mm=40.0, separation_mm=10.0, name="aruco-4x3-40mm")
    save_target(target, out / "target.toml")
    rig = ctx.truth_rig
    first = rig[rig.names[0]].model
    dpi = 2 * 25.4 * focal_length_px(first) / 600.0  # texture pitch ~ half a camera pixel at 600 mm; each pixel integrates 2 x 2 rays
    rendered = render_target(target, dpi, margin_mm=10.0)
    poses = target_poses_in_bin(target, 8, ctx.rng)
    shots = simulate_validation_shots(rig, rendered, poses, out / "captures", ctx.rng, target_text=target.to_toml())
    detections = detect_shots(out / "captures", rig.names, target, rig=rig)
    seen = [len(f) // 4 for per in detections.values() for f in per.values()]
    ctx.log(f"{len(shots)} shots x {len(rig.cameras)} cameras ({first.image_size[0]}x{first.image_size[1]} px), "
            f"{target.markers[0]}x{target.markers[1]} markers of {target.marker_mm:g} mm; markers found per image: "
            f"min {min(seen)}, mean {np.mean(seen):.1f}")

    seed = pi_hq_camera(6.0).scaled(ctx.scale)
    variants = {
        "truth": rig,
        "central (no pupil shift)": rig.with_cameras(**{n: RigCamera(n, c.model.pinhole, c.rig_from_camera) for n, c in rig.cameras.items()}),
        "datasheet pinhole": rig.with_cameras(**{n: RigCamera(n, seed, c.rig_from_camera) for n, c in rig.cameras.items()}),
    }
    if hasattr(ctx, "generic_rig"):
        variants["generic (true poses)"] = ctx.generic_rig
    if hasattr(ctx, "calibrated_rig"):
        variants["raxel (generic + ICP)" if hasattr(ctx, "generic_rig") else "ICP extrinsics"] = ctx.calibrated_rig
    ctx.log("  rig                        points  RMSE med  RMSE p95  side-40 mean   std  max|e|  |p - truth| rms (mm)")
    report = {}
    for name, variant in variants.items():
        result = validate_target(variant, target, detections, truth=shots)
        folder = out / name.split(" ")[0]
        summary = write_validation_report(result, folder, title=name, extra={"rig": name})
        le, rm, pe = summary["length_error_mm"], summary["rmse_mm"], summary["point_error_mm"]
        ctx.log(f"  {name:26s} {summary['points']:6d} {rm['median']:8.3f} {rm['p95']:8.3f} {le['mean']:+10.3f} {le['std']:7.3f} "
                f"{le['max_abs']:7.3f} {pe['rms']:10.3f}")
        report[name] = {k: summary[k] for k in ("points", "edges", "rmse_mm", "length_error_mm", "point_error_mm")}
        report[name]["folder"] = str(folder.relative_to(ctx.out))
    ctx.report["stages"]["validation"] = {"target": target.to_toml(), "dpi": dpi, "shots": len(shots), "rigs": report}


#: ``raxel demo`` runs these in order (``--only NAME`` picks some); append a capability's stage here.
DEMO_STAGES = [("scene", _demo_scene), ("pinhole", _demo_pinhole), ("patterns", _demo_patterns), ("generic", _demo_generic),
               ("extrinsic", _demo_extrinsic), ("validation", _demo_validation)]
