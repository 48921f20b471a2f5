"""Simulated scenes of the three robot-cell examples, with their ground truth.

* :func:`wire_scene` / :func:`render_wire`: a grey wire (a tube of known radius along a smooth
  3D curve, cut square at its end, a printed label wrapped around it) held in front of a white
  panel, seen by one pinhole camera at several robot poses. Each pixel integrates k x k
  sub-samples (anti-aliased silhouette); the wire is shaded as a Lambertian cylinder lit from the
  camera; the panel carries a linear intensity gradient, the wire's soft shadow and a broad
  shadow band; a :class:`rigs.simulate.Sensor` adds vignetting, blur, shot and read noise.
* :func:`conductor_scene` / :func:`conductor_mask`: a straight overhead conductor (a cylinder)
  over a binocular camera, rendered as the segmentation masks a network would give, with
  boundary noise, holes and false-positive blobs.
* :func:`harness_scene`: a harness segment in the bin of the Pi HQ rig, as 4 keypoints along
  it (keypoint 0 at the connector), and their detections per camera with pixel noise; one camera
  is sometimes wrong.

Frames: camera frames are x right, y down, z forward (docs/CONVENTIONS.md); lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rigs import PinholeCamera, Rig, invert, make_transform, rotvec_to_matrix, transform_points
from rigs.simulate import Sensor
from triangulate import LABEL_POSITIONS

__all__ = ["WireScene", "wire_scene", "render_wire", "ConductorScene", "conductor_scene", "conductor_mask",
           "HarnessScene", "harness_scene", "pi_hq_pinhole"]


def pi_hq_pinhole(scale: float) -> PinholeCamera:
    """The Raspberry Pi HQ camera with its 6 mm lens as an ideal pinhole (K of the shipped rig's
    cam0, no distortion), resampled by ``scale`` (0.25 -> 1014 x 760 pixels)."""
    return PinholeCamera((4056, 3040), [[3882.0, 0.0, 2027.5], [0.0, 3882.0, 1519.5], [0.0, 0.0, 1.0]]).scaled(scale)


# ----------------------------------------------------------------------------------------------
# wire insertion


#: Angle of the label's centre around the wire, from the direction facing the camera towards
#: image-up, per label position (triangulate.LABEL_POSITIONS gives the same normals).
_LABEL_ANGLE = {"centred": 0.0, "top": np.pi / 2, "bottom": -np.pi / 2, "none": np.pi}


@dataclass(frozen=True)
class WireScene:
    """A wire in front of a panel and the robot poses of the camera.

    camera : the camera model
    base_from_camera : (P, 4, 4) mm, camera poses; pose 1 is ``baseline_mm`` along camera 0's
        image vertical (+y); further poses lie on the same line
    centreline : (K, 3) mm, the wire's axis in camera-0's frame, from outside the left image
        edge to the cut end (last row)
    radius_mm, label, label_span_mm : the tube radius, label position (a key of
        triangulate.LABEL_POSITIONS), and the label's extent along the wire (mm from the end)
    baseline_mm : the robot's move between poses 0 and 1, mm
    gradient, shadow, band : strengths of the panel gradient, the wire's shadow and the band shadow
    """

    camera: PinholeCamera
    base_from_camera: np.ndarray
    centreline: np.ndarray
    radius_mm: float
    label: str
    label_span_mm: tuple[float, float]
    baseline_mm: float
    gradient: float = 0.3
    shadow: float = 0.25
    band: float = 0.3
    text_seed: int = 0

    @property
    def end_point(self) -> np.ndarray:
        """(3,) mm, camera-0 frame: the end of the axis."""
        return self.centreline[-1]

    @property
    def end_tangent(self) -> np.ndarray:
        """(3,) unit tangent at the end, camera-0 frame, pointing out of the wire."""
        d = self.centreline[-1] - self.centreline[-2]
        return d / np.linalg.norm(d)

    def camera_from_camera0(self, k: int) -> np.ndarray:
        """(4, 4) mm: camera pose k from pose 0."""
        return invert(self.base_from_camera[k]) @ self.base_from_camera[0]


def wire_scene(rng: np.random.Generator, *, scale: float = 0.25, label: str | None = None, baseline_mm: float = 70.0,
               n_poses: int = 3, gradient: float = 0.3, shadow: float = 0.25, band: float = 0.3) -> WireScene:
    """A random wire entering from the left edge, roughly horizontal, its end at 200-260 mm
    (``label`` None: a random one of the four positions). Poses: 0, ``baseline_mm`` and (for
    ``n_poses`` = 3) half of it along camera 0's +y."""
    cam = pi_hq_pinhole(scale)
    (w, h), f, cx, cy = cam.image_size, cam.K[0, 0], cam.K[0, 2], cam.K[1, 2]
    label = label or str(rng.choice(sorted(LABEL_POSITIONS)))
    if label not in LABEL_POSITIONS:
        raise ValueError(f"label must be one of {sorted(LABEL_POSITIONS)}, got {label!r}")
    z_end = rng.uniform(220.0, 260.0)
    x_end = (rng.uniform(0.55, 0.65) * w - cx) / f * z_end
    y_end = (rng.uniform(0.68, 0.74) * h - cy) / f * z_end
    x_left = (-0.05 * w - cx) / f * (z_end + 60)  # outside the left edge even for the farthest part
    x = np.linspace(x_left, x_end, 3000)
    a = x - x_end
    slope_y, curv_y = rng.uniform(-0.06, 0.06), rng.uniform(-1.5e-4, 1.5e-4)
    slope_z, curv_z = rng.uniform(-0.15, 0.15), rng.uniform(-2e-4, 2e-4)
    centre = np.column_stack([x, y_end + slope_y * a + curv_y * a**2, z_end + slope_z * a + curv_z * a**2])
    # base: the robot base; camera 0 looks along base +y, image down = base -z
    base_from_camera0 = make_transform(np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]), [0.0, -300.0, 500.0])
    steps = [0.0, baseline_mm, baseline_mm / 2][:n_poses]
    poses = np.stack([base_from_camera0 @ make_transform(np.eye(3), [0.0, s, 0.0]) for s in steps])
    return WireScene(cam, poses, centre, 1.25, label, (12.0, 40.0), baseline_mm, gradient=gradient, shadow=shadow,
                     band=band, text_seed=int(rng.integers(1 << 31)))


