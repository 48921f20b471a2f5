"""A decoding against the truth: the one error metric of the demo, the tests and bench/bench_decode.py.

The truth is the screen coordinate every camera pixel really sees (NaN where it sees no screen),
as the simulator writes it (``truth.h5``, ``rigs.simulate.view_plane``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

__all__ = ["DecodeErrors", "decode_errors"]


@dataclass(frozen=True)
class DecodeErrors:
    """Errors of decoded screen coordinates against the truth (one pose, or several merged).

    error_px : (M,) |decoded - true| (screen pixels) of the M valid pixels that see the screen
    z : (M, 2) |error / sigma| per axis, or None without sigma
    sigma_px : (M,) |sigma|, or None without sigma
    visible : pixels that see the screen
    covered : of them, pixels decoded as valid (= M)
    gross : valid pixels more than half the finest period off on either axis
    valid_off_screen : pixels decoded as valid although they see no screen
    """

    error_px: np.ndarray
    z: np.ndarray | None
    sigma_px: np.ndarray | None
    visible: int
    covered: int
    gross: int
    valid_off_screen: int

    @classmethod
    def merge(cls, parts: Iterable["DecodeErrors"]) -> "DecodeErrors":
        """All pixels of several decodings as one."""
        parts = list(parts)
        if not parts:
            raise ValueError("no decodings to merge")
        cat = (lambda name: None if any(getattr(p, name) is None for p in parts)
               else np.concatenate([getattr(p, name) for p in parts]))
        return cls(np.concatenate([p.error_px for p in parts]), cat("z"), cat("sigma_px"),
                   *(sum(getattr(p, k) for p in parts) for k in ("visible", "covered", "gross", "valid_off_screen")))

    @property
    def coverage_pct(self) -> float:
        """Percent of the pixels that see the screen decoded as valid."""
        return 100.0 * self.covered / self.visible if self.visible else float("nan")

    @property
    def z_ratio_xy(self) -> np.ndarray:
        """(2,) median |error / sigma| / 0.6745 per axis: 1 when sigma is honest (Gaussian errors)."""
        if self.z is None:
            raise ValueError("z_ratio_xy needs the decoded sigma")
        return np.median(self.z, axis=0) / 0.6745

    def summary(self) -> dict:
        """Median / p95 |error| (screen px), coverage, gross errors, valid off-screen pixels
        (and with sigma: median |sigma| and the z ratio per axis)."""
        e = self.error_px
        out = {"median_px": float(np.median(e)) if e.size else float("nan"),
               "p95_px": float(np.percentile(e, 95)) if e.size else float("nan"),
               "coverage_pct": self.coverage_pct, "gross": int(self.gross), "valid_offscreen": int(self.valid_off_screen)}
        if self.sigma_px is not None and e.size:
            out["sigma_median_px"] = float(np.median(self.sigma_px))
            out["z_ratio_xy"] = self.z_ratio_xy.tolist()
        return out


def decode_errors(screen_xy, valid, truth_xy, fine_period_px, sigma=None) -> DecodeErrors:
    """Compare a decoding with the truth.

    Parameters
    ----------
    screen_xy : (H, W, 2) decoded screen coordinates, screen pixels
    valid : (H, W) bool, the decoder's validity mask
    truth_xy : (H, W, 2) true screen coordinates, NaN where the pixel sees no screen
    fine_period_px : (2,) or scalar finest fringe period (screen pixels): an error above half of
        it on either axis is gross (a wrong fringe order)
    sigma : (H, W, 2) decoded standard deviations, or None
    """
    xy, truth = np.asarray(screen_xy), np.asarray(truth_xy)
    valid = np.asarray(valid, bool)
    visible = np.isfinite(truth[..., 0])
    ok = valid & visible & np.isfinite(xy).all(axis=-1)
    e = xy[ok] - truth[ok]
    gross = int((np.abs(e) > np.asarray(fine_period_px, float) / 2).any(axis=1).sum())
    z = s = None
    if sigma is not None:
        sig = np.asarray(sigma)[ok]
        z, s = np.abs(e / sig), np.linalg.norm(sig, axis=1)
    return DecodeErrors(np.linalg.norm(e, axis=1), z, s, int(visible.sum()), int(ok.sum()), gross, int((valid & ~visible).sum()))
