"""Whole-image passes of the generic calibration: every pixel's line, or its residuals from a
given line, one compiled call per chunk of pixels.

Each call reads the observations of its chunk where they lie (float32 screen points and sigmas,
the validity flags), forms each pixel's points through the screen model and its residual
variances in the loop, fits (:mod:`.lines`' per-pixel kernels), rejects outlier observations and
refits, and writes the pixel's line, packed covariance (float32), RMS and used observations into
the field's arrays, with the chunk's sums (chi-square, its dof, the predicted squared distance,
the observations; per pose the squared distances and counts). No (K, n) array of points,
variances or residuals is built.

The rounds are those of the per-chunk numpy composition they replace (``fit_round`` with the
slopes of the round before, until no observation of the chunk is an outlier, at most 4 rejection
rounds and a last fit), chunk for chunk, so the lines are the same to rounding; the test
``tests/test_calib_generic_field.py`` holds that composition and compares.

:func:`fit_field` fits the lines (free, or through a centre: the central variant);
:func:`fixed_field` scores given lines (the smooth variant). Both run their chunks on all cores
(the kernels release the GIL) and may run together in one pass (:func:`fit_and_score`).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numba import njit

from .lines import _fit_pixel, _pixel_variance, _residuals_pixel, _usable
from .observations import MIN_POSES, Observations
from .screen_model import ScreenParams

__all__ = ["Field", "fit_field", "fixed_field", "fit_and_score", "screen_args"]

#: upper triangle of a 4 x 4 covariance, in the packed order of the camera files
_TRIU = np.triu_indices(4)
#: rounds of outlier rejection before the last fit
_REJECTION_ROUNDS = 4


class Field:
    """A full-image fit, filled chunk by chunk.

    lines : (H*W, 4) float64, NaN where not kept; cov : (H*W, 10) float32 packed unit-weight
    covariances (None for fixed lines); rms : (H*W,) float32 mm; used : (K, H*W) bool, the
    observations of the kept pixels' fits (None unless asked for); chi2, dof, pred (mm^2), n :
    sums over the kept pixels; pose_sq (K,) mm^2 and pose_n (K,): squared distances and
    observations per pose; cov_pose : (H*W, 10) float32, the poses' and screen's part (set later)
    """

    def __init__(self, n_pixels: int, k: int, *, with_cov: bool = True, with_used: bool = True, lines=None):
        self.lines = np.full((n_pixels, 4), np.nan) if lines is None else lines
        self.cov = np.full((n_pixels, 10), np.nan, np.float32) if with_cov else None
        self.rms = np.full(n_pixels, np.nan, np.float32)
        self.used = np.zeros((k, n_pixels), bool) if with_used else None
        self.chi2 = self.dof = self.pred = self.n = 0.0
        self.pose_sq = np.zeros(k)
        self.pose_n = np.zeros(k)
        self.cov_pose = None

    def add(self, sums: np.ndarray) -> None:
        """Add a chunk's sums (4 + 2K,): chi2, dof, pred, n, pose_sq (K), pose_n (K)."""
        k = len(self.pose_sq)
        self.chi2 += sums[0]
        self.dof += sums[1]
        self.pred += sums[2]
        self.n += sums[3]
        self.pose_sq += sums[4:4 + k]
        self.pose_n += sums[4 + k:]


def screen_args(screen: ScreenParams | None) -> np.ndarray:
    """The screen model as the kernels take it: (12,) ideal, pitch x, y, glass, index, bow x, y,
    centre x, y, half size x, y (the last four in declared mm), flat (no glass, no bow)."""
    if screen is None:
        return np.array([1.0, 1, 1, 0, 1, 0, 0, 0, 0, 1, 1, 1])
    flat = screen.glass_mm == 0 and tuple(screen.bow_mm) == (0.0, 0.0)
    return np.array([float(screen.is_ideal), *screen.pitch_scale, screen.glass_mm, screen.glass_index, *screen.bow_mm,
                     *screen.centre_mm, *screen.half_size_mm, float(flat)], dtype=float)


@njit(cache=True, nogil=True, error_model="numpy")
def _finite_or(x, big):
    """numpy.nan_to_num of one value (NaN: 0, +-inf: +-big)."""
    if math.isnan(x):
        return 0.0
    if math.isinf(x):
        return big if x > 0 else -big
    return x


@njit(cache=True, nogil=True, error_model="numpy")
def _load(S, sig, i, Sb, sb):
    """One pixel's screen points Sb (K, 2) (NaN as 0) and sigmas sb (K, 2), in float64."""
    big = np.finfo(np.float64).max
    for k in range(S.shape[0]):
        for j in range(2):
            Sb[k, j] = _finite_or(np.float64(S[k, i, j]), big)
            sb[k, j] = np.float64(sig[k, i, j])


