"""Streaming decoder: camera frames of a phase-shift sequence -> per-pixel screen coordinates.

Frames are added one at a time (any order) as integer or float images. The frames of one
(axis, periods) group are held in their own dtype (never as floats) until the group is complete;
the group is then fitted in cache-sized row blocks (:func:`patterns.phase.fit_group`) and only
its phase and phase-variance factor are kept. Memory for a 4056 x 3040 capture of the default
96-frame sequence stays near 1.5 GB when frames arrive in display order (groups one after the
other); an interleaved order holds every open group's frames.

Validity (each test physically motivated, none tuned to a simulator):

* modulation against noise: every frequency's phase standard deviation ``sigma_I sqrt(q) <=
  max_phase_sigma``, with ``sigma_I`` from the fit residuals of all the pixel's groups pooled
  over its 5 x 5 neighbourhood;
  the dark background and the bezel have no modulation;
* saturation: a pixel clipped in any frame (phase or white/black) is invalid;
* fringe order: posterior probability of the chosen orders ``>= min_posterior``;
* consistency: the frequencies' coordinates agree (chi-square with F - 1 dof below the
  ``consistency_p`` quantile) - catches mixed pixels at the screen edge, moire and motion;
* extent: the coordinate lies on the screen (within 3 sigma of [-0.5, size - 0.5]).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .phase import fit_group, shift_design
from .sequence import PhaseSequence
from .unwrap import METHODS, unwrap

__all__ = ["DecodeOptions", "PoseDecoding", "PhaseDecoder", "decode_frames"]

POOL = 5  # side of the neighbourhood over which fit residuals are pooled into a noise estimate
CLIP_PIXELS = 20  # pixels piled up at the top value that reveal clipping


@dataclass(frozen=True, kw_only=True)
class DecodeOptions:
    """Options of :class:`PhaseDecoder`.

    method : "probabilistic" (joint-likelihood fringe orders with posterior) or "hierarchical"
    min_posterior : minimum posterior probability of the chosen fringe orders
    max_phase_sigma : maximum phase standard deviation of any frequency, radians
    consistency_p : false-rejection probability of the frequencies' consistency test
    saturation : intensity at or above which a pixel counts as clipped; None: detected from the
        data (see :meth:`PhaseDecoder.saturated`)
    noise : intensity noise standard deviation to use instead of the fit residuals (needed when
        the shifts leave no residual, e.g. 3-step sequences)
    threads : worker threads for fitting and unwrapping
    block_pixels : pixels per work block (cache-sized)
    """

    method: str = "probabilistic"
    min_posterior: float = 0.99
    max_phase_sigma: float = 0.3
    consistency_p: float = 1e-6
    saturation: float | None = None
    noise: float | None = None
    threads: int = 2
    block_pixels: int = 1 << 15

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if not 0 <= self.min_posterior <= 1:
            raise ValueError(f"min_posterior must be in [0, 1], got {self.min_posterior}")
        if not self.max_phase_sigma > 0:
            raise ValueError(f"max_phase_sigma must be > 0, got {self.max_phase_sigma}")
        if not 0 < self.consistency_p < 1:
            raise ValueError(f"consistency_p must be in (0, 1), got {self.consistency_p}")
        if self.noise is not None and not self.noise > 0:
            raise ValueError(f"noise must be > 0, got {self.noise}")
        if self.threads < 1 or self.block_pixels < 1:
            raise ValueError("threads and block_pixels must be >= 1")


@dataclass(frozen=True)
class PoseDecoding:
    """Decoded screen coordinates of one pose (camera image H x W).

    screen_xy : (H, W, 2) float32, screen pixels (x = i is the centre of column i); NaN where invalid
    sigma : (H, W, 2) float32, standard deviation of screen_xy, screen pixels; NaN where invalid
    valid : (H, W) bool, every decoded axis valid
    modulation : (H, W) float32, mean fringe amplitude B over the groups, intensity units
    posterior : (H, W, 2) float32, probability of the chosen fringe orders per axis (NaN: axis absent)
    noise : (H, W) float32, intensity noise standard deviation used, intensity units
    """

    screen_xy: np.ndarray
    sigma: np.ndarray
    valid: np.ndarray
    modulation: np.ndarray
    posterior: np.ndarray
    noise: np.ndarray


class PhaseDecoder:
    """Accumulate the frames of one pose and decode them.

    Parameters
    ----------
    sequence : the displayed sequence
    image_shape : (H, W) of the camera images
    options : DecodeOptions

    Use ``add(index, image)`` for every frame of the sequence, then ``result()``.
    """

    def __init__(self, sequence: PhaseSequence, image_shape: tuple[int, int], options: DecodeOptions = DecodeOptions()):
        self.sequence = sequence
        self.options = options
        self.shape = tuple(int(v) for v in image_shape)
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f"image_shape must be (H, W), got {image_shape}")
        self._groups = sequence.groups()
        self._designs = {key: shift_design([f.shift for f in frames]) for key, frames in self._groups.items()}
        self._slot = {}
        for key, frames in self._groups.items():
            for k, f in enumerate(frames):
                self._slot[f.index] = (key, k)
        self._other = {f.index for f in sequence.frames if f.kind != "phase"}
        self._seen: set[int] = set()
        self._buffers: dict = {}
        self._filled: dict = {}
        self._theta: dict = {}
        self._factor: dict = {}
        h, w = self.shape
        self._rss = np.zeros((h, w), np.float32)
        self._dof = 0
        self._bsum = np.zeros((h, w), np.float32)
        self._peak = None  # per-pixel maximum over all frames, input dtype
        self._dtype = None

    # -- frames --------------------------------------------------------------------------------

    def saturated(self) -> np.ndarray:
        """(H, W) bool: pixels clipped in any frame added so far.

        With ``options.saturation`` unset: float frames are clipped where a reader marked them +inf;
        integer frames where they reach the highest value seen, if at least ``CLIP_PIXELS`` pixels
        (or 1e-4 of the image) pile up exactly there - clipping stacks pixels at one value, an
        unclipped image has only a few at its maximum - so left- and right-aligned 10-16 bit data
        both work.
        """
        peak = self._peak
        if self.options.saturation is not None:
            return peak >= self.options.saturation
        if not np.issubdtype(peak.dtype, np.integer):
            return np.isinf(peak)
        top = peak.max()
        at_top = peak == top
        if at_top.sum() >= max(CLIP_PIXELS, 1e-4 * peak.size):
            return at_top
        return np.zeros(peak.shape, bool)

    def add(self, index: int, image: np.ndarray) -> None:
        """Add frame ``index`` (an index of the sequence): image (H, W), integer or float."""
        image = np.asarray(image)
        if index in self._seen:
            raise ValueError(f"frame {index} was added twice")
        if index not in self._slot and index not in self._other:
            raise ValueError(f"frame {index} is not in the sequence")
        if image.shape != self.shape:
            raise ValueError(f"frame {index} is {image.shape[1::-1] if image.ndim >= 2 else image.shape} "
                             f"(W, H), expected {self.shape[::-1]}")
        if not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
            raise ValueError(f"frame {index}: unsupported image dtype {image.dtype}")
        if self._dtype is None:
            self._dtype = image.dtype
        elif image.dtype != self._dtype:
            raise ValueError(f"frame {index} is {image.dtype}, earlier frames are {self._dtype}")
        self._seen.add(index)
        if self._peak is None:
            self._peak = image.copy()
        else:
            np.maximum(self._peak, image, out=self._peak)
        if index in self._other:
            return
        key, k = self._slot[index]
        buf = self._buffers.get(key)
        if buf is None:
            buf = self._buffers[key] = np.empty((len(self._groups[key]),) + self.shape, image.dtype)
            self._filled[key] = 0
        buf[k] = image
        self._filled[key] += 1
        if self._filled[key] == len(buf):
            self._fit(key, self._buffers.pop(key))

    def _blocks(self):
        h, w = self.shape
        rows = max(1, self.options.block_pixels // w)
        return [slice(r, min(h, r + rows)) for r in range(0, h, rows)]

    def _map(self, fn, items):
        from threadpoolctl import threadpool_limits

        # small (K, N) @ (N, n) products: BLAS threads only add overhead; parallelism is ours
        with threadpool_limits(1, user_api="blas"):
            if self.options.threads == 1:
                return [fn(i) for i in items]
            with ThreadPoolExecutor(self.options.threads) as pool:
                return list(pool.map(fn, items))

    def _fit(self, key, buf: np.ndarray) -> None:
        design = self._designs[key]
        theta = np.empty(self.shape, np.float32)
        factor = np.empty(self.shape, np.float32)
        n = buf.shape[0]

        def work(rows):
            block = buf[:, rows]
            x = block.reshape(n, -1).astype(np.float32)
            with np.errstate(invalid="ignore", over="ignore"):
                t, b, q, rss = fit_group(design, x)
            shape = block.shape[1:]
            theta[rows] = t.reshape(shape)
            factor[rows] = q.reshape(shape)
            self._rss[rows] += rss.reshape(shape)
            self._bsum[rows] += b.reshape(shape)

        self._map(work, self._blocks())
        self._theta[key] = theta
        self._factor[key] = factor
        self._dof += design.dof

    # -- result --------------------------------------------------------------------------------

    def missing(self) -> list[int]:
        """Sequence indices not added yet."""
        return sorted(set(self.sequence.indices) - self._seen)

    def _pooled_variance(self) -> np.ndarray:
        """Intensity noise variance per pixel: fit residuals pooled over the pixel's groups and its
        5 x 5 neighbourhood (sensor noise varies smoothly with the light level; 25 x the dof keeps
        the thresholds that use it from being fooled by a lucky small residual)."""
        import cv2

        finite = np.isfinite(self._rss)
        rss = np.where(finite, self._rss, 0).astype(np.float32)
        k = (POOL, POOL)
        total = cv2.boxFilter(rss, -1, k, normalize=False, borderType=cv2.BORDER_REFLECT)
        count = cv2.boxFilter(finite.astype(np.float32), -1, k, normalize=False, borderType=cv2.BORDER_REFLECT)
        with np.errstate(invalid="ignore", divide="ignore"):
            var = total / (count * np.float32(self._dof))
        step = 1.0 if np.issubdtype(self._dtype, np.integer) else 0.0
        return np.where(finite, np.maximum(var, np.float32(step / 12 + 1e-12)), np.nan).astype(np.float32)

    def result(self) -> PoseDecoding:
        """Decode the added frames (all frames of the sequence must have been added)."""
        from scipy.special import chdtri

        if missing := self.missing():
            raise ValueError(f"missing frames {missing[:10]}{' ...' if len(missing) > 10 else ''} of the sequence")
        opts = self.options
        h, w = self.shape
        if opts.noise is not None:
            var_i = np.full((h, w), opts.noise**2, np.float32)
        elif self._dof == 0:
            raise ValueError("the sequence's shifts leave no residual to estimate the noise from "
                             "(e.g. 3-step groups): give DecodeOptions(noise=...)")
        else:
            var_i = self._pooled_variance()
        seq = self.sequence
        xy = np.full((h, w, 2), np.nan, np.float32)
        sig = np.full((h, w, 2), np.nan, np.float32)
        post = np.full((h, w, 2), np.nan, np.float32)
        axis_ok = np.ones((h, w), bool)
        for a, axis in enumerate(seq.axes):
            keys = [k for k in self._groups if k[0] == axis]
            periods = np.array([k[1] for k in keys])
            length, origin = seq.length[axis], seq.origin[axis]
            extent = (-0.5 - origin, seq.extent(axis) - 0.5 - origin)
            chi2_max = chdtri(len(keys) - 1, opts.consistency_p) if len(keys) > 1 else math.inf
            ok_axis = np.zeros((h, w), bool)

            def work(rows, keys=keys, periods=periods, length=length, origin=origin, extent=extent,
                     chi2_max=chi2_max, a=a, ok_axis=ok_axis):
                theta = np.stack([self._theta[k][rows] for k in keys]).astype(np.float64)
                phi = seq.sign * (theta - seq.phase_offset)
                with np.errstate(invalid="ignore"):
                    sd = np.sqrt(np.stack([self._factor[k][rows] for k in keys]).astype(np.float64) * var_i[rows])
                good = np.all(np.isfinite(sd) & (sd <= opts.max_phase_sigma) & np.isfinite(phi), axis=0)
                sd = np.where(good, np.maximum(sd, 1e-9), 1.0)
                phi = np.where(good, phi, 0.0)
                shape = theta.shape[1:]
                r = unwrap(phi.reshape(len(keys), -1), sd.reshape(len(keys), -1), periods, length, extent, opts.method)
                u, s, p, c2 = (v.reshape(shape) for v in (r.coordinate, r.sigma, r.posterior, r.chi2))
                lo, hi = extent
                ok = good & (p >= opts.min_posterior) & (c2 <= chi2_max) & (u >= lo - 3 * s) & (u <= hi + 3 * s)
                xy[rows, :, a] = u + origin
                sig[rows, :, a] = s
                post[rows, :, a] = p
                ok_axis[rows] = ok

            self._map(work, self._blocks())
            axis_ok &= ok_axis
        valid = axis_ok & ~self.saturated()
        xy[~valid] = np.nan
        sig[~valid] = np.nan
        n_groups = max(1, len(self._groups))
        modulation = self._bsum / np.float32(n_groups)
        return PoseDecoding(xy, sig, valid, modulation, post, np.sqrt(var_i).astype(np.float32))


def decode_frames(sequence: PhaseSequence, frames, options: DecodeOptions = DecodeOptions(), progress=None) -> PoseDecoding:
    """Decode one pose from an iterable of ``(index, image (H, W))`` pairs (streamed, any order)."""
    decoder = None
    for index, image in frames:
        if decoder is None:
            decoder = PhaseDecoder(sequence, np.shape(image)[:2], options)
        decoder.add(index, image)
        if progress:
            progress(1)
    if decoder is None:
        raise ValueError("no frames to decode")
    return decoder.result()
