"""Held-out-style renders of a printed ArUco grid, independent of ``rigs.simulate`` and
``rigs.target.render_target`` (a second source of truth for the detector).

The board is drawn with OpenCV's own marker images on a fine texture (``TEXELS_PER_MM``); every
camera pixel is rendered 3 x 3 supersampled: each sub-pixel is undistorted with OpenCV's
iterative ``undistortPoints`` (200 iterations, 1e-12) (the OpenCV radial model, k1 = -0.2), mapped through the board's
homography into the texture and sampled by ``cv2.remap``; the sub-pixel image is blurred
(sigma 0.6 camera pixels), averaged 3 x 3, and quantised to 8 bits with noise. Truth comes from
``cv2.projectPoints`` of the board's corners (OpenCV pixel convention: centres at integers).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

TEXELS_PER_MM = 6.0
SS = 3  # supersampling per axis


@dataclass(frozen=True)
class HeldoutCamera:
    size: tuple[int, int] = (1024, 768)
    K: np.ndarray = field(default_factory=lambda: np.array([[760.0, 0, 515.0], [0, 760.0, 380.0], [0, 0, 1]]))
    dist: np.ndarray = field(default_factory=lambda: np.array([-0.2, 0.0, 0.0, 0.0, 0.0]))


def board_texture(dictionary: str, markers=(4, 3), marker_mm=40.0, separation_mm=10.0, first_id=0, margin_mm=15.0):
    """(texture float32 in [0, 1], texel_from_board (3, 3)): board mm (x, y) -> texture pixel (centres at integers)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cols, rows = markers
    s = TEXELS_PER_MM
    w = int(round((cols * marker_mm + (cols - 1) * separation_mm + 2 * margin_mm) * s))
    h = int(round((rows * marker_mm + (rows - 1) * separation_mm + 2 * margin_mm) * s))
    tex = np.ones((h, w), np.float32)
    m = int(round(marker_mm * s))
    for r in range(rows):
        for c in range(cols):
            img = cv2.aruco.generateImageMarker(d, first_id + r * cols + c, m, borderBits=1)
            x0 = int(round((margin_mm + c * (marker_mm + separation_mm)) * s))
            y0 = int(round((margin_mm + r * (marker_mm + separation_mm)) * s))
            tex[y0:y0 + m, x0:x0 + m] = img / 255.0
    # texture pixel i covers [i, i + 1) / s mm from the sheet edge: centre i <-> (i + 0.5) / s
    texel_from_board = np.array([[s, 0, margin_mm * s - 0.5], [0, s, margin_mm * s - 0.5], [0, 0, 1]])
    return tex, texel_from_board


def board_corners(markers=(4, 3), marker_mm=40.0, separation_mm=10.0) -> np.ndarray:
    """(M, 4, 3) mm: TL, TR, BR, BL of every marker, row-major (OpenCV GridBoard frame)."""
    cols, rows = markers
    out = []
    for r in range(rows):
        for c in range(cols):
            x, y = c * (marker_mm + separation_mm), r * (marker_mm + separation_mm)
            out.append([[x, y, 0], [x + marker_mm, y, 0], [x + marker_mm, y + marker_mm, 0], [x, y + marker_mm, 0]])
    return np.array(out, float)


