"""The optics of a physical monitor: a bowed emitter surface under a parallel cover glass.

Plane frame (mm): x right, y down, z away from a viewer in front. The emitter of texture pixel
(i, j) lies at ``E = (i * pitch_x, j * pitch_y, sag)`` on the surface

    sag(X, Y) = -(bow_x * u**2 + bow_y * v**2),   u = (X - Xc) / (width / 2),  v = (Y - Yc) / (height / 2)

(``(Xc, Yc)`` the centre of the active area): the centre lies on z = 0 and, for a positive bow,
the edges of the active area come ``bow_x`` (left/right) and ``bow_y`` (top/bottom) toward the
viewer - a panel concave toward the viewer, as a curved monitor. A cover glass of thickness
``t`` and refractive index ``n`` lies on it with parallel faces: its front face is the emitter
surface moved by ``t`` toward the viewer along the local normal. A camera ray of direction ``d``
meets the front face at ``Q``, refracts (Snell) into ``d'`` and reaches the emitter at
``E = Q + t / cos(theta') d'``; so the point the ray *passes through* is not the emitter it sees
but ``Q = E - t / cos(theta') d'`` (:func:`apparent_points`), which lies ``t (tan(theta) -
tan(theta'))`` sideways of where an unrefracted ray through the same front point would land.
The part of that displacement linear in ``tan(theta)`` is a shift of an apparent flat plane
(absorbed by a pose); the rest bends every ray by up to ~0.1 mm at 50 deg incidence for 1 mm
of glass.

Every function takes the array module (``numpy`` or ``jax.numpy``) first, so that the same
formulas serve the simulator and the calibration's differentiable solve.
"""

from __future__ import annotations

import numpy as np

__all__ = ["surface", "refract", "apparent_points", "trace_to_emitter"]


def surface(xp, X, Y, bow_mm, centre_mm, half_size_mm):
    """Emitter surface at plane-frame (X, Y) mm: ``(sag, normal)``, sag (...) mm and the unit
    normal (..., 3) pointing away from the viewer (+z for a flat panel)."""
    u = (X - centre_mm[0]) / half_size_mm[0]
    v = (Y - centre_mm[1]) / half_size_mm[1]
    sag = -(bow_mm[0] * u * u + bow_mm[1] * v * v)
    gx = -2.0 * bow_mm[0] * u / half_size_mm[0]  # d sag / dX
    gy = -2.0 * bow_mm[1] * v / half_size_mm[1]
    n = xp.stack([-gx, -gy, xp.ones_like(gx)], axis=-1)
    return sag, n / xp.sqrt(1.0 + gx * gx + gy * gy)[..., None]


def refract(xp, d, n, index):
    """Direction inside the glass ``d'`` (..., 3) unit and ``cos(theta')`` (...) for rays of unit
    direction ``d`` (..., 3) entering through a face of unit normal ``n`` (..., 3) (pointing along
    the propagation) from air into glass of refractive ``index`` (Snell's law, vector form)."""
    c = xp.sum(d * n, axis=-1)
    ct = xp.sqrt(1.0 - (1.0 - c * c) / (index * index))
    return d / index + ((ct - c / index)[..., None]) * n, ct


def apparent_points(xp, X, Y, d, *, glass_mm, index, bow_mm, centre_mm, half_size_mm):
    """Plane-frame points (..., 3) mm that a ray of direction ``d`` (..., 3, not necessarily unit,
    pointing away from the viewer) passes through on the front face of the glass when it sees the
    emitter at (X, Y) (...) mm. With no glass and no bow: ``(X, Y, 0)``."""
    sag, n = surface(xp, X, Y, bow_mm, centre_mm, half_size_mm)
    E = xp.stack([X, Y, sag], axis=-1)
    d = d / xp.sqrt(xp.sum(d * d, axis=-1))[..., None]
    dg, ct = refract(xp, d, n, index)
    return E - (glass_mm / ct)[..., None] * dg


def trace_to_emitter(origins, directions, *, pitch_mm, glass_mm=0.0, index=1.52, bow_mm=(0.0, 0.0),
                     centre_mm=(0.0, 0.0), half_size_mm=(1.0, 1.0), iterations: int = 6):
    """Texture coordinates (n, 2) (pixels, x = i the centre of column i) of the emitters seen by
    rays ``origins``, ``directions`` (n, 3) in the plane frame (mm), through the cover glass and
    onto the bowed surface; NaN for rays that do not travel toward the screen.

    Solved by fixed-point iteration on the emitter: the front face is replaced by its tangent
    plane at the current emitter's front point, refracted there, and followed through the glass
    to the emitter surface (the panel's curvature is ~1e-5 /mm, so this converges to 1e-9 mm in
    a few iterations). ``pitch_mm`` is (x, y).
    """
    o = np.asarray(origins, dtype=float)
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    px, py = float(pitch_mm[0]), float(pitch_mm[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -o[:, 2] / d[:, 2]
        E = o + lam[:, None] * d  # the flat, glass-free hit as the start
        flat = not (glass_mm or bow_mm[0] or bow_mm[1])
        for _ in range(0 if flat else iterations):
            sag, n = surface(np, E[:, 0], E[:, 1], bow_mm, centre_mm, half_size_mm)
            E = np.column_stack([E[:, 0], E[:, 1], sag])
            F = E - glass_mm * n  # the front face above the emitter
            lam = ((F - o) * n).sum(axis=1) / (d * n).sum(axis=1)
            Q = o + lam[:, None] * d
            dg, ct = refract(np, d, n, index)
            # through the glass along dg until the emitter surface (its tangent plane at E)
            s = ((E - Q) * n).sum(axis=1) / (dg * n).sum(axis=1)
            E = Q + s[:, None] * dg
        xy = E[:, :2] / np.array([px, py])
        xy[~(lam > 0)] = np.nan
    return xy
