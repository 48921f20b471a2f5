"""PNG views of a decoded pose: where each pixel looks on the screen, its uncertainty, validity."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._files import atomic_path
from .decode import PoseDecoding

__all__ = ["plot_pose"]


def plot_pose(dec: PoseDecoding, path, *, title: str = "", truth_xy: np.ndarray | None = None) -> None:
    """Write a PNG of one decoded pose: screen x and y per camera pixel, sigma, and validity.

    With ``truth_xy`` (H, W, 2) screen pixels (NaN where the screen is not seen), the last panel
    shows the coordinate error |decoded - truth| instead of the modulation.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5), constrained_layout=True)
    panels = [
        (dec.screen_xy[..., 0], "screen x (px)", "viridis", None),
        (dec.screen_xy[..., 1], "screen y (px)", "viridis", None),
        (np.fmax(dec.sigma[..., 0], dec.sigma[..., 1]), "sigma, worse axis (screen px)", "magma", None),
    ]
    if truth_xy is not None:
        err = np.linalg.norm(dec.screen_xy - truth_xy, axis=2)
        hi = np.nanpercentile(err, 99) if np.isfinite(err).any() else 1.0
        panels.append((err, "|decoded - truth| (screen px)", "magma", (0, hi)))
    else:
        panels.append((np.where(dec.valid, dec.modulation, np.nan), "modulation of valid pixels", "gray", None))
    for ax, (img, label, cmap, lim) in zip(axes.ravel(), panels):
        shown = ax.imshow(img, cmap=cmap, interpolation="nearest", vmin=None if lim is None else lim[0],
                          vmax=None if lim is None else lim[1])
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        fig.colorbar(shown, ax=ax, shrink=0.85)
    fig.suptitle(f"{title}  valid {100 * dec.valid.mean():.1f} % of {dec.valid.size} pixels (invalid: blank)", fontsize=11)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
