"""Dense screen correspondences of one camera, read from a ``raxel.registration`` file.

Every pose holds, per camera pixel, the screen point it sees (mm in that screen's frame: texture
pixel (x, y) at ``(x * pitch, y * pitch, 0)``), its standard deviation and a validity flag.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Observations", "read_observations", "MIN_POSES"]

#: A pixel needs this many poses for its line to be tested (two points always fit a line).
MIN_POSES = 3


@dataclass(frozen=True)
class Observations:
    """Screen points seen by every pixel of one camera at K screen poses.

    screen_mm : (K, H, W, 2) float32, mm in each pose's screen frame, NaN where invalid
    sigma_mm : (K, H, W, 2) float32, mm, standard deviation of each coordinate
    valid : (K, H, W) bool
    pose_names : K names, in the registration's order
    pitch_mm : the declared pitch the screen pixels were scaled by (a number, or (x, y))
    screen_size : (width, height) screen pixels of the decoded sequence (None: unknown)
    source : where the data came from (file path) and ``digest`` its SHA-256
    """

    screen_mm: np.ndarray
    sigma_mm: np.ndarray
    valid: np.ndarray
    pose_names: tuple[str, ...]
    pitch_mm: float | tuple[float, float]
    source: str = ""
    digest: str = ""
    screen_size: tuple[int, int] | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        k, h, w = self.valid.shape
        return w, h

    @property
    def n_poses(self) -> int:
        return self.valid.shape[0]

    def flat(self, index: np.ndarray):
        """Observations of flat pixel indices ``index`` (n,): S (K, n, 2) mm, sigma (K, n, 2) mm, mask (K, n)."""
        k = self.n_poses
        index = np.asarray(index)
        if len(index) and index[-1] - index[0] == len(index) - 1 and (np.diff(index) == 1).all():
            index = slice(int(index[0]), int(index[-1]) + 1)  # a run of pixels: a view, no gather
        S = self.screen_mm.reshape(k, -1, 2)[:, index].astype(np.float64)
        sig = self.sigma_mm.reshape(k, -1, 2)[:, index].astype(np.float64)
        m = self.valid.reshape(k, -1)[:, index].copy()
        return S, sig, m


def _stack_consuming(arrays: list) -> np.ndarray:
    """``np.stack(arrays)`` that frees each input as it is copied (peak: the result + one input)."""
    out = np.empty((len(arrays),) + arrays[0].shape, arrays[0].dtype)
    for i in range(len(arrays)):
        out[i] = arrays[i]
        arrays[i] = None
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_observations(path, pitch_mm, subpixels: str = "none") -> Observations:
    """Read a registration file and convert its screen pixels to mm with ``pitch_mm`` (a number,
    or (x, y) for non-square screen pixels).

    ``subpixels``: the panel's sub-pixel layout (``rigs.screens.SUBPIXEL_LAYOUTS``). On an RGB
    stripe the red and blue emitters sit 1/3 pixel left and right of the green, so a pose decoded
    from one colour channel (the registration's ``reader`` weights) sees columns shifted by the
    weighted emitter offset, which is added to x here. (A DNG decoded as ``grey`` mixes photosites
    of all colours pixel by pixel: decode each ``--channel`` for such a panel.)

    Raises ``ValueError`` naming the file when it is not a registration, its poses differ in
    image size, it has fewer than :data:`MIN_POSES` poses, or no pixel is valid in enough poses.
    """
    from patterns.registration import open_registration

    path = Path(path)
    pitch = np.broadcast_to(np.asarray(pitch_mm, dtype=float) if np.ndim(pitch_mm) else float(pitch_mm), (2,)) \
        if isinstance(pitch_mm, (int, float, tuple, list, np.ndarray)) else np.array([np.nan, np.nan])
    if not (np.isfinite(pitch).all() and (pitch > 0).all()):
        raise ValueError(f"the screen pixel pitch must be a positive number of mm (or x, y), got {pitch_mm!r}")
    scale = pitch.astype(np.float32)
    names, shapes, screen, sigma, valid = [], {}, [], [], []
    with open_registration(path) as (attrs, poses):
        screen_size = attrs["screen_size"]  # pose by pose: memory stays at the result + one pose
        for name, read in poses(("screen_xy", "sigma", "valid")):
            p = read()
            if subpixels != "none":
                from rigs.screens import subpixel_offset_px

                weights = (read.reader or {}).get("weights", (0.2126, 0.7152, 0.0722))
                p["screen_xy"][..., 0] += np.float32(subpixel_offset_px(subpixels, weights))
            shapes[name] = p["valid"].shape
            if len(set(shapes.values())) != 1:
                listing = ", ".join(f"{n}: {s[1]}x{s[0]}" for n, s in shapes.items())
                raise ValueError(f"{path}: poses have different image sizes ({listing})")
            ok = p["valid"] & np.isfinite(p["screen_xy"]).all(axis=2) & (np.isfinite(p["sigma"]) & (p["sigma"] > 0)).all(axis=2)
            names.append(name)
            valid.append(ok)
            screen.append(np.where(ok[..., None], p["screen_xy"], np.nan).astype(np.float32) * scale)
            sigma.append(np.where(ok[..., None], p["sigma"], np.nan).astype(np.float32) * scale)
            del p
    if len(names) < MIN_POSES:
        raise ValueError(f"{path}: {len(names)} pose(s); generic calibration needs at least {MIN_POSES} screen poses")
    valid = np.stack(valid)
    if not (valid.sum(axis=0) >= MIN_POSES).any():
        raise ValueError(f"{path}: no pixel is valid in {MIN_POSES} or more poses (valid pixels per pose: "
                         + ", ".join(f"{n} {int(v.sum())}" for n, v in zip(names, valid)) + ")")
    screen, sigma, names = _stack_consuming(screen), _stack_consuming(sigma), tuple(names)
    stored = float(pitch[0]) if pitch[0] == pitch[1] else (float(pitch[0]), float(pitch[1]))
    return Observations(screen, sigma, valid, names, stored, str(path), _sha256(path), tuple(screen_size))
