"""Joint least-squares refinement of every camera pose (and optionally the target mount) on all
point-to-ray distances, with a robust loss (jax + optimistix Levenberg-Marquardt, x64).

This is not a second rigid point-to-line alignment: :func:`rigs.ray_alignment.point_to_line_icp`
aligns one camera's rays with fixed known points; here all cameras are solved together with the
mount ``ee_from_target`` that moves the known points of every camera at once (hand-eye), under a
robust loss (Huber / Cauchy) that the ICP's closed-form Kabsch step cannot carry. The residual is
the same: :func:`rigs.ray_alignment.ray_offsets`.

Residuals: a corner's known point in the target frame ``X``, carried to the base by its robot
pose and the mount, ``p_base = base_from_ee @ ee_from_target @ X``, then into its camera,
``p_cam = camera_from_base @ p_base``; its offset across the corner's ray ``(o, d)`` (camera
frame; any model, the origins are used as they are; ``rigs.ray_alignment.ray_offsets``), divided
by the corner's scale in mm. The robust loss (Huber or Cauchy, in those normalised units) is applied by scaling
each residual pair by ``sqrt(rho(r^2)) / |r|``, so that LM minimises ``sum rho``.

Parameters are small corrections: camera ``camera_from_base = [exp(w / L) | t] @ T0`` (rotation
about the camera origin, scaled by the working distance L so that every parameter moves points by
about a mm), mount ``ee_from_target = M0 @ [exp(w_m / L_m) | t_m]`` (about the target origin).

**Robot kinematic correction** (``pose_prior``): every robot pose gets its own 6-DoF correction,
``base_from_ee = [R exp(w_i / L_m) | t + dt_i]`` (the translation in the base frame, the rotation
about the flange: how a robot's positioning and orientation errors act), estimated jointly with a
Gaussian prior from the robot's stated accuracy: residuals ``dt_i / sigma_mm`` and
``(w_i / L_m) / sigma_rad`` beside the corners' (not under the robust loss). A pose with no rows
(held out) keeps a zero correction.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from rigs.jax_precision import float64, jax_x64 as _jax
from rigs.ray_alignment import perpendicular_basis, ray_offsets
from rigs.transforms_jax import rotation_from_rotvec

__all__ = ["RayRows", "Refinement", "refine_rig_extrinsics", "leave_out_refits", "LOSSES"]

LOSSES = ("huber", "cauchy", "linear")


@dataclass(frozen=True)
class RayRows:
    """Every corner observation of every camera, one row each (M rows).

    camera : (M,) int, index of the corner's camera
    origins : (M, 3) mm, ray origins in the camera frame
    directions : (M, 3) unit ray directions in the camera frame
    target_points : (M, 3) mm, the corner in the target frame
    base_from_ee : (M, 4, 4) mm, the robot pose of the corner's view
    scale_mm : (M,) mm, the corner's expected point-to-ray scatter (robust-loss scale); ``inf``
        leaves the row out (zero residual) without changing the problem's shape
    pose : optional (M,) int, the row's robot pose (0..P-1), for the kinematic correction
    """

    camera: np.ndarray
    origins: np.ndarray
    directions: np.ndarray
    target_points: np.ndarray
    base_from_ee: np.ndarray
    scale_mm: np.ndarray
    pose: np.ndarray | None = None


@dataclass(frozen=True)
class Refinement:
    """camera_from_base (C, 4, 4) mm; ee_from_target (4, 4) mm; steps of LM; converged; cost
    (sum of the robust loss) before and after; pose_corrections (P, 6): per robot pose the
    translation correction (mm, base frame) and rotation vector (rad, about the flange), or None."""

    camera_from_base: np.ndarray
    ee_from_target: np.ndarray
    steps: int
    converged: bool
    initial_cost: float
    cost: float
    pose_corrections: np.ndarray | None = None


def _problem(estimate_mount: bool, loss: str, k: float, scale_mm: float, mount_scale_mm: float,
             prior: tuple[float, float] | None):
    """``(unpack, residuals)`` of one problem layout (jax functions of the parameters ``y``)."""
    _, jnp = _jax()

    def unpack(y, T0, M0):
        dR = rotation_from_rotvec(y["w"] / scale_mm)
        R = dR @ T0[:, :3, :3]
        t = jnp.einsum("cij,cj->ci", dR, T0[:, :3, 3]) + y["t"]
        if estimate_mount:
            Rm = M0[:3, :3] @ rotation_from_rotvec(y["mw"] / mount_scale_mm)
            tm = M0[:3, :3] @ y["mt"] + M0[:3, 3]
        else:
            Rm, tm = M0[:3, :3], M0[:3, 3]
        return R, t, Rm, tm

    def residuals(y, args):
        T0, M0, cam, o, basis, X, B, s, pose = args
        R, t, Rm, tm = unpack(y, T0, M0)
        p_ee = X @ Rm.T + tm
        if prior is None:
            p_b = jnp.einsum("mij,mj->mi", B[:, :3, :3], p_ee) + B[:, :3, 3]
        else:
            dR = rotation_from_rotvec(y["pw"] / mount_scale_mm)[pose]
            p_b = jnp.einsum("mij,mj->mi", B[:, :3, :3], jnp.einsum("mij,mj->mi", dR, p_ee)) + B[:, :3, 3] + y["pt"][pose]
        p_c = jnp.einsum("mij,mj->mi", R[cam], p_b) + t[cam]
        r = ray_offsets(p_c, o, basis) / s[:, None]
        if prior is not None:
            return robust(r), jnp.concatenate([y["pt"] / prior[0], y["pw"] / (mount_scale_mm * prior[1])], axis=1)
        return robust(r)

    def robust(r):
        if loss == "linear":
            return r
        d2 = jnp.sum(r * r, -1)
        if loss == "huber":
            big = d2 > k * k
            d = jnp.sqrt(jnp.where(big, d2, k * k))
            factor = jnp.where(big, jnp.sqrt(jnp.maximum(2.0 * k * d - k * k, 0.0)) / d, 1.0)
        else:  # cauchy: rho = k^2 log(1 + d^2 / k^2)
            small = d2 < 1e-12
            d2s = jnp.where(small, 1.0, d2)
            factor = jnp.where(small, 1.0 - d2 / (4 * k * k), jnp.sqrt(k * k * jnp.log1p(d2s / (k * k)) / d2s))
        return r * factor[:, None]

    return unpack, residuals


@lru_cache(maxsize=None)
def _solver(n_cameras: int, estimate_mount: bool, loss: str, k: float, max_steps: int, scale_mm: float,
            mount_scale_mm: float, prior: tuple[float, float] | None = None):
    """A jitted solve for one problem layout (compiled once per layout and row count)."""
    jax, jnp = _jax()
    import optimistix as optx

    unpack, residuals = _problem(estimate_mount, loss, k, scale_mm, mount_scale_mm, prior)

    # optimistix LM (docs/ARCHITECTURE.md, Optimisers): the robust loss and the mount make the
    # residuals nonlinear beyond the ICP's closed-form step; jax differentiates them exactly, and
    # the dense (2M, 6C + 6) problem is small
    solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)

    def cost(y, args):
        return sum(jnp.sum(r ** 2) for r in jax.tree_util.tree_leaves(residuals(y, args)))

    @jax.jit
    def solve(y0, args):
        sol = optx.least_squares(residuals, solver, y0, args=args, max_steps=max_steps, throw=False)
        R, t, Rm, tm = unpack(sol.value, args[0], args[1])
        corr = (jnp.concatenate([sol.value["pt"], sol.value["pw"] / mount_scale_mm], axis=1) if prior is not None
                else jnp.zeros((0, 6)))
        return (R, t, Rm, tm, sol.stats["num_steps"], sol.result == optx.RESULTS.successful, cost(y0, args),
                cost(sol.value, args), corr)

    return solve


@lru_cache(maxsize=None)
def _linearisation(estimate_mount: bool, loss: str, k: float, scale_mm: float, mount_scale_mm: float,
                   prior: tuple[float, float] | None):
    """Jitted ``lin(y, args) -> (r, J)`` (flat residuals and their Jacobian in the flat parameters)
    and ``apply(v, y, args)`` (the poses at the flat parameter vector ``v``)."""
    jax, jnp = _jax()
    from jax.flatten_util import ravel_pytree

    unpack, residuals = _problem(estimate_mount, loss, k, scale_mm, mount_scale_mm, prior)

    @jax.jit
    def lin(y, args):
        flat, unravel = ravel_pytree(y)
        f = lambda v: ravel_pytree(residuals(unravel(v), args))[0]  # noqa: E731
        return f(flat), jax.jacfwd(f)(flat)

    @jax.jit
    def apply(v, y, args):
        _, unravel = ravel_pytree(y)
        value = unravel(v)
        R, t, Rm, tm = unpack(value, args[0], args[1])
        corr = (jnp.concatenate([value["pt"], value["pw"] / mount_scale_mm], axis=1) if prior is not None
                else jnp.zeros((0, 6)))
        return R, t, Rm, tm, corr

    return lin, apply


def _setup(rows: RayRows, camera_from_base0, ee_from_target0, estimate_mount, pose_prior, n_poses):
    """(args, y0, prior) of a problem: the jax arrays, zero corrections and the prior (or None)."""
    _, jnp = _jax()
    T0 = np.asarray(camera_from_base0, dtype=float).reshape(-1, 4, 4)
    C = len(T0)
    f64 = lambda a: jnp.asarray(np.asarray(a, dtype=float), dtype=jnp.float64)  # noqa: E731
    if pose_prior is not None and rows.pose is None:
        raise ValueError("the kinematic correction needs every row's robot pose (RayRows.pose)")
    pose = np.zeros(len(rows.camera), dtype=int) if rows.pose is None else np.asarray(rows.pose, dtype=int)
    args = (f64(T0), f64(ee_from_target0), jnp.asarray(np.asarray(rows.camera, dtype=int)), f64(rows.origins),
            f64(perpendicular_basis(rows.directions)), f64(rows.target_points), f64(rows.base_from_ee), f64(rows.scale_mm),
            jnp.asarray(pose))
    y0 = {"w": jnp.zeros((C, 3), dtype=jnp.float64), "t": jnp.zeros((C, 3), dtype=jnp.float64)}
    if estimate_mount:
        y0 |= {"mw": jnp.zeros(3, dtype=jnp.float64), "mt": jnp.zeros(3, dtype=jnp.float64)}
    prior = None
    if pose_prior is not None:
        P = int(n_poses if n_poses is not None else pose.max() + 1)
        prior = (float(pose_prior[0]), float(pose_prior[1]))
        if not (prior[0] > 0 and prior[1] > 0):
            raise ValueError(f"the robot accuracy must be > 0, got {prior[0]:g} mm and {np.degrees(prior[1]):g} deg")
        y0 |= {"pt": jnp.zeros((P, 3), dtype=jnp.float64), "pw": jnp.zeros((P, 3), dtype=jnp.float64)}
    return args, y0, prior


def _poses(R, t, Rm, tm):
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = np.asarray(R), np.asarray(t)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = np.asarray(Rm), np.asarray(tm)
    return T, M


@float64
def leave_out_refits(rows: RayRows, camera_from_base, ee_from_target, groups, *, estimate_mount: bool = False,
                     loss: str = "huber", loss_scale: float = 3.0, scale_mm: float = 500.0,
                     mount_scale_mm: float = 100.0, pose_prior: tuple[float, float] | None = None,
                     n_poses: int | None = None) -> dict[int, Refinement]:
    """The refinement without each group of rows, for leave-one-out: one Gauss-Newton step of the
    reduced problem from the full solution (exact for a linear problem; the full fit is converged,
    so the step is its small displacement).

    Parameters
    ----------
    rows, camera_from_base, ee_from_target, estimate_mount, loss, loss_scale, pose_prior, n_poses :
        as :func:`refine_rig_extrinsics`, at its solution
    groups : (M,) int, every row's group (e.g. its robot pose); rows of group g are left out of fold g; -1: no group

    Returns
    -------
    {group: Refinement} (``steps`` 1; costs NaN)
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    args, y0, prior = _setup(rows, camera_from_base, ee_from_target, estimate_mount, pose_prior, n_poses)
    lin, apply = _linearisation(bool(estimate_mount), loss, float(loss_scale), float(scale_mm), float(mount_scale_mm), prior)
    r, J = lin(y0, args)
    r, J = np.asarray(r), np.asarray(J)
    H = J.T @ J
    g = J.T @ r
    groups = np.asarray(groups, dtype=int)
    out = {}
    for grp in np.unique(groups[groups >= 0]):
        sel = np.repeat(groups == grp, 2)
        sel = np.r_[sel, np.zeros(len(r) - len(sel), bool)]
        Jg, rg = J[sel], r[sel]
        try:
            v = -np.linalg.solve(H - Jg.T @ Jg, g - Jg.T @ rg)
        except np.linalg.LinAlgError:
            continue
        R, t, Rm, tm, corr = apply(v, y0, args)
        T, M = _poses(R, t, Rm, tm)
        out[int(grp)] = Refinement(T, M, 1, True, float("nan"), float("nan"),
                                   np.asarray(corr) if prior is not None else None)
    return out


