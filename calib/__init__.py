"""Calibration: pinhole models (``calib.pinhole``), the generic per-pixel ray model
(``calib.intrinsic_generic``) and rig extrinsics by point-to-line ICP (``calib.extrinsic_icp``)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["check_outputs"]


def check_outputs(*outputs) -> None:
    """Check, before any work starts, that every output can be written; create nothing.

    ``outputs``: ``(path, what, kind)`` triples - ``what`` names the option in messages (e.g.
    ``"-o"``, ``"--plots"``), ``kind`` is ``"file"`` or ``"folder"``; a ``None`` path is skipped.
    Raises ``OSError`` naming the option and the path when the output is a folder where a file is
    wanted (or the reverse), when a parent is a file, or when the folder it goes into (its nearest
    existing parent) is not writable.
    """
    for path, what, kind in outputs:
        if path is None:
            continue
        path = Path(path)
        if path.exists():
            if kind == "file" and path.is_dir():
                raise IsADirectoryError(f"{what} {path}: is a folder, cannot write a file there")
            if kind == "folder" and not path.is_dir():
                raise NotADirectoryError(f"{what} {path}: is a file, not a folder")
        where = path if kind == "folder" and path.is_dir() else path.parent
        while not where.exists() and where != where.parent:
            where = where.parent
        if not where.is_dir():
            raise NotADirectoryError(f"{what} {path}: {where} is a file, not a folder")
        if not os.access(where, os.W_OK | os.X_OK):
            raise PermissionError(f"{what} {path}: cannot write in {where} (permission denied)")
