"""Render what a camera sees of a flat screen or printed target, with ground truth.

Each pixel's ray (from any :class:`~rigs.camera.CameraModel`, central or not) is intersected
with the plane; the hit gives the true plane coordinates of the pixel, and the plane's texture
(converted to luminance through the display gamma) is sampled there bilinearly. A
:class:`Sensor` then applies vignetting, optional blur, Poisson shot noise, Gaussian read noise,
black level, saturation and quantisation to the sensor's bit depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import CameraModel
from .screen_optics import trace_to_emitter
from .screens import Plane
from .transforms import invert, make_transform, rotate_vectors, rotvec_to_matrix, transform_points

__all__ = ["PlaneView", "PixelRays", "Sensor", "disk_kernel", "pixel_rays", "view_plane", "texture_luminance", "stage_poses", "render"]


@dataclass(frozen=True)
class PlaneView:
    """Geometry of one camera looking at one plane at one pose (computed once, reused per frame).

    screen_xy : (H, W, 2) float64, true plane coordinates of each pixel's central ray, texture
        pixels (x = i is the centre of texture column i); NaN where the ray misses the active area.
    sample_xy : (S, H, W, 2) float64, the S sub-pixel sampling positions that are averaged to
        integrate over the pixel's area (S = 1: the centre ray only).
    """

    plane: Plane
    camera_from_plane: np.ndarray
    screen_xy: np.ndarray
    sample_xy: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(H, W) bool: pixels whose central ray meets the plane's active area."""
        return np.isfinite(self.screen_xy[..., 0])

    def reprojection_error_px(self, camera: CameraModel) -> np.ndarray:
        """(N,) |camera.project(hit point) - pixel| over the N pixels that see the plane: a
        self-check of the ray tracing against the model's projection (~1e-12 px when consistent)."""
        hit = self.hit
        uv = camera.pixel_grid().reshape(hit.shape + (2,))[hit]
        if not self.plane.is_ideal:
            raise ValueError(f"plane {self.plane.name!r} has glass or bow: its pixels are not where a ray meets z = 0")
        xy = self.screen_xy[hit]
        plane_pts = np.column_stack([xy * np.array(self.plane.pitch_xy), np.zeros(len(xy))])
        return np.linalg.norm(camera.project(transform_points(self.camera_from_plane, plane_pts)) - uv, axis=1)

    def sample(self, texture: np.ndarray, background: float = 0.0, emitter_offset_px: float = 0.0) -> np.ndarray:
        """Bilinearly sample ``texture`` (h, w) (plane resolution), averaged over each pixel's
        sub-samples; (H, W) float32. Sub-samples that miss the plane see ``background``.

        ``emitter_offset_px``: the x offset of the emitters seen (a colour of an RGB-stripe
        panel, :func:`rigs.screens.subpixel_offset_px`): the light at texture x comes from the
        column at ``x - offset``.
        """
        w, h = self.plane.resolution
        texture = np.asarray(texture, dtype=np.float32)
        if texture.shape != (h, w):
            raise ValueError(f"texture must be {(h, w)} for plane {self.plane.name!r}, got {texture.shape}")
        if emitter_offset_px:
            shift = np.array([emitter_offset_px, 0.0])
            taps = [_bilinear_taps(xy - shift, w, h) for xy in self.sample_xy]
        else:
            if not hasattr(self, "_taps"):
                object.__setattr__(self, "_taps", [_bilinear_taps(xy, w, h) for xy in self.sample_xy])
            taps = self._taps
        flat = texture.ravel()
        out = np.zeros(self.screen_xy.shape[:2], dtype=np.float32)
        for i00, fx, fy, hit in taps:
            top = flat[i00] * (1 - fx) + flat[i00 + 1] * fx
            bottom = flat[i00 + w] * (1 - fx) + flat[i00 + w + 1] * fx
            part = np.full(out.shape, background, dtype=np.float32)
            part[hit] = top * (1 - fy) + bottom * fy
            out += part
        return out / np.float32(len(taps))


