"""Image files and detector input: ``read_grey`` for every image raxel reads (boards, validation
shots, displayed frames) and ``to_uint8`` for the feature detectors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["read_grey", "is_image_file", "IMAGE_EXTENSIONS", "to_uint8", "check_image_size", "block_artifacts",
           "lossy_compression", "more_than_8_bits"]


#: image file extensions every command reads: OpenCV's image readers, DNG (rawpy) and NPY
OPENCV_EXTENSIONS = ("png", "tif", "tiff", "bmp", "dib", "jpg", "jpeg", "jpe", "jp2", "webp", "pbm", "pgm", "ppm",
                     "pnm", "pxm", "pfm", "sr", "ras", "exr", "hdr", "pic")
IMAGE_EXTENSIONS = OPENCV_EXTENSIONS + ("dng", "npy")


def is_image_file(path) -> bool:
    """Whether ``path``'s extension is one :func:`read_grey` reads (:data:`IMAGE_EXTENSIONS`)."""
    return Path(path).suffix.lower().lstrip(".") in IMAGE_EXTENSIONS


def read_grey(path) -> np.ndarray:
    """An image file as grey (H, W): 8/16-bit as stored (colour converted to luminance), float32 for
    float formats and DNG; ``OSError`` naming the file.

    Every format of :data:`IMAGE_EXTENSIONS`: OpenCV's, NPY (a 2-D numeric array), and DNG - the raw
    mosaic minus its black level, scaled to [0, 1] of the white level, filtered with the 3 x 3
    kernel [1 2 1]^T [1 2 1] / 16, which weighs R : G : B as 1 : 2 : 1 at every photosite of a
    2 x 2 colour filter and moves no edge (a symmetric kernel: no half-pixel shift)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image file")
    ext = path.suffix.lower().lstrip(".")
    if ext == "npy":
        try:
            img = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise OSError(f"{path}: cannot read NPY image ({err})") from None
        if img.ndim != 2 or not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
            raise OSError(f"{path}: an NPY image must be a 2-D numeric array, got {img.dtype} {img.shape}")
        return img
    if ext == "dng":
        return _read_dng_grey(path)
    try:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise OSError(f"{path}: cannot read image ({str(err).strip().splitlines()[-1]})") from None
    if img is None:
        raise OSError(f"{path}: cannot read image (unknown format or corrupt file)")
    if img.ndim == 3:
        img = img[:, :, 0] if img.shape[2] in (1, 2) else cv2.cvtColor(
            img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return img


def _read_dng_grey(path: Path) -> np.ndarray:
    import cv2
    import rawpy

    try:
        with rawpy.imread(str(path)) as raw:
            mosaic = raw.raw_image_visible.astype(np.float32)
            black = np.asarray(raw.black_level_per_channel, np.float32)[raw.raw_colors_visible]
            white = float(raw.white_level)
    except (rawpy.LibRawError, OSError) as err:
        raise OSError(f"{path}: cannot read DNG ({err})") from None
    img = (mosaic - black) / np.float32(max(white - float(black.max()), 1.0))
    k = np.array([1.0, 2.0, 1.0], np.float32) / 4
    return cv2.sepFilter2D(img, cv2.CV_32F, k, k, borderType=cv2.BORDER_REFLECT_101)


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


def more_than_8_bits(image: np.ndarray) -> bool:
    """Whether the pixel values carry more than 8 bits: not 8-bit data, nor 8-bit data stored in 16
    bits (every value <= 255, or a multiple of 256 or of 257), nor integer at all (float). A baseline
    JPEG decodes to 8 bits, so such an image was not saved from one."""
    g = np.asarray(image)
    if g.dtype == np.uint8:
        return False
    if not np.issubdtype(g.dtype, np.integer):
        return True
    return bool(g.max() > 255 and np.any(g % 256) and np.any(g % 257))


def lossy_compression(path, image: np.ndarray | None = None) -> str | None:
    """Why the capture ``path`` carries a compression error that a noise model from the image
    itself does not see ('JPEG file', or the block artifacts an 8-bit lossless file kept from an
    earlier JPEG), or None when it looks lossless. An image with more than 8 bits per pixel
    (:func:`more_than_8_bits`: a 10-16-bit capture) is lossless here whatever its block statistic:
    content near an 8-pixel period moves :func:`block_artifacts` beyond its limit (a 16-bit PNG of
    the simulator at 1.10), and no 8-bit JPEG decode holds such values."""
    path = Path(path)
    if path.suffix.lower() in (".jpg", ".jpeg", ".jpe", ".jfif"):
        return "JPEG file"
    if image is None:
        if path.suffix.lower() in (".npy", ".dng"):
            return None
        image = read_grey(path)
    if more_than_8_bits(image):
        return None
    ratio = block_artifacts(image)
    if ratio > BLOCK_ARTIFACT_LIMIT:
        return f"8 x 8 block artifacts ({ratio:.2f}x the other pixel steps: it was JPEG-compressed before)"
    return None
