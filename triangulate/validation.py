"""Metrology validation with a printed ArUco / ChArUco target (the harness paper's Section 3.1).

Detect the target's features (marker corners, or ChArUco corners) in every camera's shot,
triangulate every feature seen by at least 2 cameras, and compare the distances between
neighbouring features (marker sides) with their nominal length. The report gives per-feature RMSE
between rays and point (scatter from above, coloured by RMSE, like Fig. 10a), the length errors
(histogram with mean, std, max, like Fig. 10b), and CSV + JSON of all values.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from rigs import Rig, transform_points
from rigs.images import to_uint8
from rigs.fileio import atomic_path, write_json
from rigs.target import Target

from .pixels import from_pixels

__all__ = ["DetectionOptions", "detect_features", "refine_quad_edges", "detect_shots", "ValidationResult", "validate_target",
           "write_validation_report"]

#: {shot: {camera: {feature_id: uv (2,) pixels}}}
Detections = Mapping[str, Mapping[str, Mapping[int, np.ndarray]]]


@dataclass(frozen=True, kw_only=True)
class DetectionOptions:
    """ArUco detection settings.

    refine : corner refinement: "edges" (default: straight-line fit of each marker side to its
        sub-pixel edge points, corners = intersections of adjacent sides; unbiased for the convex
        corners of a marker, where corner detectors are pulled inwards), or OpenCV's "subpix",
        "contour", "none" ("apriltag" is not offered: it uses a pixel-corner origin)
    win_size : half window of OpenCV's sub-pixel refinement, pixels
    min_perimeter_rate : smallest marker perimeter as a fraction of the image's larger side
    """

    refine: str = "edges"
    win_size: int = 3
    min_perimeter_rate: float = 0.01

    def parameters(self):
        import cv2

        methods = {"edges": cv2.aruco.CORNER_REFINE_NONE, "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                   "contour": cv2.aruco.CORNER_REFINE_CONTOUR, "none": cv2.aruco.CORNER_REFINE_NONE}
        if self.refine not in methods:
            raise ValueError(f"refine must be one of {list(methods)}, got {self.refine!r}")
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = methods[self.refine]
        p.cornerRefinementWinSize = int(self.win_size)
        p.cornerRefinementMinAccuracy = 0.01
        p.minMarkerPerimeterRate = float(self.min_perimeter_rate)
        return p


def detect_features(image: np.ndarray, target: Target, options: DetectionOptions = DetectionOptions()) -> dict[int, np.ndarray]:
    """Target features found in one image: ``{feature_id: uv (2,) pixels}`` (see ``Target.features``).

    Markers whose id is not on the target are ignored.
    """
    import cv2

    grey = to_uint8(image)
    if target.type == "charuco":
        charuco_params = cv2.aruco.CharucoParameters()
        det = cv2.aruco.CharucoDetector(target.cv_board(), charuco_params, options.parameters())
        corners, ids, _, _ = det.detectBoard(grey)
        if ids is None or len(ids) == 0:
            return {}
        return {int(i): c for i, c in zip(np.ravel(ids), np.asarray(corners, dtype=float).reshape(-1, 2))}
    det = cv2.aruco.ArucoDetector(target.cv_dictionary(), options.parameters())
    corners, ids, _ = det.detectMarkers(grey)
    if ids is None:
        return {}
    valid = set(target.marker_ids.tolist())
    img = np.asarray(grey, dtype=np.float32)
    out = {}
    for mid, c in zip(np.ravel(ids), corners):
        if int(mid) in valid:
            quad = np.asarray(c, dtype=float).reshape(4, 2)
            if options.refine == "edges":
                quad = refine_quad_edges(img, quad)
                if quad is None:
                    continue
            for k, uv in enumerate(quad):
                out[4 * int(mid) + k] = uv
    return out


def refine_quad_edges(image: np.ndarray, quad: np.ndarray, iterations: int = 3) -> np.ndarray | None:
    """Sub-pixel corners of a dark quadrilateral on a bright surround, from its four straight sides.

    Along each side, intensity profiles across the edge (bilinear samples, pixel centres at
    integers) give the positions where the intensity crosses half way between the dark inside and
    the bright outside; a line is fitted to them and the corners are the intersections of adjacent
    lines. Returns (4, 2) pixels, or None when a side has too little contrast.

    Parameters
    ----------
    image : (H, W) float grey image
    quad : (4, 2) initial corners (within about a pixel), pixels, in order around the quad
    """
    from scipy.ndimage import map_coordinates

    quad = np.asarray(quad, dtype=float)
    centre = quad.mean(axis=0)
    side = np.mean(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1))
    reach = float(np.clip(0.08 * side, 1.5, 4.0))  # +- pixels across the edge; inside the black border
    offsets = np.linspace(-reach, reach, int(np.ceil(reach * 8)) + 1)
    fractions = np.linspace(0.15, 0.85, int(np.clip(side / 1.5, 6, 40)))
    for _ in range(iterations):
        lines = []
        for k in range(4):
            a, b = quad[k], quad[(k + 1) % 4]
            t = (b - a) / np.linalg.norm(b - a)
            n = np.array([t[1], -t[0]])
            if np.dot(n, (a + b) / 2 - centre) < 0:
                n = -n  # outward normal
            base = a + fractions[:, None] * (b - a)
            pts = base[:, None, :] + offsets[None, :, None] * n
            prof = map_coordinates(image, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1, mode="nearest")
            prof = prof.reshape(pts.shape[:2])
            q = max(2, len(offsets) // 5)
            dark = prof[:, :q].mean(axis=1)
            bright = prof[:, -q:].mean(axis=1)
            ok = bright - dark > 0.1 * max(float(np.max(bright)), 1e-6)
            level = (dark + bright) / 2
            above = prof >= level[:, None]
            first = np.argmax(above, axis=1)  # first sample at or above half level
            ok &= above.any(axis=1) & (first > 0)
            i = np.clip(first, 1, len(offsets) - 1)
            rows = np.arange(len(prof))
            p0, p1 = prof[rows, i - 1], prof[rows, i]
            with np.errstate(divide="ignore", invalid="ignore"):
                frac = np.clip((level - p0) / (p1 - p0), 0, 1)
            s = offsets[i - 1] + frac * (offsets[i] - offsets[i - 1])
            if ok.sum() < 3:
                return None
            edge = base[ok] + s[ok, None] * n
            mean = edge.mean(axis=0)
            _, _, vt = np.linalg.svd(edge - mean)
            lines.append((mean, vt[0]))
        new = np.empty_like(quad)
        for k in range(4):
            (p, u), (q0, v) = lines[k - 1], lines[k]
            A = np.column_stack([u, -v])
            if abs(np.linalg.det(A)) < 1e-9:
                return None
            s_, _ = np.linalg.solve(A, q0 - p)
            new[k] = p + s_ * u
        if np.max(np.linalg.norm(new - quad, axis=1)) > 3.0:
            return None
        quad = new
    return quad


def detect_shots(capdir, cameras, target: Target, options: DetectionOptions = DetectionOptions(),
                 progress=None) -> dict[str, dict[str, dict[int, np.ndarray]]]:
    """Detect ``target`` in every image of a validation capture folder (layout: :mod:`triangulate.shots`).

    Returns {shot: {camera: {feature_id: uv (2,)}}}; ``progress(1)`` is called per image.
    """
    from rigs.images import read_grey

    from .shots import shot_paths

    out: dict[str, dict[str, dict[int, np.ndarray]]] = {}
    for shot, per_cam in shot_paths(capdir, list(cameras)).items():
        out[shot] = {}
        for cam, path in per_cam.items():
            out[shot][cam] = detect_features(read_grey(path), target, options)
            if progress:
                progress(1)
    return out


@dataclass(frozen=True)
class ValidationResult:
    """Triangulated target features and neighbour distances.

    points: one row per (shot, feature) seen by >= 2 cameras -
        shot (P,) str, feature (P,) int, xyz (P, 3) mm rig frame, rmse_mm (P,), n_cameras (P,),
        error_mm (P,) distance to the true position (NaN without ground truth)
    edges: one row per (shot, edge) with both ends triangulated -
        edge_shot (E,) str, edge (E, 2) int feature ids, length_mm (E,), nominal_mm (E,)
    """

    target: Target
    shot: np.ndarray
    feature: np.ndarray
    xyz: np.ndarray
    rmse_mm: np.ndarray
    n_cameras: np.ndarray
    error_mm: np.ndarray
    edge_shot: np.ndarray
    edge: np.ndarray
    length_mm: np.ndarray
    nominal_mm: np.ndarray
    cameras: list[str] = field(default_factory=list)

    @property
    def length_error_mm(self) -> np.ndarray:
        """(E,) measured minus nominal length, mm."""
        return self.length_mm - self.nominal_mm

    def summary(self) -> dict:
        """Statistics (mm) for the report: counts, RMSE percentiles, length error mean/std/max."""
        e = self.length_error_mm
        stats = {
            "points": int(len(self.xyz)),
            "edges": int(len(e)),
            "shots": int(len(set(self.shot.tolist()))),
            "rmse_mm": {"median": _f(np.median(self.rmse_mm)), "p95": _f(np.percentile(self.rmse_mm, 95)),
                        "max": _f(np.max(self.rmse_mm))} if len(self.rmse_mm) else {},
            "length_error_mm": {"mean": _f(e.mean()), "std": _f(e.std(ddof=1) if len(e) > 1 else 0.0),
                                "max_abs": _f(np.abs(e).max()), "rmse": _f(np.sqrt(np.mean(e * e)))} if len(e) else {},
        }
        if np.isfinite(self.error_mm).any():
            err = self.error_mm[np.isfinite(self.error_mm)]
            stats["point_error_mm"] = {"rms": _f(np.sqrt(np.mean(err**2))), "max": _f(err.max())}
        return stats


def _f(v) -> float:
    return round(float(v), 6)


def validate_target(
    rig: Rig,
    target: Target,
    detections: Detections,
    *,
    truth: Mapping[str, np.ndarray] | None = None,
    max_rmse_mm: float | None = None,
) -> ValidationResult:
    """Triangulate every detected target feature seen by >= 2 cameras and measure the target's edges.

    Parameters
    ----------
    rig : calibrated rig
    target : the target spec
    detections : {shot: {camera: {feature_id: uv (2,) pixels}}} (e.g. from :func:`detect_features`)
    truth : optional {shot: rig_from_target (4, 4) mm} (simulation) for per-point errors
    max_rmse_mm : robust triangulation threshold (see :func:`triangulate.closest_point`)
    """
    feat_ids, feat_pts = target.features()
    feat_pos = {int(i): p for i, p in zip(feat_ids, feat_pts)}
    pairs, nominal = target.edges()
    cams = [n for n in rig.names if any(n in per_cam for per_cam in detections.values())]
    rows: list[tuple[str, int]] = []
    kp = {n: [] for n in cams}
    for shot in sorted(detections):
        per_cam = detections[shot]
        unknown = set(per_cam) - set(rig.names)
        if unknown:
            raise ValueError(f"shot {shot!r}: cameras {sorted(unknown)} are not in the rig (cameras: {', '.join(rig.names)})")
        for fid in sorted({f for feats in per_cam.values() for f in feats}):
            if int(fid) not in feat_pos or sum(fid in per_cam.get(n, {}) for n in cams) < 2:
                continue
            rows.append((shot, int(fid)))
            for n in cams:
                kp[n].append(per_cam.get(n, {}).get(fid, (np.nan, np.nan)))
    if not rows:
        raise ValueError("no target feature was detected by 2 or more cameras in any shot")
    keypoints = {n: np.asarray(v, dtype=float).reshape(-1, 2) for n, v in kp.items()}
    xyz, rmse, info = from_pixels(rig, keypoints, return_info=True, max_rmse_mm=max_rmse_mm)
    shot = np.array([r[0] for r in rows])
    feature = np.array([r[1] for r in rows])
    keep = np.isfinite(xyz).all(axis=1)
    error = np.full(len(rows), np.nan)
    if truth is not None:
        for i, (s, f) in enumerate(rows):
            if s in truth:
                error[i] = np.linalg.norm(xyz[i] - transform_points(truth[s], feat_pos[f]))
    shot, feature, xyz, rmse, error = shot[keep], feature[keep], xyz[keep], rmse[keep], error[keep]
    n_cam = info.n_rays[keep]
    index = {(s, int(f)): i for i, (s, f) in enumerate(zip(shot, feature))}
    e_shot, e_pair, e_len, e_nom = [], [], [], []
    for s in sorted(set(shot.tolist())):
        for (a, b), nom in zip(pairs, nominal):
            ia, ib = index.get((s, int(a))), index.get((s, int(b)))
            if ia is not None and ib is not None:
                e_shot.append(s)
                e_pair.append((a, b))
                e_len.append(np.linalg.norm(xyz[ia] - xyz[ib]))
                e_nom.append(nom)
    return ValidationResult(target, shot, feature, xyz, rmse, n_cam, error, np.array(e_shot, dtype=str),
                            np.array(e_pair, dtype=int).reshape(-1, 2), np.array(e_len, dtype=float),
                            np.array(e_nom, dtype=float), cams)


def _write_csv(path: Path, header: list[str], rows) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write(",".join(header) + "\n")
            for r in rows:
                f.write(",".join(x if isinstance(x, str) else f"{x:.6f}" if isinstance(x, float) else str(x) for x in r) + "\n")


def write_validation_report(result: ValidationResult, out_dir, *, title: str = "", extra: dict | None = None) -> dict:
    """Write ``points.csv``, ``edges.csv``, ``validation.json``, ``rmse_scatter.png`` and
    ``length_error_hist.png`` into ``out_dir``; returns the JSON summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    r = result
    marker = r.target.type == "aruco-grid"
    _write_csv(out / "points.csv",
               ["shot", "feature", "marker_id", "corner", "x_mm", "y_mm", "z_mm", "rmse_mm", "n_cameras", "error_mm"],
               [(s, int(f), int(f) // 4 if marker else "", int(f) % 4 if marker else "", *map(float, p), float(e), int(n), float(t))
                for s, f, p, e, n, t in zip(r.shot, r.feature, r.xyz, r.rmse_mm, r.n_cameras, r.error_mm)])
    _write_csv(out / "edges.csv", ["shot", "feature_a", "feature_b", "length_mm", "nominal_mm", "error_mm"],
               [(s, int(a), int(b), float(v), float(n), float(v - n))
                for s, (a, b), v, n in zip(r.edge_shot, r.edge, r.length_mm, r.nominal_mm)])
    summary = {"format": "raxel.validation", "version": 1, "units": "mm", "frame": "rig",
               "target": r.target.to_toml(), "cameras": r.cameras, **(extra or {}), **r.summary()}
    summary["edges_detail"] = {"length_mm": [_f(v) for v in r.length_mm], "nominal_mm": [_f(v) for v in r.nominal_mm]}
    summary["points_detail"] = {"rmse_mm": [_f(v) for v in r.rmse_mm]}
    write_json(out / "validation.json", summary)
    _plots(r, out, title)
    return summary


def _plots(r: ValidationResult, out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    sc = ax.scatter(r.xyz[:, 0], r.xyz[:, 1], c=r.rmse_mm, s=8, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="RMSE ray to point (mm)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm, rig frame)")
    ax.set_ylabel("y (mm, rig frame)")
    ax.set_title(f"{title} triangulated corners seen from above".strip())
    with atomic_path(out / "rmse_scatter.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)

    e = r.length_error_mm
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(e, bins=max(10, min(60, len(e) // 4)), color="tab:blue")
    if len(e):
        ax.axvline(e.mean(), color="k", lw=1)
        ax.set_title(f"{title} length - {r.nominal_mm[0]:g} mm: mean {e.mean():.3f}, std "
                     f"{e.std(ddof=1) if len(e) > 1 else 0:.3f}, max |e| {np.abs(e).max():.3f} mm".strip(), fontsize=9)
    ax.set_xlabel("measured minus nominal length (mm)")
    ax.set_ylabel("edges")
    with atomic_path(out / "length_error_hist.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
