"""Capture folders and frame readers: which file holds which frame, and how it becomes an image.

Layout: a capture folder holds one folder per monitor pose (``pose_*``, or any glob), or the
frames of one pose directly. In a pose folder frame ``index`` is the file the sequence names for
it (:meth:`PhaseSequence.file_names`: a per-frame ``file``, the ``files`` pattern, or a pattern
given here; default ``NNNN.ext``). raxel's own layout - a ``pose_*`` folder with default names -
is checked strictly (any other file is an error, it hints at the wrong sequence); elsewhere only
the frames' files matter. Missing frames and a frame in two files are always errors naming them.

Frames: whatever OpenCV reads (:data:`EXTENSIONS`: PNG, TIFF, BMP, JPEG, PGM/PPM, WebP, ... 8 or
16 bit, float for PFM/EXR/HDR), DNG through rawpy and NPY (a 2-D numeric array). A grey image is
returned as it is (uint8 / uint16 / float32). A colour image becomes one float32 plane::

    I = w_R R + w_G G + w_B B        (ReaderOptions: channel r/g/b -> one weight 1; default the
                                       Rec. 709 luminance 0.2126 / 0.7152 / 0.0722)

and is +inf where a channel of non-zero weight is at its type's maximum (clipped), so a pixel
clipped only in a channel that is not used stays valid. A DNG is the linear raw mosaic with the
black level subtracted (no demosaicing, no gamma): with ``channel="grey"`` every photosite, with
``r``/``g``/``b`` only that colour's photosites, the others NaN (the decoder marks them invalid),
so the image keeps the sensor's full size and pixel grid, as calibration expects; clipped
photosites (at the white level) are +inf.

Reading is done ahead of the decoder on a few threads (OpenCV and rawpy release the GIL), at most
``ReaderOptions.ahead`` frames beyond the one being decoded, delivered in display order.
"""

from __future__ import annotations

import collections
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .decode import DecodeOptions, PoseDecoding, decode_frames
from .sequence import PhaseSequence

__all__ = ["ReaderOptions", "read_frame", "read_frames", "pose_folders", "frame_files", "decode_pose_folder", "EXTENSIONS"]

#: frame file extensions: OpenCV's image readers, DNG (rawpy) and NPY
OPENCV_EXTENSIONS = ("png", "tif", "tiff", "bmp", "dib", "jpg", "jpeg", "jpe", "jp2", "webp", "pbm", "pgm", "ppm",
                     "pnm", "pxm", "pfm", "sr", "ras", "exr", "hdr", "pic")
EXTENSIONS = OPENCV_EXTENSIONS + ("dng", "npy")
CHANNELS = ("grey", "r", "g", "b")
#: Rec. 709 luminance weights (R, G, B): the default for colour frames
LUMINANCE = (0.2126, 0.7152, 0.0722)
DEFAULT_POSES = "pose_*"
#: reader threads by default: the machine's cores, at most 4 (PNG inflating scales with them)
DEFAULT_READERS = max(1, min(4, os.cpu_count() or 1))


@dataclass(frozen=True, kw_only=True)
class ReaderOptions:
    """How frame files become images (see the module docstring).

    channel : "grey" (colour: ``weights``, default the Rec. 709 luminance; DNG: every photosite)
        or "r", "g", "b" (colour: that channel; DNG: that colour's photosites, the others NaN)
    weights : (w_R, w_G, w_B) >= 0, not all 0, for colour frames, instead of the luminance
        (e.g. (0.299, 0.587, 0.114)); only with channel "grey"; not for DNG
    threads : threads reading frames ahead of the decoder (1: read in the decoding thread);
        default :data:`DEFAULT_READERS`
    ahead : at most this many frames read ahead of the decoder (memory: ``ahead`` + 1 frames)
    """

    channel: str = "grey"
    weights: tuple[float, float, float] | None = None
    threads: int = DEFAULT_READERS
    ahead: int = 8

    def __post_init__(self):
        if self.channel not in CHANNELS:
            raise ValueError(f"channel must be one of {', '.join(CHANNELS)}, got {self.channel!r}")
        if self.weights is not None:
            try:
                weights = tuple(float(w) for w in self.weights)
            except (TypeError, ValueError):
                raise ValueError(f"weights must be three numbers (R, G, B), got {self.weights!r}") from None
            if len(weights) != 3 or not all(math.isfinite(w) and w >= 0 for w in weights) or not any(weights):
                raise ValueError(f"weights must be three finite numbers >= 0 (R, G, B), not all 0, got {self.weights!r}")
            if self.channel != "grey":
                raise ValueError(f"give channel {self.channel!r} or weights, not both")
            object.__setattr__(self, "weights", weights)
        if not (isinstance(self.threads, int) and self.threads >= 1):
            raise ValueError(f"threads must be an integer >= 1, got {self.threads!r}")
        if not (isinstance(self.ahead, int) and self.ahead >= 1):
            raise ValueError(f"ahead must be an integer >= 1, got {self.ahead!r}")

    def colour_weights(self) -> tuple[float, float, float]:
        """(w_R, w_G, w_B) applied to a colour frame."""
        if self.channel != "grey":
            return tuple(float(c == self.channel) for c in "rgb")
        return self.weights if self.weights is not None else LUMINANCE