def _smooth(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def render_wire(scene: WireScene, pose: int, rng: np.random.Generator, *, sensor: Sensor = Sensor(exposure=0.75, vignetting=0.1, blur_sigma_px=0.5),
                supersample: int = 3, wire: bool = True) -> np.ndarray:
    """The image (H, W) uint16 (``sensor.bit_depth`` bits) camera pose ``pose`` records
    (``wire=False``: the bare panel, for the negative case)."""
    cam = scene.camera
    (w, h), f = cam.image_size, cam.K[0, 0]
    P = transform_points(scene.camera_from_camera0(pose), scene.centreline)
    uv = cam.project(P)
    if not np.isfinite(uv).all() or np.any(np.diff(uv[:, 0]) <= 0):
        raise ValueError("wire scene: the wire's axis must project left to right across the image")
    arc_from_end = np.concatenate([np.cumsum(np.linalg.norm(np.diff(P[::-1], axis=0), axis=1))[::-1], [0.0]])
    u_end = uv[-1, 0]
    steps = (np.arange(supersample) + 0.5) / supersample - 0.5
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    text = np.random.default_rng(scene.text_seed).random((512, 16)) < 0.45  # label print: cells along x around
    theta = _LABEL_ANGLE[scene.label]
    out = np.zeros((h, w), dtype=np.float32)
    for dv in steps:
        for du in steps:
            us, vs = jj + np.float32(du), ii + np.float32(dv)
            g = 1 + scene.gradient * ((us / w - 0.5) * 0.8 + (vs / h - 0.5) * 0.6)
            # a broad soft shadow band across the panel (cast by the arm), the same light on the wire
            band = 1 - scene.band * _smooth(1.0 - np.abs((us - 0.45 * w) + 0.8 * (vs - 0.5 * h)) / (0.12 * w))
            img = (0.85 * g * band).astype(np.float32)
            if wire:
                vc = np.interp(us, uv[:, 0], uv[:, 1]).astype(np.float32)
                zc = np.interp(us, uv[:, 0], P[:, 2])
                slope = np.interp(us, uv[:, 0], np.gradient(uv[:, 1], uv[:, 0]))
                r_px = (f * scene.radius_mm / zc).astype(np.float32)
                s = (vs - vc) / np.sqrt(1 + slope**2) / r_px  # signed offset across the wire, -1 top .. 1 bottom
                # the wire's shadow on the panel: below and right of the wire, soft
                sh_u = us - 1.5 * r_px
                s_sh = (vs - 2.5 * 2 * r_px - np.interp(sh_u, uv[:, 0], uv[:, 1])) / (1.4 * r_px)
                sh = _smooth(1.6 - np.abs(s_sh)) * (sh_u <= u_end)
                img *= 1 - scene.shadow * sh
                inside = (np.abs(s) < 1) & (us <= u_end)
                cosphi = np.sqrt(np.clip(1 - s[inside] ** 2, 0, 1))
                phi = np.arcsin(np.clip(-s[inside], -1, 1))  # angle from facing the camera towards image-up
                arc = np.interp(us[inside], uv[:, 0], arc_from_end)
                d = np.angle(np.exp(1j * (phi - theta)))
                on_label = (np.abs(d) < np.deg2rad(70)) & (arc >= scene.label_span_mm[0]) & (arc <= scene.label_span_mm[1])
                cell = text[(arc / 0.9).astype(int) % 512, ((d + np.pi) / 0.35).astype(int) % 16]
                albedo = np.where(on_label, np.where(cell & (np.abs(d) < np.deg2rad(50)), 0.25, 0.55), 0.35)
                img[inside] = (albedo * (0.3 + 0.7 * cosphi) * (g * band)[inside]).astype(np.float32)
            out += img
    return sensor.capture(out / np.float32(len(steps) ** 2), rng)


# ----------------------------------------------------------------------------------------------
# live line


@dataclass(frozen=True)
class ConductorScene:
    """A straight conductor over a parallel binocular camera.

    camera : both cameras' model; baseline_mm : camera 2 sits at (b, 0, 0) in camera 1
    point, direction : (3,) mm and unit, the conductor's axis in camera 1 (point = the foot of the
        perpendicular from camera 1's centre); radius_mm, half_length_mm : its size
    camera_from_marker : (4, 4) mm, the lead-wire clamp with the four marker points (camera 1)
    marker_points : (4, 3) mm in the clamp frame (a 200 x 120 mm rectangle)
    """

    camera: PinholeCamera
    baseline_mm: float
    point: np.ndarray
    direction: np.ndarray
    radius_mm: float
    half_length_mm: float
    camera_from_marker: np.ndarray
    marker_points: np.ndarray = field(default_factory=lambda: np.array(
        [[-100.0, -60.0, 0.0], [100.0, -60.0, 0.0], [100.0, 60.0, 0.0], [-100.0, 60.0, 0.0]]))

    @property
    def camera1_from_camera2(self) -> np.ndarray:
        return make_transform(np.eye(3), [self.baseline_mm, 0.0, 0.0])


def conductor_scene(rng: np.random.Generator, *, scale: float = 0.25, baseline_mm: float = 120.0,
                    rotvec_deg=(63.21, 0.0, 15.02), distance_mm: float = 1500.0) -> ConductorScene:
    """The conductor's direction is ``R(rotvec) @ y`` (the rotation that makes the camera's y axis
    parallel to it, jittered by up to 3 degrees), at ``distance_mm`` (+-10 %) from camera 1."""
    cam = pi_hq_pinhole(scale)
    rv = np.deg2rad(np.asarray(rotvec_deg, dtype=float) + rng.uniform(-3, 3, 3) * [1, 0, 1])
    d = rotvec_to_matrix(rv) @ np.array([0.0, 1.0, 0.0])
    z = np.array([0.0, 0.0, 1.0])
    n = z - np.dot(z, d) * d  # towards the conductor from camera 1, orthogonal to it
    n /= np.linalg.norm(n)
    point = distance_mm * rng.uniform(0.9, 1.1) * n
    # the clamp: 550-700 mm in front of camera 1, facing it, slightly turned
    R = rotvec_to_matrix(np.deg2rad(rng.uniform(-20, 20, 3)))
    camera_from_marker = make_transform(R, [rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(550, 700)])
    return ConductorScene(cam, baseline_mm, point, d, 12.5, 6000.0, camera_from_marker)


def conductor_mask(scene: ConductorScene, camera: int, rng: np.random.Generator, *, noise: bool = True) -> np.ndarray:
    """(H, W) bool segmentation mask of the conductor in camera 0 (left) or 1 (right).

    A pixel is set when its central ray passes within the radius of the axis segment. With
    ``noise``: pixels within 0.7 px of the silhouette flip with probability 1/2, 5 % of the mask
    is dropped, 0.05 % of all pixels are set at random, and 4-8 false-positive blobs (ellipses of
    4-20 px) are added.
    """
    cam = scene.camera
    w, h = cam.image_size
    origin = np.array([camera * scene.baseline_mm, 0.0, 0.0])
    _, r = cam.pixel_to_ray(cam.pixel_grid())  # rays from this camera's centre (same orientation)
    p0 = scene.point - origin
    d = scene.direction
    # closest approach between the ray t r and the line p0 + s d
    rd = r @ d
    rp = r @ p0
    dp = float(d @ p0)
    denom = 1 - rd**2
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (rp - rd * dp) / denom
        s = (rd * rp - dp) / denom
    dist = np.linalg.norm(t[:, None] * r - (p0 + s[:, None] * d), axis=1)
    ok = (t > 0) & (np.abs(s) <= scene.half_length_mm)
    mask = (ok & (dist <= scene.radius_mm)).reshape(h, w)
    if not noise:
        return mask
    px_mm = np.where(t > 0, t / cam.K[0, 0], np.inf).reshape(h, w)  # one pixel's footprint at the axis
    near = ok.reshape(h, w) & (np.abs(dist.reshape(h, w) - scene.radius_mm) < 0.7 * px_mm)
    mask ^= near & (rng.random((h, w)) < 0.5)
    mask &= ~(rng.random((h, w)) < 0.05)
    mask |= rng.random((h, w)) < 0.0005
    yy, xx = np.mgrid[:h, :w]
    for _ in range(int(rng.integers(4, 9))):
        c = rng.uniform([0, 0], [w, h])
        a, b = rng.uniform(4, 20, 2)
        ang = rng.uniform(0, np.pi)
        du, dv = xx - c[0], yy - c[1]
        x1, y1 = du * np.cos(ang) + dv * np.sin(ang), -du * np.sin(ang) + dv * np.cos(ang)
        mask |= (x1 / a) ** 2 + (y1 / b) ** 2 <= 1
    return mask


# ----------------------------------------------------------------------------------------------
# harness grasp


@dataclass(frozen=True)
class HarnessScene:
    """One bin configuration: keypoints (4, 3) mm in the rig frame (0 = the connector point),
    detections {camera: uv (4, 2)}, and which camera's detection is wrong (None: all right)."""

    keypoints: np.ndarray
    detections: dict
    wrong_camera: str | None


def harness_scene(rig: Rig, rng: np.random.Generator, *, sigma_px: float = 0.5, p_wrong: float = 0.3,
                  wrong_px=(10.0, 30.0)) -> HarnessScene:
    """A harness segment lying in the 400 x 300 mm bin (rig frame z up, floor at z = 0): the
    connector point 10-40 mm above the floor, the first segment 15-60 mm long (some grasps come
    too close to the connector), two more of 40-60 mm bending by up to 30 degrees. Every camera
    detects the keypoints with Gaussian noise ``sigma_px``; with probability ``p_wrong`` one
    camera's detections are all off by ``wrong_px`` pixels in a common direction (its detector
    found another segment), plus the noise."""
    for _ in range(100):
        c = np.array([rng.uniform(-120, 120), rng.uniform(-80, 80), rng.uniform(10, 40)])
        yaw = rng.uniform(-np.pi, np.pi)
        pts = [c]
        for k, length in enumerate([rng.uniform(15, 60), rng.uniform(40, 60), rng.uniform(40, 60)]):
            yaw += 0.0 if k == 0 else rng.uniform(-0.5, 0.5)
            z = np.clip(pts[-1][2] + rng.uniform(-8, 8), 3, 50)
            step = np.array([np.cos(yaw), np.sin(yaw), 0.0]) * np.sqrt(max(length**2 - (z - pts[-1][2]) ** 2, 1.0))
            pts.append(np.array([pts[-1][0] + step[0], pts[-1][1] + step[1], z]))
        K = np.array(pts)
        if np.all(np.abs(K[:, 0]) < 190) and np.all(np.abs(K[:, 1]) < 140):
            break
    det = {}
    for name in rig.names:
        uv = rig.project(name, K)
        if not np.isfinite(uv).all() or not rig[name].model.in_image(uv).all():
            raise ValueError(f"harness scene: camera {name} does not see every keypoint")
        det[name] = uv + rng.normal(0, sigma_px, uv.shape)
    wrong = None
    if rng.random() < p_wrong:
        wrong = str(rng.choice(rig.names))
        ang = rng.uniform(0, 2 * np.pi)
        det[wrong] = det[wrong] + rng.uniform(*wrong_px) * np.array([np.cos(ang), np.sin(ang)])
    return HarnessScene(K, det, wrong)
