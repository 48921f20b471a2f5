"""The screen as the calibration sees it: where, in a pose's screen frame, a camera ray passes
when it sees a decoded screen point - through a cover glass, on a bowed panel, with a pitch.

The decoder reports, per pixel, the emitter it sees (screen pixels; :mod:`.observations` turns
them into mm with the declared pitch). The camera's ray does not pass through that emitter but
through the point of the glass's front face above it (:func:`rigs.screen_optics.apparent_points`),
which depends on the ray's direction in the screen frame. :class:`ScreenParams` holds the
parameters of that map that the calibration may estimate (``PARAMS``), with the declared values
as the default.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from rigs.screen_optics import apparent_points

__all__ = ["ScreenParams", "FITTABLE"]

#: the screen parameters calibrate_generic can estimate, and what each one is
FITTABLE = {
    "glass": "cover-glass thickness glass_mm (index held at the declared value)",
    "bow": "parabolic bow of the panel, bow_mm (x, y)",
    "pitch": "pixel pitch in x and y (a scale of the declared pitch)",
}


@dataclass(frozen=True)
class ScreenParams:
    """The screen model of a calibration.

    pitch_scale : (x, y) true pitch / declared pitch (the observations are in declared mm)
    glass_mm, glass_index : cover glass thickness (mm) and refractive index
    bow_mm : (x, y) mm, see :mod:`rigs.screen_optics`
    centre_mm, half_size_mm : (x, y) mm, centre and half size of the active area (declared pitch)
    fitted : names from :data:`FITTABLE` that were estimated
    sigma : {name: standard deviation} of the estimated values (``pitch``: of pitch_scale)
    """

    pitch_scale: tuple[float, float] = (1.0, 1.0)
    glass_mm: float = 0.0
    glass_index: float = 1.52
    bow_mm: tuple[float, float] = (0.0, 0.0)
    centre_mm: tuple[float, float] = (0.0, 0.0)
    half_size_mm: tuple[float, float] = (1.0, 1.0)
    fitted: tuple[str, ...] = ()
    sigma: dict = field(default_factory=dict)

    @classmethod
    def from_plane(cls, plane) -> "ScreenParams":
        """The declared model of a :class:`rigs.Plane` (its pitch is the observations' unit)."""
        opt = plane.optics()
        return cls((1.0, 1.0), opt["glass_mm"], opt["index"], tuple(opt["bow_mm"]), tuple(opt["centre_mm"]),
                   tuple(opt["half_size_mm"]))

    @property
    def is_ideal(self) -> bool:
        return self.glass_mm == 0 and tuple(self.bow_mm) == (0.0, 0.0) and tuple(self.pitch_scale) == (1.0, 1.0)

    def with_values(self, **values) -> "ScreenParams":
        return replace(self, **values)

    def points(self, xp, S, d, values=None):
        """Screen-frame points (..., 3) mm the rays of directions ``d`` (..., 3, screen frame, away
        from the viewer) pass through when they see the decoded screen points ``S`` (..., 2) mm.

        ``values`` optionally overrides the parameters with traced ones (a dict with keys
        ``pitch_scale`` (2,), ``glass_mm``, ``bow_mm`` (2,)) for a differentiable solve.
        """
        v = {"pitch_scale": self.pitch_scale, "glass_mm": self.glass_mm, "bow_mm": self.bow_mm} | (values or {})
        sx, sy = v["pitch_scale"][0], v["pitch_scale"][1]
        X, Y = S[..., 0] * sx, S[..., 1] * sy
        if values is None and self.glass_mm == 0 and tuple(self.bow_mm) == (0.0, 0.0):
            return xp.stack([X, Y, xp.zeros_like(X)], axis=-1)
        cx, cy = self.centre_mm
        hx, hy = self.half_size_mm
        return apparent_points(xp, X, Y, d, glass_mm=v["glass_mm"], index=self.glass_index, bow_mm=v["bow_mm"],
                               centre_mm=(cx * sx, cy * sy), half_size_mm=(hx * sx, hy * sy))

    def to_summary(self, declared_pitch_mm) -> dict:
        """The ``screen`` block of ``summary.json``: values, sigmas (None where not estimated)."""
        px, py = (float(p) for p in np.broadcast_to(np.asarray(declared_pitch_mm, dtype=float), (2,)))
        s = self.sigma
        sig = lambda name, n=None: None if name not in self.fitted else (s[name] if n is None else s[name][n])  # noqa: E731
        return {"pitch_mm": [px * self.pitch_scale[0], py * self.pitch_scale[1]],
                "pitch_mm_sigma": None if "pitch" not in self.fitted else [px * s["pitch"][0], py * s["pitch"][1]],
                "glass_mm": float(self.glass_mm), "glass_mm_sigma": sig("glass"), "glass_index": float(self.glass_index),
                "bow_mm": [float(b) for b in self.bow_mm], "bow_mm_sigma": sig("bow"), "fitted": list(self.fitted)}
