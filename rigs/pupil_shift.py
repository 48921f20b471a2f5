"""A non-central test lens: an OpenCV-distorted pinhole whose entrance pupil moves along the
optical axis with the field angle, as in real wide-angle and fisheye lenses.

The ray of a pixel has the pinhole model's direction ``d`` (field angle ``theta`` from the
optical axis) and starts at ``(0, 0, shift_mm * sin(theta)**2)`` in the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import CameraModel, as_pixels, as_points, register_format
from .fileio import check_format
from .pinhole import PinholeCamera

__all__ = ["PupilShiftCamera"]


@dataclass(frozen=True, eq=False)
class PupilShiftCamera(CameraModel):
    """Non-central lens for simulation and tests.

    Parameters
    ----------
    pinhole : PinholeCamera giving the ray directions
    shift_mm : float, axial pupil position at 90 degrees field (mm, + = forward along z)
    """

    format_name = "raxel.camera.pupil-shift"
    pinhole: PinholeCamera
    shift_mm: float

    def __post_init__(self):
        if not np.isfinite(self.shift_mm):
            raise ValueError(f"shift_mm must be finite, got {self.shift_mm}")

    @property
    def image_size(self) -> tuple[int, int]:
        return self.pinhole.image_size

    @property
    def is_central(self) -> bool:
        return self.shift_mm == 0

    def pupil_z(self, directions: np.ndarray) -> np.ndarray:
        """Axial origin (N,) mm of rays with unit ``directions`` (N, 3)."""
        sin2 = 1.0 - np.clip(directions[:, 2], -1.0, 1.0) ** 2
        return self.shift_mm * sin2

    def pixel_to_ray(self, uv):
        _, d = self.pinhole.pixel_to_ray(as_pixels(uv))
        origins = np.zeros_like(d)
        origins[:, 2] = self.pupil_z(d)
        return origins, d

    def project(self, points, iterations: int = 30) -> np.ndarray:
        p = as_points(points)
        z0 = np.zeros(len(p))
        for _ in range(iterations):
            d = p - np.column_stack([np.zeros((len(p), 2)), z0])
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            z_new = self.pupil_z(d)
            if np.nanmax(np.abs(z_new - z0), initial=0.0) < 1e-13:
                z0 = z_new
                break
            z0 = z_new
        rel = p.copy()
        rel[:, 2] -= z0
        return self.pinhole.project(rel)

    def scaled(self, factor: float) -> "PupilShiftCamera":
        """The same lens on an image resampled by ``factor``."""
        return PupilShiftCamera(self.pinhole.scaled(factor), self.shift_mm)

    def to_dict(self) -> dict:
        d = self.pinhole.to_dict()
        d.update(format=self.format_name, version=1, shift_mm=float(self.shift_mm))
        return d

    @classmethod
    def from_dict(cls, data: dict, path="<dict>") -> "PupilShiftCamera":
        check_format(data, path, cls.format_name, (1,))
        inner = dict(data, format=PinholeCamera.format_name, version=1)
        if "shift_mm" not in data:
            raise ValueError(f"{path}: missing field 'shift_mm'")
        return cls(PinholeCamera.from_dict(inner, path), float(data["shift_mm"]))


register_format(PupilShiftCamera.format_name, lambda data, path: PupilShiftCamera.from_dict(data, Path(path)))
