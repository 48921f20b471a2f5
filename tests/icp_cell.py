"""The robot-cell ICP scene shared by tests/test_rigs_ray_alignment.py and bench/bench_icp.py."""

import numpy as np

from rigs import make_transform, rotvec_to_matrix


def cell(distance_mm, seed, sigma_px=0.1, f_px=1500.0):
    """A robot-held 9 x 7 grid (30 mm pitch) in 4 poses (tilted 14 deg, +-30 mm in depth), its
    centroid ``distance_mm`` in front of a slightly non-central camera; the rays carry
    ``sigma_px / f_px`` rad of angular noise. Returns rays, points, weights 1 / sigma_mm^2,
    the true camera_from_points and a start 0.57 deg and 1 % of the distance off."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(9) * 30.0 - 120, np.arange(7) * 30.0 - 90), -1).reshape(-1, 2)
    X = np.column_stack([g, np.zeros(len(g))])
    p = np.concatenate([X @ rotvec_to_matrix(rv).T + [0, 0, dz] for rv, dz in
                        [([0.25, 0, 0], 0), ([-0.25, 0.1, 0], 30), ([0, 0.25, 0.1], -30), ([0.1, -0.25, 0], 15)]])
    R = rotvec_to_matrix([2.5, 0.1, -0.2])
    truth = make_transform(R, np.array([0, 0, distance_mm]) - R @ p.mean(0))
    pc = p @ R.T + truth[:3, 3]
    o = rng.normal(scale=0.5, size=p.shape)
    d = pc - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d += rng.normal(scale=sigma_px / f_px, size=d.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w = 1.0 / (sigma_px / f_px * np.linalg.norm(pc - o, axis=1)) ** 2
    wr, tr = rng.normal(size=3), rng.normal(size=3)
    start = make_transform(rotvec_to_matrix(0.01 * wr / np.linalg.norm(wr)), 0.01 * distance_mm * tr / np.linalg.norm(tr))
    return o, d, p, w, truth, start @ truth


def pose_from_vector(x, T0, p):
    """(4, 4) T0 moved by the (6,) mm vector x: (RMS radius of p x rotation vector about the
    points' centroid under T0, centroid shift)."""
    c = T0[:3, :3] @ p.mean(0) + T0[:3, 3]
    L = np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1)))
    dR = rotvec_to_matrix(x[:3] / L)
    return make_transform(dR, c + x[3:] - dR @ c) @ T0


def max_displacement(A, B, p):
    """mm: the largest distance between the points p (N, 3) mapped by A and by B."""
    return float(np.max(np.linalg.norm(p @ (A[:3, :3] - B[:3, :3]).T + A[:3, 3] - B[:3, 3], axis=1)))
