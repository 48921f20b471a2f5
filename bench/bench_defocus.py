"""Defocus: what a disk (pillbox) blur does to the phase-shift decode, per period.

The scene of ``tests/test_patterns_defocus.py`` (and of the fusion table): cam1 of the built-in rig
at 1/8 resolution (507 x 380), the half-size full-HD monitor (960 x 540) at 300 mm tilted by
15 / 20 degrees, 12-bit Poisson-Gaussian sensor, frames compensated for gamma 2.2, periods
1,4,16,64 x 8 shifts, each axis's periods counted over its own extent (so y's fringes are finer).
The blur is ``Sensor(defocus_radius_px=r)`` (a pillbox PSF applied before the noise).

Per radius, axis and period:

* ``fringe``: the median fringe period in camera px (from the true screen coordinates' gradient);
* ``ratio``: the median per-pixel modulation B of noise-free captures, blurred over sharp, the
  closed-form disk MTF ``2 J1(2 pi r nu) / (2 pi r nu)`` (median over the same pixels, nu from the
  true gradient) and the transfer function of the simulator's discrete kernel at the same
  frequency vectors (what was applied; it is no disk below ~1 px radius); ``reported``: the decoder's ``modulation_ratio`` (against the coarsest period,
  noisy captures) over the sharp decode's;
* ``phase bias``: the noise-free phase, blurred against sharp, as screen px (median, and the 95th
  percentile of its magnitude), and that percentile in units of the period's own sigma
  (``sqrt(2 / N) sigma_I / B lam / 2 pi`` with the blurred B);

per radius and axis: the fused coordinate's median sigma, its median error and the rms of its
bias over the pixels (two noise realisations e1, e2: ``var((e1 + e2) / 2) - var((e1 - e2) / 2)``,
the noise removed) over that sigma, the valid fraction,
the decoder's ``blur_radius_px``, and the correlation of the decoded-coordinate errors between
pixels 1, 2 and 4 px apart (mean of the row and column neighbours): ``noise`` from two noise
realisations ((e1 - e2): the bias cancels), ``total`` from one (e1 = decoded - truth). Pixels
within 10 camera px of the screen's or the image's border are left out (the blur mixes the bezel in
there; at the image border the simulator's blur reflects the image).

Usage::

    .venv/bin/python bench/bench_defocus.py [--radii 0,0.5,1,1.5,3,4.5,6] [--shifts 8]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from patterns import DecodeOptions, decode_frames, fit_group, make_sequence, render_frame, shift_design  # noqa: E402
from patterns.defocus import disk_mtf  # noqa: E402
from rigs import load_rig, load_screen  # noqa: E402
from rigs.simulate import Sensor, stage_poses, texture_luminance, view_plane  # noqa: E402

MARGIN = 10   # camera px of the screen's border left out


def scene(shifts: int = 8, periods=(1, 4, 16, 64)):
    """(screen, view, seq, luminances {index: (H, W)}) of the tilted half-size monitor."""
    screen = load_screen("monitor-27in-fhd").scaled(0.5)
    cam = load_rig()["cam1"].model.scaled(0.125)
    view = view_plane(cam, stage_poses(screen, [300.0], tilt_deg=(15.0, -20.0, 3.0))[0], screen)
    seq = make_sequence(screen.resolution, periods=periods, shifts=shifts, gamma=screen.gamma, bit_depth=16)
    lums = {f.index: view.sample(texture_luminance(render_frame(seq, f), screen), 0.02) for f in seq.frames}
    return screen, view, seq, lums


def interior(view, margin: int = MARGIN) -> np.ndarray:
    """Pixels whose central ray meets the screen at least ``margin`` camera px inside its border and
    that lie as far inside the image (the simulator's blur reflects the image at its border, which
    a real sensor does not see: there the blurred image is wrong)."""
    import cv2

    hit = view.hit.astype(np.uint8)
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    return cv2.erode(hit, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def true_frequency(view, seq, axis: str, periods: float) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) x 2: the fringe frequency vector (cycles per camera px along u, v) from the true screen
    coordinates' gradient."""
    c = view.screen_xy[..., "xy".index(axis)]
    gv, gu = np.gradient(c)
    return gu * periods / seq.length[axis], gv * periods / seq.length[axis]