@njit(cache=True, nogil=True, error_model="numpy")
def _points(Sb, R, t, scr, a, b, P):
    """Working-frame points P (K, 3) mm of one pixel's screen points Sb (K, 2) at poses R, t,
    through the screen ``scr`` (:func:`screen_args`) along the ray's slopes (a, b) (as
    ``estimate.model_points``, refraction through ``rigs.screen_optics.apparent_points``)."""
    K = Sb.shape[0]
    for k in range(K):
        if scr[0] != 0.0:
            q0, q1, q2 = Sb[k, 0], Sb[k, 1], 0.0
        else:
            X, Y = Sb[k, 0] * scr[1], Sb[k, 1] * scr[2]
            if scr[11] != 0.0:
                q0, q1, q2 = X, Y, 0.0
            else:
                # the ray's direction in the screen frame: R^T (a, b, 1), normalised
                dx = R[k, 0, 0] * a + R[k, 1, 0] * b + R[k, 2, 0]
                dy = R[k, 0, 1] * a + R[k, 1, 1] * b + R[k, 2, 1]
                dz = R[k, 0, 2] * a + R[k, 1, 2] * b + R[k, 2, 2]
                dn = math.sqrt(dx * dx + dy * dy + dz * dz)
                dx, dy, dz = dx / dn, dy / dn, dz / dn
                glass, index, bx, by = scr[3], scr[4], scr[5], scr[6]
                hx, hy = scr[9] * scr[1], scr[10] * scr[2]
                u = (X - scr[7] * scr[1]) / hx
                v = (Y - scr[8] * scr[2]) / hy
                sag = -(bx * u * u + by * v * v)
                gx = -2.0 * bx * u / hx
                gy = -2.0 * by * v / hy
                nn = math.sqrt(1.0 + gx * gx + gy * gy)
                nx, ny, nz = -gx / nn, -gy / nn, 1.0 / nn
                c = dx * nx + dy * ny + dz * nz
                ct = math.sqrt(1.0 - (1.0 - c * c) / (index * index))
                f = ct - c / index
                s = glass / ct
                q0 = X - s * (dx / index + f * nx)
                q1 = Y - s * (dy / index + f * ny)
                q2 = sag - s * (dz / index + f * nz)
        for r in range(3):
            P[k, r] = R[k, r, 0] * q0 + R[k, r, 1] * q1 + (R[k, r, 2] * q2 + t[k, r])


@njit(cache=True, nogil=True, error_model="numpy")
def _keep(i, m, P, var, C, line, chi2, n_obs, dof, accept, min_obs, dist, lines, cov, rms, used, keep_used, sums):
    """Write pixel i's results where kept (chi2 within ``accept`` per dof, enough observations),
    NaN where not, and add its sums; returns whether it was kept."""
    K = m.shape[0]
    ok = n_obs >= min_obs and chi2 <= accept * max(dof, 1)
    if ok:
        d2s = 0.0
        vs = 0.0
        nk = 0
        for k in range(K):
            if m[k, i]:
                d2 = dist[k] * dist[k]
                d2s += d2
                vs += var[k, 0] + var[k, 1]
                nk += 1
                sums[4 + k] += d2
                sums[4 + K + k] += 1.0
        for j in range(4):
            lines[i, j] = line[j]
        if cov.shape[0] > 0:
            p = 0
            for r in range(4):
                for c in range(r, 4):
                    cov[i, p] = np.float32(C[r, c])
                    p += 1
        rms[i] = np.float32(math.sqrt(d2s / nk))
        sums[0] += chi2
        sums[1] += dof
        sums[2] += vs * dof / max(2 * nk, 1)
        sums[3] += nk
    else:
        for j in range(4):
            lines[i, j] = np.nan
        for p in range(cov.shape[1] if cov.shape[0] > 0 else 0):
            cov[i, p] = np.nan
        rms[i] = np.nan
    if keep_used:
        for k in range(K):
            used[k, i] = m[k, i] and ok
    return ok


