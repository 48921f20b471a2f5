"""Cross-validation of a generic (raxel) calibration: does the non-central ray field predict
screen poses it was not fitted to, and do two disjoint halves of the poses agree?

Steps (:func:`cross_validate`):

1. Folds. The poses are dealt into ``folds`` groups (pose k into fold k mod F). For each fold the
   per-pixel model is calibrated on the other poses (:func:`calibrate_generic`, no variants); each
   held-out pose's rigid ``camera_from_screen`` is then re-solved from its own data with the
   fold's rays fixed (Gauss-Newton on 6 parameters, seeded by the full calibration's pose carried
   into the fold's frame). Its residuals from the fixed lines are normalised by the sigma the
   model predicts: the decoder's sigma propagated into the lateral residual (as
   :func:`.lines.residual_variance` does) plus the fold's ray covariance at the point's depth.
   ``normalised_rms = sqrt(chi2 / (n_residuals - 6 per held-out pose))`` is ~1 when the model is
   right. Observations beyond 5 robust sigmas of the held-out residuals are left out (gross
   decoding errors; the robust sigma grows with a model error, so a systematic error is kept).
2. Halves. Even and odd poses are calibrated separately; their rays are compared at the working
   distance (the point of the first half's ray at z = ``working_distance_mm``, to the second
   half's ray after the best rigid alignment, :func:`.evaluate.align_rays`), beside what their
   covariances predict: ``sqrt(tr C_a + tr C_b)``, the RMS distance of two independent rays with
   these lateral covariances at that depth.
3. Model-error signatures. The held-out residual field is fitted against the change of the
   predicted held-out residuals when one screen parameter (cover-glass thickness; bow x and y;
   pitch scale x and y) is perturbed - through the whole fold (the training poses re-solved to
   first order - free poses only: a linear stage's are known -, their lines refitted, the held-out
   pose re-solved: what the calibration would
   absorb is projected out; the training poses' first-order response drops the directions of
   their normal matrix below 1e-7 of its largest eigenvalue: the gauge). The parameter whose
   signature explains the largest fraction of the held-out (normalised) residual sum of squares
   is the match, if that fraction is at least :data:`MATCH_FRACTION`; the least-squares
   coefficient is the estimate of how far the calibration's screen value is off.

Verdict (:data:`NOISE_RMS`, :data:`NOISE_DIFF`): "noise-limited" when ``normalised_rms <=
NOISE_RMS`` and the halves' difference normalised by its prediction (RMS over the pixels of
diff / predicted) ``<= NOISE_DIFF``; otherwise "model error of N um", N the held-out RMS
point-to-ray distance beyond the predicted noise, at the screens.

Every screen observation becomes a 3D point through :meth:`GenericCalibration.screen_points`
(the calibration's screen model), so the same code serves an estimated screen.
All work runs on a pixel subsample: a regular grid of about ``pixels`` pixels (the observations
of every ``stride``-th row and column, itself an image that :func:`calibrate_generic` takes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from rigs.ray_alignment import point_to_ray_distances, rigid_fit
from rigs.transforms import make_transform, rotate_vectors, rotvec_to_matrix, transform_points

from .estimate import GenericCalibration, GenericOptions, calibrate_generic
from .evaluate import align_rays
from .lines import fit_lines, residual_variance
from .observations import MIN_POSES, Observations, pose_subset
from .screen_model import ScreenParams

__all__ = ["CrossValidation", "cross_validate", "pose_subset", "strided", "default_folds", "describe_estimate",
           "write_plots", "PLOTS",
           "NOISE_RMS", "NOISE_DIFF", "MATCH_FRACTION", "SIGNATURES"]

#: noise-limited: held-out normalised RMS at most this
NOISE_RMS = 1.2
#: noise-limited: the halves' difference, normalised by what their covariances predict, at most this
NOISE_DIFF = 1.5
#: a screen parameter is named as the match when its signature explains at least this fraction
#: of the held-out (normalised) residual sum of squares
MATCH_FRACTION = 0.5
#: screen parameter -> (ScreenParams fields perturbed, step of each)
SIGNATURES = {"glass": (("glass_mm",), 0.5), "bow": (("bow_mm.0", "bow_mm.1"), 0.2),
              "pitch": (("pitch_scale.0", "pitch_scale.1"), 1e-3)}


def describe_estimate(name: str, value) -> str:
    """Human text of a signature estimate: ``glass 0.91 mm``, ``bow (0.40, 0.20) mm``, ``pitch scale (...)``."""
    if name == "glass":
        return f"glass {value:+.3f} mm"
    if name == "bow":
        return f"bow ({value[0]:+.3f}, {value[1]:+.3f}) mm"
    return f"pitch scale ({value[0]:+.2e}, {value[1]:+.2e})"


def default_folds(n_poses: int, requested: int | None = None) -> int:
    """Folds of ``--cross-validate``: None = 5 when there are >= 6 poses (else 0, off); K -> min(K, poses)."""
    if requested is None:
        return min(5, n_poses) if n_poses >= 6 else 0
    return max(0, min(int(requested), n_poses))


def strided(obs: Observations, stride: int) -> Observations:
    """The observations of every ``stride``-th pixel row and column (an image of its own)."""
    s = int(stride)
    return replace(obs, screen_mm=obs.screen_mm[:, ::s, ::s], sigma_mm=obs.sigma_mm[:, ::s, ::s],
                   valid=obs.valid[:, ::s, ::s])


@dataclass(frozen=True)
class CrossValidation:
    """Result of :func:`cross_validate`.

    normalised_rms : held-out sqrt(chi2 / dof), 1 = the model predicts unseen poses to the noise
    n_residuals : held-out residuals used (2 per observation); ``dof`` = n_residuals - 6 per pose
    held_out_rms_um, predicted_rms_um : held-out RMS point-to-ray distance and its prediction, um
    model_error_um : sqrt(max(held-out MS - predicted MS, 0)), um
    diff_um, predicted_um : (h, w) halves' difference at the working distance and its prediction,
        um, on the ``stride`` grid (NaN where either half has no ray)
    diff_normalised : sqrt(mean((diff / predicted)^2)) over the grid
    residual_map : (h, w) RMS of each pixel's held-out normalised residuals
    sigma_um : (H, W) predicted ray sigma of the full calibration at the working distance
        (per axis, as :meth:`rigs.RaxelCamera.ray_sigma_at`), um; None without covariances
    fractions : {screen parameter: fraction of the held-out residual sum of squares (normalised)
        that its signature explains}
    estimates : {screen parameter: the value (change from the calibration's screen) that fits best}
    """

    folds: int
    working_distance_mm: float
    stride: int
    normalised_rms: float
    n_residuals: int
    dof: int
    held_out_rms_um: float
    predicted_rms_um: float
    model_error_um: float
    diff_um: np.ndarray
    predicted_um: np.ndarray
    diff_normalised: float
    residual_map: np.ndarray
    sigma_um: np.ndarray | None
    fractions: dict
    estimates: dict
    verdict: str
    match: str
    seconds_per_fold: float
    rejected_fraction: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def noise_limited(self) -> bool:
        return self.verdict == "noise-limited"

    def summary(self) -> dict:
        """The ``cross_validation`` block of ``summary.json``."""
        d = self.diff_um[np.isfinite(self.diff_um)]
        p = self.predicted_um[np.isfinite(self.predicted_um)]
        stat = lambda v, f: float(f(v)) if v.size else None  # noqa: E731
        return {"folds": self.folds, "normalised_rms": self.normalised_rms, "diff_um_median": stat(d, np.median),
                "diff_um_p95": stat(d, lambda v: np.percentile(v, 95)), "predicted_um_median": stat(p, np.median),
                "verdict": self.verdict, "match": self.match,
                "diff_normalised": self.diff_normalised, "model_error_um": self.model_error_um,
                "held_out_rms_um": self.held_out_rms_um, "predicted_rms_um": self.predicted_rms_um,
                "n_residuals": self.n_residuals, "rejected_fraction": self.rejected_fraction,
                "working_distance_mm": self.working_distance_mm, "stride_px": self.stride,
                "match_fractions": dict(self.fractions), "match_estimates": dict(self.estimates),
                "seconds_per_fold": self.seconds_per_fold, "rules": {
                    "noise_limited": f"normalised_rms <= {NOISE_RMS} and diff_normalised <= {NOISE_DIFF}",
                    "match": f"the screen parameter whose signature explains the largest fraction of the held-out "
                             f"residual sum of squares, if >= {MATCH_FRACTION}"}}


# --- geometry helpers -------------------------------------------------------------------------


def _dirs(L):
    d = np.column_stack([L[:, 2], L[:, 3], np.ones(len(L))])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _ray_var(C, z):
    """(n, 2) lateral variances (x, y) of lines with covariances C (n, 4, 4) at depths z (n,)."""
    vx = C[:, 0, 0] + 2 * z * C[:, 0, 2] + z * z * C[:, 2, 2]
    vy = C[:, 1, 1] + 2 * z * C[:, 1, 3] + z * z * C[:, 3, 3]
    return np.column_stack([vx, vy])


def _unpack(packed):
    """(n, 4, 4) from packed (n, 10) upper triangles."""
    iu = np.triu_indices(4)
    C = np.zeros((len(packed), 4, 4))
    C[:, iu[0], iu[1]] = packed
    C[:, iu[1], iu[0]] = packed
    return C


def _model(cal: GenericCalibration):
    """(n, 4) lines and (n, 4, 4) covariances of every pixel of a calibration's per-pixel field."""
    cam = cal.variants["per-pixel"].camera
    w, h = cam.image_size
    L = cam.lines.reshape(-1, 4).astype(float).copy()
    L[~cam.valid.ravel()] = np.nan
    cov = cam.covariance
    C = np.zeros((w * h, 4, 4)) if cov is None else _unpack(cov.reshape(-1, 10).astype(float))
    return L, np.nan_to_num(C)


def _frame_from_full(fold: GenericCalibration, full_poses, keep, extent):
    """fold_from_full (4, 4) from the screens both calibrations placed (their corners)."""
    (x0, y0), (x1, y1) = extent
    corners = np.array([[x0, y0, 0, 1], [x1, y0, 0, 1], [x0, y1, 0, 1], [x1, y1, 0, 1]], float)
    A = np.concatenate([(fold.camera_from_screen[i] @ corners.T).T[:, :3] for i in range(len(keep))])
    B = np.concatenate([(full_poses[k] @ corners.T).T[:, :3] for k in keep])
    return rigid_fit(B, A)


def _skew(x):
    z = np.zeros(len(x))
    return np.stack([z, -x[:, 2], x[:, 1], x[:, 2], z, -x[:, 0], -x[:, 1], x[:, 0], z], 1).reshape(-1, 3, 3)


# --- one held-out pose ------------------------------------------------------------------------


def _residuals(cal, T, L, C, S, sig):
    """Lateral residuals (n, 2) mm of the points of screen observations S (n, 2) at pose T from
    lines L (n, 4), their predicted variances (n, 2) and the points (n, 3)."""
    P = cal.screen_points(S, _dirs(L), T)
    r = np.column_stack([P[:, 0] - L[:, 0] - L[:, 2] * P[:, 2], P[:, 1] - L[:, 1] - L[:, 3] * P[:, 2]])
    var = residual_variance(T[None, :3, :3], sig[None], L[:, 2:])[0] + _ray_var(C, P[:, 2])
    return r, var, P


def _pose_jacobian(P, L, c, scale):
    """(n, 2, 6) d(lateral residual)/d(rotation about c (scaled by ``scale``), translation)."""
    dP = np.concatenate([-_skew(P - c) / scale, np.broadcast_to(np.eye(3), (len(P), 3, 3))], axis=2)  # (n, 3, 6)
    jx = dP[:, 0] - L[:, 2:3] * dP[:, 2]
    jy = dP[:, 1] - L[:, 3:4] * dP[:, 2]
    return np.stack([jx, jy], axis=1)


def _step(T, x, c, scale):
    Rw = rotvec_to_matrix(x[:3] / scale)
    return make_transform(Rw, c + x[3:] - Rw @ c) @ T


def _solve_pose(cal, T, L, C, S, sig, m, outlier_sigma=5.0, iterations=30):
    """Re-solve the rigid pose T of one held-out screen with the lines fixed (Gauss-Newton,
    weights from the predicted variances, then robust rejection); returns (T, mask).

    Hand-written on purpose (docs/ARCHITECTURE.md, Optimisers): the weights and the refracted
    screen points are re-evaluated at every iterate (iteratively reweighted), which a library
    least-squares solver would either differentiate through (a different estimator) or need this
    loop around."""
    m = m.copy()
    scale = float(np.linalg.norm(T[:3, 3])) or 1.0
    for rnd in range(3):
        for _ in range(iterations):
            r, var, P = _residuals(cal, T, L[m], C[m], S[m], sig[m])
            s = 1.0 / np.sqrt(var)
            c = P.mean(axis=0)
            J = (_pose_jacobian(P, L[m], c, scale) * s[..., None]).reshape(-1, 6)
            x = np.linalg.solve(J.T @ J, -J.T @ (r * s).ravel())
            T = _step(T, x, c, scale)
            if np.max(np.abs(x)) < 1e-9:
                break
        r, var, _ = _residuals(cal, T, L, C, S, sig)
        with np.errstate(invalid="ignore"):
            z = np.abs(r / np.sqrt(var))
            robust = np.median(z[m]) / 0.6745  # the median of |N(0, 1)| is 0.6745
            bad = m & (z > outlier_sigma * max(robust, 1.0)).any(axis=1)
        if not bad.any():
            break
        m &= ~bad
    return T, m


# --- screen-parameter signatures ------------------------------------------------------------


def _with_geometry(screen: ScreenParams, geometry: ScreenParams) -> ScreenParams:
    """``screen`` with the centre and half size of ``geometry`` when it has none of its own."""
    if tuple(screen.half_size_mm) != (1.0, 1.0):
        return screen
    return screen.with_values(centre_mm=geometry.centre_mm, half_size_mm=geometry.half_size_mm)


def _perturbed(screen: ScreenParams, name: str, delta: float) -> ScreenParams:
    base, _, i = name.partition(".")
    if not i:
        return screen.with_values(**{base: getattr(screen, base) + delta})
    v = list(getattr(screen, base))
    v[int(i)] += delta
    return screen.with_values(**{base: tuple(v)})


def _on_lines(cal, T, L, S0, iterations: int = 4):
    """(n, 2) screen observations (mm, declared pitch) that rays on lines L (n, 4) would give at
    pose T through ``cal``'s screen model: the noise-free counterpart of S0 (the start)."""
    R, t = T[:3, :3], T[:3, 3]
    o = (np.column_stack([L[:, :2], np.zeros(len(L))]) - t) @ R  # the lines in the screen frame
    d = _dirs(L) @ R
    S = np.array(S0, dtype=float)
    scale = np.asarray(cal.screen.pitch_scale, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        for _ in range(iterations):
            Q = cal.screen.points(np, S, d)
            X = o + ((Q[:, 2] - o[:, 2]) / d[:, 2])[:, None] * d  # the line's point at Q's depth
            S = S + (X - Q)[:, :2] / scale
    return np.nan_to_num(S)


def _signatures(fold, sel, Ts_train, S_tr, sig_tr, m_tr, held, free_poses: bool = True):
    """Signature columns of every screen parameter in the held-out residuals of one fold, on
    the pixels ``sel`` (indices into the grid).

    held : list of (T, L, C, S, sig, m) per held-out pose (the fold's lines and covariances, the
        pose's observations and the mask of those used, over the grid)
    Returns ({parameter: (n_res, p) columns}, (n_res,) normalised residuals) over the used
    observations of the held-out poses at ``sel``.
    """
    L0, _ = _model(fold)
    L0 = L0[sel]
    sig_tr, m_tr = sig_tr[:, sel], m_tr[:, sel]
    held = [(T, L[sel], C[sel], S[sel], sig[sel], m[sel]) for T, L, C, S, sig, m in held]
    r = []
    for T, L, C, S, sig, m in held:  # the data: residuals of the observations
        rb, var, _ = _residuals(fold, T, L[m], C[m], S[m], sig[m])
        r.append((rb / np.sqrt(var)).ravel())
    # the signatures are changes of the *predicted* residuals: of noise-free observations on the
    # fold's lines (else a parameter that the fold absorbs entirely, as the pitch on a linear
    # stage, would show the residuals themselves, scaled, as its signature)
    S_tr = np.stack([_on_lines(fold, Ts_train[k], np.nan_to_num(L0), S_tr[k, sel]) for k in range(len(Ts_train))])
    held = [(T, L, C, _on_lines(fold, T, L, S), sig, m) for T, L, C, S, sig, m in held]
    n = len(sel)
    good = np.isfinite(L0).all(axis=1)
    d_tr = _dirs(np.nan_to_num(L0))
    var_tr = residual_variance(Ts_train[:, :3, :3], sig_tr, np.nan_to_num(L0[:, 2:]))
    m_tr = m_tr & good[None]
    K = len(Ts_train)
    scale = float(np.median(np.linalg.norm(Ts_train[:, :3, 3], axis=1)))

    def train(screen, dx):
        """Training points at poses moved by dx (K, 6) through ``screen``; normalised residuals and lines."""
        c = replace(fold, screen=screen)
        P = np.empty((K, n, 3))
        for k in range(K):
            T = Ts_train[k]
            cen = T[:3, 3]
            P[k] = c.screen_points(S_tr[k], d_tr, _step(T, dx[k], cen, scale))
        f = fit_lines(P, var_tr, m_tr)
        return np.where(m_tr[..., None], np.nan_to_num(f.normalized), 0.0).ravel(), f.lines

    zero = np.zeros((K, 6))
    r0, _ = train(fold.screen, zero)
    h = 1e-3
    Jp = np.zeros((r0.size, 6 * K))
    for j in range(6 * K if free_poses else 0):  # a linear stage's poses are known: they do not respond
        dx = zero.copy()
        dx.flat[j] = h
        Jp[:, j] = (train(fold.screen, dx)[0] - r0) / h
    # the 6 gauge directions (all poses moved together) are null up to the finite differences'
    # error (~1e-10 of the largest eigenvalue); the weakest real direction is ~1e-3: cut at 1e-7
    Jp_pinv = np.linalg.pinv(Jp.T @ Jp, rcond=1e-7, hermitian=True) if free_poses else np.zeros((6 * K, 6 * K))
    out = {}
    for pname, (fields, step) in SIGNATURES.items():
        cols = []
        for f in fields:
            scr = _perturbed(fold.screen, f, step)
            rt, _ = train(scr, zero)
            dposes = -(Jp_pinv @ (Jp.T @ (rt - r0))).reshape(K, 6)
            _, L1 = train(scr, dposes)
            L1 = np.nan_to_num(L1)
            cp = replace(fold, screen=scr)
            col = []
            for T, L, C, S, sig, m in held:
                r_b, var, P = _residuals(fold, T, L[m], C[m], S[m], sig[m])
                r_p, _, _ = _residuals(cp, T, L1[m], C[m], S[m], sig[m])
                s = 1.0 / np.sqrt(var)
                dr = ((r_p - r_b) * s).ravel()
                J = (_pose_jacobian(P, L[m], P.mean(axis=0), scale) * s[..., None]).reshape(-1, 6)
                dr = dr - J @ np.linalg.solve(J.T @ J, J.T @ dr)
                col.append(dr / step)
            cols.append(np.concatenate(col))
        out[pname] = np.column_stack(cols)
    return out, np.concatenate(r)


# --- the whole study ----------------------------------------------------------------------------


def _calibrate(obs_s: Observations, keep, options: GenericOptions) -> GenericCalibration:
    sub = pose_subset(obs_s, keep)
    opts = replace(options, compare=(), variant="per-pixel")
    if options.stage_positions_mm is not None:
        opts = replace(opts, stage_positions_mm=tuple(options.stage_positions_mm[k] for k in keep))
    return calibrate_generic(sub, opts)


def _screen_extent(obs: Observations):
    S = obs.screen_mm[:, ::4, ::4].reshape(-1, 2)
    S = S[np.isfinite(S).all(axis=1)]
    return (S.min(axis=0), S.max(axis=0))


def _halves(obs_s, options, z_w):
    """Even and odd poses calibrated apart: (diff_um, predicted_um) on the grid."""
    K = obs_s.n_poses
    a = _calibrate(obs_s, list(range(0, K, 2)), options)
    b = _calibrate(obs_s, list(range(1, K, 2)), options)
    La, Ca = _model(a)
    Lb, Cb = _model(b)
    ok = np.isfinite(La).all(axis=1) & np.isfinite(Lb).all(axis=1)
    Xa = np.column_stack([La[ok, 0] + La[ok, 2] * z_w, La[ok, 1] + La[ok, 3] * z_w, np.full(ok.sum(), z_w)])
    ob = np.column_stack([Lb[ok, :2], np.zeros(ok.sum())])
    T = align_rays(Xa, ob, _dirs(Lb[ok]), truth_directions=_dirs(La[ok]))
    dist = point_to_ray_distances(transform_points(T, ob), rotate_vectors(T, _dirs(Lb[ok])), Xa)
    zb = ((Xa - T[:3, 3]) @ T[:3, :3])[:, 2]  # the point's depth in the second half's frame
    pred = np.sqrt(_ray_var(Ca[ok], np.full(ok.sum(), z_w)).sum(axis=1) + _ray_var(Cb[ok], zb).sum(axis=1))
    diff = np.full(len(La), np.nan)
    diff[ok] = dist * 1e3
    predicted = np.full(len(La), np.nan)
    predicted[ok] = pred * 1e3
    return diff, predicted


def _sigma_map(result: GenericCalibration, z_w):
    cov = result.variants["per-pixel"].camera.covariance
    if cov is None:
        return None
    C = cov.astype(float)
    vx = C[..., 0] + 2 * z_w * C[..., 2] + z_w * z_w * C[..., 7]
    vy = C[..., 4] + 2 * z_w * C[..., 6] + z_w * z_w * C[..., 9]
    s = np.sqrt(np.maximum((vx + vy) / 2, 0)) * 1e3
    s[~result.variants["per-pixel"].camera.valid] = np.nan
    return s


def cross_validate(obs: Observations, result: GenericCalibration, options: GenericOptions = GenericOptions(), *,
                   folds: int = 5, working_distance_mm: float = 600.0, pixels: int = 20000,
                   signature_pixels: int = 3000, screen: ScreenParams | None = None,
                   progress=None) -> CrossValidation:
    """Cross-validate the per-pixel raxel field of ``result`` (calibrated from ``obs`` with ``options``).

    folds : K >= 2 folds over the poses (pose k in fold k mod K; at most one per pose)
    working_distance_mm : depth at which the halves' rays are compared
    pixels : about this many pixels (a regular grid) are used
    signature_pixels : the screen-parameter signatures are fitted on this many of them (random)
    screen : the screen geometry (centre, half size) that the bow signature is defined on
        (default: ``result.screen`` when it has a size, else the extent of the observations);
        only its shape matters for the match
    progress : optional ``progress(stage, done, total)``

    Raises ``ValueError`` for fewer than 4 poses or fewer than 2 folds; a fold whose calibration
    fails (e.g. its poses are too few or parallel) raises with the fold named.
    """
    K = obs.n_poses
    folds = min(int(folds), K)
    if folds < 2 or K < 4:
        raise ValueError(f"{obs.source}: cross-validation needs at least 2 folds and 4 poses (got {folds} folds, {K} poses)")
    if not working_distance_mm > 0:
        raise ValueError(f"working distance must be > 0 mm, got {working_distance_mm}")
    w, h = obs.image_size
    stride = max(1, int(np.floor(np.sqrt(w * h / max(pixels, 1)))))
    obs_s = strided(obs, stride)
    n = obs_s.valid[0].size
    ext = _screen_extent(obs)
    if screen is None:
        c, hs = (ext[0] + ext[1]) / 2, (ext[1] - ext[0]) / 2
        screen = _with_geometry(result.screen, ScreenParams(centre_mm=tuple(map(float, c)), half_size_mm=tuple(map(float, hs))))
    sel = np.sort(np.random.default_rng(options.seed).choice(n, min(n, signature_pixels), replace=False))
    S_all, sig_all, m_all = obs_s.flat(np.arange(n))
    S_all = np.nan_to_num(S_all)
    sig_all = np.where(m_all[..., None], sig_all, 1.0)

    chi2 = 0.0
    n_res = dof = 0
    sq = pv = 0.0
    n_used = n_valid = 0
    res_sq = np.zeros(n)
    res_n = np.zeros(n)
    r_all, sig_cols = [], {p: [] for p in SIGNATURES}
    times = []
    total = folds + 1
    for f in range(folds):
        t0 = time.perf_counter()
        out = [k for k in range(K) if k % folds == f]
        keep = [k for k in range(K) if k % folds != f]
        try:
            fold = _calibrate(obs_s, keep, options)
        except ValueError as err:
            raise ValueError(f"cross-validation fold {f + 1} (poses {', '.join(obs.pose_names[k] for k in out)} held out): "
                             f"{err}") from None
        fold = replace(fold, screen=_with_geometry(fold.screen, screen))
        L, C = _model(fold)
        G = _frame_from_full(fold, result.camera_from_screen, keep, ext)
        held = []
        for k in out:
            m = m_all[k] & np.isfinite(L).all(axis=1)
            n_valid += int(m.sum())
            if m.sum() < 50:
                continue
            T, m = _solve_pose(fold, G @ result.camera_from_screen[k], np.nan_to_num(L), C, S_all[k], sig_all[k], m)
            r, var, _ = _residuals(fold, T, np.nan_to_num(L[m]), C[m], S_all[k][m], sig_all[k][m])
            rn = r / np.sqrt(var)
            chi2 += float((rn ** 2).sum())
            n_res += rn.size
            dof += rn.size - 6
            sq += float((r ** 2).sum())
            pv += float(var.sum())
            n_used += int(m.sum())
            idx = np.flatnonzero(m)
            res_sq[idx] += (rn ** 2).sum(axis=1)
            res_n[idx] += 2
            held.append((T, np.nan_to_num(L), C, S_all[k], sig_all[k], m))
        if held:
            sigs, r_sel = _signatures(fold, sel, fold.camera_from_screen, S_all[keep], sig_all[keep], m_all[keep], held,
                                      free_poses=options.stage_positions_mm is None)
            for p, cols in sigs.items():
                sig_cols[p].append(cols)
            r_all.append(r_sel)
        times.append(time.perf_counter() - t0)
        if progress:
            progress("cross-validation", f + 1, total)
    if dof <= 0:
        raise ValueError(f"{obs.source}: cross-validation found no held-out residuals")

    diff, predicted = _halves(obs_s, options, float(working_distance_mm))
    if progress:
        progress("cross-validation", total, total)
    hs, ws = obs_s.valid.shape[1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = diff / predicted
        diff_norm = float(np.sqrt(np.nanmean(ratio ** 2)))
        res_map = np.where(res_n > 0, np.sqrt(res_sq / res_n), np.nan).reshape(hs, ws)
    nrms = float(np.sqrt(chi2 / dof))
    n_obs = max(n_used, 1)
    held_rms = float(np.sqrt(sq / n_obs)) * 1e3
    pred_rms = float(np.sqrt(pv / n_obs)) * 1e3
    model_err = float(np.sqrt(max(sq - pv, 0.0) / n_obs)) * 1e3

    # signatures: which screen parameter explains the held-out residuals
    r = np.concatenate(r_all)
    fractions, estimates = {}, {}
    for p, cols in sig_cols.items():
        A = np.concatenate(cols)
        coef = np.linalg.lstsq(A, r, rcond=None)[0]
        fractions[p] = float(np.sum((A @ coef) ** 2) / max(float(r @ r), 1e-300))
        # the residuals of a model whose parameter is short by x are -x times the signature
        estimates[p] = [-float(c) for c in coef] if len(coef) > 1 else -float(coef[0])
    best = max(fractions, key=fractions.get)
    match = best if fractions[best] >= MATCH_FRACTION else "none"
    noise = nrms <= NOISE_RMS and diff_norm <= NOISE_DIFF
    verdict = "noise-limited" if noise else f"model error of {model_err:.1f} um"
    return CrossValidation(folds, float(working_distance_mm), stride, nrms, n_res, dof, held_rms, pred_rms, model_err,
                           diff.reshape(hs, ws), predicted.reshape(hs, ws), diff_norm, res_map,
                           _sigma_map(result, float(working_distance_mm)), fractions, estimates, verdict,
                           "none" if noise else match, float(np.mean(times)),
                           1.0 - n_used / max(n_valid, 1))


#: the PNG maps :func:`write_plots` writes
PLOTS = ("crossval_halves_diff.png", "crossval_sigma.png", "crossval_residuals.png")


def write_plots(cv: CrossValidation, folder) -> tuple[str, ...]:
    """The cross-validation maps in ``folder``: the halves' difference (um), the full calibration's
    predicted ray sigma at the working distance (um) and the held-out normalised residual RMS."""
    from pathlib import Path

    from .plots import plot_grid_map

    folder = Path(folder)
    s = cv.summary()
    z = f"{cv.working_distance_mm:g} mm"
    plot_grid_map(cv.diff_um, cv.stride, folder / PLOTS[0],
                  f"even vs odd poses calibrated apart: ray difference at {z} after rigid alignment\n"
                  f"median {s['diff_um_median']:.2f} um, p95 {s['diff_um_p95']:.2f} um\npredicted median "
                  f"{s['predicted_um_median']:.2f} um (RMS of difference / predicted {cv.diff_normalised:.2f})",
                  "difference (um)", "magma")
    sigma = cv.sigma_um if cv.sigma_um is not None else np.full_like(cv.diff_um, np.nan)
    plot_grid_map(sigma, 1 if cv.sigma_um is not None else cv.stride, folder / PLOTS[1],
                  f"predicted ray sigma (per axis) of the calibration at {z}", "sigma (um)")
    plot_grid_map(cv.residual_map, cv.stride, folder / PLOTS[2],
                  f"held-out poses ({cv.folds} folds): RMS normalised residual per pixel\n"
                  f"normalised RMS {cv.normalised_rms:.3f}; {cv.verdict}"
                  + (f", best match {cv.match}" if cv.match != "none" else ""), "RMS residual / predicted sigma",
                  "viridis", vmax=max(2.0, float(np.nanpercentile(cv.residual_map, 99))) if np.isfinite(cv.residual_map).any() else 2.0)
    return PLOTS