def _bilinear_taps(xy: np.ndarray, w: int, h: int):
    hit = np.isfinite(xy[..., 0])
    x = xy[..., 0][hit]
    y = xy[..., 1][hit]
    x0 = np.clip(np.floor(x), 0, w - 2)
    y0 = np.clip(np.floor(y), 0, h - 2)
    fx = np.clip(x - x0, 0, 1).astype(np.float32)
    fy = np.clip(y - y0, 0, 1).astype(np.float32)
    i00 = (y0 * w + x0).astype(np.int64)
    return i00, fx, fy, hit


@dataclass(frozen=True)
class PixelRays:
    """Rays of every pixel of a camera, computed once and reused for every pose.

    centre : (origins, directions), each (H, W, 3), camera frame (mm, unit vectors) - the ray
        through each pixel centre
    samples : (origins, directions), each (S, H, W, 3) - the S = k x k rays spread over each
        pixel's area that are averaged when rendering (S = 1: the centre ray)
    """

    image_size: tuple[int, int]
    centre: tuple[np.ndarray, np.ndarray]
    samples: tuple[np.ndarray, np.ndarray]


def pixel_rays(camera: CameraModel, supersample: int = 1) -> PixelRays:
    """The rays of every pixel of ``camera``; ``supersample`` k > 1 adds k x k rays per pixel area."""
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    w, h = camera.image_size

    def grid(du: float, dv: float):
        uu, vv = np.meshgrid(np.arange(w, dtype=float) + du, np.arange(h, dtype=float) + dv)
        o, d = camera.pixel_to_ray(np.column_stack([uu.ravel(), vv.ravel()]))
        return o.reshape(h, w, 3), d.reshape(h, w, 3)

    centre = grid(0.0, 0.0)
    if supersample == 1:
        return PixelRays((w, h), centre, (centre[0][None], centre[1][None]))
    steps = (np.arange(supersample) + 0.5) / supersample - 0.5
    subs = [grid(du, dv) for dv in steps for du in steps]
    return PixelRays((w, h), centre, (np.stack([o for o, _ in subs]), np.stack([d for _, d in subs])))


def _intersect(origins: np.ndarray, directions: np.ndarray, plane_from_camera: np.ndarray, plane: Plane,
               rows_per_chunk: int = 256) -> np.ndarray:
    """(H, W, 2) texture coordinates (pixels) of the emitters rays (H, W, 3) see, through the
    plane's cover glass and onto its bowed surface (:mod:`rigs.screen_optics`); NaN where they miss."""
    h, w = origins.shape[:2]
    xy = np.full((h, w, 2), np.nan)
    x_max = plane.resolution[0] - 0.5
    y_max = plane.resolution[1] - 0.5
    for r0 in range(0, h, rows_per_chunk):
        o = transform_points(plane_from_camera, origins[r0 : r0 + rows_per_chunk].reshape(-1, 3))
        d = rotate_vectors(plane_from_camera, directions[r0 : r0 + rows_per_chunk].reshape(-1, 3))
        with np.errstate(divide="ignore", invalid="ignore"):
            p = trace_to_emitter(o, d, pitch_mm=plane.pitch_xy, **plane.optics())
            ok = (p[:, 0] >= -0.5) & (p[:, 0] <= x_max) & (p[:, 1] >= -0.5) & (p[:, 1] <= y_max)
        p[~ok] = np.nan
        xy[r0 : r0 + rows_per_chunk] = p.reshape(-1, w, 2)
    return xy


