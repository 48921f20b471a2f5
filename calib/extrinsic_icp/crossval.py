"""Leave-one-group-out cross-validation, generic over the calibration: fit on every group but one,
predict the one left out.

A group is one robot pose here (all cameras' corners of that capture); the fit and the
prediction are the caller's: the eye-to-hand extrinsics pass a warm-started joint refinement with
the held-out pose's rows left out and the point-to-ray / reprojection errors of its corners; the
eye-in-hand mode passes its own. :func:`summarise` turns the held-out errors into the RMS per key
(camera) beside the in-sample figure and the noise prediction.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Hashable, Iterable, Mapping, TypeVar

import numpy as np

__all__ = ["leave_one_out", "HeldOut", "summarise"]

M = TypeVar("M")
G = TypeVar("G", bound=Hashable)


def leave_one_out(groups: Iterable[G], fit: Callable[[G], M], predict: Callable[[M, G], object]) -> dict[G, object]:
    """``{group: predict(fit(group), group)}``: ``fit(g)`` calibrates without group ``g``,
    ``predict(model, g)`` returns whatever measures the prediction of ``g`` (e.g. its errors).
    A fold whose fit raises ``ValueError`` (too little data without ``g``) is left out."""
    out = {}
    for g in groups:
        try:
            model = fit(g)
        except ValueError:
            continue
        out[g] = predict(model, g)
    return out


@dataclass(frozen=True)
class HeldOut:
    """Errors of one held-out group for one key (camera): point-to-ray distances (mm) and
    reprojection errors (px) of its corners, (N,) each."""

    mm: np.ndarray
    px: np.ndarray


def summarise(folds: Mapping[object, Mapping[str, HeldOut]]) -> dict[str, dict]:
    """Per key: ``{"rmse_mm", "rmse_px", "max_mm", "max_px", "folds", "corners", "worst_fold"}``
    over every fold's held-out errors (pixels NaN where a point does not project)."""
    keys = sorted({k for f in folds.values() for k in f})
    out = {}
    for k in keys:
        parts = [(g, f[k]) for g, f in folds.items() if k in f and len(f[k].mm)]
        if not parts:
            continue
        mm = np.concatenate([h.mm for _, h in parts])
        px = np.concatenate([h.px for _, h in parts])
        px = px[np.isfinite(px)]
        worst = max(parts, key=lambda gh: float(np.sqrt(np.mean(gh[1].mm ** 2))))
        out[k] = {"rmse_mm": float(np.sqrt(np.mean(mm ** 2))), "max_mm": float(mm.max()),
                  "rmse_px": float(np.sqrt(np.mean(px ** 2))) if len(px) else float("nan"),
                  "max_px": float(px.max()) if len(px) else float("nan"), "folds": len(parts), "corners": int(len(mm)),
                  "worst_fold": worst[0] if not isinstance(worst[0], np.integer) else int(worst[0]),
                  "worst_fold_rmse_mm": float(np.sqrt(np.mean(worst[1].mm ** 2)))}
    return out
