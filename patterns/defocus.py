"""Defocus: the disk (pillbox) PSF's MTF, the blur radius measured modulations imply, and which
fringe periods survive a given blur.

A lens focused away from the screen blurs it with a disk of radius ``r`` camera pixels
(geometric optics). A fringe of ``nu`` cycles per camera pixel keeps the fraction
``M(r nu) = 2 J1(2 pi r nu) / (2 pi r nu)`` of its contrast: 1 at ``nu = 0``, zero first at
``r nu = FIRST_ZERO`` (a fringe period of ``r / FIRST_ZERO = 1.64 r`` camera pixels), negative
beyond (the contrast inverted: the fringe's phase flips by pi, |M| <= 0.13). The decoder measures
``|M|`` per period as the modulation B of that period over that of the coarsest one of the axis
(:attr:`patterns.PoseDecoding.modulation_ratio`); the fringe frequency in camera pixels is the
local gradient of the decoded phase, ``nu = |grad phi| / 2 pi`` (it depends on the pose and the
magnification, so it is measured per pixel).

Other losses of contrast that grow with the fringe frequency - the camera pixel's aperture, the
lens's own MTF, the display's pixel shape - are not modelled: the fitted radius includes them (a
sharp simulated capture with 5 % less contrast in its 8 px fringes reads 0.76 px; docs/PATTERNS.md, *Defocus*).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["FIRST_ZERO", "MIN_MODULATION", "DEAD_MODULATION", "disk_mtf", "fit_blur_radius", "phase_frequency", "PlanRow", "plan"]

#: r nu at the first zero of the disk MTF (j_1,1 / 2 pi): a fringe period of 1.64 r camera px
FIRST_ZERO = 3.8317059702075125 / (2 * math.pi)
#: modulation (relative to the coarse fringes) below which a period counts as lost to blur:
#: its phase noise is more than 2x that of a sharp capture (``raxel decode`` warns, the plan says
#: "weak" below it)
MIN_MODULATION = 0.5
#: below this fraction a period is extinguished (phase noise > 10x; the plan says "dead")
DEAD_MODULATION = 0.1


def disk_mtf(x) -> np.ndarray:
    """The MTF of a disk PSF at ``x = r nu`` (radius x cycles per pixel): ``2 J1(2 pi x) / (2 pi x)``
    (signed: negative between the first and second zeros, i.e. the contrast inverted)."""
    from scipy.special import j1

    # j1(z) = z / 2 - z^3 / 16 + ...: at z = 1e-300 the quotient is 1 to rounding (<= 1 exactly)
    z = np.maximum(2 * np.pi * np.abs(np.asarray(x, dtype=np.float64)), 1e-300)
    return np.minimum(2 * j1(z) / z, 1.0)


def fit_blur_radius(blocks, max_pixels: int = 1000) -> float:
    """The disk radius (camera px) that best explains measured modulation ratios.

    blocks : one ``(ratio, nu, nu_ref)`` per axis - ratio (F, n): the measured B of F periods over
        the reference period's B at n pixels; nu (F, n): those periods' fringe frequencies, cycles
        per camera px; nu_ref (n,): the reference period's (the coarsest of the axis)

    Minimises the sum over the axes and periods of the squared median (over the pixels) of
    ``ratio - |M(r nu)| / |M(r nu_ref)|`` (medians: robust to the odd pixel; per pixel: nu varies
    over a tilted view; at most ``max_pixels`` per axis, evenly spread) on a grid of 46 radii up to
    3 first zeros of the finest fringe, then refined by golden section. NaN
    without data. Beyond the first zero |M| is no longer monotonic, so a radius beyond it is only
    as unique as the ratios of the coarser periods make it.
    """
    data = []
    for ratio, nu, nu_ref in blocks:
        ratio, nu = np.atleast_2d(np.asarray(ratio, np.float64)), np.atleast_2d(np.asarray(nu, np.float64))
        nu_ref = np.asarray(nu_ref, np.float64)
        ok = np.all(np.isfinite(ratio) & np.isfinite(nu), axis=0) & np.isfinite(nu_ref)
        if ratio.shape[0] == 0 or np.count_nonzero(ok) < 10:
            continue
        idx = np.flatnonzero(ok)
        idx = idx[np.linspace(0, idx.size - 1, min(max_pixels, idx.size)).astype(int)]
        data.append((ratio[:, idx], nu[:, idx], nu_ref[idx]))
    if not data:
        return math.nan

    def loss(r):
        total = 0.0
        for ratio, nu, nu_ref in data:
            model = np.abs(disk_mtf(r * nu)) / np.maximum(np.abs(disk_mtf(r * nu_ref)), 1e-6)
            total += float(np.sum(np.median(ratio - model, axis=1) ** 2))
        return total


    finest = max(float(np.median(nu.max(axis=0))) for _, nu, _ in data)
    grid = np.linspace(0, 3 * FIRST_ZERO / max(finest, 1e-9), 46)
    values = [loss(r) for r in grid]
    k = int(np.argmin(values))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    g = (math.sqrt(5) - 1) / 2
    for _ in range(22):   # golden section on the bracket (to 3e-5 of it)
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        if loss(a) < loss(b):
            hi = b
        else:
            lo = a
    return 0.5 * (lo + hi)


def phase_frequency(theta: np.ndarray, rows: np.ndarray, step: int = 2) -> np.ndarray:
    """(len(rows), W) fringe frequency, cycles per camera px, of a wrapped phase map theta (H, W)
    at the given rows: ``|grad theta| / 2 pi`` from central differences over +-``step`` px,
    wrapped to (-pi, pi] (right for fringes longer than 4 ``step`` px); NaN within ``step`` of the
    image border."""
    h, w = theta.shape
    out = np.full((len(rows), w), np.nan)
    inner = (rows >= step) & (rows < h - step)
    if w <= 2 * step or not inner.any():
        return out
    r = rows[inner]
    t, above, below = (theta[i].astype(np.float64) for i in (r, r + step, r - step))   # these rows only
    du = np.angle(np.exp(1j * (t[:, 2 * step:] - t[:, :-2 * step])))
    dv = np.angle(np.exp(1j * (above[:, step:-step] - below[:, step:-step])))
    out[np.flatnonzero(inner), step:-step] = np.hypot(du, dv) / (2 * step * 2 * np.pi)
    return out


class PlanRow(tuple):
    """(axis, periods, screen px per fringe, camera px per fringe, modulation |M|, status)."""

    __slots__ = ()

    def __new__(cls, axis, periods, screen_px, camera_px, modulation, status):
        return tuple.__new__(cls, (axis, periods, screen_px, camera_px, modulation, status))

    axis = property(lambda self: self[0])
    periods = property(lambda self: self[1])
    screen_px = property(lambda self: self[2])
    camera_px = property(lambda self: self[3])
    modulation = property(lambda self: self[4])
    status = property(lambda self: self[5])


def plan(screen_size, periods, blur_radius_px: float, camera_px_per_screen_px: float, axes=("x", "y")) -> list[PlanRow]:
    """Which periods survive a disk blur of ``blur_radius_px`` camera px when one screen pixel
    spans ``camera_px_per_screen_px`` camera px (the magnification at the screen).

    Per axis and period (counted over the screen's extent on that axis): the fringe in screen and
    camera pixels, the signed modulation ``M(r / fringe_camera_px)`` and a status: "ok" (|M| >=
    ``MIN_MODULATION``), "weak" (``DEAD_MODULATION`` <= M < ``MIN_MODULATION``: more than 2x the
    phase noise), "dead" (M < ``DEAD_MODULATION`` before the first zero: extinguished) or
    "inverted" (between the MTF's first and second zeros: the contrast flips and the phase is off
    by pi, whatever |M| is - the decode's frequencies then disagree by half a fringe).
    """
    if not (math.isfinite(blur_radius_px) and blur_radius_px >= 0):
        raise ValueError(f"blur radius must be a finite number of camera px >= 0, got {blur_radius_px}")
    if not (math.isfinite(camera_px_per_screen_px) and camera_px_per_screen_px > 0):
        raise ValueError(f"camera px per screen px must be > 0, got {camera_px_per_screen_px}")
    rows = []
    for axis in axes:
        extent = screen_size["xy".index(axis)]
        for p in sorted(periods):
            screen_px = extent / p
            camera_px = screen_px * camera_px_per_screen_px
            x = blur_radius_px / camera_px
            m = float(disk_mtf(x))
            if x >= FIRST_ZERO:   # past the second zero (r nu = 1.117) the lobes are >= 0 again, |M| < 0.07
                status = "inverted" if m < 0 else "dead"
            elif m < DEAD_MODULATION:
                status = "dead"
            elif m < MIN_MODULATION:
                status = "weak"
            else:
                status = "ok"
            rows.append(PlanRow(axis, float(p), screen_px, camera_px, m, status))
    return rows
