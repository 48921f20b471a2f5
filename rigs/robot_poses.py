"""Robot poses: where the robot says its flange (end effector, ``ee``) was for every capture.

JSON (format ``raxel.robot-poses`` version 1), all lengths in mm::

    {"format": "raxel.robot-poses", "version": 1,
     "ee_from_target": [[4x4]],                       # the target screwed into the gripper
     "poses": [{"index": 0, "base_from_ee": [[4x4]]}, ...]}   # optional "joints_deg": [J] per pose

CSV with named columns (``base_from_ee`` per row; the header names decide the meaning and the
units, docs/FORMATS.md lists them): ``index`` (optional: row order 0, 1, ... without it), a
translation ``x,y,z`` (mm; ``x_mm`` or ``x [mm]`` alike, ``x_m`` metres) and one rotation:
``qw,qx,qy,qz`` (unit quaternion), ``q1,q2,q3,q4`` (ABB, q1 the scalar), ``rx,ry,rz`` (rotation
vector, rad: UR; ``rx_deg`` degrees) or ``a,b,c`` (KUKA ZYX Euler angles, deg: ``R = Rz(A) Ry(B)
Rx(C)``; ``a_rad`` radians); a UR RTDE log's ``actual_TCP_pose_0..5`` (m, rotation vector) as
well. Optional joint angles ``j1..jN`` (deg; ``j1_rad``) or ``actual_q_0..N`` (rad). The file is
comma, semicolon, tab or white-space separated. The CSV has no mount, so ``ee_from_target``
comes from the caller (an option, or a JSON file holding it) unless the caller estimates it
(``require_mount=False``). The pose ``index`` is the capture number: image
``CAPDIR/<camera>/NNNN.png`` was taken at pose NNNN.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .fileio import atomic_path, check_format, read_json, write_json
from .transforms import check_transform, make_transform

__all__ = ["RobotPoses", "read_robot_poses", "write_robot_poses", "quaternion_to_matrix", "matrix_to_quaternion",
           "euler_zyx_to_matrix"]

FORMAT = "raxel.robot-poses"
CSV_COLUMNS = ("index", "x", "y", "z", "qw", "qx", "qy", "qz")


@dataclass(frozen=True)
class RobotPoses:
    """Flange poses of the robot, one per capture.

    Attributes
    ----------
    indices : (P,) int, pose (capture) numbers, distinct, in file order
    base_from_ee : (P, 4, 4) mm, flange pose in the robot base frame for each index
    ee_from_target : (4, 4) mm, the target frame in the flange frame (the mount; identity and
        ``mount_given`` False when the file had none and the caller estimates it)
    path : the file read (for messages), or None
    rotation : how the file gave the rotations ("matrix", "quaternion", "rotation vector",
        "euler ZYX"): which misreadings :mod:`calib.extrinsic_icp.robot_checks` tries
    mount_given : whether ``ee_from_target`` was given (False: a placeholder to estimate)
    joints_rad : optional (P, J) joint angles, rad, per pose (from the CSV's joint columns)
    """

    indices: np.ndarray
    base_from_ee: np.ndarray
    ee_from_target: np.ndarray
    path: Path | None = None
    rotation: str = "matrix"
    mount_given: bool = True
    joints_rad: np.ndarray | None = None

    def __post_init__(self):
        idx = np.asarray(self.indices, dtype=int).ravel()
        T = np.asarray(self.base_from_ee, dtype=float).reshape(-1, 4, 4)
        where = f"{self.path}: " if self.path else ""
        if len(idx) != len(T):
            raise ValueError(f"{where}{len(idx)} indices but {len(T)} poses")
        if len(set(idx.tolist())) != len(idx):
            dup = sorted({int(i) for i in idx if (idx == i).sum() > 1})
            raise ValueError(f"{where}duplicate pose index {dup[0]}" + (f" (and {len(dup) - 1} more)" if len(dup) > 1 else ""))
        for i, Ti in zip(idx, T):
            check_transform(Ti, f"{where}pose {int(i)} base_from_ee")
        object.__setattr__(self, "indices", idx)
        object.__setattr__(self, "base_from_ee", T)
        object.__setattr__(self, "ee_from_target", check_transform(self.ee_from_target, f"{where}ee_from_target"))
        if self.joints_rad is not None:
            q = np.asarray(self.joints_rad, dtype=float)
            if q.ndim != 2 or len(q) != len(idx) or not np.isfinite(q).all():
                raise ValueError(f"{where}joint angles must be finite, one row per pose")
            object.__setattr__(self, "joints_rad", q)

    def replace(self, **changes) -> "RobotPoses":
        """A copy with some fields changed (e.g. ``base_from_ee``)."""
        from dataclasses import replace

        return replace(self, **changes)

    def __len__(self) -> int:
        return len(self.indices)

    def pose(self, index: int) -> np.ndarray:
        """(4, 4) base_from_ee of pose ``index``; ``KeyError`` when the file has no such pose."""
        hit = np.flatnonzero(self.indices == int(index))
        if not hit.size:
            raise KeyError(f"{self.path or 'robot poses'}: no pose with index {int(index)}")
        return self.base_from_ee[hit[0]]

    def base_from_target(self, index: int, ee_from_target=None) -> np.ndarray:
        """(4, 4) mm: the target frame in the base frame at pose ``index`` (mount ``ee_from_target``
        or the file's)."""
        return self.pose(index) @ (self.ee_from_target if ee_from_target is None else ee_from_target)


def quaternion_to_matrix(q) -> np.ndarray:
    """(3, 3) rotation of a quaternion ``(qw, qx, qy, qz)`` (normalised here; must be non-zero)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quaternion(R) -> np.ndarray:
    """(4,) unit quaternion ``(qw, qx, qy, qz)``, qw >= 0, of a rotation matrix (3, 3)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def _matrix(value, what: str) -> np.ndarray:
    try:
        return check_transform(value, what)
    except (TypeError, ValueError) as err:
        raise ValueError(str(err) if what in str(err) else f"{what}: {err}") from None


def euler_zyx_to_matrix(a, b, c) -> np.ndarray:
    """(3, 3) ``Rz(a) Ry(b) Rx(c)`` (radians): KUKA's A, B, C; ABB's and Fanuc's Euler ZYX alike."""
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cc, -sc], [0.0, sc, cc]])
    return Rz @ Ry @ Rx


