"""Point-to-line ICP (``rigs.ray_alignment.point_to_line_icp``) from 200 to 2000 mm: steps and errors.

A robot-held 9 x 7 grid (30 mm pitch) in 4 poses (tilted 14 deg, +-30 mm in depth) with its
centroid at each distance from a slightly non-central camera (origins scattered 0.5 mm); 0.1 px
of angular noise at f = 1500 px, weights 1 / sigma_mm^2; the start 0.57 deg and 1 % of the
distance off. Per distance, over 5 seeds: mean (max) ICP steps, how many converged, the largest
point error against the truth, the largest predicted point sd (Gauss-Newton covariance), and
the largest point distance to the exact weighted least-squares pose (scipy Levenberg-Marquardt).

Run: ``.venv/bin/python bench/bench_icp.py``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rigs.ray_alignment import perpendicular_basis, point_to_line_icp, ray_offsets  # noqa: E402
from icp_cell import cell, max_displacement, pose_from_vector  # noqa: E402

DISTANCES_MM = (200, 350, 500, 750, 1000, 1500, 2000)


def exact(o, d, p, w, T0):
    """The weighted least-squares pose (scipy LM) and the largest predicted point sd (mm)."""
    basis = perpendicular_basis(d)
    c = T0[:3, :3] @ p.mean(0) + T0[:3, 3]
    L = np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1)))

    def pose(x):
        return pose_from_vector(x, T0, p)

    def residuals(x):
        T = pose(x)
        return (ray_offsets(p @ T[:3, :3].T + T[:3, 3], o, basis) * np.sqrt(w)[:, None]).ravel()

    sol = least_squares(residuals, np.zeros(6), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    cov = np.linalg.inv(sol.jac.T @ sol.jac)
    T = pose(sol.x)
    q = p @ T[:3, :3].T + T[:3, 3] - c
    K = np.zeros((len(q), 3, 6))
    K[:, :, 3:] = np.eye(3)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0], K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = q[:, 2], -q[:, 1], -q[:, 2], q[:, 0], q[:, 1], -q[:, 0]
    K[:, :, :3] /= L
    sd = np.sqrt(np.einsum("nij,jk,nik->n", K, cov, K))
    return T, float(sd.max())


def table(label, seeds=5, **options):
    print(f"{label}\n{'D mm':>6} {'steps mean (max)':>17} {'conv':>5} {'err truth mm':>13} {'pred sd mm':>11} "
          f"{'err exact mm':>13}")
    for D in DISTANCES_MM:
        steps, conv, et, sd, ex = [], 0, 0.0, 0.0, 0.0
        for seed in range(seeds):
            o, d, p, w, truth, start = cell(D, seed)
            ref, s = exact(o, d, p, w, truth)
            r = point_to_line_icp(o, d, p, start, w, **options)
            steps.append(r.iterations)
            conv += r.converged
            et, sd, ex = max(et, max_displacement(r.camera_from_points, truth, p)), max(sd, s), max(ex, max_displacement(r.camera_from_points, ref, p))
        print(f"{D:6d} {np.mean(steps):10.1f} ({max(steps):4d}) {conv:3d}/{seeds} {et:13.4g} {sd:11.4g} {ex:13.3g}")


if __name__ == "__main__":
    table("Anderson (default: 30 steps, 1e-9 mm)")
    table("plain loop (acceleration=None, up to 5000 steps)", acceleration=None, max_iterations=5000)