@njit(cache=True, nogil=True, error_model="numpy")
def _robust_kernel(S, sig, valid, R, t, scr, centre, central, threshold, accept, min_obs,
                   lines, cov, rms, used, keep_used, sums):
    """Lines of a chunk of n pixels: S, sig (K, n, 2) mm, valid (K, n); results into lines (n, 4),
    cov (n, 10) float32, rms (n,) float32, used (K, n) (if keep_used), sums (4 + 2K,)."""
    K, n = valid.shape
    m = np.empty((K, n), np.bool_)
    for k in range(K):
        for i in range(n):
            m[k, i] = valid[k, i]
    slopes = np.zeros((n, 2))   # the last fit's slopes (the variances' and, next round, the points')
    pslopes = np.zeros((n, 2))  # the slopes the points are formed along (refraction)
    Sb, sb = np.empty((K, 2)), np.empty((K, 2))
    P, var = np.empty((K, 3)), np.empty((K, 3))
    mu = np.empty(K, np.bool_)
    line, C = np.empty(4), np.empty((4, 4))
    normalized, dist = np.empty((K, 2)), np.empty(K)
    ideal = scr[0] != 0.0 or scr[11] != 0.0
    for rnd in range(_REJECTION_ROUNDS + 2):
        # rnd 0: a first fit for the slopes; 1..4: fit, reject; 5 (still rejecting): the last fit
        for j in range(len(sums)):
            sums[j] = 0.0
        outliers = False
        for i in range(n):
            a, b = slopes[i, 0], slopes[i, 1]
            a = a if math.isfinite(a) else 0.0
            b = b if math.isfinite(b) else 0.0
            if 1 <= rnd <= _REJECTION_ROUNDS and not ideal:
                pslopes[i, 0], pslopes[i, 1] = a, b
            _load(S, sig, i, Sb, sb)
            _points(Sb, R, t, scr, pslopes[i, 0], pslopes[i, 1], P)
            _pixel_variance(R, sb, a, b, var)
            n_obs = _usable(P, var, m[:, i], mu)
            _fit_pixel(P, var, mu, centre, central, line, C)
            if n_obs < min_obs:
                for j in range(4):
                    line[j] = np.nan
                    for q in range(4):
                        C[j, q] = np.nan
            slopes[i, 0], slopes[i, 1] = line[2], line[3]
            if rnd == 0:
                continue
            chi2 = _residuals_pixel(P, var, mu, line, normalized, dist)
            dof = max(2 * n_obs - (2 if central else 4), 0)
            _keep(i, m, P, var, C, line, chi2, n_obs, dof, accept, min_obs, dist, lines, cov, rms, used,
                  keep_used, sums)
            if rnd <= _REJECTION_ROUNDS:
                for k in range(K):
                    if m[k, i] and (abs(normalized[k, 0]) > threshold or abs(normalized[k, 1]) > threshold):
                        m[k, i] = False
                        outliers = True
        if rnd >= 1 and not outliers:
            break


@njit(cache=True, nogil=True, error_model="numpy")
def _fixed_kernel(S, sig, valid, R, t, scr, masks, good, min_obs, lines, rms, sums):
    """Residuals of a chunk's given lines (n, 4) (set to NaN where not kept): observations used
    where valid and (masks (K, n) or not good (n,)); rms, sums as :func:`_robust_kernel`."""
    K, n = valid.shape
    m = np.empty((K, n), np.bool_)
    Sb, sb = np.empty((K, 2)), np.empty((K, 2))
    P, var = np.empty((K, 3)), np.empty((K, 3))
    normalized, dist = np.empty((K, 2)), np.empty(K)
    line, C = np.empty(4), np.empty((0, 0))
    cov, used = np.empty((0, 10), np.float32), np.empty((0, 0), np.bool_)
    for i in range(n):
        finite = True
        for j in range(4):
            line[j] = lines[i, j]
            finite = finite and math.isfinite(line[j])
        a = line[2] if math.isfinite(line[2]) else 0.0
        b = line[3] if math.isfinite(line[3]) else 0.0
        _load(S, sig, i, Sb, sb)
        _points(Sb, R, t, scr, a, b, P)
        _pixel_variance(R, sb, a, b, var)
        n_obs = 0
        for k in range(K):
            m[k, i] = valid[k, i] and (masks[k, i] or not good[i]) and finite
            n_obs += m[k, i]
        chi2 = _residuals_pixel(P, var, m[:, i], line, normalized, dist)
        _keep(i, m, P, var, C, line, chi2, n_obs, 2 * n_obs, np.inf, min_obs, dist, lines, cov, rms, used, False, sums)


def _workers() -> int:
    """Threads of the full-image passes (the kernels release the GIL)."""
    return max(1, min(4, os.cpu_count() or 1))


def _flat(obs: Observations):
    """The observations as (K, H*W, 2) screen points, sigmas and (K, H*W) flags (views)."""
    k = obs.n_poses
    return obs.screen_mm.reshape(k, -1, 2), obs.sigma_mm.reshape(k, -1, 2), obs.valid.reshape(k, -1)