#: rotation columns: (name, columns, default angle unit, how to build the matrix)
_ROTATIONS = (("quaternion", ("qw", "qx", "qy", "qz"), None),
              ("quaternion", ("q1", "q2", "q3", "q4"), None),        # ABB: q1 is the scalar
              ("rotation vector", ("rx", "ry", "rz"), "rad"),         # UR
              ("euler ZYX", ("a", "b", "c"), "deg"))                  # KUKA A, B, C
_UNITS = {"mm": 1.0, "m": 1000.0, "cm": 10.0, "um": 1e-3}
_ANGLES = {"deg": np.pi / 180.0, "rad": 1.0}
_UR_JOINT = re.compile(r"^actual_q_([0-9])$")


def _column_name(text: str) -> str:
    """Header cell -> key: lower case, ``x [mm]`` / ``x (mm)`` -> ``x_mm``."""
    t = text.strip().strip('"').strip().lower()
    t = re.sub(r"\s*[\[(]\s*([a-z]+)\s*[\])]\s*$", r"_\1", t)
    return re.sub(r"\s+", "_", t)


def _split(line: str, sep: str | None) -> list[str]:
    return [c.strip() for c in (line.split(sep) if sep else line.split())]


def _csv_layout(path: Path, header: list[str]) -> dict:
    """Which header columns hold the index, translation (and its unit), rotation and joints."""
    cols = {_column_name(h): k for k, h in enumerate(header)}
    layout = {"index": cols.get("index", cols.get("pose", cols.get("id")))}
    if all(f"actual_tcp_pose_{k}" in cols for k in range(6)):  # a UR RTDE log: metres, rotation vector
        layout |= {"t": [cols[f"actual_tcp_pose_{k}"] for k in range(3)], "t_scale": 1000.0,
                   "rotation": "rotation vector", "r": [cols[f"actual_tcp_pose_{k}"] for k in range(3, 6)],
                   "r_scale": 1.0, "r_kind": "rotvec"}
    else:
        t, unit = [], None
        for axis in "xyz":
            hits = [(k, c) for c, k in cols.items() if re.fullmatch(rf"{axis}(_[a-z]+)?", c)]
            if len(hits) != 1:
                what = "no" if not hits else "more than one"
                raise ValueError(f"{path}: {what} column for the translation {axis} (expected a header like "
                                 "index,x,y,z,qw,qx,qy,qz; units by suffix: x_mm or x [mm], x_m)")
            k, c = hits[0]
            u = c[2:] or "mm"
            if u not in _UNITS:
                raise ValueError(f"{path}: column {header[k].strip()!r}: unknown length unit {u!r} "
                                 f"(known: {', '.join(_UNITS)})")
            if unit not in (None, u):
                raise ValueError(f"{path}: the translation columns mix units ({unit} and {u})")
            unit = u
            t.append(k)
        layout |= {"t": t, "t_scale": _UNITS[unit]}
        found = []
        for name, names, angle in _ROTATIONS:
            hits = []
            for n in names:
                m = [(k, c) for c, k in cols.items() if re.fullmatch(rf"{n}(_[a-z]+)?", c)]
                if len(m) == 1:
                    hits.append(m[0])
            if len(hits) == len(names):
                found.append((name, names, angle, hits))
        if len(found) != 1:
            kinds = "; ".join(",".join(n) for _, n, _, _ in found) if found else "none"
            raise ValueError(f"{path}: expected exactly one rotation in the header: qw,qx,qy,qz (quaternion), "
                             f"q1,q2,q3,q4 (ABB), rx,ry,rz (rotation vector, rad) or a,b,c (KUKA ZYX, deg); found {kinds}")
        name, names, angle, hits = found[0]
        scale = 1.0
        if angle is not None:
            units = {c[len(n) + 1:] or angle for n, (_, c) in zip(names, hits)}
            if len(units) != 1 or not units <= set(_ANGLES):
                raise ValueError(f"{path}: rotation columns {','.join(header[k].strip() for k, _ in hits)}: angle units "
                                 f"must be one of {', '.join(_ANGLES)} for all three")
            scale = _ANGLES[units.pop()]
        layout |= {"rotation": name, "r": [k for k, _ in hits], "r_scale": scale,
                   "r_kind": {"quaternion": "quat", "rotation vector": "rotvec", "euler ZYX": "zyx"}[name]}
    joints = sorted((int(m.group(1)), k, _ANGLES[m.group(2) or "deg"]) for c, k in cols.items()
                    if (m := re.fullmatch(r"j([1-9])(?:_(deg|rad))?", c)))
    joints = joints or sorted((int(m.group(1)), k, 1.0) for c, k in cols.items() if (m := _UR_JOINT.match(c)))
    layout["joints"] = [(k, s) for _, k, s in joints]
    return layout


