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

**Robot kinematic correction** (``robot``, :class:`RobotModel`), one of two parametrisations,
estimated jointly with a Gaussian prior (residuals beside the corners', not under the robust loss):

- ``"poses"``: every robot pose gets its own 6-DoF correction, the true flange at
  ``base_from_ee @ D_i`` with ``D_i`` a rotation about the flange and a shift (how a robot's
  positioning and orientation errors act), parametrised ``base_from_ee = [R exp(w_i / L_m) | t + dt_i]``
  (translation in the base frame); prior residuals ``dt_i / sigma_mm`` and ``(w_i / L_m) / sigma_rad``.
- ``"joints"``: a zero offset ``dq_j`` of every joint, the poses computed from the kinematic model,
  ``base_from_ee_i = forward(kinematics, q_i + dq)`` (``rigs.kinematics``; the reported poses are
  not used), prior ``dq_j / sigma_j``. Rows need their pose's joint angles (``joints_rad``).

**Eye-in-hand** (``inverted``) is the dual problem: the rows' "robot poses" are ``ee_from_base``
(the inverted robot poses carry the static target's points into the flange, the cameras' fixed
frame) and the mount is ``base_from_target``. The same error model then acts on the left:
``ee_from_base_true = inv(D_i) @ ee_from_base``, parametrised ``[exp(w_i / L_m) | dt_i] @ ee_from_base``
(the same isotropic prior: ``|dt_i| = |b_i|``, ``|w_i| = |a_i|`` for ``D_i = [exp(a_i) | b_i]``), and
with joints ``ee_from_base_i = inv(forward(kinematics, q_i + dq))``. A pose with no rows (held out)
keeps a zero correction.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from rigs.jax_precision import float64, jax_x64 as _jax
from rigs.kinematics import Kinematics, forward
from rigs.ray_alignment import perpendicular_basis, ray_offsets
from rigs.transforms_jax import rotation_from_rotvec

__all__ = ["RayRows", "RobotModel", "Refinement", "refine_rig_extrinsics", "leave_out_refits", "LOSSES"]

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
class RobotModel:
    """What the refinement estimates of the robot besides the cameras (hashable: it selects the
    compiled solver).

    kind : "exact" (the poses are trusted), "poses" (a 6-DoF correction per pose) or "joints"
        (one zero offset per joint, the poses from ``kinematics``)
    inverted : the rows' poses are ``ee_from_base`` (eye-in-hand, the dual problem; module docstring)
    sigma_mm, sigma_rad : the "poses" prior per axis (mm; rad)
    kinematics : the "joints" model (``rigs.kinematics.Kinematics``)
    joint_sigma_rad : (J,) the "joints" prior per joint, rad
    """

    kind: str = "exact"
    inverted: bool = False
    sigma_mm: float = 0.0
    sigma_rad: float = 0.0
    kinematics: Kinematics | None = None
    joint_sigma_rad: tuple = ()

    def __post_init__(self):
        if self.kind not in ("exact", "poses", "joints"):
            raise ValueError(f"robot model kind must be 'exact', 'poses' or 'joints', got {self.kind!r}")
        if self.kind == "poses" and not (self.sigma_mm > 0 and self.sigma_rad > 0):
            raise ValueError(f"the robot accuracy must be > 0, got {self.sigma_mm:g} mm and "
                             f"{np.degrees(self.sigma_rad):g} deg")
        if self.kind == "joints":
            if self.kinematics is None:
                raise ValueError("the joint-offset correction needs the robot's kinematics")
            sig = tuple(float(v) for v in np.broadcast_to(np.asarray(self.joint_sigma_rad, dtype=float),
                                                          (self.kinematics.n_joints,)))
            if not all(v > 0 for v in sig):
                raise ValueError(f"the joint prior sigmas must be > 0, got {np.degrees(sig).round(4).tolist()} deg")
            object.__setattr__(self, "joint_sigma_rad", sig)


EXACT = RobotModel()


@dataclass(frozen=True)
class Refinement:
    """camera_from_base (C, 4, 4) mm; ee_from_target (4, 4) mm; steps of LM; converged; cost
    (sum of the robust loss) before and after; pose_corrections (P, 6) ("poses"): per robot pose
    the translation correction (mm) and rotation vector (rad) of the parametrisation in the module
    docstring, or None; joint_offsets (J,) rad ("joints") and joint_offsets_sigma (J,) rad, their
    standard deviation from the Gauss-Newton covariance at the solution, or None."""

    camera_from_base: np.ndarray
    ee_from_target: np.ndarray
    steps: int
    converged: bool
    initial_cost: float
    cost: float
    pose_corrections: np.ndarray | None = None
    joint_offsets: np.ndarray | None = None
    joint_offsets_sigma: np.ndarray | None = None


def _problem(estimate_mount: bool, loss: str, k: float, scale_mm: float, mount_scale_mm: float, robot: RobotModel):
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

    def apply_pose(R, t, p):
        return jnp.einsum("mij,mj->mi", R, p) + t

    def residuals(y, args):
        T0, M0, cam, o, basis, X, B, s, pose, Q = args
        R, t, Rm, tm = unpack(y, T0, M0)
        p_ee = X @ Rm.T + tm
        if robot.kind == "exact":
            p_b = apply_pose(B[:, :3, :3], B[:, :3, 3], p_ee)
        elif robot.kind == "poses":
            dR = rotation_from_rotvec(y["pw"] / mount_scale_mm)[pose]
            if robot.inverted:  # [dR | dt] @ ee_from_base
                p_b = jnp.einsum("mij,mj->mi", dR, apply_pose(B[:, :3, :3], B[:, :3, 3], p_ee)) + y["pt"][pose]
            else:  # [R dR | t + dt]
                p_b = apply_pose(B[:, :3, :3], B[:, :3, 3], jnp.einsum("mij,mj->mi", dR, p_ee)) + y["pt"][pose]
        else:
            F = forward(robot.kinematics, Q + y["dq"], jnp)
            FR, Ft = F[:, :3, :3], F[:, :3, 3]
            if robot.inverted:
                FR, Ft = jnp.swapaxes(FR, 1, 2), -jnp.einsum("pji,pj->pi", FR, Ft)
            p_b = apply_pose(FR[pose], Ft[pose], p_ee)
        p_c = apply_pose(R[cam], t[cam], p_b)
        r = robust(ray_offsets(p_c, o, basis) / s[:, None])
        if robot.kind == "poses":
            return r, jnp.concatenate([y["pt"] / robot.sigma_mm, y["pw"] / (mount_scale_mm * robot.sigma_rad)], axis=1)
        if robot.kind == "joints":
            return r, y["dq"] / jnp.asarray(robot.joint_sigma_rad)
        return r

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


def _robot_out(value, robot: RobotModel, mount_scale_mm: float):
    """The robot parameters of a solution: (P, 6) pose corrections, (J,) joint offsets or (0,)."""
    _, jnp = _jax()
    if robot.kind == "poses":
        return jnp.concatenate([value["pt"], value["pw"] / mount_scale_mm], axis=1)
    if robot.kind == "joints":
        return value["dq"]
    return jnp.zeros(0)


@lru_cache(maxsize=None)
def _solver(n_cameras: int, estimate_mount: bool, loss: str, k: float, max_steps: int, scale_mm: float,
            mount_scale_mm: float, robot: RobotModel = EXACT):
    """A jitted solve for one problem layout (compiled once per layout and row count)."""
    jax, jnp = _jax()
    import optimistix as optx

    unpack, residuals = _problem(estimate_mount, loss, k, scale_mm, mount_scale_mm, robot)

    # optimistix LM (docs/ARCHITECTURE.md, Optimisers): the robust loss, the mount and the robot's
    # corrections make the residuals nonlinear beyond the ICP's closed-form step; jax differentiates
    # them exactly, and the dense (2M, 6C + 6 + robot) problem is small
    solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)

    def cost(y, args):
        return sum(jnp.sum(r ** 2) for r in jax.tree_util.tree_leaves(residuals(y, args)))

    @jax.jit
    def solve(y0, args):
        sol = optx.least_squares(residuals, solver, y0, args=args, max_steps=max_steps, throw=False)
        R, t, Rm, tm = unpack(sol.value, args[0], args[1])
        return (R, t, Rm, tm, sol.stats["num_steps"], sol.result == optx.RESULTS.successful, cost(y0, args),
                cost(sol.value, args), _robot_out(sol.value, robot, mount_scale_mm), sol.value)

    return solve


