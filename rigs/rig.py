"""Rigs: named cameras, each with a model and (once calibrated) ``rig_from_camera``; stored as TOML."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import CameraModel, load_camera
from .fileio import atomic_path, check_format, read_toml
from .transforms import check_transform, invert, rotate_vectors, transform_points

__all__ = ["RigCamera", "Rig", "load_rig", "save_rig", "DEFAULT_RIG"]

#: The shipped simulated rig: three Raspberry Pi HQ cameras over a 400 x 300 mm bin.
DEFAULT_RIG = Path(__file__).with_name("rpi_hq_3cam.toml")


@dataclass(frozen=True)
class RigCamera:
    """One camera of a rig.

    rig_from_camera : (4, 4) mm, or None before extrinsic calibration.
    model_path : where the model was read from (None if built in memory).
    calibration : how ``rig_from_camera`` was obtained, flat ``{key: number | string | bool}``
        (e.g. ``method``, ``rmse_mm``, ``max_mm``), the TOML table ``[cameras.NAME.calibration]``;
        empty when unknown.
    """

    name: str
    model: CameraModel
    rig_from_camera: np.ndarray | None = None
    model_path: Path | None = None
    description: str = ""
    calibration: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Rig:
    """Named cameras; ``cameras`` keeps the file's order."""

    cameras: dict[str, RigCamera]
    description: str = ""
    path: Path | None = field(default=None, compare=False)

    @property
    def names(self) -> list[str]:
        return list(self.cameras)

    def __getitem__(self, name: str) -> RigCamera:
        try:
            return self.cameras[name]
        except KeyError:
            raise KeyError(f"rig has no camera {name!r} (cameras: {', '.join(self.cameras)})") from None

    def rig_from_camera(self, name: str) -> np.ndarray:
        """(4, 4) transform of camera ``name``; raises ``ValueError`` if the rig is not calibrated."""
        T = self[name].rig_from_camera
        if T is None:
            where = f"{self.path}: " if self.path else ""
            raise ValueError(f"{where}camera {name!r} has no rig_from_camera (run an extrinsic calibration)")
        return T

    def rays(self, name: str, uv) -> tuple[np.ndarray, np.ndarray]:
        """Rays of pixels ``uv`` (N, 2) of camera ``name`` in the rig frame: origins (N, 3) mm, unit directions (N, 3)."""
        o, d = self[name].model.pixel_to_ray(uv)
        T = self.rig_from_camera(name)
        return transform_points(T, o), rotate_vectors(T, d)

    def project(self, name: str, points_rig) -> np.ndarray:
        """Pixels (N, 2) of rig-frame points (N, 3) mm in camera ``name`` (NaN where not visible)."""
        return self[name].model.project(transform_points(invert(self.rig_from_camera(name)), points_rig))

    def scaled(self, factor: float) -> "Rig":
        """The same rig with every camera's image resampled by ``factor`` (``CameraModel.scaled``);
        poses and descriptions are kept, the models live in memory (no ``model_path``)."""
        return Rig({n: RigCamera(n, c.model.scaled(factor), c.rig_from_camera, None, c.description, dict(c.calibration))
                    for n, c in self.cameras.items()}, self.description, self.path)

    def with_cameras(self, **updates: RigCamera) -> "Rig":
        """A copy with some cameras replaced or added."""
        return Rig({**self.cameras, **updates}, self.description, self.path)


def load_rig(path=DEFAULT_RIG) -> Rig:
    """Read a rig TOML (format ``raxel.rig`` version 1); model paths are relative to the file."""
    path = Path(path)
    data = read_toml(path, "rig file")
    check_format(data, path, "raxel.rig", (1,))
    tables = data.get("cameras")
    if not isinstance(tables, dict) or not tables:
        raise ValueError(f"{path}: no [cameras.NAME] tables")
    cameras = {}
    for name, table in tables.items():
        if not isinstance(table, dict) or "model" not in table:
            raise ValueError(f"{path}: [cameras.{name}] needs model = \"path/to/model\"")
        model_path = (path.parent / table["model"]).resolve()
        try:
            model = load_camera(model_path)
        except (OSError, ValueError) as err:
            raise ValueError(f"{path}: camera {name!r}: {err}") from None
        T = table.get("rig_from_camera")
        if T is not None:
            try:
                T = check_transform(T, f"{path}: [cameras.{name}] rig_from_camera")
            except (TypeError, ValueError) as err:
                raise ValueError(str(err) if str(path) in str(err) else f"{path}: {err}") from None
        calibration = table.get("calibration", {})
        if not isinstance(calibration, dict):
            raise ValueError(f"{path}: [cameras.{name}] calibration must be a table")
        cameras[name] = RigCamera(name, model, T, model_path, str(table.get("description", "")), calibration)
    return Rig(cameras, str(data.get("description", "")), path)


def _toml_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def _toml_value(value, camera: str, key: str) -> str:
    if not key.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"camera {camera!r}: calibration key {key!r} must be letters, digits, '_' or '-'")
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not np.isfinite(value):
            raise ValueError(f"camera {camera!r}: calibration {key} = {value} is not a finite number")
        return repr(float(value))
    if isinstance(value, str):
        return _toml_string(value)
    raise ValueError(f"camera {camera!r}: calibration {key} must be a number, string or bool, got {type(value).__name__}")


def save_rig(rig: Rig, path) -> None:
    """Write ``rig`` as TOML at ``path`` (atomically).

    Models with a ``model_path`` are referenced relative to ``path``; others are saved beside it
    as ``<stem>.<camera>.json``.
    """
    path = Path(path)
    lines = ['format = "raxel.rig"', "version = 1"]
    if rig.description:
        lines.append(f"description = {_toml_string(rig.description)}")
    for name, cam in rig.cameras.items():
        model_path = cam.model_path
        if model_path is None or not Path(model_path).exists():
            model_path = path.parent / f"{path.stem}.{name}.json"
            cam.model.save(model_path)
        rel = os.path.relpath(Path(model_path).resolve(), path.parent.resolve())
        lines += ["", f"[cameras.{name}]", f"model = {_toml_string(Path(rel).as_posix())}"]
        if cam.description:
            lines.append(f"description = {_toml_string(cam.description)}")
        if cam.rig_from_camera is not None:
            rows = ",\n  ".join("[" + ", ".join(f"{0.0 if abs(v) < 1e-12 else v:.12g}" for v in row) + "]" for row in cam.rig_from_camera)
            lines.append(f"rig_from_camera = [\n  {rows},\n]")
        if cam.calibration:
            lines += ["", f"[cameras.{name}.calibration]"]
            for key, value in cam.calibration.items():
                lines.append(f"{key} = {_toml_value(value, name, key)}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
