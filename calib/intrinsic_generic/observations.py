"""Dense screen correspondences of one camera, read from a ``raxel.registration`` file.

Every pose holds, per camera pixel, the screen point it sees (mm in that screen's frame: texture
pixel (x, y) at ``(x * pitch, y * pitch, 0)``), its standard deviation and a validity flag, and
per pose the decoder's model error (:class:`PoseModelError`).

Model error. With few phase shifts (4: the 3rd harmonic of an S-shaped or gamma-mismatched
response) a display's or camera's harmonics alias into the phase: a bias of every pixel that
depends on its phase, so it repeats with every fringe and is correlated between neighbouring
pixels. The decoder sizes it from the frequencies' disagreement and adds it to sigma in
quadrature (``patterns.decode.PoseDecoding.model_error``), so each observation's sigma is already
``sqrt(sigma_noise^2 + b^2)``, ``b`` the bias size, and the line fit weighs a biased pose down by
it. Over one pixel's tilted poses the bias is effectively independent (each pose shows the pixel
another part of a fringe), and the per-ray covariance stays honest; what does not average like
noise is its pattern across pixels (a fringe-periodic ripple of the ray field) and, on a linear
stage, the pixels near the stage axis, which see the same fringe phase at every position. The
rule (:func:`biased_poses`): a pose whose bias exceeds ``max_ratio`` (default 1) times its noise
on either axis - most of its error is then that correlated pattern - or whose frequencies
disagree beyond the noise with no model error in its sigma, is left out of the calibration, unless
the caller keeps it (``GenericOptions.keep_biased_poses``, ``--keep-biased-poses``). Leaving a
pose out costs its information: on the whole-chain scene with 3 of 10 poses biased 3x their noise
(``tests/test_calib_generic_model_error.py``) the rays at 450 mm are 86 um RMS from the truth
without them, 75 um with them kept; both honest against the reported sigma.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Observations", "PoseModelError", "read_observations", "biased_poses", "pose_subset", "MIN_POSES", "MAX_BIAS_RATIO"]

#: A pixel needs this many poses for its line to be tested (two points always fit a line).
MIN_POSES = 3
#: a pose whose model error (bias, screen px) exceeds this many times its noise is left out
MAX_BIAS_RATIO = 1.0


@dataclass(frozen=True)
class PoseModelError:
    """The decoder's model error of one pose (``patterns.decode.PoseDecoding``), per axis.

    eps_rad : {axis: radians}, the systematic phase error added to every frequency's sigma
    bias_px : {axis: screen px}, the median part it adds to the reported sigma (in quadrature)
    noise_px : {axis: screen px}, the median reported sigma without it
    scatter : the frequencies' disagreement before it (median chi-square over its expectation, 1 = noise)
    derived : the sizes were derived (``raxel.registration`` v1, which stored only ``eps_rad``):
        ``bias = eps x finest fringe / 2 pi``, ``noise = sqrt(median sigma^2 - bias^2)``
    """

    eps_rad: dict
    bias_px: dict
    noise_px: dict
    scatter: float = float("nan")
    derived: bool = False

    @property
    def ratio(self) -> float:
        """The largest bias / noise over the axes (0 without a model error, NaN when unknown)."""
        r = [b / n for a, b in self.bias_px.items() if b is not None and (n := self.noise_px.get(a))]
        if not r and any(self.bias_px.values()):
            return float("nan")
        return max(r, default=0.0)

    @property
    def unsized(self) -> bool:
        """The frequencies disagree beyond the noise (``scatter`` above the decoder's threshold) but
        an axis's sigma holds no model error (decoded with ``--no-model-error``, or the error beyond
        the decoder's largest)."""
        from patterns.decode import MODEL_SCATTER

        return bool(self.scatter > MODEL_SCATTER) and any(not v for v in self.eps_rad.values())

    def to_summary(self) -> dict:
        return {"eps_rad": self.eps_rad, "bias_px": self.bias_px, "noise_px": self.noise_px, "ratio": _finite(self.ratio),
                "scatter": _finite(self.scatter), "derived": self.derived}


def _finite(v):
    import math

    return float(v) if v is not None and math.isfinite(v) else None


def biased_poses(obs: "Observations", max_ratio: float = MAX_BIAS_RATIO) -> dict[str, str]:
    """{pose name: reason} of the poses the model-error rule leaves out (see the module docstring):
    bias above ``max_ratio`` x noise on an axis, or a disagreement beyond the noise that sigma does
    not hold. Poses without the decoder's statistics (``model_errors`` lacks them) pass."""
    out = {}
    for name in obs.pose_names:
        e = obs.model_errors.get(name)
        if e is None:
            continue
        if e.unsized:
            out[name] = (f"its frequencies disagree {e.scatter:.1f}x beyond the noise and its sigma holds no model error "
                         "(decoded with --no-model-error, or an error beyond the decoder's 0.15 rad)")
        elif e.ratio > max_ratio:
            worst = max((a for a in e.bias_px if e.noise_px.get(a)), key=lambda a: e.bias_px[a] / e.noise_px[a])
            out[name] = (f"model error {e.bias_px[worst]:.3g} px ({worst}) = {e.ratio:.1f}x its noise "
                         f"{e.noise_px[worst]:.3g} px > {max_ratio:g}x")
    return out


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
    model_errors : {pose name: PoseModelError} from the registration's decode statistics (poses
        without them are absent)
    """

    screen_mm: np.ndarray
    sigma_mm: np.ndarray
    valid: np.ndarray
    pose_names: tuple[str, ...]
    pitch_mm: float | tuple[float, float]
    source: str = ""
    digest: str = ""
    screen_size: tuple[int, int] | None = None
    model_errors: dict = field(default_factory=dict)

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


def pose_subset(obs: Observations, poses) -> Observations:
    """The observations of the poses ``poses`` (indices, in that order)."""
    from dataclasses import replace

    idx = np.asarray(poses, dtype=int)
    return replace(obs, screen_mm=obs.screen_mm[idx], sigma_mm=obs.sigma_mm[idx], valid=obs.valid[idx],
                   pose_names=tuple(obs.pose_names[i] for i in idx))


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
    names, shapes, screen, sigma, valid, errors = [], {}, [], [], [], {}
    with open_registration(path) as (attrs, poses):
        screen_size = attrs["screen_size"]  # pose by pose: memory stays at the result + one pose
        for name, read in poses(("screen_xy", "sigma", "valid")):
            p = read()
            if error := _model_error(read.decoding, attrs["sequence"], p):
                errors[name] = error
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
    return Observations(screen, sigma, valid, names, stored, str(path), _sha256(path), tuple(screen_size), errors)


def _model_error(decoding: dict, sequence, pose: dict) -> PoseModelError | None:
    """The pose's :class:`PoseModelError` from its ``decoding`` statistics (None without them);
    a v1 file's sizes are derived from ``eps`` (see :attr:`PoseModelError.derived`)."""
    eps = {a: v for a, v in (decoding.get("model_error") or {}).items()}
    if not eps:
        return None
    scatter = decoding.get("scatter")
    scatter = float("nan") if scatter is None else float(scatter)
    if "model_error_px" in decoding:
        return PoseModelError(eps, dict(decoding["model_error_px"]), dict(decoding.get("noise_px") or {}), scatter)
    bias, noise = {}, {}
    for a, e in eps.items():
        finest = max(f.periods for f in sequence.frames if f.kind == "phase" and f.axis == a)
        bias[a] = (e or 0.0) * sequence.length[a] / finest / (2 * np.pi)
        s = pose["sigma"][..., "xy".index(a)][pose["valid"]]
        s = s[np.isfinite(s)]
        noise[a] = float(np.sqrt(max(np.median(s) ** 2 - bias[a] ** 2, 0.0))) if s.size else None
    return PoseModelError(eps, bias, noise, scatter, derived=True)
