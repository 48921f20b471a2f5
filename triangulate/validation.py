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
from rigs.detection import DetectionOptions, TargetDetection, detect_target, refine_quad_edges
from rigs.fileio import atomic_path, write_json
from rigs.target import Target

from .board_fit import ShapeFit, board_shape_fit
from .length_checks import PairLengths, ScaleFit, all_pairs, binned_errors, fit_scale
from .pixels import from_pixels
from .uncertainty import covariance_from_pixels, weighted_from_pixels, without_ray_covariance

__all__ = ["DetectionOptions", "detect_features", "refine_quad_edges", "detect_shots", "ValidationResult", "validate_target",
           "write_validation_report"]

#: {shot: {camera: {feature_id: uv (2,) pixels}}}
Detections = Mapping[str, Mapping[str, Mapping[int, np.ndarray]]]


def detect_features(image: np.ndarray, target: Target, options: DetectionOptions = DetectionOptions(),
                    model=None) -> dict[int, np.ndarray]:
    """Target features found in one image: ``{feature_id: uv (2,) pixels}`` (see ``Target.features``);
    :func:`rigs.detection.detect_target` without the uncertainties. Markers whose id is not on the
    target are ignored."""
    return detect_target(image, target, model, options).as_dict()


def detect_shots(capdir, cameras, target: Target, options: DetectionOptions = DetectionOptions(),
                 progress=None, models=None, *, rig: Rig | None = None) -> dict[str, dict[str, TargetDetection]]:
    """Detect ``target`` in every image of a validation capture folder (layout: :mod:`triangulate.shots`).

    Returns {shot: {camera: TargetDetection}} (each reads as ``{feature_id: uv (2,)}`` and carries
    the corners' sigma and the rejected corners); ``models`` optional {camera: CameraModel} for the
    detector; ``progress(1)`` is called per image. Every image is checked against the size of its
    camera's model (from ``models`` and ``rig``): a mismatch raises ``ValueError`` naming the image
    and the model (:func:`rigs.images.check_image_size`).
    """
    from rigs.images import check_image_size, read_grey

    from .shots import shot_paths

    models = models or {}
    checks = {}
    if rig is not None:
        for n in rig.names:
            path = rig[n].model_path
            checks[n] = (rig[n].model, f"{n!r}" + (f" ({path})" if path else "") + (f" of {rig.path}" if rig.path else ""))
    for n, m in models.items():
        checks.setdefault(n, (m, f"{n!r}"))
    out: dict[str, dict[str, TargetDetection]] = {}
    for shot, per_cam in shot_paths(capdir, list(cameras)).items():
        out[shot] = {}
        for cam, path in per_cam.items():
            image = read_grey(path)
            if cam in checks:
                check_image_size(checks[cam][0], image, path, checks[cam][1])
            out[shot][cam] = detect_target(image, target, models.get(cam), options)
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
    rejected: {reason: count} of the corners the detector found but did not trust (all shots, cameras)
    covariance_mm2: (P, 3, 3) mm^2, rig frame, the points' covariance (calibration + corner noise),
        or None when a camera's model carries no calibration covariance
    error_chi2: (P,) squared Mahalanobis distance of each point from its true position under
        ``covariance_mm2`` (3 on average when the covariance is right); NaN without truth or covariance
    uncertainty: how the rays were weighted - ``weights`` ("calibration" or "corner sigma"),
        ``covariance_includes`` (list; empty = no covariance), ``cameras_without_covariance``
    nominal_xyz: (P, 3) mm, every point's position on the board (target frame)
    noise_covariance_mm2: (P, 3, 3) mm^2, the covariance the checks below use: ``covariance_mm2``,
        or without calibration covariance the corner sigma's alone
    ray_chi2: (chi2, dof) of the rays' distances to their points under their weights (the rays meet
        as the corner noise and the calibration predict: chi2 about dof)
    pairs: every pair of corners of a shot (:func:`triangulate.length_checks.all_pairs`); scale_fit:
        their length error against length (:class:`~triangulate.length_checks.ScaleFit`); shape_fit:
        the board against its nominal shape (:class:`~triangulate.board_fit.ShapeFit`); None when
        too few points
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
    rejected: dict = field(default_factory=dict)
    covariance_mm2: np.ndarray | None = None
    error_chi2: np.ndarray | None = None
    uncertainty: dict = field(default_factory=dict)
    nominal_xyz: np.ndarray | None = None
    noise_covariance_mm2: np.ndarray | None = None
    ray_chi2: tuple[float, int] = (float("nan"), 0)
    pairs: PairLengths | None = None
    scale_fit: ScaleFit | None = None
    shape_fit: ShapeFit | None = None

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
            "rejected_corners": {"total": int(sum(self.rejected.values())), **{k: int(v) for k, v in self.rejected.items()}},
            "rmse_mm": {"median": _f(np.median(self.rmse_mm)), "p95": _f(np.percentile(self.rmse_mm, 95)),
                        "max": _f(np.max(self.rmse_mm))} if len(self.rmse_mm) else {},
            "length_error_mm": {"mean": _f(e.mean()), "std": _f(e.std(ddof=1) if len(e) > 1 else 0.0),
                                "max_abs": _f(np.abs(e).max()), "rmse": _f(np.sqrt(np.mean(e * e)))} if len(e) else {},
        }
        if np.isfinite(self.error_mm).any():
            err = self.error_mm[np.isfinite(self.error_mm)]
            stats["point_error_mm"] = {"rms": _f(np.sqrt(np.mean(err**2))), "max": _f(err.max())}
        if self.error_chi2 is not None and np.isfinite(self.error_chi2).any():
            chi2 = self.error_chi2[np.isfinite(self.error_chi2)]
            stats["point_error_chi2"] = {"mean": _f(chi2.mean()), "expected": 3.0, "points": int(len(chi2))}
        if self.uncertainty:
            stats["uncertainty"] = dict(self.uncertainty)
        if self.pairs is not None and len(self.pairs):
            pe = self.pairs.error_mm
            stats["pair_length_error_mm"] = {"pairs": int(len(pe)), "max_nominal_mm": _f(self.pairs.nominal_mm.max()),
                                             "mean": _f(pe.mean()), "std": _f(pe.std(ddof=1) if len(pe) > 1 else 0.0),
                                             "rmse": _f(np.sqrt(np.mean(pe * pe))), "max_abs": _f(np.abs(pe).max())}
        if self.scale_fit is not None:
            stats["scale_fit"] = self.scale_fit.summary()
        if self.shape_fit is not None:
            stats["shape_fit"] = self.shape_fit.summary()
        chi2, dof = self.ray_chi2
        if dof > 0:
            stats["rays"] = {"chi2": _f(chi2), "dof": dof, "normalized_rms": _f(np.sqrt(chi2 / dof))}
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
    detections : {shot: {camera: TargetDetection}} from :func:`detect_shots` (or plain
        {feature_id: uv (2,) pixels} mappings). When every camera's model carries calibration
        covariance, rays are weighted by 1 / their variance at the point, the calibration's plus
        the detector's predicted corner sigma (:func:`~triangulate.weighted_from_pixels`), and each
        point gets its covariance; otherwise by 1 / sigma^2 of the corner sigma turned into mm at
        the point (equal weights without sigma) and no covariance (``uncertainty`` says which)
    truth : optional {shot: rig_from_target (4, 4) mm} (simulation) for per-point errors
    max_rmse_mm : robust triangulation threshold (see :func:`triangulate.closest_point`)
    """
    feat_ids, feat_pts = target.features()
    feat_pos = {int(i): p for i, p in zip(feat_ids, feat_pts)}
    pairs, nominal = target.edges()
    cams = [n for n in rig.names if any(n in per_cam for per_cam in detections.values())]
    rows: list[tuple[str, int]] = []
    kp = {n: [] for n in cams}
    sig = {n: [] for n in cams}
    rejected: dict[str, int] = {}
    for shot in sorted(detections):
        for det in detections[shot].values():
            for reason in getattr(det, "rejected", {}).values():
                key = reason.split(":")[0]
                rejected[key] = rejected.get(key, 0) + 1
        per_cam = detections[shot]
        unknown = set(per_cam) - set(rig.names)
        if unknown:
            raise ValueError(f"shot {shot!r}: cameras {sorted(unknown)} are not in the rig (cameras: {', '.join(rig.names)})")
        for fid in sorted({f for feats in per_cam.values() for f in feats}):
            if int(fid) not in feat_pos or sum(fid in per_cam.get(n, {}) for n in cams) < 2:
                continue
            rows.append((shot, int(fid)))
            for n in cams:
                det = per_cam.get(n, {})
                kp[n].append(det.get(fid, (np.nan, np.nan)))
                sig[n].append(det.sigma(fid) if fid in det and hasattr(det, "sigma") else 1.0)
    if not rows:
        raise ValueError("no target feature was detected by 2 or more cameras in any shot")
    keypoints = {n: np.asarray(v, dtype=float).reshape(-1, 2) for n, v in kp.items()}
    sigma_px = np.column_stack([np.asarray(sig[n], dtype=float) for n in cams])  # (N, C) corner sigma, pixels
    lacking = without_ray_covariance(rig, cams)
    if lacking:  # rays weighted by 1 / sigma^2 of the corner, sigma in mm at the point (pixels times mm per pixel there)
        xyz0, _ = from_pixels(rig, keypoints, max_rmse_mm=max_rmse_mm)
        weights = 1.0 / np.maximum(sigma_px * _mm_per_px(rig, keypoints, xyz0), 1e-9) ** 2
        xyz, rmse, info = from_pixels(rig, keypoints, weights, return_info=True, max_rmse_mm=max_rmse_mm)
        weights = np.where(info.used, weights, 0.0)
        cov = None
        noise_cov = covariance_from_pixels(rig, keypoints, xyz, sigma_px, weights, calibration=False)
        uncertainty = {"weights": "corner sigma", "covariance_includes": [], "cameras_without_covariance": lacking}
    else:
        solved = weighted_from_pixels(rig, keypoints, sigma_px, max_rmse_mm=max_rmse_mm)
        xyz, rmse, info, cov = solved.points, solved.rmse, solved.info, solved.covariance
        weights, noise_cov = solved.weights, solved.covariance
        uncertainty = {"weights": "calibration", "covariance_includes": ["calibration", "corner sigma"],
                       "cameras_without_covariance": []}
    shot = np.array([r[0] for r in rows])
    feature = np.array([r[1] for r in rows])
    keep = np.isfinite(xyz).all(axis=1)
    delta = np.full((len(rows), 3), np.nan)
    if truth is not None:
        for i, (s, f) in enumerate(rows):
            if s in truth:
                delta[i] = xyz[i] - transform_points(truth[s], feat_pos[f])
    error = np.linalg.norm(delta, axis=1)
    chi2 = None
    if cov is not None:
        cov = cov[keep]
        chi2 = np.full(int(keep.sum()), np.nan)
        known = np.isfinite(delta[keep]).all(axis=1)
        if known.any():
            e = delta[keep][known]
            chi2[known] = np.einsum("ni,ni->n", e, np.linalg.solve(cov[known], e[:, :, None])[:, :, 0])
    k_used = np.asarray(info.used, dtype=bool)[keep]
    ray_chi2 = (float(np.sum(rmse[keep] ** 2 * np.sum(np.asarray(weights)[keep], axis=1))),
                int(np.sum(2 * k_used.sum(axis=1) - 3)))
    shot, feature, xyz, rmse, error = shot[keep], feature[keep], xyz[keep], rmse[keep], error[keep]
    noise_cov = noise_cov[keep]
    nominal_xyz = np.array([feat_pos[int(f)] for f in feature]).reshape(-1, 3)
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
    shape = board_shape_fit(shot, xyz, nominal_xyz, noise_cov) if len(xyz) >= 4 else None
    all_pl = all_pairs(shot, xyz, nominal_xyz)
    scale = None
    if len(all_pl) >= 3 and np.ptp(all_pl.nominal_mm) > 0:
        scale = fit_scale(all_pl, noise_cov, shape.normalized_rms_similarity if shape is not None and shape.dof_similarity
                          else 1.0)
    return ValidationResult(target, shot, feature, xyz, rmse, n_cam, error, np.array(e_shot, dtype=str),
                            np.array(e_pair, dtype=int).reshape(-1, 2), np.array(e_len, dtype=float),
                            np.array(e_nom, dtype=float), cams, rejected, cov, chi2, uncertainty, nominal_xyz, noise_cov,
                            ray_chi2, all_pl, scale, shape)


def _mm_per_px(rig: Rig, keypoints, points) -> np.ndarray:
    """(N, C) mm that one pixel of each keypoint spans at its triangulated point (1 where unknown)."""
    from .pixels import pixel_ray_sigma

    out = np.ones((len(points), len(keypoints)))
    for c, (name, uv) in enumerate(keypoints.items()):
        ok = np.isfinite(uv).all(axis=1) & np.isfinite(points).all(axis=1)
        if ok.any():
            rad, mm = pixel_ray_sigma(rig[name].model, uv[ok], 1.0)
            centre = rig.rig_from_camera(name)[:3, 3]
            out[ok, c] = rad * np.linalg.norm(points[ok] - centre, axis=1) + mm
    return np.where(np.isfinite(out) & (out > 0), out, 1.0)


_AXES = {"x": 0, "y": 1, "z": 2}
_COV_COLUMNS = ("xx", "xy", "xz", "yy", "yz", "zz")


def _write_csv(path: Path, header: list[str], rows) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write(",".join(header) + "\n")
            for r in rows:
                f.write(",".join(x if isinstance(x, str) else f"{x:.6f}" if isinstance(x, float) else str(x) for x in r) + "\n")


def write_validation_report(result: ValidationResult, out_dir, *, title: str = "", extra: dict | None = None) -> dict:
    """Write ``points.csv``, ``edges.csv``, ``validation.json``, ``rmse_scatter.png``,
    ``length_error_hist.png`` and ``length_error_vs_length.png`` into ``out_dir``; returns the JSON
    summary (with the ``verdict``, :func:`triangulate.validation_verdict.validation_verdict`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    r = result
    marker = r.target.type == "aruco-grid"
    header = ["shot", "feature", "marker_id", "corner", "x_mm", "y_mm", "z_mm", "rmse_mm", "n_cameras", "error_mm"]
    rows = [[s, int(f), int(f) // 4 if marker else "", int(f) % 4 if marker else "", *map(float, p), float(e), int(n), float(t)]
            for s, f, p, e, n, t in zip(r.shot, r.feature, r.xyz, r.rmse_mm, r.n_cameras, r.error_mm)]
    if r.covariance_mm2 is not None:  # optional trailing columns: the point's covariance, mm^2
        header += [f"cov_{a}{b}_mm2" for a, b in _COV_COLUMNS] + ["error_chi2"]
        for row, C, q in zip(rows, r.covariance_mm2, r.error_chi2):
            row += [f"{C[_AXES[a], _AXES[b]]:.6g}" for a, b in _COV_COLUMNS] + [float(q)]
    _write_csv(out / "points.csv", header, rows)
    _write_csv(out / "edges.csv", ["shot", "feature_a", "feature_b", "length_mm", "nominal_mm", "error_mm"],
               [(s, int(a), int(b), float(v), float(n), float(v - n))
                for s, (a, b), v, n in zip(r.edge_shot, r.edge, r.length_mm, r.nominal_mm)])
    summary = {"format": "raxel.validation", "version": 1, "units": "mm", "frame": "rig",
               "target": r.target.to_toml(), "cameras": r.cameras, **(extra or {}), **r.summary()}
    summary["edges_detail"] = {"length_mm": [_f(v) for v in r.length_mm], "nominal_mm": [_f(v) for v in r.nominal_mm]}
    summary["points_detail"] = {"rmse_mm": [_f(v) for v in r.rmse_mm]}
    if r.pairs is not None and len(r.pairs) >= 2:
        summary["length_error_vs_length"] = binned_errors(r.pairs)
    if r.covariance_mm2 is not None:
        summary["points_detail"]["sigma_mm"] = [_f(v) for v in np.sqrt(np.trace(r.covariance_mm2, axis1=1, axis2=2))]
    from .validation_verdict import validation_verdict

    summary["verdict"] = validation_verdict(r)
    write_json(out / "validation.json", summary)
    _plots(r, out, title)
    if r.pairs is not None and len(r.pairs) >= 2:
        from .length_plot import plot_length_error_vs_length

        plot_length_error_vs_length(r.pairs, r.scale_fit, out / "length_error_vs_length.png", title)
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
