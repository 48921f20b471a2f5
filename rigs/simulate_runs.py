"""What every ``raxel simulate`` mode shares: the plan it prints before it starts (poses, noise,
the estimated time and size), the true rig it writes beside its images, and an output left clean
when the run is interrupted.

The modes themselves live with their consumers: monitor captures in :mod:`rigs.capture` (for
``raxel decode`` / ``calib generic``), robot-held target captures in
``calib.extrinsic_icp.simulate_command`` (for ``calib extrinsic``), validation shots in
``triangulate.simulate_command`` (for ``validate aruco``).
"""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from .camera import CameraModel
from .rig import Rig, RigCamera, save_rig
from .screens import Plane
from .simulate import Sensor

__all__ = ["parse_pose_spec", "stage_geometry", "distance_tilt", "pose_lines", "sensor_line", "estimate_cost",
           "cost_lines", "removed_on_failure", "write_truth_rig", "print_dpi", "LARGE_SECONDS", "LARGE_BYTES"]

#: Measured on the project's 2-core test machine (rigs.simulate, 16-bit PNG, compression 1): ns per
#: camera pixel and traced ray of sampling the texture and adding the sensor noise, ns per pixel of
#: encoding and writing the PNG, ns per pixel and ray of tracing a pose's rays (once per pose), ns per
#: texture pixel of converting a displayed frame to luminance, and
#: the PNG's bytes per pixel of a noisy 12-bit image (noise-free images compress better: an upper bound).
NS_PER_SAMPLE = 65.0
NS_PER_WRITTEN_PX = 125.0
NS_PER_TRACED_RAY = 1000.0
NS_PER_TEXTURE_PX = 2.5
BYTES_PER_PX = 1.8
#: A run estimated beyond either is announced with a warning before it starts.
LARGE_SECONDS = 120.0
LARGE_BYTES = 2e9


def parse_pose_spec(text: str, default_count: int = 10) -> tuple[str, int]:
    """``--poses`` of ``raxel simulate``: ``N`` (N stage positions), ``stage`` / ``free`` (the
    default count of that kind) or ``stage:N`` / ``free:N``. Returns (kind, count); raises
    ``ValueError`` naming the option."""
    text = str(text).strip().lower()
    if ":" in text:
        kind, _, count = text.partition(":")
    elif text in ("stage", "free"):
        kind, count = text, ""
    else:
        kind, count = "stage", text
    if kind not in ("stage", "free") or not text:
        raise ValueError(f"--poses {text!r}: expected a count N (stage positions), 'stage', 'free', 'stage:N' or 'free:N'")
    try:
        n = int(count) if count else default_count
    except ValueError:
        raise ValueError(f"--poses {text!r}: expected a count N (stage positions), 'stage', 'free', 'stage:N' or "
                         "'free:N' (N a whole number)") from None
    if not 1 <= n <= 1000:
        raise ValueError(f"--poses must be between 1 and 1000, got {n}")
    return kind, n