class Renderer:
    def __init__(self, camera: HeldoutCamera = HeldoutCamera(), dictionary: str = "DICT_4X4_50", **board):
        self.camera = camera
        self.board = dict(markers=(4, 3), marker_mm=40.0, separation_mm=10.0) | board
        self.texture, self.texel_from_board = board_texture(dictionary, **self.board)
        w, h = camera.size
        # sub-pixel centres: camera pixel u covers [u - 0.5, u + 0.5]; sub-pixel k at u + (k - 1) / 3
        sub = (np.arange(SS) - (SS - 1) / 2) / SS
        uu = (np.arange(w)[:, None] + sub[None, :]).ravel()
        vv = (np.arange(h)[:, None] + sub[None, :]).ravel()
        U, V = np.meshgrid(uu, vv)
        pts = np.column_stack([U.ravel(), V.ravel()]).astype(np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        xy = cv2.undistortPoints(pts, camera.K, camera.dist, None, None, None, crit).reshape(-1, 2)
        self.xy = np.column_stack([xy, np.ones(len(xy))])  # ideal normalised rays
        self.shape = (len(vv), len(uu))

    def truth(self, camera_from_board) -> np.ndarray:
        """(M * 4, 2) pixels of every marker corner."""
        P = board_corners(**self.board).reshape(-1, 3)
        R, t = camera_from_board[:3, :3], camera_from_board[:3, 3]
        uv, _ = cv2.projectPoints(P, cv2.Rodrigues(R)[0], t, self.camera.K, self.camera.dist)
        return uv.reshape(-1, 2)

    def render(self, camera_from_board, rng, *, blur_px=0.6, white=215.0, black=18.0, background=70.0, noise=1.5):
        R, t = camera_from_board[:3, :3], camera_from_board[:3, 3]
        H = np.column_stack([R[:, 0], R[:, 1], t])  # board (x, y, 1) mm -> normalised ray
        tex_from_ray = self.texel_from_board @ np.linalg.inv(H)
        q = self.xy @ tex_from_ray.T
        front = q[:, 2] > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            mx = np.where(front, q[:, 0] / q[:, 2], -1e6).astype(np.float32).reshape(self.shape)
            my = np.where(front, q[:, 1] / q[:, 2], -1e6).astype(np.float32).reshape(self.shape)
        # board seen from behind is not visible
        if (R[:, 2] @ t) < 0:
            raise ValueError("board faces away from the camera")
        refl = cv2.remap(self.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        img = np.where(refl < 0, background, black + (white - black) * refl).astype(np.float32)
        img = cv2.GaussianBlur(img, (0, 0), blur_px * SS)
        h, w = self.shape[0] // SS, self.shape[1] // SS
        img = img.reshape(h, SS, w, SS).mean(axis=(1, 3))
        img = img + rng.normal(0, noise, img.shape) + rng.normal(0, 1, img.shape) * np.sqrt(np.maximum(img, 0) / 60.0)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def pose_at(camera: HeldoutCamera, rng, *, view_deg: float, distance_mm: float, board_size_mm=(190.0, 140.0),
            field: float = 0.55) -> np.ndarray:
    """``camera_from_board``: the board centre at ``distance_mm`` along a random ray within ``field`` of
    the half image, its normal ``view_deg`` from the line of sight, rolled at random."""
    w, h = camera.size
    uv = np.array([[(w - 1) / 2 * (1 + field * rng.uniform(-1, 1)), (h - 1) / 2 * (1 + field * rng.uniform(-1, 1))]])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    xy = cv2.undistortPoints(uv.reshape(1, 1, 2), camera.K, camera.dist, None, None, None, crit).ravel()
    sight = np.array([xy[0], xy[1], 1.0])
    sight /= np.linalg.norm(sight)
    centre = sight * distance_mm
    # board z (into the board) starts along the line of sight, tilted by view_deg about a random axis
    a = rng.normal(size=3)
    a -= a @ sight * sight
    a /= np.linalg.norm(a)
    tilt = cv2.Rodrigues(a * np.deg2rad(view_deg))[0]
    z = tilt @ sight
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    roll = rng.uniform(-np.pi, np.pi)
    Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
    R = np.column_stack([x, y, z]) @ Rz
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ np.array([board_size_mm[0] / 2, board_size_mm[1] / 2, 0.0])
    return T


def heldout_views(rng, n_regular: int = 16, grazing_deg=(62.0, 70.0, 78.0), camera: HeldoutCamera = HeldoutCamera()):
    """``camera_from_board`` poses: ``n_regular`` views up to 55 degrees off axis and a few grazing ones,
    markers of 40 mm at 600-700 mm; every corner inside the image by 10 px."""
    r = Renderer.__new__(Renderer)
    r.camera, r.board = camera, dict(markers=(4, 3), marker_mm=40.0, separation_mm=10.0)
    angles = list(np.linspace(0, 55, n_regular)) + list(grazing_deg)
    poses = []
    for ang in angles:
        for _ in range(500):
            T = pose_at(camera, rng, view_deg=float(ang), distance_mm=rng.uniform(600, 700))
            uv = r.truth(T)
            w, h = camera.size
            if (uv > 10).all() and (uv[:, 0] < w - 11).all() and (uv[:, 1] < h - 11).all():
                poses.append(T)
                break
    return poses, angles


@dataclass(frozen=True)
class RenderSet:
    """One set of held-out-style renders: its seed, blur (sigma, camera px), noise (DN) and grazing views."""

    name: str
    seed: int
    blur_px: float
    noise: float
    grazing_deg: tuple[float, ...]

    def shots(self, n_regular: int = 16, camera: HeldoutCamera = HeldoutCamera(), dictionary: str = "DICT_4X4_50"):
        """[(image (H, W) uint8, truth (48, 2) px, view angle deg)] of the set's views."""
        rng = np.random.default_rng(self.seed)
        poses, angles = heldout_views(rng, n_regular, self.grazing_deg, camera)
        renderer = Renderer(camera, dictionary)
        return [(renderer.render(T, rng, blur_px=self.blur_px, noise=self.noise), renderer.truth(T), ang)
                for T, ang in zip(poses, angles)]


# The detector's thresholds (DetectionOptions.min_aspect) are tuned on the first set only
# (bench/bench_corners.py); its accuracy is reported, and tested, on the second: other seeds (other
# views and noise), more blur and noise, other grazing angles.
TUNING_SET = RenderSet("tuning set", 0, 0.6, 1.5, (62.0, 70.0, 78.0))
HELDOUT_SET = RenderSet("held-out set", 1, 0.8, 2.5, (58.0, 66.0, 74.0))
