"""Matplotlib (Agg) figures of the examples, written atomically as PNG."""

from __future__ import annotations

from pathlib import Path

from rigs.fileio import atomic_path

__all__ = ["figure", "save_figure"]


def figure(nrows: int, ncols: int, size=(12, 5)):
    """(fig, axes) of a new Agg figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(nrows, ncols, figsize=size, constrained_layout=True, squeeze=False)


def save_figure(fig, path) -> Path:
    """Write ``fig`` as PNG at ``path`` (atomically) and close it; returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return path