class _Pass:
    """What one chunk of :func:`fit_and_score` computes: a fit and/or a scoring of given lines."""

    def __init__(self, obs: Observations, fit: dict | None, score: dict | None):
        self.S, self.sig, self.valid = _flat(obs)
        self.k = obs.n_poses
        self.fit, self.score = fit, score

    def __call__(self, span):
        start, stop = span
        s = slice(start, stop)
        S, sig, valid = self.S[:, s], self.sig[:, s], self.valid[:, s]
        out = []
        if self.fit is not None:
            f, fld = self.fit, self.fit["field"]
            sums = np.zeros(4 + 2 * self.k)
            _robust_kernel(S, sig, valid, f["R"], f["t"], f["screen"], f["centre"], f["central"], f["threshold"],
                           f["accept"], MIN_POSES, fld.lines[s], fld.cov[s], fld.rms[s],
                           fld.used[:, s] if fld.used is not None else np.empty((0, 0), bool), fld.used is not None, sums)
            out.append(sums)
        if self.score is not None:
            f, fld = self.score, self.score["field"]
            sums = np.zeros(4 + 2 * self.k)
            _fixed_kernel(S, sig, valid, f["R"], f["t"], f["screen"], f["masks"][:, s], f["good"][s], MIN_POSES,
                          fld.lines[s], fld.rms[s], sums)
            out.append(sums)
        return stop - start, out


def fit_and_score(obs: Observations, fit: dict | None = None, score: dict | None = None, *, chunk: int,
                  progress=None) -> tuple[Field | None, Field | None]:
    """One pass over the image: the lines of ``fit`` and the residuals of ``score``, chunk by chunk.

    fit : {R (K, 3, 3), t (K, 3) mm, screen, scale, outlier_sigma, centre (3,) mm or None,
        with_used} (see :func:`fit_field`); score : {R, t, screen, lines (H*W, 4), masks (K, H*W),
        good (H*W,)} (see :func:`fixed_field`). Returns their :class:`Field` (None where not asked).
    """
    w, h = obs.image_size
    n, k = w * h, obs.n_poses
    fit_field_ = score_field = None
    if fit is not None:
        fit_field_ = Field(n, k, with_used=fit.get("with_used", True))
        centre = fit.get("centre")
        fit = {"field": fit_field_, "R": np.ascontiguousarray(fit["R"], dtype=float),
               "t": np.ascontiguousarray(fit["t"], dtype=float), "screen": screen_args(fit.get("screen")),
               "centre": np.zeros(3) if centre is None else np.asarray(centre, dtype=float).reshape(3),
               "central": centre is not None, "threshold": float(fit["outlier_sigma"] * fit["scale"]),
               "accept": float((3 * fit["scale"]) ** 2)}
    if score is not None:
        lines = score["lines"]
        if lines.dtype != np.float64 or not lines.flags.c_contiguous:
            raise ValueError("the lines to score must be a C-contiguous float64 (H*W, 4) array (scored in place)")
        score_field = Field(n, k, with_cov=False, with_used=False, lines=lines)
        score = {"field": score_field, "R": np.ascontiguousarray(score["R"], dtype=float),
                 "t": np.ascontiguousarray(score["t"], dtype=float), "screen": screen_args(score.get("screen")),
                 "masks": score["masks"], "good": score["good"]}
    work = _Pass(obs, fit, score)
    spans = [(s, min(n, s + chunk)) for s in range(0, n, chunk)]
    with ThreadPoolExecutor(max_workers=_workers()) as pool:
        for count, sums in pool.map(work, spans):
            for fld, s in zip([f for f in (fit_field_, score_field) if f is not None], sums):
                fld.add(s)
            if progress:
                progress(count)
    return fit_field_, score_field


def fit_field(obs: Observations, R, t, *, scale: float, outlier_sigma: float, chunk: int, centre=None,
              screen: ScreenParams | None = None, with_used: bool = True, progress=None) -> Field:
    """Every pixel's line over the whole image, outlier observations (normalized residual beyond
    ``outlier_sigma * scale``) rejected and refitted chunk by chunk, pixels whose chi-square
    exceeds ``(3 scale)^2`` per dof dropped.

    R (K, 3, 3), t (K, 3) mm: the poses (working frame); centre (3,) mm: every line through it
    (central variant); with_used: keep the used observations (K, H*W)."""
    fld, _ = fit_and_score(obs, {"R": R, "t": t, "screen": screen, "scale": scale, "outlier_sigma": outlier_sigma,
                                 "centre": centre, "with_used": with_used}, chunk=chunk, progress=progress)
    return fld


def fixed_field(obs: Observations, R, t, lines: np.ndarray, masks: np.ndarray, good: np.ndarray, *, chunk: int,
                screen: ScreenParams | None = None, progress=None) -> Field:
    """Residuals of given ``lines`` (H*W, 4) (float64; those not kept are set to NaN in place):
    observations used where valid and ``masks`` (K, H*W), or everywhere for pixels not ``good`` (H*W,)."""
    _, fld = fit_and_score(obs, score={"R": R, "t": t, "screen": screen, "lines": lines, "masks": masks, "good": good},
                           chunk=chunk, progress=progress)
    return fld