def read_frame(path, options: ReaderOptions = ReaderOptions()) -> np.ndarray:
    """One capture frame as a 2-D array (H, W), intensity units.

    Grey images: uint8 / uint16 (float32 for float formats) as stored. Colour images: float32,
    the weighted channels (``options``), +inf where a used channel is clipped. DNG: float32 raw
    mosaic minus black, NaN on the photosites ``options.channel`` leaves out, +inf where clipped.
    NPY: a 2-D numeric array as stored.

    Raises ValueError naming the file when it cannot be read, is not an image, or the options do
    not apply to it (a channel or weights for a grey image).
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
        _check_grey_options(path, options)
        return img
    if ext == "dng":
        return _read_dng(path, options)
    if ext not in OPENCV_EXTENSIONS:
        raise ValueError(f"{path}: unsupported frame type .{ext} (expected one of {', '.join(EXTENSIONS)})")
    import cv2

    try:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise ValueError(f"{path}: cannot read image ({str(err).strip().splitlines()[-1]})") from None
    if img is None:
        raise ValueError(f"{path}: cannot read image (missing, damaged, or a type this OpenCV cannot decode)")
    if img.ndim == 3 and img.shape[2] in (1, 2):   # grey (+ alpha)
        img = img[:, :, 0]
    if img.dtype not in (np.uint8, np.uint16, np.float32):
        raise ValueError(f"{path}: unsupported image type {img.dtype} (expected 8 or 16 bit, or float32)")
    if img.ndim == 2:
        _check_grey_options(path, options)
        return img
    return _weigh_colour(img[:, :, 2::-1], options.colour_weights())   # BGR(A) -> RGB


def _check_grey_options(path: Path, options: ReaderOptions) -> None:
    if options.channel != "grey" or options.weights is not None:
        what = f"--channel {options.channel}" if options.channel != "grey" else "--weights"
        raise ValueError(f"{path}: {what} needs colour frames (or DNG for a channel), this one is grey")


def _weigh_colour(rgb: np.ndarray, weights) -> np.ndarray:
    """(H, W, 3) R, G, B -> (H, W) float32 sum of weighted channels, +inf where a weighted channel is clipped."""
    used = [c for c in range(3) if weights[c] != 0]
    if len(used) == 1 and weights[used[0]] == 1:
        out = rgb[:, :, used[0]].astype(np.float32)
    else:
        out = np.zeros(rgb.shape[:2], np.float32)
        for c in used:
            out += np.float32(weights[c]) * rgb[:, :, c]
    if np.issubdtype(rgb.dtype, np.integer):
        top = np.iinfo(rgb.dtype).max
        clipped = rgb[:, :, used[0]] == top
        for c in used[1:]:
            clipped |= rgb[:, :, c] == top
        out[clipped] = np.inf
    return out


def _read_dng(path: Path, options: ReaderOptions) -> np.ndarray:
    import rawpy

    if options.weights is not None:
        raise ValueError(f"{path}: --weights apply to colour frames; for a DNG (a raw mosaic) choose --channel r|g|b|grey")
    try:
        with rawpy.imread(str(path)) as raw:
            mosaic = raw.raw_image_visible.astype(np.float32)
            colours = raw.raw_colors_visible
            black = np.asarray(raw.black_level_per_channel, np.float32)[colours]
            white = float(raw.white_level)
            desc = raw.color_desc.decode("ascii", "replace").upper()
    except (rawpy.LibRawError, OSError) as err:
        raise ValueError(f"{path}: cannot read DNG ({err})") from None
    saturated = mosaic >= white
    img = mosaic - black
    img[saturated] = np.inf
    if options.channel != "grey":
        keep = np.array([c == options.channel.upper() for c in desc])   # e.g. "RGBG": both greens
        if not keep.any():
            raise ValueError(f"{path}: the sensor's colour filter ({desc}) has no {options.channel.upper()} photosites")
        img[~keep[colours]] = np.nan
    return img


def pose_folders(capture_dir, glob: str | None = None) -> list[Path]:
    """The pose folders of a capture folder, sorted by name.

    ``glob`` (relative to ``capture_dir``, e.g. ``"scan_*"``) selects them; by default the
    ``pose_*`` folders, or - when there are none - the capture folder itself, as one pose (its
    frames directly inside). Files beside pose folders are ignored.
    """
    capture_dir = Path(capture_dir)
    if not capture_dir.is_dir():
        raise FileNotFoundError(f"{capture_dir}: no such capture folder")
    poses = sorted(p for p in capture_dir.glob(glob or DEFAULT_POSES) if p.is_dir())
    if poses:
        return poses
    if glob:
        raise ValueError(f"{capture_dir}: no folder matches --poses {glob!r}")
    if any(p.is_file() and not p.name.startswith(".") for p in capture_dir.iterdir()):
        return [capture_dir]
    raise ValueError(f"{capture_dir}: no pose_* folders and no frames (expected CAPDIR/pose_00/0000.png ... "
                     f"or the frames of one pose in CAPDIR)")


def frame_files(pose_dir, sequence: PhaseSequence, files: str | None = None) -> list[tuple[int, Path]]:
    """``[(index, path)]`` of a pose folder in display order.

    ``files``: a file-name pattern overriding the sequence's (frames with their own ``file``
    keep it). Every frame must have its file; a name without an image extension matches one with
    any of :data:`EXTENSIONS` (two are an error). In a ``pose_*`` folder with the default names
    every other file (except hidden ones) is an error naming it; otherwise other files are ignored.
    ValueError naming the file or folder.
    """
    pose_dir = Path(pose_dir)
    if not pose_dir.is_dir():
        raise FileNotFoundError(f"{pose_dir}: no such pose folder")
    try:
        names = sequence.file_names(files)
    except ValueError as err:
        raise ValueError(f"{'--files' if files is not None else 'sequence'}: {err}") from None
    default = files is None and sequence.files is None and not any(f.file for f in sequence.frames)
    strict = default and pose_dir.name.startswith("pose_")
    listings: dict[Path, dict[str, list[Path]]] = {}

    def listing(folder: Path) -> dict[str, list[Path]]:
        """{stem: [frame files]} and {name: [file]} of one folder, read once."""
        if folder not in listings:
            entries: dict[str, list[Path]] = {}
            if folder.is_dir():
                for p in sorted(folder.iterdir()):
                    if p.name.startswith(".") or not p.is_file():
                        continue
                    entries.setdefault(p.name, []).append(p)
                    if p.suffix.lower().lstrip(".") in EXTENSIONS:
                        entries.setdefault("\0" + p.name[:-len(p.suffix)], []).append(p)
            listings[folder] = entries
        return listings[folder]

    found: dict[int, Path] = {}
    missing = []
    for index, name in names.items():
        target = pose_dir / name
        entries = listing(target.parent)
        if Path(name).suffix.lower().lstrip(".") in EXTENSIONS:
            hits = entries.get(target.name, [])
        else:
            hits = entries.get("\0" + target.name, [])
        if not hits:
            missing.append(name)
        elif len(hits) > 1:
            raise ValueError(f"{hits[1]}: frame {index} is also {hits[0].name}")
        else:
            found[index] = hits[0]
    if strict:
        _check_strict(pose_dir, sequence, found)
    if missing:
        shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
        how = (f"named by --files {files!r}" if files is not None else f"named by the sequence's files {sequence.files!r}"
               if sequence.files is not None else "NNNN.ext: frame index, any image extension" if default
               else "named by the sequence")
        hint = ("; no frame of the sequence is here (a capture folder holds pose_* folders, or one pose's frames)"
                if len(missing) == len(names) else "")
        raise ValueError(f"{pose_dir}: missing frame(s) {shown} ({len(missing)} of {len(names)}; {how}){hint}")
    return [(f.index, found[f.index]) for f in sequence.frames]


def _check_strict(pose_dir: Path, sequence: PhaseSequence, found: dict[int, Path]) -> None:
    """raxel's own layout: every file in the pose folder is a frame of the sequence."""
    import re

    wanted = set(sequence.indices)
    used = set(found.values())
    for p in sorted(pose_dir.iterdir()):
        if p.name.startswith(".") or p in used:
            continue
        m = re.match(r"^(\d+)\.([A-Za-z0-9]+)$", p.name)
        if not m or m.group(2).lower() not in EXTENSIONS or not p.is_file():
            raise ValueError(f"{p}: unexpected file in a pose folder (expected NNNN.{{{','.join(EXTENSIONS)}}}, "
                             f"or give the frames' names: sequence \"files\" / decode --files)")
        index = int(m.group(1))
        if index not in wanted:
            raise ValueError(f"{p}: frame {index} is not in the sequence (frames {min(wanted)}..{max(wanted)})")
        if index in found:
            raise ValueError(f"{p}: frame {index} is also {found[index].name}")
        raise ValueError(f"{p}: frame {index} must be named {index:04d}.ext (four or more digits)")


