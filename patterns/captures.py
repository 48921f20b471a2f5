"""Capture folders: ``CAPDIR/pose_NN/NNNN.ext`` (NNNN = frame index of the sequence).

Supported frames: PNG and TIFF (8 or 16 bit; colour converted to luminance), DNG (through rawpy,
as linear sensor data: the raw mosaic with the black level subtracted, no demosaicing, no gamma,
no brightening - the screen shows grey, so each photosite is a linear measure of the same
fringes) and NPY (a 2-D numeric array). Saturated pixels of colour and DNG frames are returned
as +inf so the decoder marks them invalid.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .decode import DecodeOptions, PoseDecoding, decode_frames
from .sequence import PhaseSequence

__all__ = ["read_frame", "pose_folders", "frame_files", "decode_pose_folder", "EXTENSIONS"]

EXTENSIONS = ("png", "tif", "tiff", "dng", "npy")
_FRAME = re.compile(r"^(\d+)\.([A-Za-z]+)$")
_LUMA = np.array([0.0722, 0.7152, 0.2126], np.float32)  # Rec. 709 weights for B, G, R


def read_frame(path) -> np.ndarray:
    """One capture frame as a 2-D array (uint8/uint16 for grey PNG/TIFF, float32 otherwise).

    Raises ValueError naming the file when it cannot be read or is not an image.
    """
    path = Path(path)
    ext = path.suffix.lower().lstrip(".")
    if ext == "npy":
        try:
            img = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise ValueError(f"{path}: cannot read NPY frame ({err})") from None
        if img.ndim != 2 or not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
            raise ValueError(f"{path}: NPY frame must be a 2-D numeric array, got {img.dtype} {img.shape}")
        return img
    if ext == "dng":
        return _read_dng(path)
    if ext not in ("png", "tif", "tiff"):
        raise ValueError(f"{path}: unsupported frame type .{ext} (expected one of {', '.join(EXTENSIONS)})")
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: cannot read image")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3:
        colour = img[:, :, :3]
        lum = colour.astype(np.float32) @ _LUMA
        if np.issubdtype(colour.dtype, np.integer):
            lum[(colour >= np.iinfo(colour.dtype).max).any(axis=2)] = np.inf
        img = lum
    if img.dtype not in (np.uint8, np.uint16, np.float32):
        raise ValueError(f"{path}: unsupported image type {img.dtype} (expected 8 or 16 bit)")
    return img


def _read_dng(path: Path) -> np.ndarray:
    import rawpy

    try:
        with rawpy.imread(str(path)) as raw:
            mosaic = raw.raw_image_visible.astype(np.float32)
            black = np.asarray(raw.black_level_per_channel, np.float32)[raw.raw_colors_visible]
            white = float(raw.white_level)
    except (rawpy.LibRawError, OSError) as err:
        raise ValueError(f"{path}: cannot read DNG ({err})") from None
    saturated = mosaic >= white
    img = mosaic - black
    img[saturated] = np.inf
    return img


def pose_folders(capture_dir) -> list[Path]:
    """The ``pose_*`` sub-folders of a capture folder, sorted by name (files beside them are ignored)."""
    capture_dir = Path(capture_dir)
    if not capture_dir.is_dir():
        raise FileNotFoundError(f"{capture_dir}: no such capture folder")
    poses = sorted(p for p in capture_dir.iterdir() if p.is_dir() and p.name.startswith("pose_"))
    if not poses:
        raise ValueError(f"{capture_dir}: no pose_* folders (expected CAPDIR/pose_00/0000.png ...)")
    return poses


def frame_files(pose_dir, sequence: PhaseSequence) -> list[tuple[int, Path]]:
    """``[(index, path)]`` of a pose folder in display order; strict about its contents.

    Every sequence frame must be present exactly once (one extension); any other file (except
    hidden ones) is an error naming it.
    """
    pose_dir = Path(pose_dir)
    wanted = set(sequence.indices)
    found: dict[int, Path] = {}
    for p in sorted(pose_dir.iterdir()):
        if p.name.startswith("."):
            continue
        m = _FRAME.match(p.name)
        if not m or m.group(2).lower() not in EXTENSIONS or not p.is_file():
            raise ValueError(f"{p}: unexpected file in a pose folder (expected NNNN.{{{','.join(EXTENSIONS)}}})")
        index = int(m.group(1))
        if index not in wanted:
            raise ValueError(f"{p}: frame {index} is not in the sequence (frames {min(wanted)}..{max(wanted)})")
        if index in found:
            raise ValueError(f"{p}: frame {index} is also {found[index].name}")
        found[index] = p
    if missing := sorted(wanted - set(found)):
        names = ", ".join(f"{i:04d}" for i in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise ValueError(f"{pose_dir}: missing frame(s) {names} ({len(missing)} of {len(wanted)})")
    return [(f.index, found[f.index]) for f in sequence.frames]


def _frames(files, shape_of: dict) -> Iterator[tuple[int, np.ndarray]]:
    for index, path in files:
        img = read_frame(path)
        if "shape" not in shape_of:
            shape_of.update(shape=img.shape, dtype=img.dtype, first=path)
        elif img.shape != shape_of["shape"]:
            raise ValueError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, "
                             f"{shape_of['first'].name} is {shape_of['shape'][1]}x{shape_of['shape'][0]}")
        elif img.dtype != shape_of["dtype"]:
            raise ValueError(f"{path}: image type {img.dtype} differs from {shape_of['first'].name} ({shape_of['dtype']})")
        yield index, img


def decode_pose_folder(pose_dir, sequence: PhaseSequence, options: DecodeOptions = DecodeOptions(),
                       progress: Callable[[int], object] | None = None) -> PoseDecoding:
    """Decode one pose folder, streaming its frames (``progress(1)`` after each)."""
    files = frame_files(pose_dir, sequence)
    # a fresh array per file: the decoder may keep it without a copy
    return decode_frames(sequence, _frames(files, {}), options, progress, copy=False)