@lru_cache(maxsize=None)
def _linearisation(estimate_mount: bool, loss: str, k: float, scale_mm: float, mount_scale_mm: float,
                   robot: RobotModel = EXACT):
    """Jitted ``lin(y, args) -> (r, J)`` (flat residuals and their Jacobian in the flat parameters)
    and ``apply(v, y, args)`` (the poses at the flat parameter vector ``v``)."""
    jax, jnp = _jax()
    from jax.flatten_util import ravel_pytree

    unpack, residuals = _problem(estimate_mount, loss, k, scale_mm, mount_scale_mm, robot)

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
        return R, t, Rm, tm, _robot_out(value, robot, mount_scale_mm)

    return lin, apply


def _setup(rows: RayRows, camera_from_base0, ee_from_target0, estimate_mount, robot: RobotModel, n_poses, joints_rad,
           joint_offsets0=None):
    """(args, y0) of a problem: the jax arrays and zero corrections (joint offsets ``joint_offsets0``)."""
    _, jnp = _jax()
    T0 = np.asarray(camera_from_base0, dtype=float).reshape(-1, 4, 4)
    C = len(T0)
    f64 = lambda a: jnp.asarray(np.asarray(a, dtype=float), dtype=jnp.float64)  # noqa: E731
    if robot.kind != "exact" and rows.pose is None:
        raise ValueError("the kinematic correction needs every row's robot pose (RayRows.pose)")
    pose = np.zeros(len(rows.camera), dtype=int) if rows.pose is None else np.asarray(rows.pose, dtype=int)
    P = int(n_poses if n_poses is not None else pose.max() + 1)
    if robot.kind == "joints":
        Q = np.asarray(joints_rad, dtype=float) if joints_rad is not None else None
        if Q is None or Q.shape != (P, robot.kinematics.n_joints):
            raise ValueError(f"the joint-offset correction needs ({P}, {robot.kinematics.n_joints}) joint angles, got "
                             f"{None if Q is None else Q.shape}")
    else:
        Q = np.zeros((0, 0))
    args = (f64(T0), f64(ee_from_target0), jnp.asarray(np.asarray(rows.camera, dtype=int)), f64(rows.origins),
            f64(perpendicular_basis(rows.directions)), f64(rows.target_points), f64(rows.base_from_ee), f64(rows.scale_mm),
            jnp.asarray(pose), f64(Q))
    y0 = {"w": jnp.zeros((C, 3), dtype=jnp.float64), "t": jnp.zeros((C, 3), dtype=jnp.float64)}
    if estimate_mount:
        y0 |= {"mw": jnp.zeros(3, dtype=jnp.float64), "mt": jnp.zeros(3, dtype=jnp.float64)}
    if robot.kind == "poses":
        y0 |= {"pt": jnp.zeros((P, 3), dtype=jnp.float64), "pw": jnp.zeros((P, 3), dtype=jnp.float64)}
    elif robot.kind == "joints":
        y0 |= {"dq": f64(np.zeros(robot.kinematics.n_joints) if joint_offsets0 is None else joint_offsets0)}
    return args, y0


