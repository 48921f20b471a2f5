"""Pinhole camera with OpenCV's distortion models (4, 5, 8, 12 or 14 coefficients).

Projection follows ``cv2.projectPoints`` exactly (coefficient order k1 k2 p1 p2 k3 k4 k5 k6
s1 s2 s3 s4 tauX tauY); unprojection inverts it by Newton's method to machine precision.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import CameraModel, as_pixels, as_points, register_format
from .fileio import check_format

__all__ = ["PinholeCamera", "DISTORTION_MODELS", "distort_normalized", "undistort_normalized"]

#: OpenCV distortion variants by name -> number of coefficients.
DISTORTION_MODELS = {"pinhole": 0, "opencv4": 4, "opencv5": 5, "opencv8": 8, "opencv12": 12, "opencv14": 14}
_LENGTHS = tuple(sorted(set(DISTORTION_MODELS.values())))


def _padded(dist) -> np.ndarray:
    d = np.zeros(14)
    dist = np.asarray(dist, dtype=float).ravel()
    d[: dist.size] = dist
    return d


def _tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """OpenCV's tilted-sensor projection matrix (computeTiltProjectionMatrix)."""
    cx, sx, cy, sy = np.cos(tau_x), np.sin(tau_x), np.cos(tau_y), np.sin(tau_y)
    rot_x = np.array([[1, 0, 0], [0, cx, sx], [0, -sx, cx]])
    rot_y = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]])
    rot_xy = rot_y @ rot_x
    proj_z = np.array([[rot_xy[2, 2], 0, -rot_xy[0, 2]], [0, rot_xy[2, 2], -rot_xy[1, 2]], [0, 0, 1]])
    return proj_z @ rot_xy


def _radial_tangential(xy: np.ndarray, d: np.ndarray, jacobian: bool = False):
    """Distortion before the tilt, with its 2x2 Jacobian if asked. xy: (N, 2) normalised."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d[:12]
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    a = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    b = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = a / b
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + r2 * (s1 + s2 * r2)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + r2 * (s3 + s4 * r2)
    out = np.column_stack([xd, yd])
    if not jacobian:
        return out
    da = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    db = k4 + r2 * (2 * k5 + 3 * k6 * r2)
    dradial = (da * b - a * db) / (b * b)  # d radial / d r2
    sx = s1 + 2 * s2 * r2
    sy = s3 + 2 * s4 * r2
    J = np.empty((xy.shape[0], 2, 2))
    J[:, 0, 0] = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x + 2 * x * sx
    J[:, 0, 1] = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y + 2 * y * sx
    J[:, 1, 0] = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y + 2 * x * sy
    J[:, 1, 1] = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x + 2 * y * sy
    return out, J


def distort_normalized(xy, dist) -> np.ndarray:
    """Apply OpenCV distortion to normalised coordinates ``xy`` (N, 2) = (X/Z, Y/Z)."""
    d = _padded(dist)
    out = _radial_tangential(np.asarray(xy, dtype=float), d)
    if d[12] or d[13]:
        h = np.column_stack([out, np.ones(len(out))]) @ _tilt_matrix(d[12], d[13]).T
        out = h[:, :2] / h[:, 2:3]
    return out


def undistort_normalized(xy_d, dist, iterations: int = 40, tol: float = 1e-15) -> np.ndarray:
    """Invert :func:`distort_normalized` by Newton's method; NaN where it does not converge."""
    d = _padded(dist)
    target = np.asarray(xy_d, dtype=float)
    if d[12] or d[13]:
        h = np.column_stack([target, np.ones(len(target))]) @ np.linalg.inv(_tilt_matrix(d[12], d[13])).T
        target = h[:, :2] / h[:, 2:3]
    x = target.copy()
    active = np.all(np.isfinite(x), axis=1)
    for _ in range(iterations):
        if not active.any():
            break
        xa = x[active]
        f, J = _radial_tangential(xa, d, jacobian=True)
        r = target[active] - f
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (J[:, 1, 1] * r[:, 0] - J[:, 0, 1] * r[:, 1]) / det
            dy = (-J[:, 1, 0] * r[:, 0] + J[:, 0, 0] * r[:, 1]) / det
        step = np.column_stack([dx, dy])
        x[active] = xa + step
        done = ~np.all(np.abs(step) > tol * (1 + np.abs(xa)), axis=1) | ~np.all(np.isfinite(step), axis=1)
        idx = np.flatnonzero(active)
        active[idx[done]] = False
    residual = np.linalg.norm(_radial_tangential(x, d) - target, axis=1)
    x[~(residual < 1e-11)] = np.nan
    return x


