"""Streaming decoder: camera frames of a phase-shift sequence -> per-pixel screen coordinates.

Frames are added one at a time (any order) as integer or float images. The frames of one
(axis, periods) group are held in their own dtype (never as floats) until the group is complete;
the group is then fitted by a numba kernel that reads each pixel's N samples once, in row chunks
that stay in cache (:func:`patterns.phase.fit_frames`), and only its phase and phase-variance
factor are kept. The noise pooling, unwrapping, validity tests and fusion run in further numba
kernels, one image row at a time. Memory for a 4056 x 3040 capture of the default 96-frame
sequence stays near 1.5 GB when frames arrive in display order (groups one after the other; the
frames of the open group are referenced, or copied into arrays reused from group to group); an
interleaved order holds every open group's frames.

Noise and sigma. One noise model serves the fit's weights and the reported sigma: the
photon-transfer curve ``var_I(I) = a + I / gain`` (intensity units), fitted robustly
(:func:`patterns.noise.photon_transfer`) to harmonic-free residual variances measured on a few
image rows of every group with a residual (:func:`patterns.noise.residual_noise_rows`: the
residual projections are regressed, in blocks of 21 pixels, on the harmonics that reach them, as
functions of the fitted phase), and evaluated at each pixel's mean level A. A frequency's phase
variance is ``q var_I(A)``, ``q`` the fit's variance factor; sigma propagates it through the
unwrapping and fusion. With ``DecodeOptions(shot_noise=True)``, where the data show shot noise
(the curve rises by 25 % over the image's levels) and no harmonics (the energy outside
``A + B cos`` matches the noise within 5 %), the finest groups of each axis (>= half its finest
periods; the others carry 1/16 of the information and less) get one exact weighted least-squares solve of ``A + C cos d + S sin d`` with weights
``1 / var_I(mu_k)``, ``mu_k`` the plain fit's prediction (within 1.1x of the bound with each
frame's own shot noise, where the plain fit gives 1.34x at full modulation), and ``q`` is the
weighted fit's. Otherwise the fit is plain least squares (harmonics up to 3 where 4 residual dof
remain). What sigma means per number of shifts N:

* N = 3: no residual. The group's noise comes from the curve of the sequence's other groups if
  any have a residual, else from ``DecodeOptions(noise=...)`` (``raxel decode --noise``); without
  either the decoder refuses. A 2nd harmonic aliases into the phase (a bias sigma does not hold).
* N = 4: the one residual direction is the 2nd harmonic (and 6th); regressed out, the noise is
  the injected one. The 3rd harmonic (an S-shaped response) aliases into the phase: a bias the
  noise does not hold - the frequencies then disagree (``scatter`` >> 1), and sigma includes the
  systematic phase error that disagreement measures (``PoseDecoding.model_error``).
* N = 8: harmonics 2-5 are regressed out of the 5 residual directions; 7 and 9 alias.
* N = 12: harmonics 2 and 3 are fitted, 4-7 regressed out of the residual; 11 and 13 alias.
* ``DecodeOptions(noise=s)`` replaces the curve by the constant ``s``; when no curve fits the
  data (a bin median 30 % off), the fit residuals pooled over 5 x 5 pixels are the fallback.

Validity (each test physically motivated, none tuned to a simulator):

* modulation against noise: every frequency's phase standard deviation ``sigma_I sqrt(q) <=
  max_phase_sigma``, ``sigma_I`` as above; the dark background and the bezel have no modulation
  (pixels that fail it are not unwrapped: their posterior is that of phase 0 at sigma 1 rad);
* saturation: a run of samples at the ceiling - at least 2 samples of a group (or of the white /
  black frames) there, or a single one cut further than the fit's residual explains (see
  :meth:`PhaseDecoder.saturated`); a sample touching the ceiling once per cycle is valid;
* fringe order: posterior probability of the chosen orders ``>= min_posterior``;
* consistency: the frequencies' coordinates agree (chi-square with F - 1 dof below the
  ``consistency_p`` quantile) - catches mixed pixels at the screen edge, moire and motion;
* extent: the coordinate lies on the screen (within 3 sigma of [-0.5, size - 0.5]).

Fusion (``DecodeOptions.fuse``): the fringe orders always come from every frequency; the reported
coordinate is their inverse-variance fusion ("all") or the finest frequency's at its chosen order
("finest", with its own sigma). "auto" (the default) fuses unless the coarser frequencies are
biased against the finest over the image: per coarser frequency f, the median over the valid
pixels of a row subsample of ``(x_f - x_finest) / sqrt(sigma_f^2 + sigma_finest^2)`` (0 +- 1.25 /
sqrt(n) from noise) beyond ``BIAS_LIMIT``. A phase error common to the frequencies moves
frequency f by ``eps lam_f / 2 pi`` - coarse fringes by more pixels - while staying far below the
per-pixel noise that the chi-square test sees; the image-wide median does see it.

Per pose, :class:`PoseDecoding` also reports whether the captures are those of the sequence:
``agreement`` (the fraction of modulated pixels whose frequencies pass the consistency test at
its 99 % quantile - 0.99 by the noise model, < 10 % when the periods differ; ``joint_agreement``
the same at the probabilistic method's joint fringe orders, which tells a hierarchical chain that
failed from captures that do not match) and ``orientation``
(the fraction of the image where the decoded coordinates keep its handedness - 0 when the axes
are swapped). ``raxel decode`` stops on either. ``modulation_ratio`` (each period's fringe
amplitude over the coarsest one's), ``fringe_px`` and ``blur_radius_px`` tell how much contrast the
optics kept of the fine fringes (defocus: :mod:`patterns.defocus`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from .noise import WINDOW as NOISE_WINDOW
from .noise import PhotonTransfer, harmonic_excess, noise_rows, photon_transfer, residual_noise_rows
from .phase import fit_frames, shift_design
from .sequence import PhaseSequence
from .unwrapping import METHODS, TWO_PI, check_method, unwrap_row

__all__ = ["DecodeOptions", "PoseDecoding", "PhaseDecoder", "decode_frames"]

FUSE = ("auto", "all", "finest")
#: median chi-square / expected above which an axis's frequencies disagree beyond the noise
#: (honest decodes 0.8-1.2) and a systematic phase error is estimated
MODEL_SCATTER = 1.5
#: largest systematic phase error (radians) that counts as a model error: beyond, the frequencies
#: disagree like captures of another sequence (wrong periods: ~1.8 rad) and nothing is added
MAX_MODEL_ERROR = 0.15
BIAS_ROWS = 32  # rows of the image (evenly spaced) over which the inter-frequency bias is measured
#: |median normalised difference| of a coarser frequency against the finest above which the bias
#: counts as systematic (auto fusion reports the finest frequency alone)
BIAS_LIMIT = 0.1
#: valid pixels needed to measure it: the median of n unbiased values scatters by 1.25 / sqrt(n),
#: so that 4000 put BIAS_LIMIT at 5 standard errors
BIAS_PIXELS = 4000
POOL = 5  # side of the neighbourhood over which fit residuals are pooled into a noise estimate
CLIP_PIXELS = 20  # pixels piled up at the top value that reveal clipping
SINUSOIDAL = 0.05  # harmonic excess (energy outside the sinusoid over the noise's) below which a group is weighted
# groups with fewer periods than this share of their axis's finest are not weighted: a group's share of
# the fused information goes with periods^2 (1/16 for 16 against 64 periods), and weighting costs time
FINE = 0.5
MEASURED = 3  # groups whose harmonic-free residuals make the photon-transfer curve (and any to be weighted)


@dataclass(frozen=True, kw_only=True)
class DecodeOptions:
    """Options of :class:`PhaseDecoder`.

    method : "probabilistic" (joint-likelihood fringe orders with posterior) or "hierarchical"
        (the classical chain; only when the coarsest fringe spans the screen)
    fuse : the reported coordinate and sigma per axis: "all" (inverse-variance fusion of every
        frequency), "finest" (the finest frequency alone), or "auto" (all, unless the coarser
        frequencies are systematically biased against the finest - see :attr:`PoseDecoding.bias` -
        then finest); the fringe orders use every frequency in all modes
    min_posterior : minimum posterior probability of the chosen fringe orders
    max_phase_sigma : maximum phase standard deviation of any frequency, radians
    consistency_p : false-rejection probability of the frequencies' consistency test
    saturation : intensity at or above which a pixel counts as clipped; None: detected from the
        data (see :meth:`PhaseDecoder.saturated`)
    noise : intensity noise standard deviation to use instead of the one estimated from the data
        (needed when no group's shifts leave a residual, e.g. 3-step sequences)
    shot_noise : weight the finest groups' fits for the shot noise of each sample
        (``1 / var_I(mu_k)`` from the photon-transfer curve) where the data show shot noise and
        no harmonics: the error comes within 1.1x of the shot-noise bound instead of 1.34x, for
        1.1-1.2x (x0.5 images) to 1.3x (4056 x 3040) the plain decoding time; False (default):
        plain least squares everywhere
    model_error : when an axis's frequencies disagree beyond the noise over the image, add one
        systematic phase error (the same in radians for every frequency) to their variances, sized
        so that they agree as the noise model predicts (see :attr:`PoseDecoding.model_error`)
    threads : worker threads of the numba kernels (fitting and unwrapping)
    """

    method: str = "probabilistic"
    fuse: str = "auto"
    min_posterior: float = 0.99
    max_phase_sigma: float = 0.3
    consistency_p: float = 1e-6
    saturation: float | None = None
    noise: float | None = None
    shot_noise: bool = False
    model_error: bool = True
    threads: int = 2

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.fuse not in FUSE:
            raise ValueError(f"fuse must be one of {FUSE}, got {self.fuse!r}")
        if not 0 <= self.min_posterior <= 1:
            raise ValueError(f"min_posterior must be in [0, 1], got {self.min_posterior}")
        if not self.max_phase_sigma > 0:
            raise ValueError(f"max_phase_sigma must be > 0, got {self.max_phase_sigma}")
        if not 0 < self.consistency_p < 1:
            raise ValueError(f"consistency_p must be in (0, 1), got {self.consistency_p}")
        if self.noise is not None and not self.noise > 0:
            raise ValueError(f"noise must be > 0, got {self.noise}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")


@dataclass(frozen=True)
class PoseDecoding:
    """Decoded screen coordinates of one pose (camera image H x W).

    screen_xy : (H, W, 2) float32, screen pixels (x = i is the centre of column i); NaN where invalid
    sigma : (H, W, 2) float32, standard deviation of screen_xy, screen pixels; NaN where invalid
    valid : (H, W) bool, every decoded axis valid
    modulation : (H, W) float32, mean fringe amplitude B over the groups, intensity units
    posterior : (H, W, 2) float32, probability of the chosen fringe orders per axis (NaN: axis absent)
    noise : (H, W) float32, intensity noise standard deviation used, intensity units
    agreement : fraction of the well-modulated pixels whose frequencies agree (chi-square below its
        99 % quantile), the lowest over the axes: 0.99 when the frames are those of the sequence
        (the noise predicts it), < 10 % when the captures show other periods; NaN when it
        cannot be measured (one frequency per axis, fewer than 100 modulated pixels)
    orientation : fraction of the valid pixel triples (a pixel and its neighbours 1/32 of the
        image to the right and below) where the decoded screen coordinates keep the image's
        handedness (det d(x, y)/d(u, v) > 0): 1 for a camera facing the screen, 0 when the
        captures are mirrored or the sequence's axes are swapped against them; NaN with one axis
        or fewer than 100 triples
    joint_agreement : the same fraction with the fringe orders of the probabilistic method (the
        frequencies admit one screen coordinate), measured on ``BIAS_ROWS`` evenly spaced rows when
        the method is hierarchical (= agreement with the probabilistic method): near 0.99 while
        agreement is low, the captures match the sequence and the method's chain failed
    scatter : median chi-square of the frequencies' agreement (at the joint fringe orders of the
        probabilistic method, whatever the method) over its expected median with the noise alone
        (before ``model_error``), the lowest over the axes: 1 when the noise estimate
        is right; far below 1 when the fit residuals hold more than noise (sigma pessimistic); far
        above 1 when harmonics aliased into the phase bias it (then ``model_error`` > 0); NaN as
        agreement
    bias : {axis: {periods: value}} for every frequency but the finest of each axis: the median,
        over the valid pixels of ``BIAS_ROWS`` evenly spaced rows, of ``(x_f - x_finest) /
        sqrt(sigma_f^2 + sigma_finest^2)``; 0 +- 1.25 / sqrt(pixels) when the frequencies measure
        the same coordinate (noise only), away from 0 when the coarse fringes are biased (a phase
        error common to the frequencies, e.g. a display that lags behind the frames, moves coarse
        fringes by more pixels); systematic beyond ``BIAS_LIMIT``; NaN below ``BIAS_PIXELS`` pixels
    fusion : {axis: "all" or "finest"}, the frequencies behind screen_xy and sigma of each axis
        (``DecodeOptions.fuse``; "auto" resolved per axis by ``bias``)
    modulation_ratio : {axis: {periods: value}} for every frequency of each axis: the median, over
        the well-modulated pixels of ``BIAS_ROWS`` evenly spaced rows, of that frequency's fringe
        amplitude B (debiased for noise) over the coarsest one's of the axis - the contrast a
        period keeps of what the display shows every period alike: 1 when sharp, the disk MTF
        ``|2 J1(2 pi r nu) / (2 pi r nu)|`` under a defocus of radius r (:mod:`patterns.defocus`);
        NaN below ``MIN_MEASURED`` pixels
    fringe_px : {axis: {periods: value}}, the median fringe period in camera pixels, from the
        local gradient of the phase (``2 pi / |grad phi|``)
    blur_radius_px : the disk radius (camera px) whose MTF fits the modulation ratios of both
        axes (:func:`patterns.defocus.fit_blur_radius`); it includes the camera's and display's
        other losses of fine contrast; NaN when not measurable (one frequency per axis)
    model_error : {axis: eps} radians, the systematic phase error included in every frequency's
        sigma of that axis (0: the frequencies agree as the noise predicts). Few shifts alias a
        display's or camera's harmonics into the phase (4 shifts: the 3rd harmonic of an S-shaped
        response), a bias of each pixel that depends on its phase; across the image it behaves
        like noise, and the frequencies' disagreement measures it: eps^2 brings their median
        chi-square to its expected value, measured on ``BIAS_ROWS`` rows. ``scatter`` is the
        disagreement before it
    noise_px : {axis: value}, screen pixels: the median, over the valid pixels of ``BIAS_ROWS``
        rows, of the reported sigma without the model error (what the intensity noise alone gives)
    model_error_px : {axis: value}, screen pixels: the median of the part the model error adds to
        sigma in quadrature, ``sqrt(sigma^2 - sigma_noise^2)`` - the size of the phase-periodic
        bias in the reported coordinate (0 without a model error). Unlike the noise it repeats with
        every fringe and is correlated between neighbouring pixels (``calib generic`` refuses poses
        where it exceeds the noise: ``calib.intrinsic_generic.observations.biased_poses``)
    """

    screen_xy: np.ndarray
    sigma: np.ndarray
    valid: np.ndarray
    modulation: np.ndarray
    posterior: np.ndarray
    noise: np.ndarray
    agreement: float = math.nan
    orientation: float = math.nan
    joint_agreement: float = math.nan
    scatter: float = math.nan
    bias: dict = field(default_factory=dict)
    fusion: dict = field(default_factory=dict)
    model_error: dict = field(default_factory=dict)
    noise_px: dict = field(default_factory=dict)
    model_error_px: dict = field(default_factory=dict)
    modulation_ratio: dict = field(default_factory=dict)
    fringe_px: dict = field(default_factory=dict)
    blur_radius_px: float = math.nan

    def biased(self) -> dict:
        """{axis: {periods: value}} of the entries of ``bias`` beyond ``BIAS_LIMIT`` (systematic)."""
        return {a: {p: v for p, v in row.items() if abs(v) > BIAS_LIMIT} for a, row in self.bias.items() if _systematic(row)}


def _systematic(row: dict) -> bool:
    """Whether any entry of one axis's ``PoseDecoding.bias`` exceeds ``BIAS_LIMIT`` (NaN: no)."""
    return any(abs(v) > BIAS_LIMIT for v in row.values())


