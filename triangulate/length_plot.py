"""``length_error_vs_length.png`` of ``raxel validate aruco``: every pair's length error against its
nominal length, the binned means, and the fitted line whose slope is the scale error."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigs.fileio import atomic_path

from .length_checks import PairLengths, ScaleFit, binned_errors

__all__ = ["plot_length_error_vs_length"]

MAX_DOTS = 20000  # pairs drawn as dots (a random subset beyond; the bins and the fit use all)


def plot_length_error_vs_length(pairs: PairLengths, fit: ScaleFit | None, path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    L, e = pairs.nominal_mm, pairs.error_mm
    show = np.arange(len(L))
    if len(L) > MAX_DOTS:
        show = np.random.default_rng(0).choice(len(L), MAX_DOTS, replace=False)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.scatter(L[show], e[show], s=2, alpha=0.25, color="tab:blue", rasterized=True, label=f"{len(L)} pairs")
    b = binned_errors(pairs)
    ax.errorbar(b["length_mm"], b["mean_mm"], yerr=b["std_mm"], fmt="o", color="k", ms=4, capsize=2,
                label="binned mean +- std")
    if fit is not None:
        x = np.array([0.0, fit.max_length_mm])
        ax.plot(x, fit.intercept_mm + fit.slope * x, color="tab:red", lw=1.5, label=fit.text())
        band = np.sqrt(fit.intercept_sigma_mm ** 2 + (fit.slope_sigma * x) ** 2)
        ax.fill_between(x, fit.intercept_mm + fit.slope * x - band, fit.intercept_mm + fit.slope * x + band,
                        color="tab:red", alpha=0.15)
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xlabel("nominal distance between the corners (mm)")
    ax.set_ylabel("measured minus nominal (mm)")
    ax.set_title(f"{title} length error against length (a scale error is the slope)".strip(), fontsize=9)
    ax.legend(fontsize=7, loc="best")
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
