"""The robot cell (``calib.extrinsic_icp.synthetic.robot_cell``: three cameras around a bin, a
4 x 3 grid of 40 mm markers at 14 robot poses) rendered by the independent renderers of
``tests/render_targets.py``, and what raxel's corners do there against the truth: the corners'
outward bias, the extrinsics against an oracle (the true projections plus noise of the detected
corners' own spread), the validation side lengths. Shared by ``tests/test_rigs_corner_bias.py``
and ``bench/bench_corners.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.extrinsic_icp import ExtrinsicOptions, calibrate_extrinsics
from calib.extrinsic_icp.observations import CornerObservation
from calib.extrinsic_icp.synthetic import pose_errors, robot_cell
from rigs import invert
from rigs.detection import DetectionOptions, detect_target
from render_targets import RENDERERS, Look, outward_errors

#: the looks of the two renderers in the tests and the bench: blur, levels, noise, response
LOOKS = {
    "area": Look(blur=0.7, white=0.78, black=0.07, noise_dn=1.5),
    "jitter": Look(blur=1.3, white=0.62, black=0.05, noise_dn=1.0, pedestal=6.0),
}


@dataclass
class CellRun:
    """Detections of one renderer over the cell: ``{camera: {pose: TargetDetection}}``, the truth
    ``{camera: {pose: (ids, uv)}}``."""

    cell: object
    detections: dict
    truth: dict

    def outward_bias(self) -> tuple[float, float, int]:
        """(mean outward corner error px, its standard error, corners): the error along the
        direction from the marker's centre to the corner (markers seen larger: > 0)."""
        out = np.concatenate([outward_errors(det, self.truth[cam][i])[0]
                              for cam, views in self.detections.items() for i, det in views.items()])
        return float(out.mean()), float(out.std() / np.sqrt(len(out))), len(out)

    def corner_rms(self, cam: str) -> float:
        e = []
        for i, det in self.detections[cam].items():
            ids, uv = self.truth[cam][i]
            index = {int(f): k for k, f in enumerate(ids)}
            e.append(det.uv - uv[[index[int(f)] for f in det.ids]])
        return float(np.sqrt(np.mean(np.concatenate(e) ** 2)))

    def growth_mm(self) -> np.ndarray:
        return np.array([d.edge_growth_mm for v in self.detections.values() for d in v.values()])

    def extrinsics(self, options=ExtrinsicOptions()) -> dict[str, float]:
        """{camera: position error mm} of ``calibrate_extrinsics`` on these corners."""
        res = calibrate_extrinsics(self.cell.rig, self.cell.target, self.cell.poses, self.detections, options)
        return {n: pose_errors(self.cell.rig.rig_from_camera(n), c.base_from_camera)[0] for n, c in res.cameras.items()}

    def oracle(self, seeds=(0, 1, 2), options=ExtrinsicOptions()) -> dict[str, float]:
        """{camera: RMS over ``seeds`` of the position error mm} from the true projections of the
        same corners plus Gaussian noise of the detected corners' RMS error per camera."""
        errs = {n: [] for n in self.detections}
        for seed in seeds:
            rng = np.random.default_rng(seed)
            obs = {}
            for cam, views in self.detections.items():
                s = self.corner_rms(cam) / np.sqrt(2)
                obs[cam] = {}
                for i, det in views.items():
                    ids, uv = self.truth[cam][i]
                    index = {int(f): k for k, f in enumerate(ids)}
                    t = uv[[index[int(f)] for f in det.ids]]
                    obs[cam][i] = CornerObservation(det.ids.copy(), t + rng.normal(scale=s, size=t.shape), det.sigma_px.copy())
            res = calibrate_extrinsics(self.cell.rig, self.cell.target, self.cell.poses, obs, options)
            for n, c in res.cameras.items():
                errs[n].append(pose_errors(self.cell.rig.rig_from_camera(n), c.base_from_camera)[0])
        return {n: float(np.sqrt(np.mean(np.square(e)))) for n, e in errs.items()}

    def side_errors_mm(self) -> np.ndarray:
        """Validation (``triangulate.validate_target``) length errors of the marker sides, mm."""
        from triangulate.validation import validate_target

        shots = {}
        for cam, views in self.detections.items():
            for i, det in views.items():
                shots.setdefault(f"{i:04d}", {})[cam] = det
        r = validate_target(self.cell.rig, self.cell.target, shots)
        return np.asarray(r.length_error_mm, float)


def run_cell(renderer: str, look: Look | None = None, options: DetectionOptions | None = None, *,
             poses: int = 14, seed: int = 0) -> CellRun:
    """Render and detect every camera x pose of the cell (``poses`` first robot poses)."""
    cell = robot_cell(n_poses=14, seed=0)
    look = LOOKS[renderer] if look is None else look
    dets, truth = {}, {}
    rng = np.random.default_rng(seed)
    for cam in cell.rig.names:
        model = cell.rig[cam].model
        r = RENDERERS[renderer](model, cell.target)
        dets[cam], truth[cam] = {}, {}
        for i in cell.poses.indices[:poses]:
            T = invert(cell.rig.rig_from_camera(cam)) @ cell.base_from_target(int(i))
            img = r.render(T, rng, look)
            dets[cam][int(i)] = detect_target(img, cell.target, model, options)
            truth[cam][int(i)] = r.truth(T)
    return CellRun(cell, dets, truth)