def _rotation(kind: str, v: np.ndarray, what: str) -> np.ndarray:
    if kind == "quat":
        n = float(np.linalg.norm(v))
        if not (np.isfinite(n) and abs(n - 1.0) < 1e-3):
            raise ValueError(f"{what}: the quaternion must be a unit quaternion (norm {n:.6g})")
        return quaternion_to_matrix(v)
    if kind == "rotvec":
        from .transforms import rotvec_to_matrix

        return rotvec_to_matrix(v)
    return euler_zyx_to_matrix(*v)


def _read_csv(path: Path, ee_from_target, require_mount: bool = True) -> RobotPoses:
    if ee_from_target is None and require_mount:
        raise ValueError(f"{path}: a CSV of robot poses has no mount: give ee_from_target (the target in the flange frame)"
                         " or estimate it")
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such robot-poses file") from None
    lines = [(n, ln) for n, ln in enumerate(text.splitlines(), start=1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"{path}: empty CSV (expected a header such as {','.join(CSV_COLUMNS)})")
    first = lines[0][1]
    sep = next((c for c in (",", ";", "\t") if c in first), None)
    header = _split(first, sep)
    layout = _csv_layout(path, header)
    indices, poses, joints = [], [], []
    for line, row in lines[1:]:
        cells = _split(row, sep)
        try:
            index = int(cells[layout["index"]]) if layout["index"] is not None else len(indices)
            t = np.array([float(cells[k]) for k in layout["t"]]) * layout["t_scale"]
            r = np.array([float(cells[k]) for k in layout["r"]]) * layout["r_scale"]
            q = [float(cells[k]) * s for k, s in layout["joints"]]
        except (IndexError, ValueError):
            raise ValueError(f"{path}:{line}: expected numbers in the columns {','.join(header)}, got {row.strip()!r}") from None
        if not (np.isfinite(t).all() and np.isfinite(r).all()):
            raise ValueError(f"{path}:{line}: pose {index}: non-finite translation or rotation")
        indices.append(index)
        poses.append(make_transform(_rotation(layout["r_kind"], r, f"{path}:{line}: pose {index}"), t))
        joints.append(q)
    if not poses:
        raise ValueError(f"{path}: no pose rows after the header")
    given = ee_from_target is not None
    mount = _matrix(ee_from_target, f"{path}: ee_from_target") if given else np.eye(4)
    return RobotPoses(np.array(indices), np.array(poses), mount, path, layout["rotation"], given,
                      np.array(joints) if layout["joints"] else None)


def read_robot_poses(path, ee_from_target=None, *, require_mount: bool = True) -> RobotPoses:
    """Read robot poses from JSON (``raxel.robot-poses`` v1), CSV (by the ``.csv`` suffix; named
    columns, see the module docstring) or a ``.txt``: the UR scripts' text export when its content
    is that (``rigs.robot_poses_ur_text``; it has no mount: a placeholder unless ``ee_from_target``
    is given - eye-in-hand needs none), else CSV.

    Parameters
    ----------
    path : file name
    ee_from_target : optional (4, 4) mm mount; required for CSV, overrides the JSON's when given
    require_mount : False: a file without a mount is read with ``mount_given`` False (the caller
        estimates it)

    Raises
    ------
    ValueError / FileNotFoundError naming the file (and the pose) for anything malformed.
    """
    path = Path(path)
    if path.suffix.lower() == ".txt" and path.is_file():
        from .robot_poses_ur_text import is_ur_pose_text, read_ur_pose_text

        if is_ur_pose_text(path.read_text(errors="replace")):  # the UR scripts' text export (metres, rotation vectors)
            indices, poses = read_ur_pose_text(path)
            given = ee_from_target is not None
            mount = _matrix(ee_from_target, f"{path}: ee_from_target") if given else np.eye(4)
            return RobotPoses(indices, poses, mount, path, "rotation vector", given)
        try:
            return _read_csv(path, ee_from_target, require_mount)
        except ValueError as err:
            raise ValueError(f"{path}: not a known robot-poses text file: not the UR text export ('N:' / 'Rotation:' "
                             f"/ 'Translation:') and not a CSV of poses ({str(err).removeprefix(f'{path}: ')})") from None
    if path.suffix.lower() == ".csv":
        return _read_csv(path, ee_from_target, require_mount)
    data = read_json(path, "robot-poses file")
    check_format(data, path, FORMAT, (1,))
    given = True
    if ee_from_target is None:
        if "ee_from_target" not in data and require_mount:
            raise ValueError(f"{path}: missing field 'ee_from_target' (the target in the flange frame, 4x4 mm)")
        given = "ee_from_target" in data
        ee_from_target = data.get("ee_from_target", np.eye(4))
    mount = _matrix(ee_from_target, f"{path}: ee_from_target")
    entries = data.get("poses")
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: 'poses' must be a non-empty list of {{\"index\": N, \"base_from_ee\": 4x4}}")
    indices, poses, joints = [], [], []
    for k, entry in enumerate(entries):
        if not isinstance(entry, dict) or "index" not in entry or "base_from_ee" not in entry:
            raise ValueError(f"{path}: poses[{k}] needs 'index' and 'base_from_ee'")
        if ("joints_deg" in entry) != ("joints_deg" in entries[0]):
            raise ValueError(f"{path}: poses[{k}]: 'joints_deg' must be given for every pose or for none")
        if "joints_deg" in entry:
            try:
                joints.append(np.radians(np.asarray(entry["joints_deg"], dtype=float).reshape(-1)))
            except (TypeError, ValueError):
                raise ValueError(f"{path}: poses[{k}]: 'joints_deg' must be a list of numbers") from None
            if len(joints[-1]) != len(joints[0]):
                raise ValueError(f"{path}: poses[{k}]: {len(joints[-1])} joint angles, poses[0] has {len(joints[0])}")
        index = entry["index"]
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ValueError(f"{path}: poses[{k}]: index must be a non-negative integer, got {index!r}")
        indices.append(index)
        poses.append(_matrix(entry["base_from_ee"], f"{path}: pose {index} base_from_ee"))
    return RobotPoses(np.array(indices), np.array(poses), mount, path, mount_given=given,
                      joints_rad=np.array(joints) if joints else None)


def write_robot_poses(path, poses: RobotPoses) -> None:
    """Write ``poses`` atomically: JSON (``raxel.robot-poses`` v1, with the joint angles when
    ``poses`` has them), or CSV when ``path`` ends in ``.csv`` (the mount is then not stored, the
    joints as ``j1_rad..jN_rad``)."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        J = 0 if poses.joints_rad is None else poses.joints_rad.shape[1]
        lines = [",".join(CSV_COLUMNS + tuple(f"j{k + 1}_rad" for k in range(J)))]
        for k, (i, T) in enumerate(zip(poses.indices, poses.base_from_ee)):
            q = matrix_to_quaternion(T[:3, :3])
            joints = () if J == 0 else tuple(poses.joints_rad[k])
            lines.append(",".join([str(int(i))] + [f"{v:.12g}" for v in (*T[:3, 3], *q, *joints)]))
        with atomic_path(path) as tmp:
            tmp.write_text("\n".join(lines) + "\n")
        return
    entries = [{"index": int(i), "base_from_ee": T.tolist()} for i, T in zip(poses.indices, poses.base_from_ee)]
    if poses.joints_rad is not None:
        for e, q in zip(entries, poses.joints_rad):
            e["joints_deg"] = np.degrees(q).tolist()
    write_json(path, {"format": FORMAT, "version": 1, "ee_from_target": poses.ee_from_target.tolist(), "poses": entries})
