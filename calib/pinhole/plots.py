"""PNG plots of calibrations: residual vectors, corner coverage, approximation error maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigs.fileio import atomic_path

from .approximate import ApproximationResult
from .calibrate import CalibrationResult

__all__ = ["plot_residuals", "plot_coverage", "plot_error_map"]


def _figure(image_size, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = image_size
    fig, ax = plt.subplots(figsize=(8, 8 * h / w + 0.6), dpi=100)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    return fig, ax


def _save(fig, path) -> None:
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)


def plot_residuals(result: CalibrationResult, path, scale: float | None = None) -> None:
    """Residual vectors (detected - projected) of every corner, magnified, as a PNG."""
    uv = np.concatenate([v.uv for v in result.views])
    res = np.concatenate([v.residuals for v in result.views])
    w, h = result.camera.image_size
    norm = np.linalg.norm(res, axis=1)
    if scale is None:
        scale = 0.03 * max(w, h) / max(np.percentile(norm, 95), 1e-9)
    fig, ax = _figure(result.camera.image_size,
                      f"residuals x{scale:.0f} ({result.camera.distortion_model}, RMS {result.rms_px:.3f} px, {len(uv)} corners)")
    q = ax.quiver(uv[:, 0], uv[:, 1], res[:, 0] * scale, -res[:, 1] * scale, norm, angles="xy", scale_units="xy",
                  scale=1, cmap="viridis", width=0.002)
    fig.colorbar(q, ax=ax, label="|residual| (px)", shrink=0.8)
    _save(fig, path)


def plot_coverage(result: CalibrationResult, path) -> None:
    """Where the corners fell on the sensor: corner dots over the per-cell counts, as a PNG."""
    w, h = result.camera.image_size
    fig, ax = _figure(result.camera.image_size,
                      f"coverage: {100 * result.coverage_fraction:.0f} % of cells, {len(result.views)} views")
    im = ax.imshow(result.coverage, extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="Greens", alpha=0.6)
    for v in result.views:
        ax.plot(v.uv[:, 0], v.uv[:, 1], ".", ms=2)
    fig.colorbar(im, ax=ax, label="corners per cell", shrink=0.8)
    _save(fig, path)


def plot_error_map(result: ApproximationResult, path) -> None:
    """Map of the pinhole approximation error over the image, as a PNG."""
    w, h = result.camera.image_size
    fig, ax = _figure((w, h), f"{result.camera.distortion_model} approximation error: RMS {result.rms_px:.3g} px, "
                              f"max {result.max_px:.3g} px")
    im = ax.imshow(result.error_px, extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="magma", interpolation="bilinear")
    fig.colorbar(im, ax=ax, label="|pinhole - model| (px)", shrink=0.8)
    _save(fig, path)
