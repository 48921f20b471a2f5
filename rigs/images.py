"""Image files and detector input: ``read_grey`` for every image raxel reads (boards, validation
shots, displayed frames) and ``to_uint8`` for the feature detectors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["read_grey", "to_uint8", "check_image_size", "block_artifacts", "lossy_compression"]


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


def check_image_size(model, image, path, model_name: str | None = None) -> None:
    """Refuse an image whose size is not the camera model's ``image_size``.

    ``image`` is the (H, W[, C]) array or a (width, height) pair; ``path`` names the image and
    ``model_name`` (default: the model's class) the model in the ``ValueError`` raised on a mismatch.
    """
    if isinstance(image, tuple) and len(image) == 2:
        w, h = (int(v) for v in image)
    else:
        h, w = np.shape(image)[:2]
    mw, mh = (int(v) for v in model.image_size)
    if (w, h) != (mw, mh):
        name = model_name or f"the {type(model).__name__} model"
        raise ValueError(f"{path}: image is {w}x{h} pixels but camera model {name} is {mw}x{mh} "
                         "(images of another camera, or resized / binned?)")


#: :func:`block_artifacts` above which an image shows JPEG's 8 x 8 block grid: lossless captures
#: of fringes measure 1.00, JPEG quality 95 1.24, quality 85 2.0 (tests/test_rigs_files.py)
BLOCK_ARTIFACT_LIMIT = 1.1


def block_artifacts(image: np.ndarray) -> float:
    """How much stronger the steps between pixels are across JPEG's 8 x 8 block borders than
    elsewhere: mean |difference| across columns 8k-1 | 8k (and rows) over the mean of the other
    neighbour differences, averaged over both directions. About 1 for any image that was never
    block-compressed; above :data:`BLOCK_ARTIFACT_LIMIT` the image went through JPEG (or a codec
    like it), whatever its file format now is."""
    g = np.asarray(image, dtype=np.float32)
    if g.ndim == 3:
        g = g.mean(axis=2)
    if min(g.shape) < 32:
        return 1.0
    ratios = []
    for d in (np.abs(np.diff(g, axis=1)), np.abs(np.diff(g, axis=0)).T):
        border = (np.arange(d.shape[1]) % 8) == 7
        other = float(d[:, ~border].mean())
        ratios.append(float(d[:, border].mean()) / other if other > 0 else 1.0)
    return float(np.mean(ratios))


def lossy_compression(path, image: np.ndarray | None = None) -> str | None:
    """Why the capture ``path`` carries a compression error that a noise model from the image
    itself does not see ('JPEG file', or the block artifacts a lossless file kept from an earlier
    JPEG), or None when it looks lossless."""
    path = Path(path)
    if path.suffix.lower() in (".jpg", ".jpeg", ".jpe", ".jfif"):
        return "JPEG file"
    if image is None:
        if path.suffix.lower() in (".npy", ".dng"):
            return None
        image = read_grey(path)
    ratio = block_artifacts(image)
    if ratio > BLOCK_ARTIFACT_LIMIT:
        return f"8 x 8 block artifacts ({ratio:.2f}x the other pixel steps: it was JPEG-compressed before)"
    return None