@float64
def refine_rig_extrinsics(rows: RayRows, camera_from_base0, ee_from_target0, *, estimate_mount: bool = False,
                          loss: str = "huber", loss_scale: float = 3.0, max_steps: int = 200,
                          scale_mm: float = 500.0, mount_scale_mm: float = 100.0,
                          pose_prior: tuple[float, float] | None = None, n_poses: int | None = None) -> Refinement:
    """Minimise the robust sum of normalised point-to-ray distances over all cameras (and the mount).

    Parameters
    ----------
    rows : RayRows of all cameras
    camera_from_base0 : (C, 4, 4) mm start poses (e.g. from ICP)
    ee_from_target0 : (4, 4) mm mount (start value when ``estimate_mount``)
    estimate_mount : also estimate ``ee_from_target`` (robot-world hand-eye; needs robot poses
        that rotate about at least two axes)
    loss : "huber", "cauchy" or "linear" (plain least squares)
    loss_scale : k of the loss, in units of ``rows.scale_mm`` (Huber: quadratic below k)
    pose_prior : ``(sigma_mm, sigma_rad)``: also estimate a correction of every robot pose
        (``rows.pose``) with this prior (the module docstring); None: the poses are exact
    n_poses : number of robot poses P (default ``max(rows.pose) + 1``)
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    args, y0, prior = _setup(rows, camera_from_base0, ee_from_target0, estimate_mount, pose_prior, n_poses)
    C = len(y0["w"])
    solve = _solver(C, bool(estimate_mount), loss, float(loss_scale), int(max_steps), float(scale_mm), float(mount_scale_mm),
                    prior)
    R, t, Rm, tm, steps, ok, c0, c1, corr = solve(y0, args)
    T, M = _poses(R, t, Rm, tm)
    if not (np.isfinite(T).all() and np.isfinite(M).all() and np.isfinite(float(c1))):
        raise ValueError("the joint refinement diverged (non-finite poses); check the robot poses and the mount")
    return Refinement(T, M, int(steps), bool(ok), float(c0), float(c1), np.asarray(corr) if prior is not None else None)
