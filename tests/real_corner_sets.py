"""The real chessboard and ChArUco sets of ``../shared/data`` (PROVENANCE.md), for the corner
accuracy tests and ``bench/bench_corners.py``: per set the images, the target, and the calibration
RMS (``cv2.calibrateCamera``, default model) through raxel's corners, OpenCV's
``findChessboardCornersSB`` and (ChArUco) OpenCV's ``CharucoDetector``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rigs.detection import detect_target
from rigs.target import Target, parse_target

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


class _CustomCharuco(Target):
    """The ur5e set's board: OpenCV's ``extendDictionary(17, 5, randomSeed=42)``."""

    def cv_dictionary(self):
        return cv2.aruco.extendDictionary(17, 5, randomSeed=42)


def real_sets() -> dict[str, tuple[list[Path], Target]]:
    """{set name: (image paths, target)} of the sets present on this machine."""
    out = {}
    stereo = DATA / "opencv-stereo-left-right"
    for side in ("left", "right"):
        files = sorted(stereo.glob(f"{side}*.jpg"))
        if files:
            out[f"opencv-stereo-{side}"] = (files, parse_target("chessboard:9x6:30mm"))
    files = sorted((DATA / "opencv-aruco-tutorial").glob("img_0[0-3].jpg"))
    if files:
        out["opencv-aruco-tutorial"] = (files, parse_target("charuco:5x7:40mm:20mm:DICT_6X6_250"))
    files = sorted((DATA / "ur5e-eye-in-hand" / "images").glob("*_Color.png"))
    if files:
        base = parse_target("charuco:7x5:25.62mm:20.56mm:DICT_5X5_50")
        out["ur5e-eye-in-hand"] = (files, _CustomCharuco(**{f: getattr(base, f) for f in base.__dataclass_fields__}))
    return out


def _rms(objs, imgs, size) -> float:
    return float(cv2.calibrateCamera([o.astype(np.float32) for o in objs],
                                     [i.astype(np.float32).reshape(-1, 1, 2) for i in imgs], size, None, None)[0])


def opencv_sb(grey, target: Target):
    """(object points, uv) of ``findChessboardCornersSB`` (None when it does not find the board)."""
    for flags in (0, cv2.CALIB_CB_NORMALIZE_IMAGE):
        ok, c = cv2.findChessboardCornersSB(grey, target.inner_corners, flags=flags)
        if ok:
            return target.chessboard_corners, c.reshape(-1, 2).astype(float)
    return None


def opencv_charuco(grey, target: Target):
    """(object points, uv) of OpenCV's ``CharucoDetector`` with its default refinement."""
    det = cv2.aruco.CharucoDetector(target.cv_board())
    corners, ids, _, _ = det.detectBoard(grey)
    if ids is None or len(ids) < 6:
        return None
    return target.chessboard_corners[np.ravel(ids)], np.asarray(corners, float).reshape(-1, 2)


def raxel(grey, target: Target):
    det = detect_target(grey, target)
    return (det.object_points(target), det.uv) if len(det) >= 6 else None


def calibration_rms(files, target: Target, method) -> tuple[float, int] | None:
    """(calibration RMS px, views) of ``method(grey, target) -> (object points, uv) | None`` over
    the images (None when fewer than 3 views were found)."""
    objs, imgs, size = [], [], None
    for f in files:
        grey = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        size = grey.shape[::-1]
        found = method(grey, target)
        if found is not None:
            objs.append(found[0])
            imgs.append(found[1])
    return (_rms(objs, imgs, size), len(objs)) if len(objs) >= 3 else None


METHODS = {"raxel": raxel, "findChessboardCornersSB": opencv_sb, "CharucoDetector": opencv_charuco}
