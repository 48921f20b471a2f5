"""Robot poses: where the robot says its flange (end effector, ``ee``) was for every capture.

JSON (format ``raxel.robot-poses`` version 1), all lengths in mm::

    {"format": "raxel.robot-poses", "version": 1,
     "ee_from_target": [[4x4]],                       # the target screwed into the gripper
     "poses": [{"index": 0, "base_from_ee": [[4x4]]}, ...]}

CSV: a header ``index,x,y,z,qw,qx,qy,qz`` and one row per pose (``base_from_ee``: translation in
mm, unit quaternion w first); the CSV has no mount, so ``ee_from_target`` comes from the caller
(an option, or a JSON file holding it). The pose ``index`` is the capture number: image
``CAPDIR/<camera>/NNNN.png`` was taken at pose NNNN.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .fileio import atomic_path, check_format, read_json, write_json
from .transforms import check_transform, make_transform

__all__ = ["RobotPoses", "read_robot_poses", "write_robot_poses", "quaternion_to_matrix", "matrix_to_quaternion"]

FORMAT = "raxel.robot-poses"
CSV_COLUMNS = ("index", "x", "y", "z", "qw", "qx", "qy", "qz")


@dataclass(frozen=True)
class RobotPoses:
    """Flange poses of the robot, one per capture.

    Attributes
    ----------
    indices : (P,) int, pose (capture) numbers, distinct, in file order
    base_from_ee : (P, 4, 4) mm, flange pose in the robot base frame for each index
    ee_from_target : (4, 4) mm, the target frame in the flange frame (the mount)
    path : the file read (for messages), or None
    """

    indices: np.ndarray
    base_from_ee: np.ndarray
    ee_from_target: np.ndarray
    path: Path | None = None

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


def _read_csv(path: Path, ee_from_target) -> RobotPoses:
    if ee_from_target is None:
        raise ValueError(f"{path}: a CSV of robot poses has no mount: give ee_from_target (the target in the flange frame)")
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such robot-poses file") from None
    rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{path}: empty CSV (expected a header {','.join(CSV_COLUMNS)})")
    header = [c.strip().lower() for c in rows[0]]
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}: CSV header lacks column(s) {', '.join(missing)} (expected {','.join(CSV_COLUMNS)})")
    col = {c: header.index(c) for c in CSV_COLUMNS}
    indices, poses = [], []
    for line, row in enumerate(rows[1:], start=2):
        try:
            vals = {c: row[k].strip() for c, k in col.items()}
            index = int(vals["index"])
            t = [float(vals[c]) for c in "xyz"]
            q = [float(vals[c]) for c in ("qw", "qx", "qy", "qz")]
        except (IndexError, ValueError):
            raise ValueError(f"{path}:{line}: expected {','.join(CSV_COLUMNS)} as numbers, got {','.join(row)!r}") from None
        n = float(np.linalg.norm(q))
        if not (np.isfinite(t).all() and np.isfinite(n) and abs(n - 1.0) < 1e-3):
            raise ValueError(f"{path}:{line}: pose {index}: the quaternion must be a unit quaternion (norm {n:.6g}) "
                             "and the translation finite")
        indices.append(index)
        poses.append(make_transform(quaternion_to_matrix(q), t))
    if not poses:
        raise ValueError(f"{path}: no pose rows after the header")
    return RobotPoses(np.array(indices), np.array(poses), _matrix(ee_from_target, f"{path}: ee_from_target"), path)


def read_robot_poses(path, ee_from_target=None) -> RobotPoses:
    """Read robot poses from JSON (``raxel.robot-poses`` v1), CSV (by the ``.csv`` suffix) or the
    UR text export (a ``.txt`` recognised by its content, ``rigs.robot_poses_ur_text``; it has no
    mount: identity unless ``ee_from_target`` is given - eye-in-hand needs none).

    Parameters
    ----------
    path : file name
    ee_from_target : optional (4, 4) mm mount; required for CSV, overrides the JSON's when given

    Raises
    ------
    ValueError / FileNotFoundError naming the file (and the pose) for anything malformed.
    """
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return _read_csv(path, ee_from_target)
    if path.suffix.lower() == ".txt" and path.is_file():
        from .robot_poses_ur_text import is_ur_pose_text, read_ur_pose_text

        if is_ur_pose_text(path.read_text()):  # the UR scripts' text export (metres, rotation vectors)
            indices, poses = read_ur_pose_text(path)
            mount = np.eye(4) if ee_from_target is None else _matrix(ee_from_target, f"{path}: ee_from_target")
            return RobotPoses(indices, poses, mount, path)
        raise ValueError(f"{path}: not a known robot-poses text file (JSON raxel.robot-poses, CSV, or the UR "
                         "text export 'N:' / 'Rotation:' / 'Translation:')")
    data = read_json(path, "robot-poses file")
    check_format(data, path, FORMAT, (1,))
    if ee_from_target is None:
        if "ee_from_target" not in data:
            raise ValueError(f"{path}: missing field 'ee_from_target' (the target in the flange frame, 4x4 mm)")
        ee_from_target = data["ee_from_target"]
    mount = _matrix(ee_from_target, f"{path}: ee_from_target")
    entries = data.get("poses")
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: 'poses' must be a non-empty list of {{\"index\": N, \"base_from_ee\": 4x4}}")
    indices, poses = [], []
    for k, entry in enumerate(entries):
        if not isinstance(entry, dict) or "index" not in entry or "base_from_ee" not in entry:
            raise ValueError(f"{path}: poses[{k}] needs 'index' and 'base_from_ee'")
        index = entry["index"]
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ValueError(f"{path}: poses[{k}]: index must be a non-negative integer, got {index!r}")
        indices.append(index)
        poses.append(_matrix(entry["base_from_ee"], f"{path}: pose {index} base_from_ee"))
    return RobotPoses(np.array(indices), np.array(poses), mount, path)


def write_robot_poses(path, poses: RobotPoses) -> None:
    """Write ``poses`` atomically: JSON (``raxel.robot-poses`` v1), or CSV when ``path`` ends in
    ``.csv`` (the mount is then not stored)."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        lines = [",".join(CSV_COLUMNS)]
        for i, T in zip(poses.indices, poses.base_from_ee):
            q = matrix_to_quaternion(T[:3, :3])
            lines.append(",".join([str(int(i))] + [f"{v:.12g}" for v in (*T[:3, 3], *q)]))
        with atomic_path(path) as tmp:
            tmp.write_text("\n".join(lines) + "\n")
        return
    write_json(path, {"format": FORMAT, "version": 1, "ee_from_target": poses.ee_from_target.tolist(),
                      "poses": [{"index": int(i), "base_from_ee": T.tolist()} for i, T in zip(poses.indices, poses.base_from_ee)]})
