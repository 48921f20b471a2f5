"""Generate phase-shift sequences and their frame images."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from .sequence import AXES, Frame, PhaseSequence

__all__ = ["make_sequence", "render_frame", "write_sequence"]


def make_sequence(
    screen_size: tuple[int, int],
    *,
    periods: Sequence[float] = (1, 4, 16, 64),
    shifts: int = 12,
    axes: Sequence[str] = ("x", "y"),
    white_black: bool = False,
    gamma: float | None = None,
    bit_depth: int = 8,
    amplitude: float = 0.5,
) -> PhaseSequence:
    """A sequence of ``len(axes) x len(periods) x shifts`` phase frames (plus white and black).

    Frames are ordered axis by axis, coarse to fine, shift ``2 pi k / shifts`` for k = 0..shifts-1;
    ``white_black`` appends a white and a black frame. ``gamma`` pre-compensates a display gamma
    (values ``v ** (1 / gamma)`` so the displayed luminance is sinusoidal).

    Every period is shown with the same contrast; what the camera keeps of it depends on its
    fringe in camera pixels (``extent / periods`` screen px times the magnification): a defocus
    disk of radius r camera px keeps ``2 J1(2 pi r / fringe) / (2 pi r / fringe)`` and extinguishes
    fringes of 1.64 r. :func:`patterns.defocus.plan` (``raxel patterns generate --plan
    --blur-radius-px R --camera-px-per-screen-px M``) says which periods survive a given blur;
    the decoder measures it (:attr:`patterns.PoseDecoding.modulation_ratio`).
    """
    if shifts < 3:
        raise ValueError(f"shifts must be >= 3, got {shifts}")
    if not periods:
        raise ValueError("periods must not be empty")
    if bad := [a for a in axes if a not in AXES]:
        raise ValueError(f"axes must be 'x' and/or 'y', got {bad}")
    frames = []
    for axis in axes:
        for p in periods:
            for k in range(shifts):
                frames.append(Frame(index=len(frames), axis=axis, periods=float(p), shift=2 * math.pi * k / shifts))
    if white_black:
        frames.append(Frame(index=len(frames), kind="white"))
        frames.append(Frame(index=len(frames), kind="black"))
    return PhaseSequence(screen_size=tuple(screen_size), frames=frames, gamma=gamma, bit_depth=bit_depth,
                         mean=0.5, amplitude=amplitude)


def render_frame(sequence: PhaseSequence, frame: Frame) -> np.ndarray:
    """The image (height, width) uint8 or uint16 (``sequence.bit_depth``) of one frame.

    Uses the sequence's mean and amplitude (0.5, 0.5 when it has none), which must then lie in
    [0, 1] of full scale.
    """
    w, h = sequence.screen_size
    mean = 0.5 if sequence.mean is None else sequence.mean
    amplitude = 0.5 if sequence.amplitude is None else sequence.amplitude
    if not (0 <= mean - amplitude and mean + amplitude <= 1 and amplitude > 0):
        raise ValueError(f"cannot render a sequence whose mean +- amplitude ({mean:g} +- {amplitude:g}) is not "
                         "within [0, 1] of full scale")
    top = 2**sequence.bit_depth - 1
    dtype = np.uint8 if sequence.bit_depth == 8 else np.uint16
    if frame.kind != "phase":
        return np.full((h, w), top if frame.kind == "white" else 0, dtype=dtype)
    n = sequence.extent(frame.axis)
    c = np.arange(n, dtype=np.float64) - sequence.origin[frame.axis]
    theta = sequence.sign * 2 * np.pi * frame.periods * c / sequence.length[frame.axis]
    v = mean + amplitude * np.cos(theta + sequence.phase_offset + frame.shift)
    v = np.clip(v, 0.0, 1.0)
    if sequence.gamma is not None:
        v = v ** (1.0 / sequence.gamma)
    profile = np.rint(v * top).astype(dtype)
    if frame.axis == "x":
        return np.broadcast_to(profile[None, :], (h, w)).copy()
    return np.broadcast_to(profile[:, None], (h, w)).copy()


def write_sequence(sequence: PhaseSequence, folder, progress=None, *, overwrite: bool = False) -> Path:
    """Write ``folder/sequence.json`` and one PNG per frame, ``folder/NNNN.png`` (NNNN = index).

    Never deletes what raxel did not write. A folder holding a raxel ``sequence.json`` is raxel's:
    the frames that file lists are replaced (those the new sequence does not have are removed, so
    no stale frame remains), after checking that each still holds the image raxel rendered for it;
    other files are left alone. Any other non-empty folder is refused unless ``overwrite``, which
    writes the frames and ``sequence.json`` into it and removes nothing.
    Returns the path of ``sequence.json``, written last so that a complete folder has one.
    """
    import cv2

    from ._files import atomic_path

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{folder}: exists and is not a folder")
    stale = _previous_frames(folder, overwrite)
    keep = {f"{frame.index:04d}.png" for frame in sequence.frames}
    folder.mkdir(parents=True, exist_ok=True)
    for path in stale:
        if path.name not in keep:
            path.unlink()
    for frame in sequence.frames:
        path = folder / f"{frame.index:04d}.png"
        ok, buf = cv2.imencode(".png", render_frame(sequence, frame), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            raise OSError(f"{path}: could not encode frame")
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.tobytes())
        if progress:
            progress(1)
    sequence.save(folder / "sequence.json")
    return folder / "sequence.json"


def _previous_frames(folder: Path, overwrite: bool) -> list[Path]:
    """The frame files of the raxel sequence already in ``folder`` (checked to be raxel's renders);
    ValueError for a non-empty folder that is not raxel's unless ``overwrite``."""
    import cv2

    from .sequence import load_sequence

    if not folder.is_dir() or not any(folder.iterdir()):
        return []
    try:
        previous = load_sequence(folder / "sequence.json")
    except (OSError, ValueError):
        if overwrite:
            return []
        raise ValueError(f"{folder}: the folder is not empty and holds no raxel sequence.json, so raxel did not "
                         f"create it; choose a new or empty folder, or pass --overwrite to write the frames into it "
                         f"(nothing else in it is touched)") from None
    frames = []
    for frame in previous.frames:
        path = folder / f"{frame.index:04d}.png"
        if not path.exists():
            continue
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None or not np.array_equal(image, render_frame(previous, frame)):
            raise ValueError(f"{path}: listed by {folder / 'sequence.json'} but not the frame raxel rendered for it, "
                             f"so it is not raxel's to replace; move it away or choose another folder")
        frames.append(path)
    return frames