def view_plane(camera: CameraModel | PixelRays, camera_from_plane, plane: Plane, *, supersample: int = 1) -> PlaneView:
    """Intersect every pixel's ray with ``plane`` posed at ``camera_from_plane`` (4, 4) mm.

    ``camera`` is a camera model or its :func:`pixel_rays` (pass those when rendering many poses:
    the rays are then computed once). ``supersample`` k > 1 (camera models only; for
    :class:`PixelRays` it was chosen when they were made) traces k x k rays over each pixel's
    area, so that sharp edges (printed targets, board corners) are integrated as a real pixel
    does, not aliased.
    """
    rays = camera if isinstance(camera, PixelRays) else pixel_rays(camera, supersample)
    T = np.asarray(camera_from_plane, dtype=float)
    plane_from_camera = invert(T)
    centre = _intersect(*rays.centre, plane_from_camera, plane)
    if rays.samples[0].shape[0] == 1:
        return PlaneView(plane, T, centre, centre[None])
    subs = [_intersect(o, d, plane_from_camera, plane) for o, d in zip(*rays.samples)]
    return PlaneView(plane, T, centre, np.stack(subs))


def texture_luminance(values, plane: Plane, max_value: float | None = None) -> np.ndarray:
    """Relative luminance (h, w) float32 of displayed/printed ``values`` through the plane's gamma.

    ``max_value`` defaults to the dtype's maximum for integer images and 1.0 for floats.
    """
    values = np.asarray(values)
    if max_value is None:
        max_value = float(np.iinfo(values.dtype).max) if np.issubdtype(values.dtype, np.integer) else 1.0
    if values.dtype in (np.uint8, np.uint16):  # look-up table: one power per possible value
        codes = np.arange(np.iinfo(values.dtype).max + 1, dtype=np.float64)
        v = np.clip(codes / max_value, 0, 1)
        lut = (plane.black + (1 - plane.black) * v**plane.gamma).astype(np.float32)
        return lut[values]
    v = np.clip(values.astype(np.float32) / np.float32(max_value), 0, 1)
    return (plane.black + (1 - plane.black) * v**plane.gamma).astype(np.float32)


