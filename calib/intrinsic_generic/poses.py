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

from rigs.jax_precision import float64, jax_x64 as _jax
from rigs.screen_optics import apparent_points
from rigs.transforms_jax import rotation_from_rotvec

__all__ = ["PoseSolution", "refine_screen_poses"]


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
    screen: object = None
    screen_sigma: dict | None = None
    covariance: np.ndarray | None = None
    point_tangent: object = None

    @float64
    def point_changes(self, S: np.ndarray, directions: np.ndarray, U: np.ndarray,
                      rotation: np.ndarray | None = None) -> np.ndarray:
        """(m, K, n, 3) mm: how the working-frame points of screen points ``S`` (K, n, 2) mm, seen
        along ``directions`` (n, 3), move for parameter changes along the m columns of ``U``
        (P, m) (the flattened parameters ``covariance`` is of); with ``rotation`` (3, 3), the
        changes rotated by it (into another frame), in the same compiled call."""
        _, jnp = _jax()
        rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)
        return np.asarray(self.point_tangent(jnp.asarray(S), jnp.asarray(np.nan_to_num(directions)), jnp.asarray(U.T),
                                             jnp.asarray(rot)))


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


#: screen parameters of the solve: name in ``y``, their scale (parameter units per mm of point motion)
_SCREEN_KEYS = {"glass": "g", "bow": "b", "pitch": "p"}
_PITCH_SCALE_MM = 300.0  # a pitch scale change of 1/300 moves a point ~1 mm at the screen's edge


def _screen_arrays(screen):
    """The screen's constants as arrays (jit-friendly args)."""
    _, jnp = _jax()
    return {"glass_mm": jnp.asarray(float(screen.glass_mm)), "bow_mm": jnp.asarray(np.asarray(screen.bow_mm, float)),
            "pitch_scale": jnp.asarray(np.asarray(screen.pitch_scale, float)),
            "index": jnp.asarray(float(screen.glass_index)), "centre_mm": jnp.asarray(np.asarray(screen.centre_mm, float)),
            "half_size_mm": jnp.asarray(np.asarray(screen.half_size_mm, float))}


def _screen_points(jnp, S, d, scr, y):
    """Screen-frame points (K, n, 3) of the rays ``d`` (K, n, 3) that see ``S`` (K, n, 2) mm,
    with the screen constants ``scr`` and the estimated ones of ``y``."""
    glass = y["g"] if "g" in y else scr["glass_mm"]
    bow = y["b"] if "b" in y else scr["bow_mm"]
    ps = 1.0 + y["p"] / _PITCH_SCALE_MM if "p" in y else scr["pitch_scale"]
    X, Y = S[..., 0] * ps[0], S[..., 1] * ps[1]
    c, hs = scr["centre_mm"] * ps, scr["half_size_mm"] * ps
    return apparent_points(jnp, X, Y, d, glass_mm=glass, index=scr["index"], bow_mm=bow, centre_mm=c, half_size_mm=hs)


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
    S, w, D = args[0], args[1], args[6]
    P = _points(y, S, D, args)  # with glass, the rays' screen-frame directions enter the points
    return _eliminated_residuals(jnp, P, w, y.get("c"))


