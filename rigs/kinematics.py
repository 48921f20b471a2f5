"""Serial-robot forward kinematics from a Denavit-Hartenberg table: ``base_from_ee`` (4x4, mm) for
joint angles, and the check that a robot's reported poses are its joints' poses.

A table has one row per revolute joint ``i`` (1..J): ``a_i`` (mm), ``d_i`` (mm), ``alpha_i`` (rad)
and ``theta_i`` (rad, the joint's zero offset), in one of two conventions:

- **standard** (Denavit-Hartenberg, as Universal Robots publish theirs):
  ``T_i = Rz(q_i + theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``
- **modified** (Craig): ``T_i = Rx(alpha_i) Tx(a_i) Rz(q_i + theta_i) Tz(d_i)`` (row i holds
  ``a_{i-1}, alpha_{i-1}`` of the link before joint i)

and ``base_from_ee = base @ T_1 @ ... @ T_J @ tool`` with two fixed transforms: ``base`` (the
frame the robot reports poses in, from the table's frame 0; e.g. a rotation of 180 deg about z for
a UR's ``base`` against its ``base_link``) and ``tool`` (the reported TCP from the last frame,
identity for the flange).

Built in (:data:`BUILT_IN`): the UR3e, UR5e and UR10e nominal tables published by Universal Robots
("DH parameters for calculations of kinematics and dynamics", standard DH, flange as the TCP). A
robot file, ``raxel.robot-kinematics`` v1 (TOML)::

    format = "raxel.robot-kinematics"
    version = 1
    convention = "standard"            # or "modified"
    a_mm = [0, -425, -392.2, 0, 0, 0]
    d_mm = [162.5, 0, 0, 133.3, 99.7, 99.6]
    alpha_deg = [90, 0, 0, 90, -90, 0]
    theta_deg = [0, 0, 0, 0, 0, 0]     # optional, zero offsets
    base = [[4x4]]                     # optional, mm
    tool = [[4x4]]                     # optional, mm
    tolerance_mm = 2.0                 # optional: reported vs joint poses (check_joint_poses)
    tolerance_deg = 0.5

:func:`forward` takes an array module (numpy or jax.numpy), so that a solver can differentiate it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Kinematics", "BUILT_IN", "forward", "load_kinematics", "check_joint_poses", "kinematics_summary"]

FORMAT = "raxel.robot-kinematics"


def _tuple(v) -> tuple[float, ...]:
    return tuple(float(x) for x in np.asarray(v, dtype=float).ravel())


@dataclass(frozen=True)
class Kinematics:
    """A DH table (hashable: tuples), the fixed ``base`` and ``tool`` transforms and the tolerance
    of the reported-pose check.

    name : for messages and reports
    convention : "standard" or "modified"
    a_mm, d_mm : (J,) mm; alpha_rad, theta_rad : (J,) rad
    base, tool : 16-tuples, row-major (4, 4) mm (identity by default)
    tolerance_mm, tolerance_deg : the largest difference between a reported pose and the pose of its
        joints that :func:`check_joint_poses` accepts (nominal tables differ from a robot's
        factory-calibrated kinematics by up to a few mm)
    """

    name: str
    convention: str
    a_mm: tuple
    d_mm: tuple
    alpha_rad: tuple
    theta_rad: tuple
    base: tuple = field(default=_tuple(np.eye(4)))
    tool: tuple = field(default=_tuple(np.eye(4)))
    tolerance_mm: float = 2.0
    tolerance_deg: float = 0.5

    def __post_init__(self):
        if self.convention not in ("standard", "modified"):
            raise ValueError(f"{self.name}: convention must be 'standard' or 'modified', got {self.convention!r}")
        n = {len(self.a_mm), len(self.d_mm), len(self.alpha_rad), len(self.theta_rad)}
        if len(n) != 1 or not n.pop():
            raise ValueError(f"{self.name}: a, d, alpha and theta must have one value per joint (>= 1), got "
                             f"{len(self.a_mm)}, {len(self.d_mm)}, {len(self.alpha_rad)}, {len(self.theta_rad)}")
        for what in ("base", "tool"):
            T = np.asarray(getattr(self, what), dtype=float)
            if T.size != 16:
                raise ValueError(f"{self.name}: {what} must be a 4x4 transform")
            from .transforms import check_transform

            check_transform(T.reshape(4, 4), f"{self.name}: {what}")
        if not (self.tolerance_mm > 0 and self.tolerance_deg > 0):
            raise ValueError(f"{self.name}: tolerance_mm and tolerance_deg must be > 0")

    @property
    def n_joints(self) -> int:
        return len(self.a_mm)

    def __call__(self, q) -> np.ndarray:
        """``forward(self, q)`` with numpy: (..., 4, 4) mm for joint angles (..., J) rad."""
        return forward(self, q)


def _ur(name, d1, a2, a3, d4, d5, d6) -> Kinematics:
    return Kinematics(name, "standard", (0.0, a2, a3, 0.0, 0.0, 0.0), (d1, 0.0, 0.0, d4, d5, d6),
                      tuple(np.radians([90.0, 0.0, 0.0, 90.0, -90.0, 0.0])), (0.0,) * 6)


#: Universal Robots' published nominal tables (standard DH, mm), flange as the TCP
BUILT_IN = {"ur3e": _ur("ur3e", 151.85, -243.55, -213.2, 131.05, 85.35, 92.1),
            "ur5e": _ur("ur5e", 162.5, -425.0, -392.2, 133.3, 99.7, 99.6),
            "ur10e": _ur("ur10e", 180.7, -612.7, -571.55, 174.15, 119.85, 116.55)}


def forward(kin: Kinematics, q, xp=np):
    """``base_from_ee`` (..., 4, 4) mm of joint angles ``q`` (..., J) rad through ``kin``;
    ``xp`` the array module (numpy, or jax.numpy to differentiate)."""
    q = xp.asarray(q)
    if q.shape[-1] != kin.n_joints:
        raise ValueError(f"{kin.name}: {kin.n_joints} joints, got {q.shape[-1]} joint angles")
    one, zero = xp.ones_like(q[..., 0]), xp.zeros_like(q[..., 0])

    def mat(rows):
        return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)

    T = xp.broadcast_to(xp.asarray(np.reshape(kin.base, (4, 4))), q.shape[:-1] + (4, 4))
    for i in range(kin.n_joints):
        th = q[..., i] + kin.theta_rad[i]
        ct, st = xp.cos(th), xp.sin(th)
        ca, sa, a, d = np.cos(kin.alpha_rad[i]), np.sin(kin.alpha_rad[i]), kin.a_mm[i], kin.d_mm[i]
        if kin.convention == "standard":  # Rz(th) Tz(d) Tx(a) Rx(alpha)
            A = mat([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                     [zero, sa * one, ca * one, d * one], [zero, zero, zero, one]])
        else:  # Rx(alpha) Tx(a) Rz(th) Tz(d)
            A = mat([[ct, -st, zero, a * one], [st * ca, ct * ca, -sa * one, -sa * d * one],
                     [st * sa, ct * sa, ca * one, ca * d * one], [zero, zero, zero, one]])
        T = T @ A
    return T @ xp.asarray(np.reshape(kin.tool, (4, 4)))


def load_kinematics(spec) -> Kinematics:
    """A built-in name (``ur3e``, ``ur5e``, ``ur10e``, any case) or a ``raxel.robot-kinematics``
    v1 TOML file (module docstring). ``ValueError`` naming the file and the field otherwise."""
    key = str(spec).strip().lower()
    if key in BUILT_IN:
        return BUILT_IN[key]
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"{spec}: not a built-in robot ({', '.join(BUILT_IN)}) and no such kinematics file")
    import tomllib

    from .fileio import check_format

    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from None
    check_format(data, path, FORMAT, (1,))
    missing = [k for k in ("convention", "a_mm", "d_mm", "alpha_deg") if k not in data]
    if missing:
        raise ValueError(f"{path}: missing field(s) {', '.join(missing)} (a {FORMAT} file needs convention, a_mm, "
                         "d_mm, alpha_deg)")
    try:
        n = len(data["a_mm"])
        return Kinematics(path.stem, str(data["convention"]), _tuple(data["a_mm"]), _tuple(data["d_mm"]),
                          _tuple(np.radians(data["alpha_deg"])), _tuple(np.radians(data.get("theta_deg", [0.0] * n))),
                          _tuple(data.get("base", np.eye(4))), _tuple(data.get("tool", np.eye(4))),
                          float(data.get("tolerance_mm", 2.0)), float(data.get("tolerance_deg", 0.5)))
    except (TypeError, ValueError) as err:
        msg = str(err)
        raise ValueError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None


def check_joint_poses(kin: Kinematics, indices, base_from_ee, joints_rad, where: str = "robot poses") -> np.ndarray:
    """Hold every reported pose to the pose of its joints; return the joint poses (P, 4, 4) mm.

    indices : (P,) pose indices; base_from_ee : (P, 4, 4) mm reported; joints_rad : (P, J) rad

    Raises ``ValueError`` naming the first pose whose reported pose is more than
    ``kin.tolerance_mm`` / ``kin.tolerance_deg`` from ``forward(kin, joints)`` (a joint column in
    the wrong unit or order, another robot's table, a TCP offset not in ``tool``), and when the
    joint count is not the table's.
    """
    from .transforms import matrix_to_rotvec

    q = np.asarray(joints_rad, dtype=float)
    if q.ndim != 2 or q.shape[1] != kin.n_joints:
        raise ValueError(f"{where}: {q.shape[-1] if q.ndim == 2 else '?'} joint columns, the kinematics "
                         f"{kin.name!r} has {kin.n_joints} joints")
    F = forward(kin, q)
    B = np.asarray(base_from_ee, dtype=float)
    for i, Fi, Bi in zip(indices, F, B):
        dt = float(np.linalg.norm(Fi[:3, 3] - Bi[:3, 3]))
        dr = float(np.degrees(np.linalg.norm(matrix_to_rotvec(Fi[:3, :3].T @ Bi[:3, :3]))))
        if dt > kin.tolerance_mm or dr > kin.tolerance_deg:
            raise ValueError(f"{where}: pose {int(i)}: the reported pose is {dt:.3f} mm / {dr:.3f} deg from the pose of "
                             f"its joint angles through {kin.name!r} (tolerance {kin.tolerance_mm:g} mm / "
                             f"{kin.tolerance_deg:g} deg): check the joint columns' unit and order, the robot model, "
                             "and the base / tool transforms of the kinematics")
    return F


def kinematics_summary(kin: Kinematics) -> dict:
    """JSON-ready description of ``kin``."""
    return {"name": kin.name, "convention": kin.convention, "a_mm": list(kin.a_mm), "d_mm": list(kin.d_mm),
            "alpha_deg": np.degrees(kin.alpha_rad).tolist(), "theta_deg": np.degrees(kin.theta_rad).tolist(),
            "base": np.reshape(kin.base, (4, 4)).tolist(), "tool": np.reshape(kin.tool, (4, 4)).tolist()}