class _Shapes:
    """Checks that every frame of a pose has the first one's size and type."""

    def __init__(self):
        self.first = None

    def check(self, path: Path, img: np.ndarray) -> np.ndarray:
        if self.first is None:
            self.first = (path, img.shape, img.dtype)
            return img
        first, shape, dtype = self.first
        if img.shape != shape:
            raise ValueError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, {first.name} is {shape[1]}x{shape[0]}")
        if img.dtype != dtype:
            raise ValueError(f"{path}: image type {img.dtype} differs from {first.name} ({dtype})")
        return img


def read_frames(files, options: ReaderOptions = ReaderOptions()) -> Iterator[tuple[int, np.ndarray]]:
    """``(index, image)`` of ``files`` ([(index, path)]) in their order, read ahead on
    ``options.threads`` threads, at most ``options.ahead`` frames beyond the one consumed.

    A read error is raised (naming the file) when its frame's turn comes; closing the generator
    (or an exception, Ctrl-C, in the consumer) cancels the reads not started.
    """
    shapes = _Shapes()
    if options.threads == 1:
        for index, path in files:
            yield index, shapes.check(path, read_frame(path, options))
        return
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=options.threads, thread_name_prefix="raxel-read")
    pending: collections.deque = collections.deque()
    todo = iter(files)
    try:
        for index, path in todo:
            pending.append((index, path, pool.submit(read_frame, path, options)))
            if len(pending) > options.ahead:
                break
        while pending:
            index, path, future = pending.popleft()
            img = future.result()
            for index_next, path_next in todo:   # keep ``ahead`` reads in flight
                pending.append((index_next, path_next, pool.submit(read_frame, path_next, options)))
                break
            yield index, shapes.check(path, img)
    finally:
        for *_, future in pending:
            future.cancel()
        pool.shutdown(wait=False, cancel_futures=True)


def decode_pose_folder(pose_dir, sequence: PhaseSequence, options: DecodeOptions = DecodeOptions(),
                       progress: Callable[[int], object] | None = None, *, reader: ReaderOptions = ReaderOptions(),
                       files: str | None = None) -> PoseDecoding:
    """Decode one pose folder, streaming its frames (``progress(1)`` after each).

    ``reader``: how files become images (channel, weights, read-ahead threads); ``files``: a
    file-name pattern overriding the sequence's (see :func:`frame_files`).
    """
    frames = read_frames(frame_files(pose_dir, sequence, files), reader)
    try:   # a fresh array per file: the decoder may keep it without a copy
        return decode_frames(sequence, frames, options, progress, copy=False)
    finally:
        frames.close()