@float64
def refine_screen_poses(S, var, mask, R0, t0, *, fixed: int | None = 0, central: bool = False, centre0=None,
                        scale_mm: float = 300.0, max_steps: int = 100, screen=None, directions=None,
                        fit_screen: tuple[str, ...] = (), covariance: bool = False) -> PoseSolution:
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
    screen : a :class:`~.screen_model.ScreenParams` (None: an ideal flat screen of the declared pitch)
    directions : (n, 3) the pixels' ray directions in the working frame (needed with a screen
        that has glass, or when ``fit_screen`` has any: refraction depends on them)
    fit_screen : screen parameters estimated with the poses (names of ``FITTABLE``); their
        values and standard deviations are in ``PoseSolution.screen`` / ``screen_sigma``
    covariance : also return the parameters' covariance and ``point_changes`` (for propagating
        the poses' and the screen's uncertainty into every ray)
    """
    _, jnp = _jax()
    import lineax as lx
    import optimistix as optx

    K = len(R0)
    free = np.ones(K, bool) if fixed is not None else np.zeros(K, bool)
    if fixed is not None:
        free[fixed] = False
    n_free = int(free.sum())
    if n_free == 0 and not central and not fit_screen:
        raise ValueError("nothing to optimise: every pose is fixed and the model is not central")
    m = np.asarray(mask, bool)
    m = m & (m.sum(axis=0) >= 3)[None]  # a pixel with fewer observations has no residual
    if (m.sum(axis=0) >= 3).sum() < 10:
        raise ValueError("fewer than 10 pixels are seen in 3 or more poses: the poses cannot be solved")
    w = jnp.asarray(np.where(m[..., None], 1.0 / np.where(m[..., None], var, 1.0), 0.0))
    Sj = jnp.asarray(np.where(m[..., None], S, 0.0))
    if screen is not None and screen.is_ideal and not fit_screen:
        screen = None
    if screen is None and fit_screen:
        raise ValueError("fit_screen needs the declared screen model (screen=ScreenParams)")
    if screen is not None and directions is None:
        raise ValueError("a screen with glass or estimated parameters needs the pixels' ray directions")
    D = None if screen is None else jnp.asarray(np.nan_to_num(np.asarray(directions, dtype=float)))
    args = (Sj, w, jnp.asarray(R0, dtype=float), jnp.asarray(t0, dtype=float), jnp.asarray(np.flatnonzero(free)),
            jnp.asarray(float(scale_mm)), D, None if screen is None else _screen_arrays(screen))
    y0 = {}
    if "glass" in fit_screen:
        y0["g"] = jnp.asarray(float(screen.glass_mm))
    if "bow" in fit_screen:
        y0["b"] = jnp.asarray(np.asarray(screen.bow_mm, dtype=float))
    if "pitch" in fit_screen:
        y0["p"] = jnp.asarray((np.asarray(screen.pitch_scale, dtype=float) - 1.0) * _PITCH_SCALE_MM)
    if n_free:
        y0["w"] = jnp.zeros((n_free, 3))
        y0["t"] = jnp.zeros((n_free, 3))
    if central:
        y0["c"] = jnp.zeros(3) if centre0 is None else jnp.asarray(centre0, dtype=float)
    initial = float(jnp.sum(_residuals(y0, args) ** 2))
    # optimistix LM (docs/ARCHITECTURE.md, Optimisers): jax differentiates the line elimination and the
    # screen model exactly, jit reuses one compilation per layout; the problem is dense and small.
    # normal equations (J^T J is 6K x 6K) are 3-4x faster than QR of the tall Jacobian, same result
    solver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8, linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(_residuals, solver, y0, args=args, max_steps=max_steps, throw=False)
    R, t = _poses(sol.value, *args[2:6])
    c = sol.value.get("c")
    cost = float(jnp.sum(_residuals(sol.value, args) ** 2))
    if not np.isfinite(cost):
        raise ValueError("the pose optimisation diverged (non-finite cost); check the registrations and the pitch")
    converged = bool(sol.result == optx.RESULTS.successful)
    fitted, sigma, cov = screen, {}, None
    if fit_screen or covariance:
        fitted, sigma, cov = _screen_estimate(sol.value, args, cost, m, screen)
        fitted = fitted if fit_screen else screen
    return PoseSolution(np.asarray(R), np.asarray(t), None if c is None else np.asarray(c), cost, initial,
                        int(sol.stats["num_steps"]), converged, fitted, sigma, cov,
                        _point_tangent(sol.value, args) if covariance else None)


def _points(y, S, D, args):
    """Working-frame points (K, n, 3) of screen points S (K, n, 2) for the parameters ``y``."""
    _, jnp = _jax()
    _, _, R0, t0, free_idx, scale, _, screen = args
    R, t = _poses(y, R0, t0, free_idx, scale)
    if screen is None:
        return jnp.einsum("kij,knj->kni", R[:, :, :2], S) + t[:, None, :]
    d = jnp.einsum("kji,nj->kni", R, D)
    return jnp.einsum("kij,knj->kni", R, _screen_points(jnp, S, d, screen, y)) + t[:, None, :]


def _point_tangent(y, args):
    """A compiled ``(S, D, U, rotation) -> dP`` (m, K, n, 3): the points' changes along the m flat
    parameter changes U (m, P), rotated by ``rotation`` (3, 3), in one call."""
    import jax
    from jax.flatten_util import ravel_pytree

    flat, unravel = ravel_pytree(y)
    tangent = lambda S, D, u: jax.jvp(lambda v: _points(unravel(v), S, D, args), (flat,), (u,))[1]  # noqa: E731
    changes = jax.vmap(tangent, in_axes=(None, None, 0))
    return jax.jit(lambda S, D, U, rot: changes(S, D, U) @ rot.T)


def _screen_estimate(y, args, cost: float, mask, screen):
    """The estimated screen, the standard deviation of each estimated parameter, and the
    covariance of all parameters (flattened ``y``, scaled by the reduced chi-square, >= 1)."""
    import jax
    from jax.flatten_util import ravel_pytree

    _, jnp = _jax()
    flat, unravel = ravel_pytree(y)
    J = np.asarray(jax.jacfwd(lambda v: _residuals(unravel(v), args))(flat))
    n_res = int(2 * mask.sum())
    dof = max(n_res - 4 * int((mask.sum(axis=0) >= 3).sum()) - flat.size, 1)
    s2 = max(cost / dof, 1.0)
    cov = np.linalg.pinv(J.T @ J) * s2
    sd = np.sqrt(np.maximum(np.diag(cov), 0))
    sd_tree = unravel(jnp.asarray(sd))
    values, sigma = {}, {}
    if "g" in y:
        values["glass_mm"], sigma["glass"] = float(y["g"]), float(sd_tree["g"])
    if "b" in y:
        values["bow_mm"], sigma["bow"] = tuple(float(v) for v in y["b"]), [float(v) for v in sd_tree["b"]]
    if "p" in y:
        values["pitch_scale"] = tuple(float(1 + v / _PITCH_SCALE_MM) for v in y["p"])
        sigma["pitch"] = [float(v / _PITCH_SCALE_MM) for v in sd_tree["p"]]
    fitted = tuple(name for name, key in _SCREEN_KEYS.items() if key in y)
    if screen is None:  # an ideal screen, nothing of it estimated
        return None, sigma, cov
    return screen.with_values(fitted=fitted, sigma=sigma, **values), sigma, cov