class PhaseDecoder:
    """Accumulate the frames of one pose and decode them.

    Parameters
    ----------
    sequence : the displayed sequence
    image_shape : (H, W) of the camera images
    options : DecodeOptions

    Use ``add(index, image)`` for every frame of the sequence, then ``result()``.
    ``weighted`` maps each fitted group's key (axis, periods) to whether its fit was weighted for
    shot noise (``DecodeOptions.shot_noise``).
    """

    def __init__(self, sequence: PhaseSequence, image_shape: tuple[int, int], options: DecodeOptions = DecodeOptions()):
        self.sequence = sequence
        self.options = options
        self.shape = tuple(int(v) for v in image_shape)
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f"image_shape must be (H, W), got {image_shape}")
        self._groups = sequence.groups()
        for axis in sequence.axes:
            check_method(options.method, [k[1] for k in self._groups if k[0] == axis], sequence.length[axis],
                         sequence.extent(axis), axis)
        self._designs = {key: shift_design([f.shift for f in frames]) for key, frames in self._groups.items()}
        self._slot = {}
        for key, frames in self._groups.items():
            for k, f in enumerate(frames):
                self._slot[f.index] = (key, k)
        self._other = {f.index for f in sequence.frames if f.kind != "phase"}
        self._seen: set[int] = set()
        self._buffers: dict = {}
        self._spare: list = []  # frame copies of fitted groups, reused
        self._copies: set[int] = set()  # ids of the held frames that are our copies
        self._filled: dict = {}
        h, w = self.shape
        self._group_slot = {key: g for g, key in enumerate(self._groups)}
        self._theta = np.empty((len(self._groups), h, w), np.float32)
        self._factor = np.empty((len(self._groups), h, w), np.float32)
        self._rss = np.zeros((h, w), np.float32)
        self._dof = 0
        self._bsum = np.zeros((h, w), np.float32)
        self._level = np.zeros((h, w), np.float32)  # sum of the groups' mean levels A
        self._peak = None  # per-pixel maximum over all frames, input dtype
        self._clip = None  # per-pixel clipping evidence (see saturated()), input dtype
        self._other_top = None  # per-pixel maximum over the white / black frames
        self._dtype = None
        # harmonic-free residual noise on a few rows (patterns.noise): sums over the groups
        self._rows = noise_rows(h, w)
        blocks = (len(self._rows), w // NOISE_WINDOW)
        self._row_level, self._row_energy, self._row_dof = np.zeros(blocks), np.zeros(blocks), np.zeros(blocks)
        self._row_groups = 0
        self._ptc = None  # photon-transfer curve for the weights and the clipping test, once measurable
        self.weighted: dict = {}  # group key -> whether its fit was weighted for shot noise
        self._finest = {axis: max(p for a, p in self._groups if a == axis) for axis, _ in self._groups}
        # each group's fringe amplitude B on the rows that measure the bias (defocus statistics)
        self._stat_rows = np.arange(0, h, max(1, -(-h // BIAS_ROWS)))
        self._group_b = np.zeros((len(self._groups), len(self._stat_rows), w), np.float32)

    # -- frames --------------------------------------------------------------------------------

    def saturated(self) -> np.ndarray:
        """(H, W) bool: pixels clipped in the frames added so far.

        Clipping is a run of samples at the ceiling, not one sample touching it: a pixel is clipped
        when, within one group (or within the white / black frames), at least 2 samples reach the
        ceiling, or a single one does that the group's fit predicts more than 4 sigmas of its
        residual above it (one clipped sample of a coarse group, e.g. 4 shifts; with 3 shifts the fit is exact and
        only 2 samples tell). Fringes whose peak touches the ceiling once per cycle stay valid.
        The ceiling is ``options.saturation``; unset, float frames are clipped where a reader
        marked any sample +inf, and integer frames at the highest value seen if at least
        ``CLIP_PIXELS`` pixels (or 1e-4 of the image) reach exactly it - clipping stacks pixels at
        one value, an unclipped image has only a few at its maximum - so that left- and
        right-aligned 10-16 bit data both work.
        """
        peak, evidence = self._peak, self._clip
        inf = np.isinf(peak) if not np.issubdtype(peak.dtype, np.integer) else np.zeros(peak.shape, bool)
        if self.options.saturation is not None:
            return (evidence >= self.options.saturation) | inf
        if not np.issubdtype(peak.dtype, np.integer):
            return inf
        top = peak.max()
        if np.count_nonzero(peak == top) >= max(CLIP_PIXELS, 1e-4 * peak.size):
            return evidence >= top
        return np.zeros(peak.shape, bool)

    def add(self, index: int, image: np.ndarray, copy: bool = True) -> None:
        """Add frame ``index`` (an index of the sequence): image (H, W), integer or float.

        copy=False keeps a reference to ``image`` until its group is fitted instead of copying it
        (saves a pass over the data; the caller must not modify the image meanwhile).
        """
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
            low = np.iinfo(image.dtype).min if np.issubdtype(image.dtype, np.integer) else -np.inf
            self._peak = np.full(self.shape, low, image.dtype)
            self._clip = np.full(self.shape, low, image.dtype)
        elif image.dtype != self._dtype:
            raise ValueError(f"frame {index} is {image.dtype}, earlier frames are {self._dtype}")
        self._seen.add(index)
        if index in self._other:   # white / black: the second-highest of them is their clipping evidence
            if self._other_top is None:
                self._other_top = image.copy()
            else:
                np.maximum(self._clip, np.minimum(self._other_top, image), out=self._clip)
                np.maximum(self._other_top, image, out=self._other_top)
            np.maximum(self._peak, image, out=self._peak)
            return
        key, k = self._slot[index]   # phase frames: their maximum is taken by the fit
        if copy or not image.flags.c_contiguous:
            # reuse the arrays of fitted groups: no page faults for the next group
            held = self._spare.pop() if self._spare else np.empty(self.shape, image.dtype)
            np.copyto(held, image)
            self._copies.add(id(held))
        else:
            held = image
        slots = self._buffers.setdefault(key, [None] * len(self._groups[key]))
        slots[k] = held
        self._filled[key] = self._filled.get(key, 0) + 1
        if self._filled[key] == len(slots):
            self._fit(key, self._buffers.pop(key))

    def _fit(self, key, frames: list) -> None:
        g = self._group_slot[key]
        design = self._designs[key]
        shot_offset = None
        candidate = self.options.shot_noise and key[1] >= FINE * self._finest[key[0]]
        with _kernel_threads(self.options.threads):
            # the noise rows of the first MEASURED groups make the curve; a group to weight needs its own
            if design.dof > 0 and (self._row_groups < MEASURED or candidate):
                level, energy, dof, orth, modulation = residual_noise_rows(design, frames, self._rows)
                self._row_level += level
                self._row_energy += energy
                self._row_dof += dof
                self._row_groups += 1
                if self._ptc is None:
                    self._ptc = self._photon_transfer()
                # weighting pays only where the samples follow A + B cos (harmonics, fitted or not,
                # would leak into the phase through the weights)
                excess = harmonic_excess(orth, energy, dof, modulation, design.dof + 2 * (design.harmonics - 1))
                if candidate and self._ptc is not None and self._ptc.shot and excess < SINUSOIDAL:
                    shot_offset = self._ptc.shot_offset
            ptc = self._ptc
            before = self._bsum[self._stat_rows]
            fit_frames(design, frames, self._theta[g], self._factor[g], self._rss, self._bsum, self._peak,
                       level=self._level, clip=self._clip, shot_offset=shot_offset,
                       clip_noise=None if ptc is None else (ptc.read_variance, 1 / ptc.gain))
        self._group_b[g] = self._bsum[self._stat_rows] - before
        self.weighted[key] = shot_offset is not None
        self._dof += design.dof
        ours = [f for f in frames if id(f) in self._copies]
        self._copies.difference_update(id(f) for f in ours)
        self._spare.extend(ours)

    # -- result --------------------------------------------------------------------------------

    def missing(self) -> list[int]:
        """Sequence indices not added yet."""
        return sorted(set(self.sequence.indices) - self._seen)

    def _photon_transfer(self):
        """The photon-transfer curve of the harmonic-free residuals measured so far, or None."""
        if self._row_groups == 0:
            return None
        dof = self._row_dof
        with np.errstate(invalid="ignore", divide="ignore"):
            ptc = photon_transfer(self._row_level / self._row_groups, self._row_energy / dof, dof)
        # integer frames carry at least their quantisation noise (a step^2 / 12)
        floor = (1 / 12 if np.issubdtype(self._dtype, np.integer) else 0.0) + 1e-12
        return None if ptc is None else PhotonTransfer(max(ptc.read_variance, floor), ptc.gain)

    def _pooled_variance(self) -> np.ndarray:
        """Intensity noise variance per pixel: fit residuals pooled over the pixel's groups and its
        5 x 5 neighbourhood (sensor noise varies smoothly with the light level; 25 x the dof keeps
        the thresholds that use it from being fooled by a lucky small residual)."""
        step = 1.0 if np.issubdtype(self._dtype, np.integer) else 0.0
        with _kernel_threads(self.options.threads):
            return _pool_variance(self._rss, float(self._dof), step / 12 + 1e-12)

    def result(self) -> PoseDecoding:
        """Decode the added frames (all frames of the sequence must have been added)."""
        from scipy.special import chdtri

        if missing := self.missing():
            raise ValueError(f"missing frames {missing[:10]}{' ...' if len(missing) > 10 else ''} of the sequence")
        opts = self.options
        h, w = self.shape
        ptc = self._photon_transfer()
        if opts.noise is not None:
            var_i = np.full((h, w), opts.noise**2, np.float32)
        elif ptc is not None:   # one noise model: the curve at each pixel's mean level
            slope = 1.0 / ptc.gain if ptc.shot else 0.0
            with _kernel_threads(opts.threads):
                var_i = _curve_variance(self._level, np.float32(len(self._groups)), np.float32(ptc.read_variance),
                                        np.float32(slope))
        elif self._dof == 0:
            raise ValueError("the sequence's shifts leave no residual to estimate the noise from "
                             "(e.g. 3-step groups): give DecodeOptions(noise=...)")
        else:   # no photon-transfer curve fits the data: the local residuals
            var_i = self._pooled_variance()
        seq = self.sequence
        # channel 0 is always x and channel 1 always y; an axis the sequence lacks stays NaN
        xy = np.full((h, w, 2), np.nan, np.float32)
        sig = np.full((h, w, 2), np.nan, np.float32)
        post = np.full((h, w, 2), np.nan, np.float32)
        chi2 = np.full((h, w, 2), np.nan, np.float32)
        axis_ok = np.ones((h, w), bool)
        saturated = self.saturated()
        n_freq, bias, fusion, model_error, raw_scatter, parts = {}, {}, {}, {}, {}, {}
        joint = np.full((len(self._stat_rows), w, 2), np.nan, np.float32)   # hierarchical: chi2 of the joint orders
        every = max(1, -(-h // BIAS_ROWS))   # the rows r % every == 0 measure the bias
        sampled = self._stat_rows
        usable = ~saturated[sampled]
        for axis in seq.axes:
            a = "xy".index(axis)
            keys = sorted((k for k in self._groups if k[0] == axis), key=lambda k: k[1])   # coarse to fine
            periods = np.array([k[1] for k in keys], np.float64)
            n_freq[a] = len(keys)
            length, origin = seq.length[axis], seq.origin[axis]
            lo, hi = -0.5 - origin, seq.extent(axis) - 0.5 - origin
            chi2_max = chdtri(len(keys) - 1, opts.consistency_p) if len(keys) > 1 else math.inf
            periodic = bool(np.all(np.abs(periods - np.rint(periods)) < 1e-9))
            z = np.full((len(keys) - 1, len(sampled), w), np.nan, np.float32)
            groups = np.array([self._group_slot[k] for k in keys])
            lam = length / periods
            args = (groups, lam, float(seq.sign), float(seq.phase_offset), opts.max_phase_sigma, float(lo), float(hi),
                    float(length), opts.method == "hierarchical", periodic, opts.min_posterior, float(chi2_max),
                    float(origin), a)
            # the joint (probabilistic) orders: the phases' own disagreement, whatever the method's chain does
            joint_args = args[:8] + (False,) + args[9:]
            extra = 0.0
            if len(keys) > 1:
                extra, raw_scatter[axis] = self._model_error(var_i, sampled, usable, joint_args, len(keys))
                model_error[axis] = math.sqrt(extra)
            with _kernel_threads(opts.threads):
                _decode_axis(self._theta, self._factor, var_i, extra, *args, every, xy, sig, post, axis_ok, chi2, z)
            if opts.method == "hierarchical" and len(keys) > 1:
                joint[..., a] = self._joint_chi2(var_i, extra, joint_args)[..., a]
            bias[axis] = _bias(z, usable, periods)
            finest = len(keys) > 1 and (opts.fuse == "finest" or (
                opts.fuse == "auto" and _systematic(bias[axis])))
            if finest:
                with _kernel_threads(opts.threads):
                    _report_finest(self._theta, self._factor, var_i, extra, groups[-1], lam[-1], float(seq.sign),
                                   float(seq.phase_offset), float(origin), a, xy, sig)
            fusion[axis] = "finest" if finest else "all"
            parts[axis] = (groups[-1:] if finest else groups, lam[-1:] if finest else lam, extra)
        valid = axis_ok
        modulation = np.empty((h, w), np.float32)
        noise = np.empty((h, w), np.float32)
        with _kernel_threads(opts.threads):
            _finish(xy, sig, valid, saturated, self._bsum, max(1, len(self._groups)), var_i, modulation, noise)
        agreement = _agreement(chi2, n_freq)
        joint_agreement = _agreement(joint, n_freq) if opts.method == "hierarchical" else agreement
        measured = [v for v in raw_scatter.values() if math.isfinite(v)]
        scatter = min(measured) if measured else math.nan
        ratio, fringe, radius = self._defocus(var_i, saturated)
        rows, f_rows, v_rows = valid[sampled] & usable, self._factor[:, sampled], var_i[sampled]
        split = {axis: _sigma_parts(f_rows[g], v_rows, lam_g, extra, rows) for axis, (g, lam_g, extra) in parts.items()}
        return PoseDecoding(xy, sig, valid, modulation, post, noise, agreement=agreement, orientation=_orientation(xy, valid),
                            joint_agreement=joint_agreement,
                            scatter=scatter, bias=bias, fusion=fusion, model_error=model_error,
                            noise_px={a: v[0] for a, v in split.items()}, model_error_px={a: v[1] for a, v in split.items()},
                            modulation_ratio=ratio, fringe_px=fringe, blur_radius_px=radius)

    def _defocus(self, var_i, saturated) -> tuple[dict, dict, float]:
        """(``modulation_ratio``, ``fringe_px``, ``blur_radius_px`` of :class:`PoseDecoding`),
        measured on the rows ``_stat_rows``: each group's B (debiased: ``B^2 - tr(cov_CS) var_I``
        is the expected squared amplitude without noise) over the axis's coarsest one, at pixels
        not clipped where the coarsest group's phase noise passes ``max_phase_sigma``; the fringe
        frequency from the phase gradient of the finest group that keeps ``MIN_MODULATION`` with
        fringes of 10+ camera px (it scales with the periods: every group measures the same
        coordinate)."""
        from .defocus import MIN_MODULATION, fit_blur_radius, phase_frequency

        rows, max_sd = self._stat_rows, self.options.max_phase_sigma
        var_r = var_i[rows].astype(np.float64)
        usable = ~saturated[rows]
        ratios, fringes, blocks = {}, {}, []
        for axis in self.sequence.axes:
            keys = sorted((k for k in self._groups if k[0] == axis), key=lambda k: k[1])
            slots = [self._group_slot[k] for k in keys]
            periods = np.array([k[1] for k in keys])
            with np.errstate(invalid="ignore"):
                ok = usable & (np.sqrt(self._factor[slots[0]][rows] * var_r) <= max_sd)
            amp = []
            for g, key in zip(slots, keys):
                cov = self._designs[key].cov_cs
                b = self._group_b[g].astype(np.float64)
                amp.append(np.sqrt(np.maximum(b * b - (cov[0, 0] + cov[1, 1]) * var_r, 0.0)))
            with np.errstate(invalid="ignore", divide="ignore"):
                ratio = np.where(ok, np.array(amp) / amp[0], np.nan)   # (F, rows, W)
            enough = np.count_nonzero(ok) >= MIN_MEASURED
            ratios[axis] = {float(p): float(np.nanmedian(ratio[f])) if enough else math.nan for f, p in enumerate(periods)}
            nu = None
            for f in range(len(keys) - 1, -1, -1):   # finest first
                if not enough or not ratios[axis][float(periods[f])] >= MIN_MODULATION:
                    continue
                cand = np.where(ok, phase_frequency(self._theta[slots[f]], rows), np.nan)
                if np.count_nonzero(np.isfinite(cand)) < MIN_MEASURED:
                    continue
                if np.nanmedian(cand) <= 0.1 or f == 0:
                    nu = cand[None] * (periods / periods[f])[:, None, None]
                    break
            if nu is None:
                fringes[axis] = {float(p): math.nan for p in periods}
                continue
            with np.errstate(divide="ignore"):
                fringes[axis] = {float(p): float(1 / np.nanmedian(nu[f])) for f, p in enumerate(periods)}
            if len(keys) > 1:
                n = ratio.shape[1] * ratio.shape[2]
                blocks.append((ratio[1:].reshape(-1, n), nu[1:].reshape(-1, n), nu[0].reshape(n)))
        return ratios, fringes, fit_blur_radius(blocks)

    def _joint_chi2(self, var_i, extra, args) -> np.ndarray:
        """(rows, W, 2) float32: the chi-square of the fringe orders of ``args`` (those of
        :func:`_decode_axis`, the probabilistic method's) of axis ``args[-1]`` on the rows
        ``_stat_rows`` (NaN where unmodulated; the other channel NaN)."""
        rows = self._stat_rows
        h, w = len(rows), self.shape[1]
        xy, sig, post, chi2 = (np.full((h, w, 2), np.nan, np.float32) for _ in range(4))
        with _kernel_threads(self.options.threads):
            _decode_axis(self._theta[:, rows], self._factor[:, rows], np.ascontiguousarray(var_i[rows]), extra,
                         *args, 1, xy, sig, post, np.ones((h, w), bool), chi2,
                         np.empty((len(args[0]) - 1, h, w), np.float32))
        return chi2

    def _model_error(self, var_i, rows, usable, args, n_freq) -> tuple[float, float]:
        """(phase variance eps^2 added to every frequency of an axis, rad^2; the frequencies'
        scatter without it), at the fringe orders of ``args`` (the joint ones, so that a failing
        hierarchical chain is not taken for a phase error): when they disagree beyond the noise (median chi-square over its
        expected median above ``MODEL_SCATTER``) - a systematic phase error of every frequency
        alike, e.g. the 3rd harmonic of an S-shaped response aliased by 4 shifts - eps^2 is the
        value that brings the median back to 1 (bisection on a few rows); 0 when it is not needed,
        when the option is off, or when it would exceed ``MAX_MODEL_ERROR`` (then the captures do
        not match the sequence: the agreement test decides)."""
        from scipy.special import chdtri

        q50 = chdtri(n_freq - 1, 0.5)
        theta, factor, var_s = self._theta[:, rows], self._factor[:, rows], np.ascontiguousarray(var_i[rows])
        h, w = var_s.shape

        def scatter(extra):
            xy, sig, post = (np.full((h, w, 2), np.nan, np.float32) for _ in range(3))
            chi2 = np.full((h, w, 2), np.nan, np.float32)
            ok = np.ones((h, w), bool)
            z = np.empty((n_freq - 1, h, w), np.float32)
            with _kernel_threads(self.options.threads):
                _decode_axis(theta, factor, var_s, extra, *args, 1, xy, sig, post, ok, chi2, z)
            c = chi2[..., args[-1]][usable]
            c = c[np.isfinite(c)]
            return float(np.median(c) / q50) if c.size >= MIN_MEASURED else math.nan

        raw = scatter(0.0)
        if not self.options.model_error or not (raw > MODEL_SCATTER):
            return 0.0, raw
        lo, hi = -12.0, 2 * math.log10(MAX_MODEL_ERROR)
        if scatter(10.0 ** hi) > 1:
            return 0.0, raw
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if scatter(10.0 ** mid) > 1 else (lo, mid)
        return 10.0 ** hi, raw


class _kernel_threads:
    """Context: run the numba kernels on ``threads`` threads (at most numba's pool size)."""

    def __init__(self, threads: int):
        self.threads = min(int(threads), numba.config.NUMBA_NUM_THREADS)

    def __enter__(self):
        self.saved = numba.get_num_threads()
        numba.set_num_threads(self.threads)

    def __exit__(self, *exc):
        numba.set_num_threads(self.saved)


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def _decode_axis(theta, factor, var_i, extra, groups, lam, sign, offset, max_sd, lo, hi, length, hierarchical, periodic,
                 min_posterior, chi2_max, origin, a, every, xy, sig, post, axis_ok, chi2_out, z_out):
    """Per image row: the axis's phases and their sigmas, unwrapping, fusion and the validity tests;
    on the rows ``r % every == 0`` the valid pixels' normalised differences of each coarser
    frequency against the finest (both at the orders nearest the fused coordinate) go to
    ``z_out[f, r // every]``."""
    n_f = groups.shape[0]
    h, w = var_i.shape
    top = n_f - 1
    # pixels without usable data (modulation or phase test failed) all get one fixed input (phase 0,
    # phase sigma 1 rad), unwrapped once here, and are rejected below; the row kernel unwraps the others
    fixed = np.empty(4)
    _unwrap_fixed(lam, lo, hi, length, hierarchical, periodic, fixed)
    for r in numba.prange(h):
        phi, sx = np.empty((n_f, w)), np.empty((n_f, w))
        good = np.ones(w, np.bool_)
        u, s, p, c2 = np.empty(w), np.empty(w), np.empty(w), np.empty(w)
        v_r = var_i[r]
        for f in range(n_f):   # loops over few arrays (vectorised); np.floor: no integer conversion
            th, fa, ph_f, sx_f, scale = theta[groups[f], r], factor[groups[f], r], phi[f], sx[f], lam[f] / TWO_PI
            for c in range(w):
                ph = sign * (np.float64(th[c]) - offset)
                ph_f[c] = ph - TWO_PI * np.floor(ph / TWO_PI)   # non-finite where ph is
            for c in range(w):
                sx_f[c] = math.sqrt(np.float64(fa[c]) * np.float64(v_r[c]) + extra)
            for c in range(w):
                sd = sx_f[c]
                good[c] &= math.isfinite(sd) & (sd <= max_sd) & math.isfinite(ph_f[c])
            for c in range(w):
                sx_f[c] = max(sx_f[c], 1e-9) * scale
        _unwrap_good(phi, sx, good, lam, lo, hi, length, hierarchical, periodic, fixed, u, s, p, c2)
        for c in range(w):
            ok = good[c] & (p[c] >= min_posterior) & (c2[c] <= chi2_max) & (u[c] >= lo - 3 * s[c]) & (u[c] <= hi + 3 * s[c])
            xy[r, c, a] = u[c] + origin
            sig[r, c, a] = s[c]
            post[r, c, a] = p[c]
            axis_ok[r, c] &= ok
            chi2_out[r, c, a] = c2[c] if good[c] and n_f > 1 else np.nan
            good[c] = ok
        if r % every == 0:
            for c in range(w):
                if good[c]:
                    x_top = _order_coordinate(phi[top, c], lam[top], u[c])
                    for f in range(top):
                        z_out[f, r // every, c] = ((_order_coordinate(phi[f, c], lam[f], u[c]) - x_top)
                                                   / math.sqrt(sx[f, c] ** 2 + sx[top, c] ** 2))


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _unwrap_fixed(lam, lo, hi, length, hierarchical, periodic, out):
    """``out`` (4,) = (u, sd, posterior, chi2) of the fixed input of pixels without usable data:
    phase 0 and phase sigma 1 rad at every frequency (fringe widths ``lam``, coarse to fine)."""
    n_f = lam.shape[0]
    phi, sx = np.zeros((n_f, 1)), np.empty((n_f, 1))
    for f in range(n_f):
        sx[f, 0] = lam[f] / TWO_PI
    res = np.empty((4, 1))
    unwrap_row(phi, sx, lam, lo, hi, length, hierarchical, periodic, res[0], res[1], res[2], res[3])
    out[:] = res[:, 0]


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _unwrap_good(phi, sx, good, lam, lo, hi, length, hierarchical, periodic, fixed, u, s, p, c2):
    """:func:`patterns.unwrapping.unwrap_row` of the pixels ``good`` of a row (phi, sx (F, n)),
    gathered into contiguous arrays (each pixel's result depends on its inputs alone); the others
    get ``fixed`` (see :func:`_unwrap_fixed`)."""
    n_f, n = phi.shape
    m = 0
    for c in range(n):
        m += good[c]
    if m == n:
        unwrap_row(phi, sx, lam, lo, hi, length, hierarchical, periodic, u, s, p, c2)
        return
    at = np.empty(m, np.int64)
    i = 0
    for c in range(n):
        if good[c]:
            at[i] = c
            i += 1
    gp, gs = np.empty((n_f, m)), np.empty((n_f, m))
    for f in range(n_f):
        for i in range(m):
            gp[f, i] = phi[f, at[i]]
            gs[f, i] = sx[f, at[i]]
    res = np.empty((4, m))
    unwrap_row(gp, gs, lam, lo, hi, length, hierarchical, periodic, res[0], res[1], res[2], res[3])
    u[:], s[:], p[:], c2[:] = fixed[0], fixed[1], fixed[2], fixed[3]
    for i in range(m):
        c = at[i]
        u[c], s[c], p[c], c2[c] = res[0, i], res[1, i], res[2, i], res[3, i]


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def _report_finest(theta, factor, var_i, extra, g, lam, sign, offset, origin, a, xy, sig):
    """Replace the fused coordinate and sigma of axis ``a`` by those of the finest frequency
    (group ``g``, fringe ``lam``) at its fringe order nearest the fused coordinate."""
    h, w = var_i.shape
    for r in numba.prange(h):
        for c in range(w):
            ph = sign * (np.float64(theta[g, r, c]) - offset)
            sd = math.sqrt(np.float64(factor[g, r, c]) * np.float64(var_i[r, c]) + extra)
            xy[r, c, a] = _order_coordinate(ph - TWO_PI * math.floor(ph / TWO_PI), lam, xy[r, c, a] - origin) + origin
            sig[r, c, a] = max(sd, 1e-9) * (lam / TWO_PI)


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _order_coordinate(phi, lam, u):
    """The coordinate of a frequency (phase phi, fringe lam) at its fringe order nearest to u."""
    t = phi / TWO_PI
    return (t + math.floor(u / lam - t + 0.5)) * lam


def _sigma_parts(factor, var_i, lam, extra: float, ok) -> tuple[float, float]:
    """(noise_px, model_error_px) of :class:`PoseDecoding` for one axis: the medians over the
    pixels ``ok`` (rows, W) of the reported sigma without the model error and of the part it adds
    in quadrature, screen pixels; ``factor`` (F, rows, W) the fused frequencies' variance factors,
    ``lam`` (F,) their fringes (screen px), ``extra`` eps^2 (rad^2). The fused variance is
    ``1 / sum_f 1 / ((q_f var_I + eps^2) (lam_f / 2 pi)^2)`` (:mod:`patterns.unwrapping`)."""
    k = (np.asarray(lam, np.float64) / TWO_PI)[:, None, None] ** 2
    v = factor.astype(np.float64) * var_i.astype(np.float64)[None]
    with np.errstate(divide="ignore", invalid="ignore"):
        s0 = 1.0 / np.sum(1.0 / (v * k), axis=0)
        s1 = 1.0 / np.sum(1.0 / ((v + extra) * k), axis=0)
    ok = ok & np.isfinite(s0) & np.isfinite(s1)
    if np.count_nonzero(ok) < MIN_MEASURED:
        return math.nan, math.nan
    return float(np.sqrt(np.median(s0[ok]))), float(np.median(np.sqrt(np.maximum(s1[ok] - s0[ok], 0.0))))


def _bias(z, usable, periods) -> dict:
    """{periods: median of z[f] over the usable finite entries} (NaN below BIAS_PIXELS) for every
    frequency but the finest (z: (F - 1, rows, W); usable: (rows, W) bool)."""
    out = {}
    for f in range(z.shape[0]):
        values = z[f][usable & np.isfinite(z[f])]
        out[float(periods[f])] = float(np.median(values)) if values.size >= BIAS_PIXELS else math.nan
    return out


MIN_MEASURED = 100  # pixels (or pixel triples) below which agreement / orientation are not measured


def _agreement(chi2: np.ndarray, n_freq: dict) -> float:
    """``agreement`` of :class:`PoseDecoding` from chi2 (H, W, 2), NaN where a frequency had too
    little modulation, and ``n_freq`` {channel: frequencies of that axis}: the lowest over the axes
    of the fraction of modulated pixels whose chi-square is below its 99 % quantile (axes with one
    frequency are skipped; ``scatter`` is measured before the model error, in ``_model_error``)."""
    from scipy.special import chdtri

    fractions = []
    for a, count in n_freq.items():
        if count < 2:
            continue
        measured, below = _count_below(chi2, a, float(chdtri(count - 1, 0.01)))
        if measured >= MIN_MEASURED:
            fractions.append(float(below / measured))
    return min(fractions) if fractions else math.nan


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def _count_below(chi2, a, limit):
    """(finite entries of chi2[..., a], those <= limit (float64, as numpy compares a float32 array with a
    numpy float64))."""
    h, w = chi2.shape[:2]
    measured, below = 0, 0
    for r in numba.prange(h):
        m, b = 0, 0
        for c in range(w):
            x = chi2[r, c, a]
            m += math.isfinite(x)
            b += x <= limit
        measured += m
        below += b
    return measured, below


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def _curve_variance(level_sum, groups, read_variance, slope):
    """(H, W) float32 :meth:`patterns.noise.PhotonTransfer.variance` at the mean level
    ``level_sum / groups``, in float32 as numpy evaluates it for float32 levels (one pass, no
    temporaries); NaN where the level is not finite."""
    h, w = level_sum.shape
    out = np.empty((h, w), np.float32)
    zero = np.float32(0)
    for r in numba.prange(h):
        for c in range(w):
            level = level_sum[r, c] / groups
            out[r, c] = read_variance + slope * max(level, zero) if math.isfinite(level) else np.float32(np.nan)
    return out


def _orientation(xy: np.ndarray, valid: np.ndarray) -> float:
    """Fraction of valid pixel triples (r, c), (r, c + k), (r + k, c) whose decoded screen
    coordinates keep the image's handedness (det of d(x, y)/d(u, v) > 0); the step k, 1/32 of
    the image's smaller side, puts the coordinate change well above the decoding noise."""
    h, w = valid.shape
    k = max(1, round(min(h, w) / 32))
    if not (np.isfinite(xy[..., 0]).any() and np.isfinite(xy[..., 1]).any()) or min(h, w) <= k:
        return math.nan
    cells, kept = _handedness(xy, valid, k)
    if cells < MIN_MEASURED:
        return math.nan
    return float(kept / cells)


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def _handedness(xy, valid, k):
    """(valid triples (r, c), (r, c + k), (r + k, c); those with det d(x, y)/d(u, v) > 0), in
    float32 as the coordinates are."""
    h, w = valid.shape
    cells, kept = 0, 0
    for r in numba.prange(h - k):
        n, m = 0, 0
        for c in range(w - k):
            if valid[r, c] & valid[r, c + k] & valid[r + k, c]:
                x0, y0 = xy[r, c, 0], xy[r, c, 1]
                xu, yu = xy[r, c + k, 0] - x0, xy[r, c + k, 1] - y0
                xv, yv = xy[r + k, c, 0] - x0, xy[r + k, c, 1] - y0
                n += 1
                m += (xu * yv - xv * yu) > 0
        cells += n
        kept += m
    return cells, kept


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def _pool_variance(rss, dof, floor):
    """Box sums (POOL x POOL, edges reflected as in ``fedcba|abcdef``) of the finite residual sums
    and of their count, divided by count x dof; NaN where the pixel's own sum is not finite."""
    h, w = rss.shape
    half = POOL // 2
    zero, one = np.float32(0), np.float32(1)
    row_sum, row_count = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
    for r in numba.prange(h):
        v = np.empty(w + 2 * half, np.float32)
        n = np.empty(w + 2 * half, np.float32)
        for c in range(w + 2 * half):
            x = rss[r, _reflect(c - half, w)]
            finite = math.isfinite(x)
            v[c] = x if finite else zero
            n[c] = one if finite else zero
        for c in range(w):
            total, count = zero, zero
            for d in range(POOL):
                total += v[c + d]
                count += n[c + d]
            row_sum[r, c], row_count[r, c] = total, count
    var = np.empty((h, w), np.float32)
    for r in numba.prange(h):
        total, count = np.zeros(w, np.float32), np.zeros(w, np.float32)
        for d in range(-half, half + 1):
            rr = _reflect(r + d, h)
            for c in range(w):
                total[c] += row_sum[rr, c]
                count[c] += row_count[rr, c]
        for c in range(w):
            x = max(total[c] / (count[c] * np.float32(dof)), np.float32(floor))
            var[r, c] = x if math.isfinite(rss[r, c]) else np.float32(np.nan)
    return var


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _reflect(i, n):
    """Index i reflected into [0, n) with the edge repeated (OpenCV's BORDER_REFLECT)."""
    while i < 0 or i >= n:
        i = -1 - i if i < 0 else 2 * n - 1 - i
    return i


@numba.njit(cache=True, parallel=True, error_model="numpy", nogil=True)
def _finish(xy, sig, valid, saturated, bsum, n_groups, var_i, modulation, noise):
    """valid &= not saturated; NaN coordinates and sigmas where invalid; mean modulation; noise sigma."""
    h, w = valid.shape
    for r in numba.prange(h):
        for c in range(w):
            ok = valid[r, c] & ~saturated[r, c]
            valid[r, c] = ok
            if not ok:
                xy[r, c, 0] = xy[r, c, 1] = sig[r, c, 0] = sig[r, c, 1] = np.nan
            modulation[r, c] = bsum[r, c] / np.float32(n_groups)
            noise[r, c] = math.sqrt(var_i[r, c])


def decode_frames(sequence: PhaseSequence, frames, options: DecodeOptions = DecodeOptions(), progress=None,
                  *, copy: bool = True) -> PoseDecoding:
    """Decode one pose from an iterable of ``(index, image (H, W))`` pairs (streamed, any order).

    ``copy=False`` lets the decoder keep references to the images (each must be a fresh array).
    """
    decoder = None
    for index, image in frames:
        if decoder is None:
            decoder = PhaseDecoder(sequence, np.shape(image)[:2], options)
        decoder.add(index, image, copy=copy)
        if progress:
            progress(1)
    if decoder is None:
        raise ValueError("no frames to decode")
    return decoder.result()