def stage_geometry(camera_from_screen: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """What a user of a linear stage knows of poses that differ by a translation only: (positions
    (K,) mm along the rail from the first pose, axis (3,) unit vector in the screen frame, pointing
    away from the camera). These are ``calib generic``'s ``--stage-positions-mm`` and ``--stage-axis``."""
    T = np.asarray(camera_from_screen, dtype=float)
    shift = T[:, :3, 3] - T[0, :3, 3]
    positions = np.linalg.norm(shift, axis=1)
    if len(T) < 2 or positions[-1] == 0:
        return positions, np.array([0.0, 0.0, 1.0])
    axis = T[0, :3, :3].T @ (shift[-1] / positions[-1])
    return positions, axis


def distance_tilt(camera_from_plane: np.ndarray, plane: Plane) -> tuple[float, float]:
    """(distance mm along the optical axis of the plane's centre, tilt deg between the plane's
    normal and the optical axis) of one pose."""
    T = np.asarray(camera_from_plane, dtype=float)
    centre = T[:3, :3] @ np.array([*plane.centre_mm, 0.0]) + T[:3, 3]
    return float(centre[2]), float(np.degrees(np.arccos(np.clip(abs(T[2, 2]), 0.0, 1.0))))


def pose_lines(kind: str, camera_from_screen: Sequence[np.ndarray], screen: Plane) -> list[str]:
    """The monitor poses as a person reads them: a stage's axis and positions (as ``calib generic``
    takes them), or every free pose's distance and tilt."""
    poses = list(camera_from_screen)
    rows = [distance_tilt(T, screen) for T in poses]
    if kind == "stage":
        positions, axis = stage_geometry(poses)
        lines = [f"linear stage: {len(poses)} positions, {rows[0][0]:.1f}-{rows[-1][0]:.1f} mm from the camera, "
                 f"screen tilted {rows[0][1]:.2f} deg; axis ({axis[0]:.5f}, {axis[1]:.5f}, {axis[2]:.5f}) in the screen frame",
                 "  positions (mm): " + ", ".join(f"{p:.3f}" for p in positions),
                 "  calib generic --stage-positions-mm " + ",".join(f"{p:.4f}" for p in positions)
                 + " --stage-axis " + ",".join(f"{a:.6f}" for a in axis)]
        return lines
    lines = [f"free poses: {len(poses)} tilted monitor poses, distance {min(r[0] for r in rows):.1f}-"
             f"{max(r[0] for r in rows):.1f} mm, tilt {min(r[1] for r in rows):.1f}-{max(r[1] for r in rows):.1f} deg"]
    lines += [f"  pose_{k:02d}: {d:7.1f} mm, tilt {t:5.1f} deg" for k, (d, t) in enumerate(rows)]
    return lines


def sensor_line(sensor: Sensor, supersample: int = 1) -> str:
    """The image formation in one line: bits, noise, blur, rays per pixel."""
    noise = (f"Poisson shot noise (full well {sensor.full_well_e:g} e-) + {sensor.read_noise_e:g} e- read noise"
             if sensor.noise else "no noise")
    blur = f"blur sigma {sensor.blur_sigma_px:g} px" if sensor.blur_sigma_px > 0 else "no blur"
    rays = f", {supersample}x{supersample} rays per pixel" if supersample > 1 else ""
    return (f"sensor: {sensor.bit_depth}-bit, {noise}, {blur}, vignetting {100 * sensor.vignetting:g} %{rays}; "
            f"16-bit PNG (values << {16 - sensor.bit_depth})")


def estimate_cost(n_images: int, image_size: tuple[int, int], *, supersample: int = 1, n_views: int = 0,
                  texture_px: int = 0) -> tuple[float, float]:
    """(seconds, bytes) of rendering and writing ``n_images`` images of ``image_size`` (w, h) with
    ``supersample`` x ``supersample`` rays per pixel, tracing ``n_views`` poses' rays and converting
    a texture of ``texture_px`` pixels per image (a monitor frame), from this module's measured rates."""
    px = float(image_size[0]) * float(image_size[1])
    rays = px * supersample**2
    seconds = 1e-9 * (n_images * (rays * NS_PER_SAMPLE + px * NS_PER_WRITTEN_PX + texture_px * NS_PER_TEXTURE_PX)
                      + n_views * rays * NS_PER_TRACED_RAY)
    return seconds, n_images * px * BYTES_PER_PX


def _human(seconds: float, size: float) -> tuple[str, str]:
    t = f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"
    b = f"{size / 1e6:.0f} MB" if size < 1e9 else f"{size / 1e9:.1f} GB"
    return t, b


def cost_lines(jobs: Sequence[tuple[int, tuple[int, int], int]], *, supersample: int = 1, texture_px: int = 0) -> list[str]:
    """The estimate of :func:`estimate_cost` as printed before a run, with a warning when it is
    large; ``jobs``: (images, image size (w, h), poses traced) per camera."""
    seconds = size = 0.0
    for n_images, image_size, n_views in jobs:
        t, b = estimate_cost(n_images, image_size, supersample=supersample, n_views=n_views, texture_px=texture_px)
        seconds, size = seconds + t, size + b
    t, b = _human(seconds, size)
    sizes = ", ".join(dict.fromkeys(f"{w}x{h}" for _, (w, h), _ in jobs))
    lines = [f"{sum(j[0] for j in jobs)} images of {sizes} px: about {t} and {b} on disk (estimated)"]
    if seconds > LARGE_SECONDS or size > LARGE_BYTES:
        lines.append(f"warning: a large run (about {t} and {b}); --scale 0.125 renders 64x fewer pixels "
                     "(Ctrl-C stops it and leaves no partial output)")
    return lines


def _first_missing(path: Path) -> Path | None:
    """The outermost folder of ``path`` (itself included) that does not exist yet."""
    missing = None
    for p in [path, *path.parents]:
        if p.exists():
            break
        missing = p
    return missing


@contextlib.contextmanager
def removed_on_failure(path) -> Iterator[Path]:
    """Run a block that writes the output folder ``path``; if it fails (Ctrl-C and SIGTERM included)
    remove what the block created: ``path`` and its parents when they did not exist before, else
    the entries of ``path`` that appeared during the block. Nothing that existed before is touched."""
    path = Path(path)
    missing = _first_missing(path)
    before = set(path.iterdir()) if missing is None and path.is_dir() else set()
    try:
        yield path
    except BaseException:
        if missing is not None:
            shutil.rmtree(missing, ignore_errors=True)
        elif path.is_dir():
            for p in set(path.iterdir()) - before:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)
        raise


def _model_file(model: CameraModel, folder: Path, name: str) -> Path:
    from .raxel_camera import RaxelCamera

    path = folder / f"rig.{name}.{'h5' if isinstance(model, RaxelCamera) else 'json'}"
    model.save(path)
    return path


def write_truth_rig(rig: Rig, folder, description: str) -> Path:
    """Write ``folder/rig.toml``: the rig the images were rendered with (the true models, as
    ``rig.CAMERA.json`` or ``.h5`` beside it, and the true ``rig_from_camera``), which the
    consumers take as ``--rig`` (their image size is the rendered one). Returns the path."""
    folder = Path(folder)
    cams = {n: RigCamera(n, c.model, c.rig_from_camera, _model_file(c.model, folder, n), c.description)
            for n, c in rig.cameras.items()}
    path = folder / "rig.toml"
    save_rig(Rig(cams, description), path)
    return path


def print_dpi(models: Sequence[CameraModel], distance_mm: float = 600.0, texels_per_px: float = 2.0,
              minimum_dpi: float = 100.0) -> float:
    """The print resolution (dots per inch) at which a target's texture has ``texels_per_px``
    texture pixels per camera pixel at ``distance_mm`` for the sharpest of ``models`` (their
    angular pixel size at the image centre), at least ``minimum_dpi``."""
    finest = np.inf
    for model in models:
        w, h = model.image_size
        c = np.array([[(w - 1) / 2, (h - 1) / 2], [(w - 1) / 2 + 1, (h - 1) / 2]])
        _, d = model.pixel_to_ray(c)
        finest = min(finest, float(np.arccos(np.clip(d[0] @ d[1], -1.0, 1.0))) * distance_mm / texels_per_px)
    return max(minimum_dpi, 25.4 / finest) if np.isfinite(finest) and finest > 0 else minimum_dpi
