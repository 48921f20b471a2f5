"""Generic calibration of one camera from monitor registrations: the raxel model and its variants.

Steps (``calibrate_generic``):

1. Seed: OpenCV's 12-coefficient model on a subsample of the correspondences
   (:mod:`.seed`), which gives the screen poses.
2. Poses. Free (tilted) poses: variable projection on a subsample of pixels (:mod:`.poses`),
   with robust re-weighting. Linear stage (parallel poses, known positions along a known axis):
   the poses are known in the first screen's frame and nothing is estimated - with parallel
   poses every pixel's points are affine in the stage position, so no rotation, axis or depth
   could be estimated from the rays (a tilt of the true axis against the given one shears the
   whole ray field by that angle).
3. The camera frame (gauge) from the rays (:mod:`.gauge`).
4. Every pixel's line in closed form (:mod:`.lines`), in chunks (one compiled call each,
   :mod:`.field`), with outlier observations (> ``outlier_sigma`` robust sigmas) and outlier
   pixels rejected; covariance per line scaled by the overall reduced chi-square, plus the
   poses' and screen's part (:mod:`.pose_uncertainty`).
5. Variants: central (all rays through one point; poses re-solved) and a smooth field (a cubic
   B-spline per line parameter, :mod:`.smooth`), fitted and scored in one more pass over the
   image, each with its fit RMS against the decoder's noise, and the recommendation of the
   simplest one the data supports. The central poses need the per-pixel lines and the spline
   all of them, so the per-pixel pass cannot be the same as theirs.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from rigs.raxel_camera import RaxelCamera, packed_lateral_variances

from .gauge import canonical_from_working, transform_field
from .field import Field, _workers, fit_and_score, fit_field
from .grid_fill import fill_from_grid, grid_pixels
from .lines import fit_lines, residual_variance, screen_points
from .observations import MAX_BIAS_RATIO, MIN_POSES, Observations, biased_poses, pose_subset
from .poses import refine_screen_poses
from .screen_model import FITTABLE, ScreenParams
from .pose_uncertainty import Modes, lateral, line_changes, mode_covariance, rigid_point_changes
from .seed import PinholeSeed, axis_from_angles, fit_stage_axis, max_relative_tilt_deg, pinhole_seed, stage_offsets
from .smooth import fit_bspline_field_with_variance

__all__ = ["GenericOptions", "VariantFit", "GenericCalibration", "calibrate_generic", "VARIANTS", "OBSERVABLE"]

#: what each pose configuration determines (see docs/GENERIC.md, "The screen as a physical object")
OBSERVABLE = {
    "free": {"glass": "yes: the refraction's part beyond a plane shift grows with tan^3 of the incidence angle, "
                      "which differs between tilted poses",
             "bow": "yes: a curved target cannot be fitted by rigid poses of a flat one (mrcal's calobject_warp)",
             "pitch": "no: with free poses a common pitch scale is a similarity of the whole solution (ray "
                      "directions do not change, distances scale with it); the declared pitch sets the scale"},
    "stage": {"glass": "no: on parallel poses a pixel's ray meets the glass at the same angle every time, so "
                       "the refraction shifts all its points alike and moves only the ray's origin",
              "bow": "yes: a pixel sees different parts of the panel at different distances",
              "pitch": "no: on parallel poses scaling x and y of every point maps lines to lines (a focal "
                       "length/pitch trade-off no lens model can tell apart); record a tilted pose",
              "axis": "from the lens's radial symmetry (a shear moves the principal point, not the "
                      "distortion's centre), refused when its sigma exceeds max_axis_sigma_deg"},
}

_TRIU = np.triu_indices(4)

VARIANTS = ("per-pixel", "central", "smooth")


@dataclass(frozen=True, kw_only=True)
class GenericOptions:
    """Options of :func:`calibrate_generic`.

    stage_positions_mm : positions of the poses on a linear stage, in the registration's pose
        order (only differences matter; larger = screen farther from the camera); None = free poses
    stage_axis : stage direction in the screen frame (+z: the screen's normal, away from the viewer);
        None (default): estimated from the lens's radial symmetry (:func:`.seed.fit_stage_axis`)
    screen : the declared screen model (:class:`~.screen_model.ScreenParams`; None: an ideal flat
        screen of the observations' pitch)
    fit_screen : screen parameters estimated with the poses: a tuple of ``glass``, ``bow``,
        ``pitch``, or ``"auto"`` (default: glass and bow where the poses determine them, each
        kept only when it differs from the declared value by more than ``screen_significance``
        sigmas); ``()`` fits none. What each pose configuration determines: :data:`OBSERVABLE`
    variant : the model returned as ``camera``: 'per-pixel', 'central', 'smooth', or 'recommended'
        (every variant fitted, the one :func:`_recommend` picks returned)
    knot_spacing_px : B-spline knot spacing of the smooth variant (None: image width / 40, >= 8)
    outlier_sigma : observations beyond this many robust sigmas are rejected
    pose_pixels : pixels in the subsample that the poses are solved on
    min_tilt_deg : free poses must differ by at least this rotation (else they count as parallel)
    chunk_pixels : pixels per chunk of the full-field passes (memory)
    pose_covariance_stride : the poses' part of the covariance is computed exactly on every this
        many pixels and interpolated between where that is exact enough (:mod:`.grid_fill`); 1: everywhere
    compare : the variants fitted beside ``variant`` for the report (() for speed)
    max_bias_ratio, keep_biased_poses : the model-error rule (:func:`.observations.biased_poses`):
        poses whose decoder's model error exceeds ``max_bias_ratio`` x their noise (or whose
        frequencies disagree with no model error in sigma) are left out, unless ``keep_biased_poses``
    """

    stage_positions_mm: tuple[float, ...] | None = None
    stage_axis: tuple[float, float, float] | None = None
    screen: ScreenParams | None = None
    fit_screen: tuple[str, ...] | str = "auto"
    screen_significance: float = 4.0
    max_axis_sigma_deg: float = 0.05
    variant: str = "per-pixel"
    knot_spacing_px: float | None = None
    outlier_sigma: float = 5.0
    pose_pixels: int = 6000
    min_tilt_deg: float = 5.0
    chunk_pixels: int = 200_000
    pose_covariance_stride: int = 4
    compare: tuple[str, ...] = ("central", "smooth")
    seed: int = 0
    max_bias_ratio: float = MAX_BIAS_RATIO
    keep_biased_poses: bool = False

    def __post_init__(self):
        if self.variant not in (*VARIANTS, "recommended"):
            raise ValueError(f"unknown variant {self.variant!r} (known: {', '.join(VARIANTS)}, recommended)")
        for v in self.compare:
            if v not in VARIANTS:
                raise ValueError(f"unknown variant {v!r} (known: {', '.join(VARIANTS)})")
        if self.stage_axis is not None:
            a = np.asarray(self.stage_axis, dtype=float)
            if a.shape != (3,) or not np.isfinite(a).all() or np.linalg.norm(a) == 0:
                raise ValueError(f"stage_axis must be a non-zero 3-vector, got {self.stage_axis}")
        if self.fit_screen != "auto":
            if isinstance(self.fit_screen, str) or any(f not in (*FITTABLE, "axis") for f in self.fit_screen):
                raise ValueError(f"fit_screen must be 'auto' or a tuple of {', '.join(FITTABLE)}, axis; got {self.fit_screen!r}")
            if "axis" in self.fit_screen and self.stage_axis is not None:
                raise ValueError("the stage axis is given (stage_axis / --stage-axis) and asked to be estimated "
                                 "(axis in fit_screen): give one of them")
        if self.stage_positions_mm is not None:
            s = np.asarray(self.stage_positions_mm, dtype=float)
            if s.ndim != 1 or not np.isfinite(s).all():
                raise ValueError(f"stage positions must be finite numbers (mm), got {self.stage_positions_mm}")
            if np.ptp(s) == 0:
                raise ValueError("stage positions are all equal: the depth scale needs the screen to move")
        if not self.max_bias_ratio > 0:
            raise ValueError(f"max_bias_ratio must be > 0, got {self.max_bias_ratio}")


@dataclass(frozen=True)
class VariantFit:
    """One model fitted to the data.

    rms_um : RMS distance of the screen points from their pixels' lines, um
    normalized_rms : sqrt(chi2 / dof) against the decoder's sigma (1 = fits to the noise)
    per_pose_rms_um : (K,) RMS per pose, um
    """

    name: str
    camera: RaxelCamera
    rms_um: float
    normalized_rms: float
    per_pose_rms_um: np.ndarray
    valid_fraction: float


@dataclass(frozen=True)
class GenericCalibration:
    """Result of :func:`calibrate_generic`.

    camera : the model of ``variant``
    variant : the variant returned as ``camera`` (``options.variant``, or the recommended one)
    variants : every variant by name ('per-pixel', 'central', 'smooth')
    camera_from_screen : (K, 4, 4) mm, the screen poses in the camera frame
    predicted_rms_um : the per-pixel fit RMS that the decoder's sigma predicts
    seed : the OpenCV 12-coefficient fit of the same data (its frame is its own pinhole)
    recommended : the simplest variant whose normalized RMS is within 10 % of the per-pixel one
    """

    camera: RaxelCamera
    variants: dict[str, VariantFit]
    camera_from_screen: np.ndarray
    pose_names: tuple[str, ...]
    predicted_rms_um: float
    seed: PinholeSeed
    recommended: str
    variant: str
    info: dict = field(default_factory=dict)
    screen: ScreenParams = field(default_factory=ScreenParams)

    def screen_points(self, S: np.ndarray, directions: np.ndarray, pose: int | np.ndarray) -> np.ndarray:
        """Camera-frame points (n, 3) mm that rays of camera-frame ``directions`` (n, 3) pass
        through when they see decoded screen points ``S`` (n, 2) (mm, declared pitch) at pose
        ``pose`` (an index into ``camera_from_screen``, or a (4, 4) camera_from_screen), through
        this calibration's screen model (glass, bow, pitch)."""
        T = self.camera_from_screen[pose] if np.ndim(pose) == 0 else np.asarray(pose, dtype=float)
        d = np.asarray(directions, dtype=float) @ T[:3, :3]  # into the screen frame
        return self.screen.points(np, np.asarray(S, dtype=float), d) @ T[:3, :3].T + T[:3, 3]

    def summary(self) -> dict:
        """JSON-friendly numbers of the calibration (per-pose RMS, variants, seed)."""
        return {
            "poses": list(self.pose_names),
            "predicted_rms_um": self.predicted_rms_um,
            "recommended": self.recommended,
            "variant": self.variant,
            "variants": {n: {"rms_um": v.rms_um, "normalized_rms": v.normalized_rms, "valid_fraction": v.valid_fraction,
                             "per_pose_rms_um": [float(x) for x in v.per_pose_rms_um]} for n, v in self.variants.items()},
            "opencv12_rms_px": self.seed.rms_px,
        } | self.info


def _chunks(n: int, size: int):
    for start in range(0, n, size):
        yield np.arange(start, min(n, start + size))


def model_points(S: np.ndarray, R: np.ndarray, t: np.ndarray, screen: ScreenParams | None, slopes) -> np.ndarray:
    """Working-frame points (K, n, 3) mm the rays of n pixels pass through when they see the
    screen points ``S`` (K, n, 2) mm at poses ``R``, ``t``, through ``screen``; ``slopes`` (n, 2)
    the rays' current ``(a, b)`` (None: along the working z; the refraction needs a direction)."""
    if screen is None or screen.is_ideal:
        return screen_points(S, R, t)
    n = S.shape[1]
    D = np.column_stack([np.zeros((n, 2)) if slopes is None else np.nan_to_num(slopes), np.ones(n)])
    d = np.einsum("kji,nj->kni", R, D)  # into each screen's frame
    return np.einsum("kij,knj->kni", R, screen.points(np, S, d)) + t[:, None, :]


def _variant(name: str, fld: Field, obs: Observations, meta: dict, with_cov: bool) -> VariantFit:
    """The variant's camera from its field. The field's covariances become the camera's, scaled
    in place (by the reduced chi-square when above 1, plus the poses' part), and its lines the
    camera's copy: the field's own arrays are not used after this."""
    w, h = obs.image_size
    valid = np.isfinite(fld.lines).all(axis=1).reshape(h, w)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_pose = np.sqrt(fld.pose_sq / fld.pose_n) * 1e3
        rms_um = float(np.sqrt(fld.pose_sq.sum() / max(fld.pose_n.sum(), 1)) * 1e3)
    s2 = fld.chi2 / max(fld.dof, 1)
    cov = None
    if with_cov:
        cov = fld.cov
        cov *= np.float32(max(s2, 1.0))
        if fld.cov_pose is not None:
            cov += fld.cov_pose
        cov = cov.reshape(h, w, 10)
    meta = dict(meta, variant=name, per_pose_rms_um=[float(x) for x in per_pose], rms_um=rms_um,
                normalized_rms=float(np.sqrt(s2)))
    camera = RaxelCamera(fld.lines.reshape(h, w, 4), valid, fld.rms.reshape(h, w), cov, meta)
    fld.lines, fld.cov, fld.cov_pose = camera.lines.reshape(-1, 4), None, None
    return VariantFit(name, camera, rms_um, float(np.sqrt(s2)), per_pose, float(valid.mean()))


def _subsample(obs: Observations, n: int, rng) -> np.ndarray:
    seen = obs.valid.reshape(obs.n_poses, -1).sum(axis=0)
    idx = np.flatnonzero(seen >= MIN_POSES)
    return idx if len(idx) <= n else np.sort(rng.choice(idx, n, replace=False))


def _robust_scale(normalized: np.ndarray, fit_dof: np.ndarray, n_obs: np.ndarray) -> float:
    r = np.abs(normalized[np.isfinite(normalized)])
    if r.size == 0:
        return 1.0
    shrink = np.sqrt(max(fit_dof.sum(), 1) / max(2 * n_obs.sum(), 1))  # residuals are smaller than the noise
    return float(max(1.4826 * np.median(r) / shrink, 1e-6))


def _model_error_rule(obs: Observations, opts: GenericOptions):
    """(observations, options, report) after the model-error rule (:func:`.observations.biased_poses`):
    the poses it names are left out (with their stage positions) unless ``keep_biased_poses``;
    the report (``info["model_error"]``) lists every pose with a model error and what was done."""
    from dataclasses import replace

    flagged = biased_poses(obs, opts.max_bias_ratio)
    report = {"rule": f"a pose whose model error (the phase-periodic bias the decoder added to sigma) exceeds "
                      f"{opts.max_bias_ratio:g}x its noise on an axis, or whose frequencies disagree with no model "
                      "error in sigma, is left out (keep_biased_poses / --keep-biased-poses keeps it)",
              "max_bias_ratio": opts.max_bias_ratio, "keep_biased_poses": opts.keep_biased_poses,
              "excluded": [] if opts.keep_biased_poses else list(flagged),
              "poses": {n: e.to_summary() | {"flagged": flagged.get(n), "excluded": n in flagged and not opts.keep_biased_poses}
                        for n, e in obs.model_errors.items() if n in obs.pose_names and (any(e.eps_rad.values()) or n in flagged)}}
    if opts.keep_biased_poses or not flagged:
        return obs, opts, report
    keep = [k for k, n in enumerate(obs.pose_names) if n not in flagged]
    if len(keep) < MIN_POSES:
        raise ValueError(f"{obs.source}: the model-error rule leaves {len(keep)} of {obs.n_poses} poses (fewer than "
                         f"{MIN_POSES}): " + "; ".join(f"{n}: {why}" for n, why in flagged.items())
                         + ". Capture with more phase shifts (8+) or a compensated display response, or keep them "
                         "(--keep-biased-poses; their error then repeats with the fringes across the rays)")
    if opts.stage_positions_mm is not None:
        _check_stage_count(obs, opts.stage_positions_mm)
        opts = replace(opts, stage_positions_mm=tuple(opts.stage_positions_mm[k] for k in keep))
    return pose_subset(obs, keep), opts, report


def _check_stage_count(obs: Observations, positions) -> None:
    if len(positions) != obs.n_poses:
        raise ValueError(f"{obs.source}: {len(positions)} stage positions for {obs.n_poses} poses "
                         f"({', '.join(obs.pose_names)}); give one position per pose, in that order")


def _check_stage(obs: Observations, positions, seed: PinholeSeed) -> float:
    """Check the stage positions against the independent planar-view seed.

    With parallel views the seed's depths are known only up to one common scale (focal length
    and distance trade off), but their changes must still be proportional to the position
    changes, with a positive factor. Returns the relative misfit; raises when the poses are not
    parallel (> 2 deg), or the positions are reversed or do not follow the poses (misfit > 15 %).
    """
    tilt = max_relative_tilt_deg(seed.planar_R)
    if tilt > 2.0:
        raise ValueError(f"{obs.source}: stage positions were given but the screen poses are not parallel (they differ "
                         f"by up to {tilt:.1f} deg): a linear stage keeps the screen's orientation; leave out the "
                         "positions to calibrate from tilted poses")
    s = np.asarray(positions, dtype=float)
    n = seed.R[0][:, 2]  # the first screen's normal (away from the viewer) in the camera frame
    dz = (seed.planar_t - seed.planar_t[0]) @ n
    ds = s - s[0]
    use = np.isfinite(dz)
    alpha = float(dz[use] @ ds[use] / (ds[use] @ ds[use]))
    misfit = float(np.sqrt(np.mean((dz[use] - alpha * ds[use]) ** 2) / max(np.mean((alpha * ds[use]) ** 2), 1e-300)))
    if alpha <= 0:
        raise ValueError(f"{obs.source}: the stage positions are reversed: the screen comes closer as the position "
                         "grows (a larger position must mean a farther screen)")
    if misfit > 0.15:
        raise ValueError(f"{obs.source}: the stage positions do not match the poses: the screen depths seen by a "
                         f"pinhole fit are not proportional to them (misfit {100 * misfit:.0f} %); check their order "
                         f"and values ({', '.join(f'{v:g}' for v in s)})")
    return misfit


def _flat_plane(obs: Observations):
    from rigs import Plane

    if obs.screen_size is None:
        raise ValueError(f"{obs.source}: the screen size is unknown: give the declared screen (GenericOptions.screen)")
    px, py = np.broadcast_to(np.asarray(obs.pitch_mm, dtype=float), (2,))
    return Plane("declared", obs.screen_size, float(px), pitch_y_mm=float(py))


def _screen_request(request, mode: str, source) -> tuple[str, ...]:
    """The screen parameters to estimate ("auto" or a tuple), refused where the poses cannot
    determine them (:data:`OBSERVABLE`)."""
    if request == "auto":
        return tuple(n for n in ("glass", "bow") if OBSERVABLE[mode][n].startswith("yes"))
    if "axis" in request and mode == "free":
        raise ValueError(f"{source}: --fit-screen axis: the stage axis is for a linear stage (--stage-positions-mm)")
    request = tuple(n for n in request if n != "axis")  # on a stage the axis is estimated unless given
    for name in request:
        why = OBSERVABLE[mode][name]
        if why.startswith("no"):
            what = "free (tilted) poses" if mode == "free" else "a linear stage (parallel poses)"
            raise ValueError(f"{source}: --fit-screen {name}: {what} cannot determine it - {why[4:]}")
    return tuple(request)


def _stage_axis(obs: Observations, opts: GenericOptions, seed: PinholeSeed, info: dict) -> np.ndarray:
    """The stage direction (3,) in the screen frame: given, or estimated (refused when the lens
    prior cannot determine it); also refuses positions that no stage geometry fits (wrong unit)."""
    if opts.stage_axis is not None:
        a = np.asarray(opts.stage_axis, dtype=float)
        info["stage_axis"] = {"axis": (a / np.linalg.norm(a)).tolist(), "estimated": False}
        return a / np.linalg.norm(a)
    est = fit_stage_axis(obs, opts.stage_positions_mm, seed, rng_seed=opts.seed)
    info["stage_axis"] = {"axis": est.axis.tolist(), "angles_deg": est.angles_deg.tolist(),
                          "angles_deg_sigma": est.sigma_deg.tolist(), "estimated": True, "lens_fit_rms_px": est.rms_px,
                          "lens_fit_rms_px_along_normal": est.rms_normal_px}
    planar = seed.planar_rms_px or 0.0
    if est.rms_px > 3 * planar + 0.2 or np.abs(est.angles_deg).max() > 10:
        raise ValueError(f"{obs.source}: the stage positions do not fit the poses: a lens fitted to the stage's 3D "
                         f"target leaves {est.rms_px:.2f} px RMS where each pose alone leaves {planar:.2f} px, with the "
                         f"stage axis {est.angles_deg[0]:+.1f}, {est.angles_deg[1]:+.1f} deg off the screen normal. Check "
                         "--stage-positions-mm: their unit is mm (not cm or m), their order the registration's pose order")
    if not (est.sigma_deg.max() <= opts.max_axis_sigma_deg):
        raise ValueError(f"{obs.source}: the stage axis cannot be determined from this lens (sigma "
                         f"{est.sigma_deg.max():.3f} deg > {opts.max_axis_sigma_deg} deg; the estimate "
                         f"{est.angles_deg[0]:+.3f}, {est.angles_deg[1]:+.3f} deg from the normal): give the measured "
                         "axis with --stage-axis AX,AY,AZ (screen frame), or add a tilted pose")
    return est.axis


def _solve_poses(S, sig, m, R, t, screen: ScreenParams, fit_screen, stage: bool, opts: GenericOptions, info: dict):
    """Poses (free) and screen parameters on the subsample, with a robust rejection round and,
    for ``fit_screen="auto"``, only the parameters the data shows to differ from the declared."""
    fixed = None if stage else 0
    scale_mm = float(np.median(np.linalg.norm(t, axis=1)))

    def lines(R, t, screen, slopes=None):
        var = residual_variance(R, sig, slopes)
        fit = fit_lines(model_points(S, R, t, screen, slopes), var, m)
        var = residual_variance(R, sig, fit.lines[:, 2:])
        return fit_lines(model_points(S, R, t, screen, fit.lines[:, 2:]), var, m), var

    def solve(R, t, screen, wanted):
        fit, var = lines(R, t, screen)
        if stage and not wanted:
            return R, t, screen, None
        D = np.column_stack([np.nan_to_num(fit.lines[:, 2:]), np.ones(len(fit.lines))])
        sol = refine_screen_poses(S, var, m & (fit.n_obs >= MIN_POSES)[None], R, t, fixed=fixed, scale_mm=scale_mm,
                                  screen=screen, directions=D, fit_screen=wanted)
        return sol.R, sol.t, (sol.screen if wanted else screen), sol

    R0, t0, declared = R, t, screen
    scale = 1.0
    for _ in range(2):  # solve, reject outliers on the subsample, solve again
        R, t, screen, sol = solve(R0 if stage else R, t0 if stage else t, declared if stage else screen, fit_screen)
        if sol is not None and fit_screen:  # refraction from the solved lines: once more from there
            R, t, screen, sol = solve(R, t, screen, fit_screen)
        fit, _ = lines(R, t, screen)
        scale = _robust_scale(fit.normalized, fit.dof, fit.n_obs)
        with np.errstate(invalid="ignore"):
            bad = (np.abs(fit.normalized) > opts.outlier_sigma * scale).any(axis=2)
        if not bad.any():
            break
        m = m & ~bad
    if opts.fit_screen == "auto" and fit_screen:
        keep = tuple(n for n in fit_screen if _significant(screen, declared, n, opts.screen_significance))
        info["screen_auto"] = {"tried": list(fit_screen), "kept": list(keep), "estimates": screen.to_summary(1.0)}
        if keep != fit_screen:
            R, t, screen, sol = solve(R, t, declared.with_values(
                **{f: getattr(screen, f) for f in ("glass_mm", "bow_mm") if f[:-3].rstrip("_") in keep}), keep)
            if sol is not None and keep:
                R, t, screen, sol = solve(R, t, screen, keep)
    if sol is not None:
        info.update(pose_steps=sol.steps, pose_cost_initial=sol.initial_cost, pose_cost=sol.cost,
                    pose_converged=sol.converged)
        # once more from the solution, for the parameters' covariance (1-2 steps)
        wanted = tuple(screen.fitted)
        fit, var = lines(R, t, screen)
        D = np.column_stack([np.nan_to_num(fit.lines[:, 2:]), np.ones(len(fit.lines))])
        sol = refine_screen_poses(S, var, m & (fit.n_obs >= MIN_POSES)[None], R, t, fixed=fixed, scale_mm=scale_mm,
                                  screen=screen, directions=D, fit_screen=wanted, covariance=True)
        R, t = sol.R, sol.t
        if wanted:
            screen = sol.screen
    return R, t, screen, scale, m, sol


def _axis_modes(opts: GenericOptions, info: dict) -> list:
    """1-sigma changes (K, 3) of the stage offsets along each estimated axis angle (working frame)."""
    ax = info.get("stage_axis") or {}
    if not ax.get("estimated"):
        return []
    th, sd = np.radians(ax["angles_deg"]), np.radians(ax["angles_deg_sigma"])
    base = stage_offsets(opts.stage_positions_mm, axis_from_angles(th))
    return [stage_offsets(opts.stage_positions_mm, axis_from_angles(th + sd[i] * np.eye(2)[i])) - base for i in (0, 1)]


def _significant(est: ScreenParams, declared: ScreenParams, name: str, nsig: float) -> bool:
    if name == "glass":
        return abs(est.glass_mm - declared.glass_mm) > nsig * est.sigma["glass"]
    if name == "bow":
        return any(abs(a - b) > nsig * s for a, b, s in zip(est.bow_mm, declared.bow_mm, est.sigma["bow"]))
    return any(abs(a - b) > nsig * s for a, b, s in zip(est.pitch_scale, declared.pitch_scale, est.sigma["pitch"]))


def _regauge(fld: Field, R, t, h: int, w: int, chunk: int):
    """Fix the gauge on the final lines of every pixel (the solve used a subsample): move the
    lines, their covariances and the poses into that frame; returns the new poses."""
    G = canonical_from_working(fld.lines.reshape(h, w, 4))
    spans = [slice(s, min(h * w, s + chunk)) for s in range(0, h * w, chunk)]
    with ThreadPoolExecutor(max_workers=_workers()) as pool:
        list(pool.map(lambda s: transform_field(fld.lines[s], fld.cov[s], G), spans))
    return G[:3, :3] @ R, t @ G[:3, :3].T + G[:3, 3], G


def _unpack(packed: np.ndarray) -> np.ndarray:
    C = np.zeros((len(packed), 4, 4))
    C[:, _TRIU[0], _TRIU[1]] = packed
    C[:, _TRIU[1], _TRIU[0]] = packed
    return C


def _mode_inputs(obs, fld: Field, idx, R, t, screen, modes: Modes):
    """What the line changes of pixels ``idx`` along the modes are computed from: points P (K, n, 3),
    variances (K, n, 2), observations used (K, n), lines (n, 4), unit covariances (n, 4, 4) and
    the modes' point changes dP (m, K, n, 3)."""
    S, sig, _ = obs.flat(idx)
    S = np.nan_to_num(S)
    L = fld.lines[idx]
    m = fld.used[:, idx] & np.isfinite(L).all(axis=1)[None]
    P = model_points(S, R, t, screen, L[:, 2:])
    var = residual_variance(R, sig, L[:, 2:])
    C = _unpack(fld.cov[idx].astype(float))
    D = np.column_stack([np.nan_to_num(L[:, 2:]), np.ones(len(idx))])
    return P, var, m, L, C, modes.point_changes(S, D)


def _mode_lines(obs, fld: Field, idx, R, t, screen, modes: Modes):
    """Line changes (m, n, 4) of pixels ``idx`` along the modes, and (6, n, 4) along rigid motions."""
    P, var, m, L, C, dP = _mode_inputs(obs, fld, idx, R, t, screen, modes)
    return line_changes(P, var, m, L, C, dP), line_changes(P, var, m, L, C, rigid_point_changes(P))


def _add_pose_covariance(fld: Field, obs, R, t, screen, modes: Modes, chunk: int, rng, stride: int = 4) -> dict:
    """Every ray's covariance gains the poses' and screen's modes minus their rigid part: computed
    exactly on every ``stride``-th pixel and where the interpolation between them is not exact
    enough (:mod:`.grid_fill`), interpolated elsewhere."""
    if modes.count == 0:
        return {"modes": 0}
    w, h = obs.image_size
    finite = np.isfinite(fld.lines).all(axis=1)
    ok = np.flatnonzero(finite)
    grid = np.sort(rng.choice(ok, min(len(ok), 4000), replace=False))
    dL, dR = _mode_lines(obs, fld, grid, R, t, screen, modes)
    X = lateral(dR).T  # (n * 4, 6)
    xi = np.linalg.lstsq(X, lateral(dL).T, rcond=None)[0]  # (6, m)
    fld.cov_pose = np.zeros_like(fld.cov)
    step = max(1000, int(chunk * 12 / max(modes.count * obs.n_poses, 1)))  # (m, K, n, 3) stays ~ chunk * 36 floats

    def work(idx):  # chunks of one size (the point tangents compile once; the last is padded)
        n = len(idx)
        idx = np.concatenate([idx, np.full(step - n, idx[-1])]) if n < step else idx
        return idx[:n], mode_covariance(*_mode_inputs(obs, fld, idx, R, t, screen, modes), xi)[:n]

    def exact(idx):
        idx = idx[finite[idx]]
        with ThreadPoolExecutor(max_workers=_workers()) as pool:
            for sub, C in pool.map(work, (idx[s:s + step] for s in range(0, len(idx), step))):
                fld.cov_pose[sub] = C
        return len(idx)

    n_exact = exact(grid_pixels(h, w, stride))
    n_exact += exact(fill_from_grid(fld.cov_pose, finite, fld.used, h, w, stride))
    C = fld.cov_pose[ok]
    x_sigma = np.sqrt(np.maximum(packed_lateral_variances(C, 600)[0], 0))
    return {"modes": modes.count, "x_sigma_um_at_600mm_median": float(np.median(x_sigma) * 1e3),
            "exact_fraction": n_exact / max(len(ok), 1), "grid_stride_px": stride}


def _central_poses(obs, per_pixel: Field, sub, R, t, stage: bool, screen):
    """The central variant's poses (free poses only) and one centre, re-solved on the subsample
    from the per-pixel lines; returns the solution and the poses with the centre as origin."""
    S, sig, m = obs.flat(sub)
    m &= per_pixel.used[:, sub]
    m &= (m.sum(axis=0) >= MIN_POSES)[None]
    var = residual_variance(R, sig, per_pixel.lines[sub, 2:])
    D = np.column_stack([np.nan_to_num(per_pixel.lines[sub, 2:]), np.ones(len(sub))])
    sol = refine_screen_poses(np.nan_to_num(S), var, m, R, t, fixed=None if stage else 0, central=True,
                              centre0=np.zeros(3), scale_mm=float(np.median(np.linalg.norm(t, axis=1))),
                              screen=screen, directions=D)
    return sol, sol.t - sol.centre[None]


def _smooth_weights(per_pixel: Field, t) -> tuple[np.ndarray, np.ndarray]:
    """The smooth fit's weights (H*W,): each line's precision at the poses' median depth (from its
    unit-weight covariance, before :func:`_variant` scales it), and the pixels weighted (good)."""
    z = float(np.median(t[:, 2]))
    C = per_pixel.cov  # packed float32; only 6 of its columns are needed
    var_x, var_y = packed_lateral_variances(C, z)
    var = var_x.astype(float) + var_y
    good = np.isfinite(per_pixel.lines).all(axis=1) & (var > 0)
    return np.where(good, 1.0 / np.where(good, var, 1.0), 0.0), good


class _SmoothFit(NamedTuple):
    """The smooth variant before scoring: lines (H*W, 4), NaN where fewer than MIN_POSES poses see
    the pixel; cov (H*W, 10) float32, the line fit's part of the covariance (unit weight, as the
    per-pixel field's); cov_pose, the poses' part (the per-pixel field's: smoothing does not
    average it out); good (H*W,) the pixels weighted; knot spacing px."""

    lines: np.ndarray
    cov: np.ndarray
    cov_pose: np.ndarray | None
    good: np.ndarray
    knots: float


def _smooth_fit(obs, per_pixel: Field, weights, good, knots: float) -> _SmoothFit:
    """A B-spline surface per line parameter through the per-pixel lines, and its covariance.

    The surface at a pixel averages the lines around it: its variance is the per-pixel line's
    times ``r = w var`` (w the pixel's weight, var the surface's variance from
    :func:`.smooth.fit_bspline_field_with_variance`; about 1e-3 at the default knots), so its
    line-fit covariance is ``r`` times the per-pixel one (the same shape, assumed to vary slowly
    over a knot cell). A pixel without a per-pixel line takes the nearest one's covariance shape.
    With more coefficients than the variance can be formed for, ``r = 1`` (the per-pixel
    covariance: larger than the surface's, never smaller)."""
    from scipy.ndimage import distance_transform_edt

    w, h = obs.image_size
    spline, var = fit_bspline_field_with_variance(per_pixel.lines.reshape(h, w, 4), weights.reshape(h, w),
                                                  knot_spacing_px=knots)
    seen = (obs.valid.sum(axis=0) >= MIN_POSES).ravel()
    lines = spline.evaluate_grid().reshape(-1, 4)
    lines[~seen] = np.nan
    ratio = np.ones(h * w, np.float32) if var is None else (var.ravel() * weights).astype(np.float32)
    cov, cov_pose = per_pixel.cov * ratio[:, None], per_pixel.cov_pose  # the per-pixel field's arrays stay as they are
    missing = seen & ~good
    if missing.any() and good.any():  # the nearest weighted pixel's covariance, scaled by the surface's variance
        _, (iy, ix) = distance_transform_edt(~good.reshape(h, w), return_indices=True)
        near = (iy * w + ix).ravel()[missing]
        r = 1.0 if var is None else (var.ravel()[missing] * weights[near]).astype(np.float32)[:, None]
        cov[missing] = per_pixel.cov[near] * r
        if cov_pose is not None:
            cov_pose = cov_pose.copy()
            cov_pose[missing] = cov_pose[near]
    return _SmoothFit(lines, cov, cov_pose, good, knots)


def _central_and_smooth(obs, per_pixel: Field, sub, R, t, stage: bool, scale, opts, meta, progress, screen,
                        wanted, smooth: _SmoothFit | None) -> tuple[dict, dict]:
    """The central variant (every pixel's direction through one centre, which becomes the
    camera-frame origin) and the smooth one (a B-spline field, scored against the per-pixel
    fit's inlier observations), in one pass over the image; returns the variants and info."""
    fit = score = None
    out, info = {}, {}
    if "central" in wanted:
        sol, t_c = _central_poses(obs, per_pixel, sub, R, t, stage, screen)
        info["central_pose_steps"] = sol.steps
        fit = {"R": sol.R, "t": t_c, "screen": screen, "scale": scale, "outlier_sigma": opts.outlier_sigma,
               "centre": np.zeros(3), "with_used": False}
    if smooth is not None:
        score = {"R": R, "t": t, "screen": screen, "lines": smooth.lines, "masks": per_pixel.used, "good": smooth.good}
        info["knot_spacing_px"] = smooth.knots
    central, scored = fit_and_score(obs, fit, score, chunk=opts.chunk_pixels, progress=progress)
    per_pixel.used = None
    if central is not None:
        poses = np.repeat(np.eye(4)[None], len(t_c), axis=0)
        poses[:, :3, :3], poses[:, :3, 3] = sol.R, t_c
        out["central"] = _variant("central", central, obs, dict(meta, centre_in_per_pixel_frame_mm=sol.centre.tolist(),
                                                                 camera_from_screen=poses.tolist()), True)
    if scored is not None:
        scored.cov, scored.cov_pose = smooth.cov, smooth.cov_pose
        out["smooth"] = _variant("smooth", scored, obs, dict(meta, knot_spacing_px=smooth.knots), True)
    return out, info


class _Start(NamedTuple):
    """Where the pose solve starts: the pinhole seed, the poses R (K, 3, 3), t (K, 3) mm, and the
    stage offsets (K, 3) mm (None: free poses)."""

    seed: PinholeSeed
    R: np.ndarray
    t: np.ndarray
    stage: np.ndarray | None


def _start(obs: Observations, opts: GenericOptions, info: dict) -> _Start:
    """The pinhole seed and the starting poses: the seed's (free poses, refused when parallel) or
    the stage's (checked against the seed, the axis given or estimated)."""
    K = obs.n_poses
    if opts.stage_positions_mm is None:
        seed = pinhole_seed(obs, seed=opts.seed)
        if not np.isfinite(seed.R).all():
            raise ValueError(f"{obs.source}: the pinhole seed could not place every pose (too few valid pixels in some)")
        tilt = max_relative_tilt_deg(seed.R)
        info["max_relative_tilt_deg"] = tilt
        if tilt < opts.min_tilt_deg:
            raise ValueError(f"{obs.source}: the screen poses are parallel (largest relative tilt {tilt:.1f} deg < "
                             f"{opts.min_tilt_deg} deg): their poses cannot be estimated from the rays. Give the stage "
                             "positions (--stage-positions-mm) or record tilted poses")
        return _Start(seed, seed.R, seed.t, None)
    _check_stage_count(obs, opts.stage_positions_mm)
    seed = pinhole_seed(obs, stage_offsets_mm=stage_offsets(opts.stage_positions_mm, (0.0, 0.0, 1.0)), seed=opts.seed)
    info["stage_misfit"] = _check_stage(obs, opts.stage_positions_mm, seed)
    stage = stage_offsets(opts.stage_positions_mm, _stage_axis(obs, opts, seed, info))
    return _Start(seed, np.repeat(np.eye(3)[None], K, axis=0), stage.copy(), stage)


def _grid_gauge(obs: Observations, R, t, screen: ScreenParams):
    """The camera frame from the rays of a coarse grid (about 20 000 pixels): the (4, 4)
    canonical_from_working and the poses R, t moved into it."""
    w, h = obs.image_size
    step = max(1, int(np.sqrt(w * h / 20000)))
    grid = np.arange(0, h, step)[:, None] * w + np.arange(0, w, step)[None, :]
    Sg, sg, mg = obs.flat(grid.ravel())
    Sg = np.nan_to_num(Sg)
    fg = fit_lines(model_points(Sg, R, t, screen, None), residual_variance(R, sg, None), mg)
    fg = fit_lines(model_points(Sg, R, t, screen, fg.lines[:, 2:]), residual_variance(R, sg, fg.lines[:, 2:]), mg)
    G = canonical_from_working(fg.lines.reshape(grid.shape + (4,)))
    return G, G[:3, :3] @ R, t @ G[:3, :3].T + G[:3, 3]


def _progress_bar(progress, stage_name: str, total: int):
    """A tick(n) callback that reports ``progress(stage_name, done, total)`` (None without progress)."""
    if progress is None:
        return None
    done = [0]

    def tick(n):
        done[0] += n
        progress(stage_name, done[0], total)
    return tick


def _metadata(obs: Observations, opts: GenericOptions, stage, info: dict, screen: ScreenParams) -> dict:
    """The metadata every variant's camera carries."""
    return {"registration": obs.source, "registration_sha256": obs.digest, "pitch_mm": obs.pitch_mm,
            "poses": list(obs.pose_names),
            "stage_positions_mm": None if stage is None else list(map(float, opts.stage_positions_mm)),
            "stage_axis": info.get("stage_axis", {}).get("axis") if stage is not None else None,
            "screen": screen.to_summary(obs.pitch_mm),
            "options": {"outlier_sigma": opts.outlier_sigma, "pose_pixels": opts.pose_pixels},
            "gauge": "origin at the rays' least-squares centre, z the mean viewing direction, x along image rows"}


def _recommend(variants: dict) -> str:
    """The simplest variant whose normalized RMS is within 10 % of the per-pixel one."""
    base = variants["per-pixel"].normalized_rms
    return next(n for n in ("central", "smooth", "per-pixel") if n in variants and variants[n].normalized_rms <= 1.1 * base)


def calibrate_generic(obs: Observations, options: GenericOptions = GenericOptions(),
                      progress: Callable[[str, int, int], None] | None = None) -> GenericCalibration:
    """Calibrate the raxel model of one camera from its :class:`Observations`.

    ``progress(stage, done, total)`` is called as the full-image passes advance (pixels).
    Raises ``ValueError`` for parallel free poses, mismatched stage positions or unusable data.
    """
    obs, opts, model_error = _model_error_rule(obs, options)
    rng = np.random.default_rng(opts.seed)
    w, h = obs.image_size
    screen = opts.screen if opts.screen is not None else ScreenParams.from_plane(_flat_plane(obs))
    fit_screen = _screen_request(opts.fit_screen, "free" if opts.stage_positions_mm is None else "stage", obs.source)
    info: dict = {"model_error": model_error}
    start = _start(obs, opts, info)
    stage = start.stage
    sub = _subsample(obs, opts.pose_pixels, rng)
    S, sig, m = obs.flat(sub)
    R, t, screen, scale, m, pose_sol = _solve_poses(np.nan_to_num(S), sig, m, start.R, start.t, screen, fit_screen,
                                                    stage is not None, opts, info)
    axis_modes = _axis_modes(opts, info)
    info["noise_scale"] = scale
    G, R, t = _grid_gauge(obs, R, t, screen)

    meta = _metadata(obs, opts, stage, info, screen)
    per_pixel = fit_field(obs, R, t, scale=scale, outlier_sigma=opts.outlier_sigma, chunk=opts.chunk_pixels,
                          progress=_progress_bar(progress, "per-pixel rays", w * h), screen=screen)
    R, t, G2 = _regauge(per_pixel, R, t, h, w, opts.chunk_pixels)
    wanted = set(VARIANTS) if opts.variant == "recommended" else set(opts.compare) | {opts.variant}
    smooth_weights = _smooth_weights(per_pixel, t) if "smooth" in wanted else None
    info["pose_uncertainty"] = _add_pose_covariance(per_pixel, obs, R, t, screen,
                                                    Modes(pose_sol, G2[:3, :3] @ G[:3, :3], axis_modes), opts.chunk_pixels, rng,
                                                    opts.pose_covariance_stride)
    cam_from_screen = np.repeat(np.eye(4)[None], obs.n_poses, axis=0)
    cam_from_screen[:, :3, :3], cam_from_screen[:, :3, 3] = R, t
    meta["camera_from_screen"] = cam_from_screen.tolist()
    pred, n_obs = per_pixel.pred, per_pixel.n
    smooth = None
    if "smooth" in wanted:  # before the per-pixel variant takes (and scales) the field's covariance
        smooth = _smooth_fit(obs, per_pixel, *smooth_weights, opts.knot_spacing_px or max(8.0, w / 40.0))
    del smooth_weights
    variants = {"per-pixel": _variant("per-pixel", per_pixel, obs, meta, True)}
    if wanted & {"central", "smooth"}:
        names = " and ".join(v for v in ("central", "smooth") if v in wanted)
        more, more_info = _central_and_smooth(obs, per_pixel, sub, R, t, stage is not None, scale, opts, meta,
                                              _progress_bar(progress, f"{names} rays", w * h), screen, wanted,
                                              smooth)
        variants |= more
        info |= more_info
    del per_pixel, smooth

    predicted = float(np.sqrt(pred / max(n_obs, 1)) * 1e3)
    info["screen"] = screen.to_summary(obs.pitch_mm)
    recommended = _recommend(variants)
    variant = recommended if opts.variant == "recommended" else opts.variant
    return GenericCalibration(variants[variant].camera, variants, cam_from_screen, obs.pose_names, predicted,
                              start.seed, recommended, variant, info, screen)
