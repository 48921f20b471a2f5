"""``raxel capture target``: the robot-held target at every robot pose, every camera together, for
``raxel calib extrinsic``.

At robot pose index i every camera's image is written ``CAPDIR/<camera>/NNNN.<ext>`` (NNNN = i, four
digits; ``png`` unless the camera stores DNG) and the robot's ``base_from_ee`` is appended to
``CAPDIR/poses.json`` (``raxel.robot-poses`` v1, rewritten atomically after each pose; without
``ee_from_target`` unless one is given, so that ``calib extrinsic --estimate-mount`` estimates it) -
exactly what ``raxel calib extrinsic CAPDIR --robot-poses CAPDIR/poses.json`` reads
(``calib/extrinsic_icp/detect.py``). After each pose the target's detection per camera is
reported - corners, markers, and with a camera model the view angle (between the target's normal
and the line of sight to its centre) - so that a useless pose is retaken at once.

Where the robot's pose comes from (:class:`RobotSource`):

- ``--robot MODULE:FUNCTION`` (or ``path/to/file.py:FUNCTION``): ``FUNCTION(index)`` moves the robot
  to its pose ``index`` (0, 1, ...) and returns its ``base_from_ee`` (4, 4) mm, or None when done;
- ``--robot-poses FILE``: the poses of a file (JSON, CSV, UR text; ``rigs.robot_poses``): before each,
  the user (or their robot program) moves the robot there and presses Enter;
- ``--manual``: the user moves the robot, presses Enter and types its pose: ``x y z rx ry rz`` (mm and
  the rotation vector in radians, as a UR pendant shows it) or the 16 numbers of the 4 x 4 matrix, row
  by row; an empty line or ``q`` ends.

At any prompt ``r`` retakes the previous pose (its images and pose are replaced).
"""

from __future__ import annotations

import importlib
import importlib.util
import math
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .cameras import Camera

__all__ = ["RobotSource", "robot_function", "describe_detection", "capture_target", "parse_manual_pose"]


