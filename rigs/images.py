"""Image files and detector input: ``read_grey`` for every image raxel reads (boards, validation
shots, displayed frames) and ``to_uint8`` for the feature detectors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["read_grey", "to_uint8"]


def read_grey(path) -> np.ndarray:
    """An image file as grey (H, W) uint8 or uint16 (colour converted); ``OSError`` naming the file."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image file")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"{path}: cannot read image (unknown format or corrupt file)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return img


def to_uint8(image: np.ndarray, percentile: float = 99.5) -> np.ndarray:
    """(H, W) uint8 for feature detectors: grey; deeper images stretched so that ``percentile`` is 255."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise ValueError(f"expected a grey (H, W) or colour (H, W, 3) image, got shape {img.shape}")
    if img.dtype == np.uint8:
        return img
    top = float(np.percentile(img, percentile)) or 1.0
    return np.clip(img.astype(np.float32) * np.float32(255.0 / top), 0, 255).astype(np.uint8)
