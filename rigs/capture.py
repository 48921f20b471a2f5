"""Capture folders: reading displayed frames and writing simulated captures with ground truth
(image files themselves are read by :mod:`rigs.images`).

Layout written by :func:`simulate_stage_captures` (one camera)::

    OUT/pose_00/0000.png ... NNNN.png   16-bit PNG, sensor values left-aligned (value << (16 - bits))
    OUT/pose_01/...
    OUT/truth.h5    format "raxel.sim-truth" v1: per pose group screen_xy (H, W, 2) float32 and
                    camera_from_screen (4, 4) mm; attrs: screen, pitch_mm, bit_depth, poses ("stage"
                    or "free"); a stage's stage_positions_mm and stage_axis (calib generic's options)
    OUT/camera.json the true camera model
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .camera import CameraModel
from .fileio import atomic_dir, atomic_path
from .images import read_grey
from .screens import Plane
from .simulate import Sensor, pixel_rays, render, stage_poses, view_plane

__all__ = ["read_frame_images", "sequence_frame_indices", "write_image", "write_sensor_image", "simulate_stage_captures", "read_truth"]

_FRAME_NAME = re.compile(r"^(\d+)\.(png|tif|tiff)$", re.IGNORECASE)


def sequence_frame_indices(folder) -> list[int] | None:
    """Frame indices listed by ``folder/sequence.json`` (a ``raxel.phase-sequence`` of ``raxel
    patterns generate``), or None when the folder has no sequence file."""
    from .fileio import read_json

    path = Path(folder) / "sequence.json"
    if not path.is_file():
        return None
    data = read_json(path, "sequence file")
    if data.get("format") != "raxel.phase-sequence":
        raise ValueError(f"{path}: format is {data.get('format')!r}, expected 'raxel.phase-sequence'")
    try:
        indices = [int(f["index"]) for f in data["frames"]]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: invalid phase sequence (every frame needs an integer 'index')") from None
    if not indices or len(set(indices)) != len(indices) or min(indices) < 0:
        raise ValueError(f"{path}: the frame indices must be distinct and >= 0, got {len(indices)} frames")
    return indices


def read_frame_images(folder, plane: Plane | None = None) -> list[tuple[int, np.ndarray]]:
    """Frames ``NNNN.png`` (or .tif) of a folder as ``[(index, image (h, w) uint8/uint16)]`` sorted by index.

    When the folder has a ``sequence.json`` only the frames it lists are read (every one must be
    there; other image files, e.g. stale frames of an older sequence, are ignored). Colour images
    are converted to grey. With ``plane`` given, every frame must match its resolution.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such frame folder")
    files = sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := _FRAME_NAME.match(p.name)))
    wanted = sequence_frame_indices(folder)
    if wanted is not None:
        by_index: dict[int, Path] = {}
        for index, path in files:
            by_index.setdefault(index, path)
        missing = [i for i in wanted if i not in by_index]
        if missing:
            raise ValueError(f"{folder}: sequence.json lists {len(wanted)} frames but {len(missing)} are missing "
                             f"(first: {missing[0]:04d}.png)")
        files = sorted((i, by_index[i]) for i in wanted)
    if not files:
        raise ValueError(f"{folder}: no frames named NNNN.png or NNNN.tif")
    frames = []
    for index, path in files:
        img = read_grey(path)
        if plane is not None and img.shape != plane.resolution[::-1]:
            raise ValueError(
                f"{path}: frame is {img.shape[1]}x{img.shape[0]}, screen {plane.name!r} is "
                f"{plane.resolution[0]}x{plane.resolution[1]}"
            )
        frames.append((index, img))
    return frames


def write_image(path, image: np.ndarray) -> None:
    """Write an image atomically (format from the suffix; PNG keeps 8 or 16 bits)."""
    import cv2

    path = Path(path)
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(path.suffix, image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise ValueError(f"{path}: could not encode image")
        tmp.write_bytes(buf.tobytes())


def write_sensor_image(path, dn: np.ndarray, bit_depth: int) -> None:
    """Write sensor values ``dn`` (H, W) in [0, 2**bit_depth) as a 16-bit PNG, left-aligned
    (``dn << (16 - bit_depth)``), as camera tools store 10-14 bit data."""
    write_image(path, (np.asarray(dn, dtype=np.uint16) << (16 - bit_depth)).astype(np.uint16))


def simulate_stage_captures(
    camera: CameraModel,
    screen: Plane,
    frames: Sequence[tuple[int, np.ndarray]],
    distances_mm,
    sensor: Sensor,
    out_dir,
    rng: np.random.Generator,
    *,
    poses: Sequence[np.ndarray] | None = None,
    pose_kind: str = "stage",
    progress: Callable[[int], object] | None = None,
    overwrite: bool = False,
) -> list[np.ndarray]:
    """Render ``camera`` looking at ``screen``, every frame at every pose.

    ``poses`` (camera_from_screen, 4x4 mm each) default to :func:`rigs.simulate.stage_poses` at
    ``distances_mm`` (a linear stage); ``pose_kind`` ("stage" or "free", e.g. the tilted poses of
    :func:`rigs.chain_scene.tilted_poses`) says which they are: a stage's positions and axis are
    stored in the truth. The folder appears complete or not at all; an existing ``out_dir`` must be
    raxel's own unless ``overwrite``, and only raxel's files in it are replaced
    (:func:`rigs.fileio.atomic_dir`). Returns the poses used.
    """
    import h5py

    from .simulate_runs import stage_geometry

    if pose_kind not in ("stage", "free"):
        raise ValueError(f"pose_kind must be 'stage' or 'free', got {pose_kind!r}")
    poses = list(poses) if poses is not None else stage_poses(screen, distances_mm)
    with atomic_dir(out_dir, overwrite) as tmp:
        with h5py.File(tmp / "truth.h5", "w") as h5:
            h5.attrs.update(format="raxel.sim-truth", version=1, screen=screen.name,
                            pitch_mm=screen.pitch_mm, bit_depth=sensor.bit_depth,
                            screen_size=list(screen.resolution), poses=pose_kind)
            if pose_kind == "stage":
                positions, axis = stage_geometry(poses)
                h5.attrs.update(stage_positions_mm=positions, stage_axis=axis)
            rays = pixel_rays(camera)
            for i, pose in enumerate(poses):
                view = view_plane(rays, pose, screen)
                g = h5.create_group(f"pose_{i:02d}")
                g.create_dataset("screen_xy", data=view.screen_xy.astype(np.float32), compression="gzip", compression_opts=1)
                g.attrs["camera_from_screen"] = pose
                for index, values in frames:
                    write_sensor_image(tmp / f"pose_{i:02d}" / f"{index:04d}.png", render(view, values, sensor, rng), sensor.bit_depth)
                    if progress:
                        progress(1)
        camera.save(tmp / "camera.json")
    return poses


def read_truth(path) -> dict[str, dict[str, np.ndarray]]:
    """Read a ``truth.h5``: ``{pose_name: {"screen_xy": (H, W, 2), "camera_from_screen": (4, 4)}}``."""
    import h5py

    path = Path(path)
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path}: not a readable HDF5 file ({err})") from None
    with h5:
        if h5.attrs.get("format") != "raxel.sim-truth" or h5.attrs.get("version") != 1:
            raise ValueError(f"{path}: not a raxel.sim-truth version 1 file")
        return {
            name: {"screen_xy": g["screen_xy"][()], "camera_from_screen": np.asarray(g.attrs["camera_from_screen"])}
            for name, g in h5.items()
        }