def robot_function(text: str) -> Callable[[int], object]:
    """``MODULE:FUNCTION`` or ``FILE.py:FUNCTION`` -> the function; ValueError naming what is missing."""
    where, sep, name = text.rpartition(":")
    if not sep or not where or not name:
        raise ValueError(f"--robot {text!r}: expected MODULE:FUNCTION or FILE.py:FUNCTION")
    if where.endswith(".py"):
        path = Path(where)
        if not path.is_file():
            raise ValueError(f"--robot {text!r}: no such file {path}")
        spec = importlib.util.spec_from_file_location(f"raxel_robot_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(where)
        except ImportError as err:
            raise ValueError(f"--robot {text!r}: cannot import {where} ({err})") from None
    fn = getattr(module, name, None)
    if not callable(fn):
        raise ValueError(f"--robot {text!r}: {where} has no function {name}")
    return fn


def parse_manual_pose(line: str) -> np.ndarray:
    """``x y z rx ry rz`` (mm, rotation vector in rad) or 16 numbers (4 x 4 row by row) -> (4, 4)."""
    from rigs.transforms import make_transform, rotvec_to_matrix

    try:
        v = [float(x) for x in line.replace(",", " ").split()]
    except ValueError:
        raise ValueError(f"pose {line!r}: expected numbers") from None
    if len(v) == 6:
        return make_transform(rotvec_to_matrix(np.array(v[3:])), np.array(v[:3]))
    if len(v) == 16:
        return np.array(v).reshape(4, 4)
    raise ValueError(f"pose {line!r}: expected 6 numbers (x y z mm, rx ry rz rad) or 16 (the 4x4 matrix), got {len(v)}")


class RobotSource:
    """The robot poses of one capture run: iterate ``(index, base_from_ee or None)``; ``None``
    means: ask (``ask`` reads a line). ``retake`` tells the source that the last pose is redone."""

    def __init__(self, *, function=None, poses=None, manual: bool = False, ask: Callable[[str], str] = input,
                 count: int | None = None):
        if sum(x is not None and x is not False for x in (function, poses, manual or None)) != 1:
            raise ValueError("give exactly one of --robot, --robot-poses, --manual")
        self.function, self.poses, self.manual, self.count = function, poses, manual, count

        def ask_or_stop(prompt: str) -> str:   # the end of the input (Ctrl-D, no terminal) ends the run
            try:
                return ask(prompt)
            except EOFError:
                return "q"

        self.ask = ask_or_stop

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        last = None
        if self.poses is not None:
            todo = list(zip(self.poses.indices, self.poses.base_from_ee))
            k = 0
            while k < len(todo):
                i, T = todo[k]
                answer = self.ask(f"move the robot to pose {int(i)} and press Enter (r: retake the last, q: stop) ").strip().lower()
                if answer == "q":
                    return
                if answer == "r" and last is not None:
                    yield last
                    continue
                last = (int(i), T)
                yield last
                k += 1
            return
        index = 0
        while self.count is None or index < self.count:
            if self.function is not None:
                T = self.function(index)
                if T is None:
                    return
                T = np.asarray(T, dtype=float)
                if T.shape != (4, 4) or not np.isfinite(T).all():
                    raise ValueError(f"--robot: the function returned {T.shape} for pose {index}, expected base_from_ee "
                                     f"as a finite 4x4 matrix (mm) or None when done")
            else:
                line = self.ask(f"pose {index}: move the robot, type its pose (x y z mm rx ry rz rad, or 16 numbers; "
                                f"r: retake the last; empty: stop) ").strip()
                if not line or line.lower() == "q":
                    return
                if line.lower() == "r" and last is not None:
                    yield last
                    continue
                T = parse_manual_pose(line)
            last = (index, np.asarray(T, dtype=float))
            yield last
            index += 1


def describe_detection(image: np.ndarray, target, model=None) -> dict:
    """``{"corners", "markers", "view_angle_deg" (None without a model), "distance_mm"}`` of one image:
    the detector without the model (fast; calib extrinsic detects again with it), PnP with it."""
    from rigs.detection import detect_target

    grey = image if image.ndim == 2 else image.mean(axis=2).astype(image.dtype)
    det = detect_target(grey, target)   # sides in the image: fast (a check between poses, not the calibration's corners)
    out = {"corners": int(len(det.ids)), "markers": int(len(det.marker_ids)), "view_angle_deg": None, "distance_mm": None}
    if model is not None and len(det.ids) >= 6:
        from rigs.pnp import solve_pnp

        ids, points = target.features()
        lookup = {int(i): p for i, p in zip(ids, points)}
        X = np.array([lookup[int(i)] for i in det.ids])
        T, _ = solve_pnp(model, X, det.uv)
        centre = T[:3, :3] @ X.mean(axis=0) + T[:3, 3]
        normal = T[:3, 2]
        cos = abs(float(normal @ centre)) / float(np.linalg.norm(centre))
        out["view_angle_deg"] = math.degrees(math.acos(min(1.0, cos)))
        out["distance_mm"] = float(np.linalg.norm(centre))
    return out


def _write_poses(path: Path, poses: dict[int, np.ndarray], ee_from_target) -> None:
    from rigs.fileio import write_json
    from rigs.robot_poses import FORMAT

    data = {"format": FORMAT, "version": 1}
    if ee_from_target is not None:
        data["ee_from_target"] = np.asarray(ee_from_target).tolist()
    data["poses"] = [{"index": i, "base_from_ee": T.tolist()} for i, T in sorted(poses.items())]
    write_json(path, data)


def capture_target(cameras: dict[str, Camera], capdir, source: RobotSource, *, target=None, models: dict | None = None,
                   ee_from_target=None, report: Callable[[str], object] = print) -> dict[int, dict]:
    """Capture every camera at every robot pose of ``source``; returns ``{index: {camera: detection}}``
    (detections only with ``target``). Files as in the module docstring."""
    from rigs.fileio import atomic_path

    from .pattern_capture import trigger_all

    capdir = Path(capdir)
    poses: dict[int, np.ndarray] = {}
    done: dict[int, dict] = {}
    previous = None
    with ThreadPoolExecutor(len(cameras), thread_name_prefix="trigger") as pool:
        iterator = iter(source)
        while True:
            try:
                index, T = next(iterator)
            except StopIteration:
                break
            frames = trigger_all(cameras, pool)
            for name, enc in frames.items():
                with atomic_path(capdir / name / f"{index:04d}.{enc.ext}") as tmp:
                    tmp.write_bytes(enc.data)
            poses[index] = T
            _write_poses(capdir / "poses.json", poses, ee_from_target)
            if target is not None:
                done[index] = {name: describe_detection(enc.image, target, (models or {}).get(name))
                               for name, enc in frames.items()}
                parts = []
                for name, d in done[index].items():
                    view = f", view {d['view_angle_deg']:.0f} deg at {d['distance_mm']:.0f} mm" if d["view_angle_deg"] is not None else ""
                    parts.append(f"{name} {d['corners']} corners ({d['markers']} markers){view}")
                report(f"pose {index:04d}: " + "; ".join(parts))
            else:
                done[index] = {}
                report(f"pose {index:04d}: captured {', '.join(frames)}")
            previous = index
    if previous is None:
        raise ValueError("no robot pose: nothing captured")
    return done
