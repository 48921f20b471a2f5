"""PNG plots of a generic calibration: RMS over the image, per-pose RMS, RMS histogram, pinhole difference.

Pure functions of arrays and a path (written atomically); matplotlib (Agg) is imported inside.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigs.fileio import atomic_path

__all__ = ["plot_rms_map", "plot_pose_rms", "plot_rms_histogram", "plot_pinhole_difference", "plot_grid_map"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _image_axes(plt, image_size, title):
    w, h = image_size
    fig, ax = plt.subplots(figsize=(8, 8 * h / w + 0.6), dpi=100)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    return fig, ax


def _save(plt, fig, path) -> None:
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)


def _limit(values: np.ndarray, percentile: float = 99.0) -> float:
    v = values[np.isfinite(values)]
    return float(np.percentile(v, percentile)) if v.size and np.percentile(v, percentile) > 0 else 1.0


def plot_rms_map(rms_um: np.ndarray, path, title: str = "per-ray fit RMS") -> None:
    """(H, W) per-pixel fit RMS, um, as an image (NaN = no ray, grey)."""
    plt = _plt()
    h, w = rms_um.shape
    fig, ax = _image_axes(plt, (w, h), title)
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.8")
    im = ax.imshow(np.ma.masked_invalid(rms_um), cmap=cmap, vmin=0, vmax=_limit(rms_um), origin="upper",
                   extent=(-0.5, w - 0.5, h - 0.5, -0.5), interpolation="nearest")
    fig.colorbar(im, ax=ax, label="RMS (um)", shrink=0.8)
    _save(plt, fig, path)


def plot_pose_rms(pose_names, per_pose_um: dict[str, np.ndarray], path, predicted_um: float | None = None) -> None:
    """Per-pose RMS (um) bars, one group per pose and one bar per variant; the predicted noise as a line."""
    plt = _plt()
    names = list(pose_names)
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(names) * max(1, len(per_pose_um)) + 2), 4), dpi=100)
    x = np.arange(len(names))
    width = 0.8 / max(1, len(per_pose_um))
    for i, (variant, values) in enumerate(per_pose_um.items()):
        ax.bar(x + (i - (len(per_pose_um) - 1) / 2) * width, np.nan_to_num(np.asarray(values, float)), width, label=variant)
    if predicted_um is not None and np.isfinite(predicted_um):
        ax.axhline(predicted_um, color="k", ls="--", lw=1, label=f"predicted by the decoder ({predicted_um:.2f} um)")
    ax.set_xticks(x, names, rotation=45 if len(names) > 8 else 0, ha="right" if len(names) > 8 else "center")
    ax.set_ylabel("RMS point-to-ray distance (um)")
    ax.set_title("RMS per screen pose", fontsize=10)
    ax.legend(fontsize=8)
    _save(plt, fig, path)


def plot_rms_histogram(rms_um: np.ndarray, path, predicted_um: float | None = None, title: str = "per-ray fit RMS") -> None:
    """Histogram of per-pixel fit RMS values (um), with the decoder's predicted RMS."""
    plt = _plt()
    v = np.asarray(rms_um, float).ravel()
    v = v[np.isfinite(v)]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    if v.size:
        ax.hist(v, bins=80, range=(0, max(_limit(v, 99.5), 1e-9)), color="C0")
        ax.axvline(float(np.median(v)), color="C1", lw=1, label=f"median {np.median(v):.2f} um")
    if predicted_um is not None and np.isfinite(predicted_um):
        ax.axvline(predicted_um, color="k", ls="--", lw=1, label=f"predicted {predicted_um:.2f} um")
    ax.set_xlabel("RMS distance of a pixel's screen points from its ray (um)")
    ax.set_ylabel("pixels")
    ax.set_title(f"{title} ({v.size} rays)", fontsize=10)
    ax.legend(fontsize=8)
    _save(plt, fig, path)


def plot_pinhole_difference(uv: np.ndarray, error_px: np.ndarray, image_size, path, title: str) -> None:
    """|best pinhole - generic field| (px) on the (ny, nx) sample grid ``uv`` (ny, nx, 2), as an image."""
    plt = _plt()
    w, h = image_size
    fig, ax = _image_axes(plt, (w, h), title)
    cmap = plt.get_cmap("magma").with_extremes(bad="0.8")
    du = uv[0, 1, 0] - uv[0, 0, 0] if uv.shape[1] > 1 else 1.0
    dv = uv[1, 0, 1] - uv[0, 0, 1] if uv.shape[0] > 1 else 1.0
    extent = (uv[0, 0, 0] - du / 2, uv[0, -1, 0] + du / 2, uv[-1, 0, 1] + dv / 2, uv[0, 0, 1] - dv / 2)
    im = ax.imshow(np.ma.masked_invalid(error_px), cmap=cmap, vmin=0, vmax=_limit(error_px, 100.0), origin="upper",
                   extent=extent, interpolation="nearest")
    fig.colorbar(im, ax=ax, label="difference (px)", shrink=0.8)
    _save(plt, fig, path)


def plot_grid_map(values: np.ndarray, stride: int, path, title: str, label: str, cmap: str = "viridis",
                  vmax: float | None = None) -> None:
    """(h, w) values of every ``stride``-th pixel (row and column, from pixel 0) as an image in
    full-image pixel coordinates (NaN = grey); colour range 0 .. ``vmax`` (default the 99th percentile)."""
    plt = _plt()
    h, w = values.shape
    s = int(stride)
    fig, ax = _image_axes(plt, (w * s, h * s), title)
    cm = plt.get_cmap(cmap).with_extremes(bad="0.8")
    im = ax.imshow(np.ma.masked_invalid(values), cmap=cm, vmin=0, vmax=_limit(values) if vmax is None else vmax,
                   origin="upper", extent=(-s / 2, (w - 0.5) * s, (h - 0.5) * s, -s / 2), interpolation="nearest")
    fig.colorbar(im, ax=ax, label=label, shrink=0.8)
    _save(plt, fig, path)
