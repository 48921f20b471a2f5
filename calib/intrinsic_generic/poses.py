"""Screen poses by variable projection: each pixel's best line is eliminated in closed form and
the poses are optimised on the cost that remains (jax + optimistix Levenberg-Marquardt, x64).

Alternating between lines and poses crawls along the poorly determined directions; eliminating
the lines gives a small problem (6 parameters per free pose, 3 more for a central model's
centre) with exact Jacobians, solved on a subsample of pixels. The gauge (the camera frame) is
fixed by holding one pose; a central model's centre is free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs.transforms_jax import jax_x64 as _jax
from rigs.transforms_jax import rotation_from_rotvec

__all__ = ["PoseSolution", "refine_poses"]


@dataclass(frozen=True)
class PoseSolution:
    """working_from_screen poses ``R`` (K, 3, 3), ``t`` (K, 3) mm; ``centre`` (3,) mm or None;
    ``cost`` final sum of squared normalized residuals; ``steps`` LM steps; ``converged``."""

    R: np.ndarray
    t: np.ndarray
    centre: np.ndarray | None
    cost: float
    initial_cost: float
    steps: int
    converged: bool


def _eliminated_residuals(jnp, P, w, centre):
    """Normalized residuals of the closed-form best lines through P (K, n, 3) with weights w (K, n, 2).

    Pixels without observations (all weights 0) give exact zeros (guarded denominators)."""
    z = P[..., 2]
    out = []
    for axis in (0, 1):
        wa, x = w[..., axis], P[..., axis]
        if centre is None:
            sw = wa.sum(axis=0)
            sw = jnp.where(sw > 0, sw, 1.0)
            zbar = (wa * z).sum(axis=0) / sw
            xbar = (wa * x).sum(axis=0) / sw
            zc, xc = z - zbar, x - xbar
        else:
            zc, xc = z - centre[2], x - centre[axis]
        szz = (wa * zc * zc).sum(axis=0)
        slope = (wa * zc * xc).sum(axis=0) / jnp.where(szz > 0, szz, 1.0)
        out.append(jnp.sqrt(wa) * (xc - slope * zc))
    return jnp.stack(out).ravel()


def _poses(y, R0, t0, free_idx, scale):
    """Poses (K, 3, 3), (K, 3) from the parameters ``y`` (rotation vectors scaled by ``scale``)."""
    _, jnp = _jax()
    R, t = R0, t0
    if "w" in y:
        R = R.at[free_idx].set(rotation_from_rotvec(y["w"] / scale) @ R0[free_idx])
        t = t.at[free_idx].add(y["t"])
    return R, t


def _residuals(y, args):
    """The line-eliminated residuals; one module-level function, so optimistix compiles it once
    per problem shape and reuses it for every later solve."""
    _, jnp = _jax()
    S, w, R0, t0, free_idx, scale = args
    R, t = _poses(y, R0, t0, free_idx, scale)
    P = jnp.einsum("kij,knj->kni", R[:, :, :2], S) + t[:, None, :]
    return _eliminated_residuals(jnp, P, w, y.get("c"))


def refine_poses(S, var, mask, R0, t0, *, fixed: int | None = 0, central: bool = False, centre0=None,
                 scale_mm: float = 300.0, max_steps: int = 100) -> PoseSolution:
    """Optimise the screen poses (and a central model's centre) on the line-eliminated cost.

    Parameters
    ----------
    S : (K, n, 2) screen points of n pixels, mm (any finite value where not observed)
    var : (K, n, 2) lateral residual variances, mm^2 (weights are 1 / var, fixed during the solve)
    mask : (K, n) bool, observations to use; pixels with fewer than 3 are left out
    R0, t0 : (K, 3, 3), (K, 3) mm, initial working_from_screen poses
    fixed : index of the pose held fixed (the gauge), or None to hold every pose (then only a
        central model's centre moves)
    central : fit lines through one centre (starting at ``centre0``, default the origin)
    scale_mm : working distance; rotations are scaled by it so that all parameters move points by mm
    """
    _, jnp = _jax()
    import lineax as lx
    import optimistix as optx

    K = len(R0)
    free = np.ones(K, bool) if fixed is not None else np.zeros(K, bool)
    if fixed is not None:
        free[fixed] = False
    n_free = int(free.sum())
    if n_free == 0 and not central:
        raise ValueError("nothing to optimise: every pose is fixed and the model is not central")
    m = np.asarray(mask, bool)
    m = m & (m.sum(axis=0) >= 3)[None]  # a pixel with fewer observations has no residual
    if (m.sum(axis=0) >= 3).sum() < 10:
        raise ValueError("fewer than 10 pixels are seen in 3 or more poses: the poses cannot be solved")
    w = jnp.asarray(np.where(m[..., None], 1.0 / np.where(m[..., None], var, 1.0), 0.0))
    Sj = jnp.asarray(np.where(m[..., None], S, 0.0))
    args = (Sj, w, jnp.asarray(R0, dtype=float), jnp.asarray(t0, dtype=float), jnp.asarray(np.flatnonzero(free)),
            jnp.asarray(float(scale_mm)))
    y0 = {}
    if n_free:
        y0["w"] = jnp.zeros((n_free, 3))
        y0["t"] = jnp.zeros((n_free, 3))
    if central:
        y0["c"] = jnp.zeros(3) if centre0 is None else jnp.asarray(centre0, dtype=float)
    initial = float(jnp.sum(_residuals(y0, args) ** 2))
    # normal equations (J^T J is 6K x 6K) are 3-4x faster than QR of the tall Jacobian, same result
    solver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8, linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(_residuals, solver, y0, args=args, max_steps=max_steps, throw=False)
    R, t = _poses(sol.value, *args[2:])
    c = sol.value.get("c")
    cost = float(jnp.sum(_residuals(sol.value, args) ** 2))
    if not np.isfinite(cost):
        raise ValueError("the pose optimisation diverged (non-finite cost); check the registrations and the pitch")
    converged = bool(sol.result == optx.RESULTS.successful)
    return PoseSolution(np.asarray(R), np.asarray(t), None if c is None else np.asarray(c), cost, initial,
                        int(sol.stats["num_steps"]), converged)
