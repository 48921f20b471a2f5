"""Synthetic monitor registrations with known truth, for tests and benchmarks.

Independent of the image simulator: every pixel's true ray is intersected with the screen plane
in closed form (or traced through the screen's cover glass onto its bowed surface,
:func:`rigs.screen_optics.trace_to_emitter`) and Gaussian noise of a known sigma (screen pixels) is added - what a decoder at
that noise level would report. The truth lens can carry what no OpenCV model has: a pupil that
slides with field angle and a smooth residual distortion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import CameraModel, PinholeCamera, PupilShiftCamera, Plane, invert, make_transform, rotvec_to_matrix
from rigs.camera import as_pixels, as_points
from rigs.chain_scene import tilted_poses  # noqa: F401 (re-exported: the monitor poses of the tests)
from rigs.screen_optics import trace_to_emitter

__all__ = ["WavyLens", "wavy_pupil_lens", "tilted_poses", "stage_scene_poses", "registration_arrays", "write_registration"]


@dataclass(frozen=True, eq=False)
class WavyLens(CameraModel):
    """A lens whose pixels are displaced by a smooth sinusoidal field before ``base`` maps them.

    pixel uv sees the ray of ``base`` at ``uv + amplitude_px * (sin(2 pi v / period), cos(2 pi u / period))``.
    """

    format_name = "raxel.camera.test-wavy"
    base: CameraModel
    amplitude_px: float
    period_px: float

    @property
    def image_size(self):
        return self.base.image_size

    @property
    def is_central(self) -> bool:
        return self.base.is_central

    def _offset(self, uv):
        k = 2 * np.pi / self.period_px
        return self.amplitude_px * np.column_stack([np.sin(k * uv[:, 1]), np.cos(k * uv[:, 0])])

    def pixel_to_ray(self, uv):
        uv = as_pixels(uv)
        return self.base.pixel_to_ray(uv + self._offset(uv))

    def project(self, points):
        q = self.base.project(as_points(points))
        uv = q.copy()
        for _ in range(50):  # uv + offset(uv) = q, a contraction for small amplitudes
            uv = q - self._offset(uv)
        return uv

    def to_dict(self) -> dict:
        return {"format": self.format_name, "version": 1, "amplitude_px": self.amplitude_px, "period_px": self.period_px,
                "base": self.base.to_dict()}


def wavy_pupil_lens(image_size=(640, 480), *, hfov_deg: float = 60.0, shift_mm: float = 0.4, wave_px: float = 0.03) -> CameraModel:
    """A strongly distorted non-central test lens: OpenCV radial/tangential distortion, a pupil
    sliding by ``shift_mm * sin^2(field angle)`` and a residual distortion of ``wave_px``."""
    w, h = image_size
    f = (w / 2) / np.tan(np.radians(hfov_deg / 2))
    K = np.array([[f, 0, (w - 1) / 2 + 3.2], [0, f * 1.001, (h - 1) / 2 - 2.1], [0, 0, 1]])
    pin = PinholeCamera((w, h), K, np.array([-0.28, 0.11, 4e-4, -3e-4, -0.02]))
    return WavyLens(PupilShiftCamera(pin, shift_mm), wave_px, w / 5.3)


def stage_scene_poses(plane: Plane, positions_mm, *, first_distance_mm: float = 220.0, tilt_deg=(2.0, -3.0, 1.0),
                      axis=(0.0, 0.0, 1.0)) -> list[np.ndarray]:
    """``camera_from_screen`` of a screen moved along ``axis`` (screen frame) to ``positions_mm``."""
    R = rotvec_to_matrix(np.radians(np.asarray(tilt_deg, dtype=float)))
    c = np.array([*plane.centre_mm, 0.0])
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    s = np.asarray(positions_mm, dtype=float)
    t0 = np.array([0.0, 0.0, first_distance_mm]) - R @ c
    return [make_transform(R, t0 + R @ a * (si - s[0])) for si in s]


def registration_arrays(camera: CameraModel, plane: Plane, camera_from_screen, sigma_px: float, rng):
    """(screen_xy, sigma, valid) of one pose: (H, W, 2) float32 screen pixels with noise of
    ``sigma_px``, (H, W, 2) float32, (H, W) bool (the ray hits the screen's active area)."""
    w, h = camera.image_size
    o, d = camera.pixel_to_ray(camera.pixel_grid())
    T = invert(np.asarray(camera_from_screen, dtype=float))
    o = o @ T[:3, :3].T + T[:3, 3]
    d = d @ T[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = trace_to_emitter(o, d, pitch_mm=plane.pitch_xy, **plane.optics())
    W, H = plane.resolution
    valid = np.isfinite(xy).all(axis=1) & (xy[:, 0] >= 0) & (xy[:, 0] <= W - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= H - 1)
    xy = xy + sigma_px * rng.standard_normal(xy.shape)
    xy[~valid] = np.nan
    sigma = np.where(valid[:, None], sigma_px, np.nan)
    return (xy.reshape(h, w, 2).astype(np.float32), np.broadcast_to(sigma, xy.shape).reshape(h, w, 2).astype(np.float32),
            valid.reshape(h, w))


def write_registration(path, camera: CameraModel, plane: Plane, poses, sigma_px: float = 0.02, seed: int = 0) -> None:
    """Write a ``raxel.registration`` file of ``camera`` seeing ``plane`` at ``poses`` (camera_from_screen)."""
    from patterns import PoseDecoding, RegistrationWriter, make_sequence

    rng = np.random.default_rng(seed)
    seq = make_sequence(plane.resolution)
    with RegistrationWriter(path, seq) as out:
        for k, T in enumerate(poses):
            xy, sigma, valid = registration_arrays(camera, plane, T, sigma_px, rng)
            zeros = np.zeros(valid.shape, np.float32)
            out.add(f"pose_{k:02d}", PoseDecoding(xy, sigma, valid, zeros + 1, np.ones(xy.shape, np.float32), zeros))

