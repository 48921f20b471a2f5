"""Two renderers of printed targets, independent of ``rigs.simulate`` (the project's own renderer):
second sources of truth for the corner detector (``rigs.detection``).

Both trace the camera model's rays of the pixel-corner grid onto the target plane once per pose;
they differ in how a pixel integrates the print and in the blur:

- :class:`AreaRenderer`: each pixel's footprint (the quadrilateral its four corner rays cut on the
  plane) is intersected *exactly* with every black module of the print (Green's theorem on the
  clipped boundary): the ink fraction of the pixel's area, with no sampling grid at all. Then a
  Gaussian PSF (``blur`` = sigma, camera pixels).
- :class:`JitterRenderer`: ``k`` x ``k`` point samples per pixel on a grid rotated by
  atan(1/2) and shifted at random per pixel (a Cranley-Patterson rotation, so the ink fraction is
  unbiased for every edge angle and phase), the plane position of each sample interpolated from
  the corner grid. Then a defocus disk PSF (``blur`` = disk radius, camera pixels, area-weighted
  at its rim).

Both then apply in linear light: paper and ink levels (``white``, ``black``, reflectances in
[0, 1]), the PSF, shot and read noise, a camera response (``gamma``: encoded = linear ** (1 /
gamma); 1 = a linear raw camera) and a ``pedestal`` (DN), and 8-bit quantisation. ``ink_mm``
grows every black module by that much on every side (printer dot gain: a ``+30 um`` spread is
``ink_mm=0.03``). Pixel centres are at integers (pixel u covers [u - 0.5, u + 0.5]); the truth is
``model.project`` of the target's features.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rigs import invert
from rigs.target import black_rectangles

__all__ = ["Look", "AreaRenderer", "JitterRenderer", "RENDERERS", "outward_errors"]


@dataclass(frozen=True)
class Look:
    """Print, optics and sensor of a render (see the module docstring)."""

    blur: float = 0.7
    white: float = 0.82
    black: float = 0.06
    gamma: float = 1.0
    pedestal: float = 0.0
    full_scale: float = 235.0  # DN of a white linear level 1 (before the response)
    noise_dn: float = 1.0
    ink_mm: float = 0.0
    background: float = 0.3


class _Renderer:
    """Rays of the pixel-corner grid of ``model`` (computed once), the print's black modules."""

    def __init__(self, model, target):
        self.model, self.target = model, target
        w, h = model.image_size
        u, v = np.meshgrid(np.arange(w + 1) - 0.5, np.arange(h + 1) - 0.5)
        o, d = model.pixel_to_ray(np.column_stack([u.ravel(), v.ravel()]))
        self.grid_rays = (o.reshape(h + 1, w + 1, 3), d.reshape(h + 1, w + 1, 3))
        self.size = (w, h)

    def truth(self, camera_from_target) -> tuple[np.ndarray, np.ndarray]:
        """(feature ids (K,), pixels (K, 2)) of every target feature."""
        ids, X = self.target.features()
        return ids, self.model.project(X @ camera_from_target[:3, :3].T + camera_from_target[:3, 3])

    def _plane_grid(self, camera_from_target) -> np.ndarray:
        """(H + 1, W + 1, 2) target-plane mm of the pixel corners (NaN where a ray misses)."""
        T = invert(camera_from_target)
        o, d = self.grid_rays
        o = o @ T[:3, :3].T + T[:3, 3]
        d = d @ T[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -o[..., 2] / d[..., 2]
            p = o[..., :2] + s[..., None] * d[..., :2]
        p[~(s > 0)] = np.nan
        return p

    def _modules(self, ink_mm: float):
        """[(x edges (m + 1,), y edges (m + 1,), inked (m, m) bool)] of every marker, mm: the black
        modules grown by ``ink_mm`` on every side, cut into rectangles that are all ink or all paper."""
        out = []
        for x0, y0, x1, y1, cells in black_rectangles(self.target):
            cells = cells > 0.5
            n = cells.shape[0]
            c = (x1 - x0) / n
            if ink_mm == 0:
                out.append((x0 + c * np.arange(n + 1), y0 + c * np.arange(n + 1), cells))
                continue
            # edges x_i -/+ e; sub-cell 2 i + 1 is column i's inside, 2 i the strip at its left edge
            lines = np.arange(n + 1) * c
            ex = np.sort(np.concatenate([lines - ink_mm, lines + ink_mm]))
            padded = np.pad(cells, 1)
            m = 2 * n + 1
            inked = np.zeros((m, m), bool)
            for b in range(m):
                rows = [b // 2] if b % 2 else [b // 2 - 1, b // 2]
                for a in range(m):
                    cols = [a // 2] if a % 2 else [a // 2 - 1, a // 2]
                    inked[b, a] = any(padded[r + 1, q + 1] for r in rows for q in cols)
            out.append((x0 + ex, y0 + ex, inked))
        return out

    def _finish(self, ink_fraction, paper_mask, look: Look, rng, psf) -> np.ndarray:
        lin = np.where(paper_mask, look.white - (look.white - look.black) * ink_fraction, look.background)
        lin = psf(lin.astype(np.float64))
        dn = look.full_scale * lin
        dn = dn + rng.normal(size=dn.shape) * np.sqrt(look.noise_dn**2 + np.maximum(dn, 0) / 40.0)
        enc = look.full_scale * np.clip(dn / look.full_scale, 0, None) ** (1.0 / look.gamma) + look.pedestal
        return np.clip(np.rint(enc), 0, 255).astype(np.uint8)

    def _paper(self, plane_xy, margin_mm=20.0):
        x0, y0, x1, y1 = self.target.extent_mm
        x, y = plane_xy[..., 0], plane_xy[..., 1]
        with np.errstate(invalid="ignore"):
            return (x > x0 - margin_mm) & (x < x1 + margin_mm) & (y > y0 - margin_mm) & (y < y1 + margin_mm)


def _ink_at(modules, x, y):
    """Bool: points (x, y) mm on ink."""
    out = np.zeros(x.shape, bool)
    for ex, ey, inked in modules:
        i = np.searchsorted(ex, x, side="right") - 1
        j = np.searchsorted(ey, y, side="right") - 1
        ok = (i >= 0) & (i < len(ex) - 1) & (j >= 0) & (j < len(ey) - 1)
        out[ok] |= inked[j[ok], i[ok]]
    return out


class AreaRenderer(_Renderer):
    """Exact area coverage of each pixel's footprint, Gaussian PSF (module docstring)."""

    name = "area coverage + Gaussian PSF"

    def render(self, camera_from_target, rng, look: Look = Look()) -> np.ndarray:
        P = self._plane_grid(camera_from_target)
        w, h = self.size
        quads = np.stack([P[:-1, :-1], P[:-1, 1:], P[1:, 1:], P[1:, :-1]], axis=2)  # (H, W, 4, 2)
        ink = np.zeros((h, w))
        flat_q = quads.reshape(-1, 4, 2)
        ok = np.isfinite(flat_q).all(axis=(1, 2))
        area = np.abs(_shoelace(flat_q))
        frac = np.zeros(len(flat_q))
        lo, hi = flat_q.min(axis=1), flat_q.max(axis=1)
        for ex, ey, inked in self._modules(look.ink_mm):
            near = ok & (hi[:, 0] > ex[0]) & (lo[:, 0] < ex[-1]) & (hi[:, 1] > ey[0]) & (lo[:, 1] < ey[-1])
            idx = np.flatnonzero(near)
            if not len(idx):
                continue
            q = flat_q[idx]
            i0, i1 = (np.searchsorted(ex, v, side="right") - 1 for v in (lo[idx, 0], hi[idx, 0]))
            j0, j1 = (np.searchsorted(ey, v, side="right") - 1 for v in (lo[idx, 1], hi[idx, 1]))
            for dj in range(int((j1 - j0).max()) + 1):
                for di in range(int((i1 - i0).max()) + 1):
                    i, j = i0 + di, j0 + dj
                    valid = (i >= 0) & (i < len(ex) - 1) & (j >= 0) & (j < len(ey) - 1) & (i <= i1) & (j <= j1)
                    black = np.zeros(len(idx), bool)
                    black[valid] = inked[j[valid], i[valid]]
                    if not black.any():
                        continue
                    ib, jb = i[black], j[black]
                    rect = np.column_stack([ex[ib], ey[jb], ex[ib + 1], ey[jb + 1]])
                    frac[idx[black]] += _quad_rect_area(q[black], rect)
        ink = np.clip(np.where(ok, frac / np.maximum(area, 1e-300), 0.0), 0, 1).reshape(h, w)
        centre = np.nanmean(quads, axis=2)
        return self._finish(ink, self._paper(centre), look, rng, lambda im: cv2.GaussianBlur(im, (0, 0), look.blur))


class JitterRenderer(_Renderer):
    """``k`` x ``k`` rotated-grid samples per pixel with a random shift per pixel, defocus disk PSF."""

    name = "rotated jittered samples + disk PSF"

    def __init__(self, model, target, k: int = 8):
        super().__init__(model, target)
        self.k = k

    def render(self, camera_from_target, rng, look: Look = Look()) -> np.ndarray:
        P = self._plane_grid(camera_from_target)
        w, h = self.size
        k = self.k
        a = np.arctan(0.5)
        g = (np.arange(k) + 0.5) / k
        gu, gv = np.meshgrid(g, g)
        base = np.column_stack([gu.ravel(), gv.ravel()])
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        base = base @ rot.T  # a rotated lattice of k * k points, taken modulo the unit square below
        modules = self._modules(look.ink_mm)
        ink = np.zeros((h, w))
        centre = 0.25 * (P[:-1, :-1] + P[:-1, 1:] + P[1:, 1:] + P[1:, :-1])
        x0, y0, x1, y1 = self.target.extent_mm
        with np.errstate(invalid="ignore"):
            inside = ((centre[..., 0] > x0 - 5) & (centre[..., 0] < x1 + 5) & (centre[..., 1] > y0 - 5) & (centre[..., 1] < y1 + 5))
        rr, cc = np.nonzero(inside)
        for c0 in range(0, len(rr), 20000):
            r, c = rr[c0:c0 + 20000], cc[c0:c0 + 20000]
            s = np.mod(base[None] + rng.uniform(size=(len(r), 1, 2)), 1.0)  # (N, k*k, 2) samples in each pixel
            fu, fv = s[..., 0:1], s[..., 1:2]
            xy = (1 - fu) * (1 - fv) * P[r, c][:, None] + fu * (1 - fv) * P[r, c + 1][:, None] \
                + (1 - fu) * fv * P[r + 1, c][:, None] + fu * fv * P[r + 1, c + 1][:, None]
            ink[r, c] = _ink_at(modules, xy[..., 0], xy[..., 1]).mean(axis=1)
        kernel = _disk(look.blur)
        return self._finish(ink, self._paper(centre), look, rng, lambda im: cv2.filter2D(im, -1, kernel, borderType=cv2.BORDER_REFLECT))


def _disk(radius: float, ss: int = 16) -> np.ndarray:
    """A uniform disk of ``radius`` pixels, each kernel pixel weighted by the disk area it holds."""
    n = int(np.ceil(radius + 0.5))
    g = (np.arange(ss) + 0.5) / ss - 0.5
    ax = np.arange(-n, n + 1)
    X = (ax[:, None] + g[None, :]).ravel()
    inside = (X[:, None] ** 2 + X[None, :] ** 2) <= radius**2
    k = inside.reshape(2 * n + 1, ss, 2 * n + 1, ss).mean(axis=(1, 3))
    return k / k.sum()


def _shoelace(q: np.ndarray) -> np.ndarray:
    x, y = q[..., 0], q[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)


def _clip_segments(A, B, normals, offsets):
    """Parameter interval [t0, t1] of segments A + t (B - A), t in [0, 1], inside every half-plane
    n . p <= c (normals (N, m, 2), offsets (N, m))."""
    D = B - A
    t0 = np.zeros(len(A))
    t1 = np.ones(len(A))
    for m in range(normals.shape[1]):
        nrm, c = normals[:, m], offsets[:, m]
        num = c - np.sum(nrm * A, axis=1)
        den = np.sum(nrm * D, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        t1 = np.where(den > 0, np.minimum(t1, t), t1)
        t0 = np.where(den < 0, np.maximum(t0, t), t0)
        t1 = np.where((den == 0) & (num < 0), -1.0, t1)
    return t0, t1


def _quad_rect_area(q: np.ndarray, rect: np.ndarray) -> np.ndarray:
    """(N,) exact area of convex quads (N, 4, 2) intersected with axis-aligned rectangles (N, 4)
    [x0, y0, x1, y1]: half the integral of x dy - y dx over the clipped boundary (the quad's edges
    inside the rectangle and the rectangle's edges inside the quad, both counter-clockwise)."""
    origin = q[:, 0].copy()
    q = q - origin[:, None]
    rect = rect - np.concatenate([origin, origin], axis=1)
    ccw = _shoelace(q) < 0
    q[ccw] = q[ccw][:, ::-1]
    x0, y0, x1, y1 = rect.T
    N = len(q)
    corners = np.stack([np.column_stack([x0, y0]), np.column_stack([x1, y0]), np.column_stack([x1, y1]),
                        np.column_stack([x0, y1])], axis=1)
    r_normals = np.broadcast_to(np.array([[-1.0, 0], [1, 0], [0, -1], [0, 1]]), (N, 4, 2))
    r_offsets = np.column_stack([-x0, x1, -y0, y1])
    E = np.roll(q, -1, axis=1) - q
    q_normals = np.stack([E[..., 1], -E[..., 0]], axis=-1)
    q_offsets = np.sum(q_normals * q, axis=-1)
    total = np.zeros(N)
    for poly, nrm, off in ((q, r_normals, r_offsets), (corners, q_normals, q_offsets)):
        for e in range(4):
            A, B = poly[:, e], poly[:, (e + 1) % 4]
            t0, t1 = _clip_segments(A, B, nrm, off)
            keep = t1 > t0
            P0 = A + t0[:, None] * (B - A)
            P1 = A + t1[:, None] * (B - A)
            total += np.where(keep, 0.5 * (P0[:, 0] * P1[:, 1] - P0[:, 1] * P1[:, 0]), 0.0)
    return total


RENDERERS = {"area": AreaRenderer, "jitter": JitterRenderer}


def outward_errors(det, truth) -> tuple[np.ndarray, np.ndarray]:
    """Errors px of a detection's marker corners against the renderer's ``truth`` (ids, uv), for the
    markers with all four corners detected: (outward (n,): along the direction from the marker's
    centre to the corner, > 0 markers seen larger; distance (n,))."""
    ids, uv = truth
    index = {int(f): k for k, f in enumerate(ids)}
    out, dist = [], []
    for m in np.unique(det.ids // 4):
        sel = det.ids // 4 == m
        if sel.sum() == 4:
            t = uv[[index[int(f)] for f in det.ids[sel]]]
            d = (t - t.mean(axis=0)) / np.linalg.norm(t - t.mean(axis=0), axis=1)[:, None]
            out.append(np.sum((det.uv[sel] - t) * d, axis=1))
            dist.append(np.linalg.norm(det.uv[sel] - t, axis=1))
    return (np.concatenate(out), np.concatenate(dist)) if out else (np.zeros(0), np.zeros(0))