@dataclass(frozen=True, kw_only=True)
class Sensor:
    """Image formation on the sensor.

    exposure : electrons at luminance 1 in the image centre, as a fraction of ``full_well_e``
    full_well_e : electrons at the top of the ADC range
    read_noise_e : Gaussian read noise, electrons RMS
    bit_depth : ADC bits; values are returned as uint16 in [0, 2**bit_depth - 1]
    black_level_dn : offset added before quantisation, DN
    vignetting : relative loss of light at the image corner (quadratic in radius)
    blur_sigma_px : Gaussian optical blur, pixels (0 = none)
    defocus_radius_px : radius of a pillbox (disk) defocus PSF, pixels (0 = none): the blur of a
        lens focused elsewhere (geometric optics; area-weighted at the rim), applied after the
        Gaussian
    noise : False renders the noise-free expected image (still quantised)
    """

    exposure: float = 0.8
    full_well_e: float = 10000.0
    read_noise_e: float = 3.0
    bit_depth: int = 12
    black_level_dn: float = 0.0
    vignetting: float = 0.3
    blur_sigma_px: float = 0.0
    defocus_radius_px: float = 0.0
    noise: bool = True

    @property
    def max_dn(self) -> int:
        return 2**self.bit_depth - 1

    def electrons(self, luminance: np.ndarray) -> np.ndarray:
        """Expected electrons (H, W) float32 for relative luminance (H, W) (before noise)."""
        h, w = luminance.shape
        yy, xx = np.ogrid[:h, :w]
        r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
        gain = (self.exposure * self.full_well_e * (1 - self.vignetting * r2)).astype(np.float32)
        img = luminance.astype(np.float32) * gain
        if self.blur_sigma_px > 0:
            import cv2

            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
        if self.defocus_radius_px > 0:
            import cv2

            img = cv2.filter2D(img, -1, disk_kernel(self.defocus_radius_px), borderType=cv2.BORDER_REFLECT)
        return img

    def capture(self, luminance: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Digital image (H, W) uint16 of a relative-luminance image (H, W)."""
        e = self.electrons(luminance)
        if self.noise:
            rng = np.random.default_rng() if rng is None else rng
            e = _shot_noise(np.maximum(e, 0), rng)
            e += rng.standard_normal(e.shape, dtype=np.float32) * np.float32(self.read_noise_e)
        dn = e * np.float32(self.max_dn / self.full_well_e) + np.float32(self.black_level_dn)
        return np.clip(np.rint(dn), 0, self.max_dn).astype(np.uint16)

    def sigma_dn(self, dn: np.ndarray) -> np.ndarray:
        """Noise standard deviation (DN) expected at mean level ``dn`` (DN above black)."""
        k = self.max_dn / self.full_well_e
        return np.sqrt(np.maximum(dn, 0) * k + (self.read_noise_e * k) ** 2 + 1 / 12)


def disk_kernel(radius_px: float, oversample: int = 8) -> np.ndarray:
    """Pillbox PSF of ``radius_px`` pixels (2r+1 square, float32, sums to 1): each tap is the
    fraction of its pixel's area inside the disk (``oversample``^2 samples per pixel)."""
    if not radius_px > 0:
        raise ValueError(f"defocus radius must be > 0 px, got {radius_px}")
    n = int(np.ceil(radius_px + 0.5))
    s = (np.arange(oversample) + 0.5) / oversample - 0.5
    c = np.arange(-n, n + 1, dtype=float)
    x = (c[:, None] + s[None, :]).ravel()
    inside = (x[:, None] ** 2 + x[None, :] ** 2) <= radius_px**2
    k = inside.reshape(2 * n + 1, oversample, 2 * n + 1, oversample).mean(axis=(1, 3))
    return (k / k.sum()).astype(np.float32)


def _shot_noise(e: np.ndarray, rng: np.random.Generator, exact_below: float = 200.0) -> np.ndarray:
    """Poisson-distributed electrons of mean ``e``: exact below ``exact_below`` electrons, the
    Gaussian limit N(e, e) above it (indistinguishable there, and 4x faster)."""
    out = e + np.sqrt(e) * rng.standard_normal(e.shape, dtype=np.float32)
    low = e < exact_below
    if low.any():
        out[low] = rng.poisson(e[low])
    return out


def render(view: PlaneView, values, sensor: Sensor, rng=None, background: float = 0.02, channel: str | None = None
           ) -> np.ndarray:
    """What the camera records (H, W) uint16 when the plane shows ``values`` (h, w).

    ``channel`` ("r", "g", "b"): what that colour's photosites record of the plane's sub-pixel
    layout (``Plane.subpixels``; None or "none": the pixel centres)."""
    offset = 0.0
    if channel is not None:
        from .screens import subpixel_offset_px

        offset = subpixel_offset_px(view.plane.subpixels, tuple(float(c == channel) for c in "rgb"))
    return sensor.capture(view.sample(texture_luminance(values, view.plane), background, offset), rng)


def stage_poses(
    plane: Plane,
    distances_mm,
    *,
    tilt_deg=(2.0, -3.0, 1.0),
    rail_direction=(0.01, -0.02, 1.0),
    offset_mm=(0.0, 0.0),
) -> list[np.ndarray]:
    """``camera_from_plane`` (4, 4) for a camera moved along a linear rail in front of a plane.

    The plane's centre lies near the optical axis at each distance (mm along the rail), tilted by
    the rotation vector ``tilt_deg`` (degrees); the rail direction is slightly off the optical
    axis, as on a real stage. ``offset_mm`` shifts the plane centre sideways (x, y) in the camera frame.
    """
    R = rotvec_to_matrix(np.deg2rad(np.asarray(tilt_deg, dtype=float)))
    c = np.array([*plane.centre_mm, 0.0])
    rail = np.asarray(rail_direction, dtype=float)
    rail /= rail[2]
    poses = []
    for dist in np.asarray(distances_mm, dtype=float):
        centre_in_camera = np.array([offset_mm[0], offset_mm[1], 0.0]) + rail * dist
        poses.append(make_transform(R, centre_in_camera - R @ c))
    return poses