def _poses(R, t, Rm, tm):
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = np.asarray(R), np.asarray(t)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = np.asarray(Rm), np.asarray(tm)
    return T, M


def _result(R, t, Rm, tm, corr, robot: RobotModel, steps=1, converged=True, c0=float("nan"), c1=float("nan"),
            joint_sigma=None) -> Refinement:
    T, M = _poses(R, t, Rm, tm)
    corr = np.array(corr, dtype=float)
    return Refinement(T, M, int(steps), bool(converged), float(c0), float(c1),
                      corr if robot.kind == "poses" else None, corr if robot.kind == "joints" else None, joint_sigma)


def _check(loss, pose_prior, robot):
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if pose_prior is not None:  # the "poses" model by its prior (the eye-to-hand call of earlier versions)
        robot = RobotModel("poses", robot.inverted, float(pose_prior[0]), float(pose_prior[1]))
    return robot


@float64
def leave_out_refits(rows: RayRows, camera_from_base, ee_from_target, groups, *, estimate_mount: bool = False,
                     loss: str = "huber", loss_scale: float = 3.0, scale_mm: float = 500.0,
                     mount_scale_mm: float = 100.0, pose_prior: tuple[float, float] | None = None,
                     n_poses: int | None = None, robot: RobotModel = EXACT,
                     joints_rad=None, joint_offsets0=None) -> dict[int, Refinement]:
    """The refinement without each group of rows, for leave-one-out: one Gauss-Newton step of the
    reduced problem from the full solution (exact for a linear problem; the full fit is converged,
    so the step is its small displacement).

    Parameters
    ----------
    rows, camera_from_base, ee_from_target, estimate_mount, loss, loss_scale, pose_prior, n_poses, robot, joints_rad :
        as :func:`refine_rig_extrinsics`, at its solution (``camera_from_base``, ``ee_from_target``;
        the "poses" corrections restart from zero, as a held-out pose's are)
    joint_offsets0 : (J,) rad, the "joints" solution's offsets (the folds start from them)
    groups : (M,) int, every row's group (e.g. its robot pose); rows of group g are left out of fold g; -1: no group

    Returns
    -------
    {group: Refinement} (``steps`` 1; costs NaN)
    """
    robot = _check(loss, pose_prior, robot)
    args, y0 = _setup(rows, camera_from_base, ee_from_target, estimate_mount, robot, n_poses, joints_rad, joint_offsets0)
    lin, apply = _linearisation(bool(estimate_mount), loss, float(loss_scale), float(scale_mm), float(mount_scale_mm),
                                robot)
    from jax.flatten_util import ravel_pytree

    r, J = lin(y0, args)
    r, J = np.asarray(r), np.asarray(J)
    v0 = np.asarray(ravel_pytree(y0)[0])  # the start: zero corrections, the joint offsets of the solution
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
        out[int(grp)] = _result(*apply(v0 + v, y0, args), robot)
    return out


