"""A camera model as a few lines a person reads (``raxel info`` on .json, .yml, .h5 models):
type, image size, focal length and principal point, distortion or ray statistics, whether a
covariance is present, and where the model came from."""

from __future__ import annotations

import numpy as np

__all__ = ["describe_camera"]

#: OpenCV's names of the distortion coefficients, in order
COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y")


def _pinhole_lines(cam) -> list[str]:
    K = np.asarray(cam.K)
    lines = [f"  focal length fx {K[0, 0]:.2f}, fy {K[1, 1]:.2f} px; principal point ({K[0, 2]:.2f}, {K[1, 2]:.2f}) px"]
    dist = np.asarray(cam.dist, dtype=float).ravel()
    if dist.size and np.any(dist):
        lines.append(f"  distortion {cam.distortion_model}: "
                     + ", ".join(f"{n} {v:.6g}" for n, v in zip(COEFFICIENTS, dist)))
    else:
        lines.append("  no distortion")
    return lines


def _ray_focal(cam) -> str | None:
    """Focal length and principal point a central camera would need for the rays at the image
    centre (pixels): the change of ray direction from one pixel to the next, and the pixel whose
    ray is the optical axis (the mean direction of the centre's neighbourhood)."""
    w, h = cam.image_size
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    uv = np.array([c, c + [1, 0], c + [0, 1]])
    try:
        _, d = cam.pixel_to_ray(uv)
    except (ValueError, IndexError):
        return None
    if not np.isfinite(d).all():
        return None
    d = d / d[:, 2:3]
    fx, fy = 1 / np.hypot(*(d[1, :2] - d[0, :2])), 1 / np.hypot(*(d[2, :2] - d[0, :2]))
    pp = c - np.array([d[0, 0] * fx, d[0, 1] * fy])
    return f"  focal length about fx {fx:.1f}, fy {fy:.1f} px at the image centre; optical axis at pixel ({pp[0]:.1f}, {pp[1]:.1f}) (from the rays)"


def _raxel_lines(cam) -> list[str]:
    valid = np.asarray(cam.valid)
    lines = []
    rms = np.asarray(cam.rms_mm, dtype=float)[valid] * 1e3
    rms = rms[np.isfinite(rms)]
    fit = f", ray fit RMS median {np.median(rms):.2f} um (95 % below {np.percentile(rms, 95):.2f} um)" if rms.size else ""
    lines.append(f"  rays: {100 * valid.mean():.1f} % of the pixels{fit}")
    origins = np.asarray(cam.lines)[..., :2][valid]
    if origins.size:
        spread = np.percentile(np.linalg.norm(origins - np.median(origins, axis=0), axis=1), 95)
        lines.append(f"  {'central' if spread < 1e-6 else 'non-central'}: ray origins within {spread:.3f} mm (95 %) in the z = 0 plane")
    lines.append("  covariance: " + ("per-ray 4 x 4 (triangulation weights and error bars use it)"
                                     if cam.covariance is not None else "none (error bars need --pixel-sigma)"))
    meta = cam.metadata or {}
    source = [f"{k} {meta[k]}" for k in ("variant", "registration", "pitch_mm") if meta.get(k) is not None]
    if source:
        lines.append("  from: " + ", ".join(source))
    return lines


def describe_camera(cam, path, fmt: str = "") -> str:
    """Lines describing camera model ``cam`` loaded from ``path`` (``fmt``: its file format name)."""
    w, h = cam.image_size
    head = f"camera model {path}" + (f" ({fmt})" if fmt else "") + f": {type(cam).__name__} {w}x{h} px"
    lines = [head]
    pinhole = getattr(cam, "pinhole", None)
    if hasattr(cam, "K"):
        lines += _pinhole_lines(cam)
    elif pinhole is not None and hasattr(pinhole, "K"):
        lines += _pinhole_lines(pinhole)
        lines.append(f"  pupil shift {cam.shift_mm:g} mm at 90 deg field (non-central)")
    else:
        if (focal := _ray_focal(cam)) is not None:
            lines.append(focal)
    if hasattr(cam, "lines") and hasattr(cam, "valid"):
        lines += _raxel_lines(cam)
    elif not hasattr(cam, "covariance"):
        lines.append("  covariance: none (a parametric model; error bars need --pixel-sigma)")
    return "\n".join(lines)
