"""Board detection over image files: which images held the board, which did not, one image size."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable


from rigs.images import check_image_size, read_grey

from .boards import Board, Detection

__all__ = ["DetectionSet", "read_grey", "detect_files"]


@dataclass(frozen=True)
class DetectionSet:
    """Detections of one camera.

    detections : {image name (file stem): Detection}, in file order
    failed : {image name: reason} for images without a usable board
    image_size : (width, height), pixels
    paths : {image name: path}
    """

    detections: dict[str, Detection]
    failed: dict[str, str]
    image_size: tuple[int, int]
    paths: dict[str, Path]


def detect_files(board: Board, paths: Iterable, progress: Callable[[int], None] | None = None, *,
                 model=None, model_name: str | None = None) -> DetectionSet:
    """Detect ``board`` in every image file.

    Raises ``ValueError`` when there are no files, when the images differ in size (listing
    them) or when two files share a name. Images without the board are listed in ``failed``.
    With a camera ``model`` (e.g. the seed the images will be calibrated from), every image must
    have the model's size: the first that does not stops the detection with a ``ValueError``
    naming the image and the model (``model_name``; :func:`rigs.images.check_image_size`).
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValueError("no images given")
    detections, failed, sizes, named = {}, {}, {}, {}
    for path in paths:
        name = path.stem
        if name in named:
            raise ValueError(f"{path}: image name {name!r} also used by {named[name]}")
        named[name] = path
        img = read_grey(path)
        if model is not None:
            check_image_size(model, img, path, model_name)
        sizes.setdefault((img.shape[1], img.shape[0]), []).append(path.name)
        det = board.detect(img)
        if det is None:
            failed[name] = f"no {board.kind} {board.cols}x{board.rows} found"
        elif len(det) < board.min_points:
            failed[name] = f"only {len(det)} board points found (need {board.min_points})"
        else:
            detections[name] = det
        if progress is not None:
            progress(1)
    if len(sizes) > 1:
        listing = "; ".join(f"{w}x{h}: {', '.join(names[:4])}{' ...' if len(names) > 4 else ''}" for (w, h), names in sizes.items())
        raise ValueError(f"images have different sizes ({listing})")
    return DetectionSet(detections, failed, next(iter(sizes)), named)