def _joint_sigma(lin, y, args) -> np.ndarray:
    """(J,) rad: the joint offsets' standard deviations, ``sqrt(diag(inv(J^T J)))`` at ``y``."""
    _, jnp = _jax()
    from jax.flatten_util import ravel_pytree

    mask = np.asarray(ravel_pytree({k: (jnp.ones_like(v) if k == "dq" else jnp.zeros_like(v)) for k, v in y.items()})[0]) > 0
    _, Jac = lin(y, args)
    Jac = np.asarray(Jac)
    cov = np.linalg.pinv(Jac.T @ Jac)
    return np.sqrt(np.clip(np.diag(cov)[mask], 0.0, None))


@float64
def refine_rig_extrinsics(rows: RayRows, camera_from_base0, ee_from_target0, *, estimate_mount: bool = False,
                          loss: str = "huber", loss_scale: float = 3.0, max_steps: int = 200,
                          scale_mm: float = 500.0, mount_scale_mm: float = 100.0,
                          pose_prior: tuple[float, float] | None = None, n_poses: int | None = None,
                          robot: RobotModel = EXACT, joints_rad=None) -> Refinement:
    """Minimise the robust sum of normalised point-to-ray distances over all cameras (and the mount
    and the robot's corrections).

    Parameters
    ----------
    rows : RayRows of all cameras
    camera_from_base0 : (C, 4, 4) mm start poses (e.g. from ICP)
    ee_from_target0 : (4, 4) mm mount (start value when ``estimate_mount``)
    estimate_mount : also estimate ``ee_from_target`` (robot-world hand-eye; needs robot poses
        that rotate about at least two axes)
    loss : "huber", "cauchy" or "linear" (plain least squares)
    loss_scale : k of the loss, in units of ``rows.scale_mm`` (Huber: quadratic below k)
    pose_prior : ``(sigma_mm, sigma_rad)``: shorthand for ``robot = RobotModel("poses", ...)``
    robot : :class:`RobotModel` (the module docstring); default: the poses are exact
    n_poses : number of robot poses P (default ``max(rows.pose) + 1``)
    joints_rad : (P, J) rad, every pose's joint angles (``robot.kind == "joints"``)
    """
    robot = _check(loss, pose_prior, robot)
    args, y0 = _setup(rows, camera_from_base0, ee_from_target0, estimate_mount, robot, n_poses, joints_rad)
    C = len(y0["w"])
    key = (bool(estimate_mount), loss, float(loss_scale))
    solve = _solver(C, *key, int(max_steps), float(scale_mm), float(mount_scale_mm), robot)
    R, t, Rm, tm, steps, ok, c0, c1, corr, value = solve(y0, args)
    T, M = _poses(R, t, Rm, tm)
    if not (np.isfinite(T).all() and np.isfinite(M).all() and np.isfinite(float(c1))):
        raise ValueError("the joint refinement diverged (non-finite poses); check the robot poses and the mount")
    sigma = None
    if robot.kind == "joints":
        lin, _ = _linearisation(*key, float(scale_mm), float(mount_scale_mm), robot)
        sigma = _joint_sigma(lin, value, args)
    return _result(R, t, Rm, tm, corr, robot, steps, ok, c0, c1, sigma)
