"""Keypoint and point files for pipelines that are not in Python (``raxel triangulate``).

keypoints.json (format ``raxel.keypoints`` version 1)::

    {"format": "raxel.keypoints", "version": 1,
     "cameras": {"cam0": {"connector_a": [u, v], "wire_3": [u, v]},
                 "cam1": {"connector_a": [u, v]}}}

pixels in each camera's image (pixel centres at integers); ids are any strings.

points.json (format ``raxel.points`` version 1): per id ``xyz`` (mm, rig frame, null when it could not
be triangulated), ``rmse_mm``, ``n_rays``, ``cameras`` (the rays used), ``status``, and
``covariance_mm2`` (3x3, mm^2) when it is known; the optional top-level ``uncertainty`` (written by
``raxel triangulate``) says what it holds: ``weights`` ("calibration": each ray weighted by
1 / its variance at the point, or "equal"), ``covariance_includes`` (a list of "calibration" and
"keypoint noise"; empty = no ``covariance_mm2``), ``pixel_sigma`` and ``cameras_without_covariance``
(the cameras whose models carry no calibration covariance). When the RMSE expected from the keypoint
noise is known (``raxel triangulate``), ``rmse_expected_mm`` and ``rmse_ratio`` (measured / expected)
too; a point whose ratio exceeds the limit (``max_rmse_ratio``, written at the top) has the status
``"inconsistent"``: its rays do not meet as their noise allows (keypoints that do not correspond),
its ``xyz`` is kept but is not to be trusted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigs.fileio import check_format, read_json, write_json

from rigs.rays import STATUS, TriangulationInfo

__all__ = ["load_keypoints", "save_points", "load_points", "inconsistent"]


def load_keypoints(path) -> tuple[list[str], dict[str, np.ndarray]]:
    """Read keypoints.json: ``(ids, {camera: uv (N, 2)})`` with NaN rows where a camera lacks an id."""
    path = Path(path)
    data = read_json(path)
    check_format(data, path, "raxel.keypoints", (1,))
    cams = data.get("cameras")
    if not isinstance(cams, dict) or not cams:
        raise ValueError(f"{path}: 'cameras' must be an object {{camera: {{id: [u, v]}}}}")
    ids: dict[str, None] = {}
    for name, pts in cams.items():
        if not isinstance(pts, dict):
            raise ValueError(f"{path}: cameras.{name} must be an object {{id: [u, v]}}")
        ids.update(dict.fromkeys(str(k) for k in pts))
    order = list(ids)
    index = {k: i for i, k in enumerate(order)}
    out = {}
    for name, pts in cams.items():
        uv = np.full((len(order), 2), np.nan)
        for k, value in pts.items():
            try:
                u, v = (float(x) for x in value)
            except (TypeError, ValueError):
                raise ValueError(f"{path}: cameras.{name}.{k} must be [u, v] numbers, got {value!r}") from None
            uv[index[str(k)]] = (u, v)
        out[str(name)] = uv
    return order, out


def inconsistent(rmse, expected_rmse_mm, max_ratio: float) -> np.ndarray:
    """(N,) bool: points whose RMSE exceeds ``max_ratio`` times the expected RMSE."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(rmse, dtype=float) > max_ratio * np.asarray(expected_rmse_mm, dtype=float)


def save_points(path, ids, points, rmse, info: TriangulationInfo, cameras, covariance=None, *,
                expected_rmse_mm=None, max_rmse_ratio: float | None = None, **provenance) -> None:
    """Write points.json (atomically). ``cameras``: names in ray order; ``covariance`` (N, 3, 3) optional;
    ``expected_rmse_mm`` (N,) optional with ``max_rmse_ratio``: flags inconsistent points (module docstring)."""
    table = {}
    flagged = (inconsistent(rmse, expected_rmse_mm, max_rmse_ratio)
               if expected_rmse_mm is not None and max_rmse_ratio is not None else np.zeros(len(ids), bool))
    for i, key in enumerate(ids):
        ok = bool(np.isfinite(points[i]).all())
        entry = {
            "xyz": [round(float(v), 6) for v in points[i]] if ok else None,
            "rmse_mm": round(float(rmse[i]), 6) if ok else None,
            "n_rays": int(info.n_rays[i]),
            "cameras": [c for c, u in zip(cameras, info.used[i]) if u],
            "status": "inconsistent" if ok and flagged[i] else STATUS[int(info.status[i])],
        }
        if expected_rmse_mm is not None and ok and np.isfinite(expected_rmse_mm[i]) and expected_rmse_mm[i] > 0:
            entry["rmse_expected_mm"] = float(f"{expected_rmse_mm[i]:.6g}")
            entry["rmse_ratio"] = round(float(rmse[i] / expected_rmse_mm[i]), 3)
        if covariance is not None and ok:
            entry["covariance_mm2"] = [[float(f"{v:.6g}") for v in row] for row in covariance[i]]
        table[key] = entry
    head = {} if max_rmse_ratio is None else {"max_rmse_ratio": float(max_rmse_ratio)}
    write_json(path, {"format": "raxel.points", "version": 1, "frame": "rig", "units": "mm", **head,
                      **{k: v for k, v in provenance.items() if v is not None}, "points": table})


def load_points(path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Read points.json: ``(ids, points (N, 3) mm with NaN rows, rmse (N,) mm)``."""
    path = Path(path)
    data = read_json(path)
    check_format(data, path, "raxel.points", (1,))
    table = data.get("points", {})
    ids = list(table)
    pts = np.array([e["xyz"] if e.get("xyz") is not None else [np.nan] * 3 for e in table.values()], dtype=float).reshape(-1, 3)
    rmse = np.array([e["rmse_mm"] if e.get("rmse_mm") is not None else np.nan for e in table.values()], dtype=float)
    return ids, pts, rmse
