"""The one camera-model API shared by every model (pinhole, test lenses, the raxel model).

Every model maps pixels to rays and 3D points to pixels in its own camera frame (mm; z forward,
x right, y down; pixel centres at integer coordinates, see docs/CONVENTIONS.md).
"""

from __future__ import annotations

import abc
from pathlib import Path
from typing import Callable, ClassVar

import numpy as np

from .fileio import read_json, write_json

__all__ = ["CameraModel", "register_format", "load_camera", "as_points", "as_pixels"]

_LOADERS: dict[str, Callable[[dict, Path], "CameraModel"]] = {}


def register_format(name: str, loader: Callable[[dict, Path], "CameraModel"]) -> None:
    """Register ``loader(data, path)`` for JSON camera files whose ``format`` is ``name``."""
    _LOADERS[name] = loader


def as_pixels(uv, name: str = "uv") -> np.ndarray:
    """Check and return pixel coordinates as float (N, 2)."""
    uv = np.asarray(uv, dtype=float)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"{name} must be (N, 2) pixels, got shape {uv.shape}")
    return uv


def as_points(points, name: str = "points") -> np.ndarray:
    """Check and return 3D points as float (N, 3)."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) mm, got shape {points.shape}")
    return points


class CameraModel(abc.ABC):
    """Abstract camera model.

    Attributes
    ----------
    image_size : tuple (width, height), pixels
    """

    format_name: ClassVar[str]
    image_size: tuple[int, int]

    @property
    @abc.abstractmethod
    def is_central(self) -> bool:
        """True when every ray passes through the camera-frame origin."""

    @abc.abstractmethod
    def pixel_to_ray(self, uv) -> tuple[np.ndarray, np.ndarray]:
        """Rays of pixels.

        Parameters
        ----------
        uv : ndarray, shape (N, 2), pixels (x right, y down, pixel centres at integers)

        Returns
        -------
        origins : ndarray, shape (N, 3), mm, camera frame
        directions : ndarray, shape (N, 3), unit vectors, camera frame; NaN rows where the
            pixel has no ray (outside the model's valid region)
        """

    @abc.abstractmethod
    def project(self, points) -> np.ndarray:
        """Pixels of 3D points.

        Parameters
        ----------
        points : ndarray, shape (N, 3), mm, camera frame

        Returns
        -------
        uv : ndarray, shape (N, 2), pixels; NaN rows where the point is not visible
            (behind the camera or outside the model's valid field of view)
        """

    @abc.abstractmethod
    def to_dict(self) -> dict:
        """JSON-serialisable description including ``format`` and ``version``."""

    def save(self, path) -> None:
        """Save the model (atomically) so that :func:`load_camera` reads it back."""
        write_json(path, self.to_dict())

    def in_image(self, uv, margin: float = 0.5) -> np.ndarray:
        """(N,) bool: pixel coordinates inside the image (pixel centres 0..w-1, +- ``margin``)."""
        uv = as_pixels(uv)
        w, h = self.image_size
        with np.errstate(invalid="ignore"):
            return (
                (uv[:, 0] >= -margin) & (uv[:, 0] <= w - 1 + margin)
                & (uv[:, 1] >= -margin) & (uv[:, 1] <= h - 1 + margin)
            )

    def scaled(self, factor: float) -> "CameraModel":
        """The same lens on an image resampled by ``factor`` (e.g. 0.125 for a fast simulation).

        Models that can be resampled override this; the default raises ``NotImplementedError``.
        """
        raise NotImplementedError(f"{type(self).__name__} cannot be rescaled")

    def pixel_grid(self) -> np.ndarray:
        """All pixel centres as (h*w, 2) float, row-major (x fastest)."""
        w, h = self.image_size
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        return np.column_stack([u.ravel(), v.ravel()])


def load_camera(path) -> CameraModel:
    """Load any saved camera model (JSON with a registered ``format``; HDF5 models register too).

    Raises ``ValueError`` naming the file when the format or version is unknown.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such camera model file")
    with open(path, "rb") as f:
        magic = f.read(8)
    if magic == b"\x89HDF\r\n\x1a\n":
        loader = _LOADERS.get("hdf5")
        if loader is None:
            raise ValueError(f"{path}: HDF5 camera models need the raxel model (not available)")
        return loader({}, path)
    data = read_json(path)
    fmt = data.get("format")
    if fmt not in _LOADERS:
        known = ", ".join(sorted(k for k in _LOADERS if k != "hdf5"))
        raise ValueError(f"{path}: unknown camera model format {fmt!r} (known: {known})")
    return _LOADERS[fmt](data, path)
