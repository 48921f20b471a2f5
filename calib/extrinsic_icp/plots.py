"""Plots of an extrinsic calibration (matplotlib, Agg backend, imported inside)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_view_residuals"]


def plot_view_residuals(result, path) -> None:
    """Per-view RMS and maximum point-to-ray distance (mm) of every camera against the robot pose
    index (one panel per camera; outlier views in red, the camera's RMSE dashed); a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result.cameras)
    fig, axes = plt.subplots(len(names), 1, figsize=(9, 2.4 * len(names) + 0.6), squeeze=False, sharex=True)
    for ax, name in zip(axes[:, 0], names):
        cam = result.cameras[name]
        idx = np.array(sorted(cam.per_view))
        rms = np.array([cam.per_view[i].rms_mm for i in idx])
        mx = np.array([cam.per_view[i].max_mm for i in idx])
        colour = ["tab:red" if i in cam.outliers else "tab:blue" for i in idx]
        ax.bar(idx - 0.2, rms, 0.4, color=colour, label="view RMS")
        ax.bar(idx + 0.2, mx, 0.4, color=colour, alpha=0.4, label="view max")
        ax.axhline(cam.rmse_mm, color="k", ls="--", lw=0.8, label=f"RMSE {cam.rmse_mm:.3f} mm")
        ax.set_ylabel("mm")
        ax.set_title(f"{name}: {cam.n_views} views, {cam.n_corners} corners, max {cam.max_mm:.3f} mm"
                     + (f", {len(cam.outliers)} outlier view(s)" if cam.outliers else ""), fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("robot pose index")
    fig.suptitle("point-to-ray distance per view", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