def kernel_transfer(radius: float, fu: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """The transfer function of the simulator's discrete pillbox (:func:`rigs.simulate.disk_kernel`)
    at frequencies (fu, fv) cycles per px: the blur it applies (it is the disk convolved with a
    pixel's box, sampled, so below ~1 px radius it is no disk: r = 0.5 is one tap, no blur)."""
    from rigs.simulate import disk_kernel

    if radius <= 0:
        return np.ones_like(fu)
    k = disk_kernel(radius).astype(np.float64)
    n = k.shape[0] // 2
    out = np.zeros_like(fu)
    for m in range(-n, n + 1):
        for q in range(-n, n + 1):
            if k[m + n, q + n] > 0:
                out += k[m + n, q + n] * np.cos(2 * np.pi * (fu * q + fv * m))
    return out


def group_fits(seq, frames: dict) -> dict:
    """{(axis, periods): (theta (H, W), B (H, W), factor (H, W))} of each group of frames {index: image}."""
    out = {}
    for key, group in seq.groups().items():
        stack = np.stack([frames[f.index].astype(np.float32) for f in group])
        n, h, w = stack.shape
        t, b, q, _ = fit_group(shift_design([f.shift for f in group]), stack.reshape(n, -1))
        out[key] = (t.reshape(h, w), b.reshape(h, w), q.reshape(h, w))
    return out


def lag_correlation(e: np.ndarray, ok: np.ndarray, lag: int) -> float:
    """Correlation of e between pixels ``lag`` apart along rows and along columns (pooled)."""
    pairs = []
    for a, b, m in ((e[:, :-lag], e[:, lag:], ok[:, :-lag] & ok[:, lag:]), (e[:-lag], e[lag:], ok[:-lag] & ok[lag:])):
        pairs.append((a[m], b[m]))
    x = np.concatenate([p[0] for p in pairs])
    y = np.concatenate([p[1] for p in pairs])
    x, y = x - x.mean(), y - y.mean()
    return float(np.sum(x * y) / np.sqrt(np.sum(x * x) * np.sum(y * y)))


def capture(lums: dict, sensor: Sensor, rng) -> dict:
    return {i: sensor.capture(lum, rng) for i, lum in lums.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--radii", default="0,0.5,1,1.5,3,4.5,6", help="disk radii, camera px at this 1/8 scale")
    ap.add_argument("--shifts", type=int, default=8)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args(argv)
    radii = [float(v) for v in args.radii.split(",")]
    rng = np.random.default_rng(args.seed)
    screen, view, seq, lums = scene(args.shifts)
    inner = interior(view)
    opts = DecodeOptions(saturation=4095)
    sharp_fit = group_fits(seq, capture(lums, Sensor(noise=False), rng))
    sharp_dec = decode_frames(seq, capture(lums, Sensor(), rng).items(), opts)
    per_period, per_axis = [], []
    for r in radii:
        sensor = Sensor(defocus_radius_px=r)
        clean = group_fits(seq, capture(lums, Sensor(noise=False, defocus_radius_px=r), rng)) if r > 0 else sharp_fit
        d1 = decode_frames(seq, capture(lums, sensor, rng).items(), opts)
        d2 = decode_frames(seq, capture(lums, sensor, rng).items(), opts)
        for a, axis in enumerate(seq.axes):
            lam_axis = seq.length[axis]
            for (ax, p), (theta, b, _) in clean.items():
                if ax != axis:
                    continue
                theta0, b0, _ = sharp_fit[ax, p]
                fu, fv = true_frequency(view, seq, axis, p)
                nu = np.hypot(fu, fv)
                sel = inner & np.isfinite(nu)
                ratio = np.median((b / b0)[sel])
                mtf = np.median(disk_mtf(r * nu[sel]))
                kernel = np.median(kernel_transfer(r, fu[sel], fv[sel]))
                reported = d1.modulation_ratio[axis][p] / sharp_dec.modulation_ratio[axis][p]
                dx = seq.sign * np.angle(np.exp(1j * (theta - theta0))) * (lam_axis / p) / (2 * np.pi)
                # that period's own sigma: sqrt(2 / N) sigma_I / B (radians) x lam / 2 pi
                sig_p = np.median(d1.noise[sel] * np.sqrt(2 / args.shifts) / np.maximum(b[sel], 1e-9)) * (lam_axis / p) / (2 * np.pi)
                per_period.append((r, axis, p, float(np.median(1 / nu[sel])), ratio, mtf, kernel, reported,
                                   float(np.median(dx[sel])), float(np.percentile(np.abs(dx[sel]), 95)), sig_p))
            ok = d1.valid & d2.valid & inner
            e1 = d1.screen_xy[..., a] - view.screen_xy[..., a]
            noise = (d1.screen_xy[..., a] - d2.screen_xy[..., a]) / np.sqrt(2)
            fused = float(np.median(e1[d1.valid & inner]) / np.median(d1.sigma[d1.valid & inner, a])) if (d1.valid & inner).any() else np.nan
            s_err = 0.5 * (e1 + d2.screen_xy[..., a] - view.screen_xy[..., a])   # bias + noise / sqrt 2
            sig = np.median(d1.sigma[ok, a]) if ok.any() else np.nan
            rms_bias = np.sqrt(max(np.var(s_err[ok]) - np.var(noise[ok]) / 2, 0)) / sig if ok.any() else np.nan
            corr_n = [lag_correlation(np.nan_to_num(noise), ok, k) if ok.sum() > 100 else np.nan for k in (1, 2, 4)]
            corr_t = [lag_correlation(np.nan_to_num(e1), ok, k) if ok.sum() > 100 else np.nan for k in (1, 2, 4)]
            per_axis.append((r, axis, float((d1.valid & inner).sum() / inner.sum()), sig, fused, rms_bias, d1.blur_radius_px,
                             corr_n, corr_t))
        print(f"radius {r:g} done", file=sys.stderr)
    print("| r (px, 1/8 scale) | full-res diameter (px) | axis | periods | fringe (camera px) | B ratio measured | disk MTF | kernel | reported / sharp | phase bias median / p95 \\|.\\| (screen px) | p95 \\|bias\\| / sigma_p |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r, axis, p, fringe, ratio, mtf, kernel, rep, med, p95, sig_p in per_period:
        print(f"| {r:g} | {16 * r:g} | {axis} | {p:g} | {fringe:.1f} | {ratio:.3f} | {mtf:.3f} | {kernel:.3f} | {rep:.3f} | "
              f"{med:+.4f} / {p95:.4f} | {p95 / sig_p:.2f} |")
    print()
    print("| r (px) | axis | valid (interior) | median sigma (screen px) | median error / sigma | rms bias / sigma | blur_radius_px | noise corr lag 1 / 2 / 4 | total error corr lag 1 / 2 / 4 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r, axis, valid, sig, fused, rms, est, cn, ct in per_axis:
        print(f"| {r:g} | {axis} | {100 * valid:.1f} % | {sig:.4f} | {fused:+.3f} | {rms:.2f} | {est:.2f} | {' / '.join(f'{c:+.3f}' for c in cn)} | "
              f"{' / '.join(f'{c:+.3f}' for c in ct)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