def _valid_radius(d: np.ndarray, r_max: float = 20.0) -> float:
    """Largest normalised radius up to which the radial mapping r -> r * radial(r^2) is monotonic."""
    r = np.linspace(0.0, r_max, 200001)
    r2 = r * r
    a = 1 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))
    b = 1 + r2 * (d[5] + r2 * (d[6] + r2 * d[7]))
    with np.errstate(divide="ignore", invalid="ignore"):
        rd = r * a / b
    bad = (np.diff(rd) <= 0) | (b[1:] <= 0) | ~np.isfinite(rd[1:])
    return float(r[np.argmax(bad)]) if bad.any() else r_max


@dataclass(frozen=True, eq=False)
class PinholeCamera(CameraModel):
    """OpenCV pinhole camera.

    Parameters
    ----------
    image_size : (width, height), pixels
    K : (3, 3) camera matrix [[fx, skew, cx], [0, fy, cy], [0, 0, 1]], pixels
    dist : (0|4|5|8|12|14,) OpenCV distortion coefficients, in OpenCV's order
    """

    format_name = "raxel.camera.pinhole"
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        K = np.array(self.K, dtype=float)
        dist = np.array(self.dist, dtype=float).ravel()
        size = tuple(int(s) for s in self.image_size)
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"image_size must be (width, height) > 0, got {self.image_size}")
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite 3x3 matrix, got {K.tolist()}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[[1, 2, 2], [0, 0, 1]] != 0) or K[2, 2] != 1:
            raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
        if dist.size not in _LENGTHS or not np.all(np.isfinite(dist)):
            raise ValueError(f"dist must have one of {_LENGTHS} finite coefficients, got {dist.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "image_size", size)
        object.__setattr__(self, "_r_valid", _valid_radius(_padded(dist)))

    @property
    def is_central(self) -> bool:
        return True

    @property
    def distortion_model(self) -> str:
        """Name of the OpenCV variant: 'pinhole', 'opencv4', ..., 'opencv14'."""
        return {v: k for k, v in DISTORTION_MODELS.items()}[self.dist.size]

    @property
    def valid_radius(self) -> float:
        """Normalised radius (tan of the field angle) up to which the distortion is monotonic."""
        return self._r_valid

    def normalized_to_pixels(self, xy) -> np.ndarray:
        """Distorted normalised coordinates (N, 2) -> pixels (N, 2)."""
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        return np.column_stack([fx * xy[:, 0] + s * xy[:, 1] + cx, fy * xy[:, 1] + cy])

    def pixels_to_normalized(self, uv) -> np.ndarray:
        """Pixels (N, 2) -> distorted normalised coordinates (N, 2)."""
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        y = (uv[:, 1] - cy) / fy
        return np.column_stack([(uv[:, 0] - cx - s * y) / fx, y])

    def project(self, points) -> np.ndarray:
        p = as_points(points)
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / p[:, 2:3]
            ok = (p[:, 2] > 0) & (np.hypot(xy[:, 0], xy[:, 1]) <= self._r_valid)
        uv = np.full((len(p), 2), np.nan)
        if ok.any():
            uv[ok] = self.normalized_to_pixels(distort_normalized(xy[ok], self.dist))
        return uv

    def pixel_to_ray(self, uv):
        uv = as_pixels(uv)
        xy = undistort_normalized(self.pixels_to_normalized(uv), self.dist)
        with np.errstate(invalid="ignore"):
            xy[~(np.hypot(xy[:, 0], xy[:, 1]) <= self._r_valid)] = np.nan
        d = np.column_stack([xy, np.ones(len(xy))])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.zeros_like(d), d

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same lens on an image resampled by ``factor`` (pixel centres stay at integers)."""
        K = self.K.copy()
        K[:2] *= factor
        K[0, 2] = factor * (self.K[0, 2] + 0.5) - 0.5
        K[1, 2] = factor * (self.K[1, 2] + 0.5) - 0.5
        size = tuple(max(1, int(round(s * factor))) for s in self.image_size)
        return PinholeCamera(size, K, self.dist)

    def to_dict(self) -> dict:
        return {
            "format": self.format_name,
            "version": 1,
            "image_size": list(self.image_size),
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict, path="<dict>") -> "PinholeCamera":
        check_format(data, path, cls.format_name, (1,))
        try:
            return cls(data["image_size"], data["K"], data.get("dist", []))
        except KeyError as err:
            raise ValueError(f"{path}: missing field {err.args[0]!r}") from None
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: {err}") from None


register_format(PinholeCamera.format_name, lambda data, path: PinholeCamera.from_dict(data, Path(path)))
