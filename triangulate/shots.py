"""Validation capture folders: shots of a target seen by every camera of a rig.

Layout (read by :func:`shot_paths`, written by :func:`simulate_validation_shots`)::

    CAPDIR/<camera>/<shot>.png     one image per camera and shot (8- or 16-bit PNG, or TIFF);
                                   the same shot names in every camera folder mean the same
                                   target pose (cameras missing a shot simply did not capture it)
    CAPDIR/truth.json              simulation only: format "raxel.validation-truth" v1,
                                   {"shots": {shot: rig_from_target (4x4, mm)}, "target": spec text}

Camera folder names are the rig's camera names.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from rigs import Rig, invert, make_transform, rotvec_to_matrix
from rigs.fileio import atomic_dir, check_format, read_json, write_json
from rigs.simulate import Sensor, pixel_rays, texture_luminance, view_plane
from rigs.target import RenderedTarget, Target

__all__ = ["shot_paths", "read_truth_poses", "target_poses_in_bin", "simulate_validation_shots", "render_shot_images",
           "write_validation_truth"]

_IMAGE = re.compile(r"^(.+)\.(png|tif|tiff)$", re.IGNORECASE)


def shot_paths(capdir, cameras: Sequence[str]) -> dict[str, dict[str, Path]]:
    """``{shot: {camera: image path}}`` for the camera folders of ``capdir`` named in ``cameras``."""
    capdir = Path(capdir)
    if not capdir.is_dir():
        raise FileNotFoundError(f"{capdir}: no such capture folder")
    shots: dict[str, dict[str, Path]] = {}
    found = False
    for cam in cameras:
        folder = capdir / cam
        if not folder.is_dir():
            continue
        found = True
        for p in sorted(folder.iterdir()):
            m = _IMAGE.match(p.name)
            if m and p.is_file():
                shots.setdefault(m.group(1), {})[cam] = p
    if not found:
        raise ValueError(f"{capdir}: no camera folder named like the rig's cameras ({', '.join(cameras)})")
    if not shots:
        raise ValueError(f"{capdir}: camera folders hold no .png/.tif images")
    return shots


def read_truth_poses(capdir) -> dict[str, np.ndarray] | None:
    """``{shot: rig_from_target}`` from ``CAPDIR/truth.json``, or None when there is none."""
    path = Path(capdir) / "truth.json"
    if not path.exists():
        return None
    data = read_json(path)
    check_format(data, path, "raxel.validation-truth", (1,))
    return {k: np.asarray(v, dtype=float) for k, v in data["shots"].items()}


def target_poses_in_bin(
    target: Target,
    n: int,
    rng: np.random.Generator,
    *,
    centre_mm=(0.0, 0.0, 80.0),
    spread_mm=(80.0, 60.0, 40.0),
    tilt_deg: float = 20.0,
) -> list[np.ndarray]:
    """``rig_from_target`` (4, 4) poses of a robot-held target facing up in the bin (rig frame z up).

    The board centre is uniform in ``centre_mm +- spread_mm``; the board is turned by a random
    angle about z and tilted by up to ``tilt_deg`` about a random horizontal axis.
    """
    face_up = np.diag([1.0, -1.0, -1.0])  # target z (into the board) points down, away from the cameras
    w, h = target.size_mm
    centre_t = np.array([w / 2, h / 2, 0.0])
    poses = []
    for _ in range(n):
        yaw = rotvec_to_matrix([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
        axis = rng.normal(size=2)
        axis = np.array([*axis / np.linalg.norm(axis), 0.0])
        tilt = rotvec_to_matrix(axis * np.deg2rad(rng.uniform(0, tilt_deg)))
        R = tilt @ yaw @ face_up
        c = np.asarray(centre_mm, dtype=float) + rng.uniform(-1, 1, 3) * np.asarray(spread_mm, dtype=float)
        poses.append(make_transform(R, c - R @ centre_t))
    return poses


def simulate_validation_shots(
    rig: Rig,
    rendered: RenderedTarget,
    rig_from_target: Sequence[np.ndarray],
    out_dir,
    rng: np.random.Generator,
    *,
    sensor: Sensor = Sensor(blur_sigma_px=0.5),
    supersample: int = 2,
    target_text: str = "",
) -> dict[str, np.ndarray]:
    """Render every camera of ``rig`` seeing the printed target at each pose; write the layout above.

    Each shot is named ``shot_NN``; images are 16-bit PNGs (sensor values left-aligned). Every
    pixel integrates ``supersample`` x ``supersample`` rays over its area (sharp print edges are
    not aliased; render the texture finer than a camera pixel). The folder appears complete or not
    at all. Returns ``{shot: rig_from_target}``.
    """
    shots = {f"shot_{i:02d}": np.asarray(T, dtype=float) for i, T in enumerate(rig_from_target)}
    with atomic_dir(out_dir) as tmp:
        render_shot_images(rig, rendered, shots, tmp, rng, sensor=sensor, supersample=supersample)
        write_validation_truth(tmp, shots, target_text)
    return shots


def write_validation_truth(folder, shots: dict[str, np.ndarray], target_text: str) -> None:
    """Write ``folder/truth.json`` (``raxel.validation-truth`` v1) of ``{shot: rig_from_target}``."""
    write_json(Path(folder) / "truth.json", {"format": "raxel.validation-truth", "version": 1, "target": target_text,
                                             "shots": {k: np.asarray(v).tolist() for k, v in shots.items()}})


def render_shot_images(rig: Rig, rendered: RenderedTarget, shots: dict[str, np.ndarray], folder, rng: np.random.Generator,
                       *, sensor: Sensor = Sensor(blur_sigma_px=0.5), supersample: int = 2, progress=None) -> None:
    """Write ``folder/<camera>/<shot>.png`` for every camera of ``rig`` and ``{shot: rig_from_target}``
    into an existing (temporary) folder; ``progress(1)`` after each image."""
    from rigs.capture import write_sensor_image

    target_from_plane = invert(rendered.plane_from_target)
    luminance = texture_luminance(rendered.texture, rendered.plane)  # once for every camera and shot
    folder = Path(folder)
    for name, cam in rig.cameras.items():
        camera_from_rig = invert(rig.rig_from_camera(name))
        rays = pixel_rays(cam.model, supersample)
        for shot, T in shots.items():
            view = view_plane(rays, camera_from_rig @ T @ target_from_plane, rendered.plane)
            img = sensor.capture(view.sample(luminance, background=0.15), rng)
            write_sensor_image(folder / name / f"{shot}.png", img, sensor.bit_depth)
            if progress:
                progress(1)
