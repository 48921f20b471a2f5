"""``raxel capture status``: per camera, what the captured monitor poses cover and what is still
missing for ``raxel calib generic`` to be well posed.

Per pose a fast decode at reduced resolution (the frames averaged down by ``scale`` with
``cv2.INTER_AREA``, then ``patterns.decode_frames``; cached in ``CAPDIR/<camera>/.status/<pose>.npz``
until the pose's ``.capture.json`` changes). From the decoded screen points:

- coverage: the image cut into ``GRID`` cells; a cell is seen by a pose when half its pixels decode;
  the map counts the poses that saw each cell;
- pose distance and tilt: OpenCV ``calibrateCamera`` over the poses' subsampled correspondences
  (screen points in mm from the screen's pitch, z = 0), as calib generic's seed does
  (``calib/intrinsic_generic/seed.py``; with fewer than 3 poses the focal length is a guess of a
  55 deg lens and the distances are approximate); distance: of the screen's centre, mm; tilt about the
  camera's x and y axes: the screen normal's angles, degrees;
- missing (:func:`missing`): fewer than ``MIN_POSES`` poses; an image corner seen by fewer than 2
  poses; cells seen by fewer than 2 poses; for tilted (free) poses, a tilt range below
  ``MIN_TILT_RANGE_DEG`` about either axis; parallel poses (all within calib generic's 5 deg) are the
  stage configuration: calib generic then needs the stage positions.

The text goes to stdout, the coverage maps to ``status.png`` (one panel per camera).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["CameraStatus", "camera_status", "missing", "write_status_png", "GRID", "MIN_POSES"]

GRID = (16, 12)           # cells across, down
MIN_POSES = 6
MIN_TILT_RANGE_DEG = 20.0
PARALLEL_DEG = 5.0        # calib generic's min_tilt_deg: below it the poses count as parallel
CORNER = 1 / 8            # the image corners: this fraction of width and height


@dataclass
class CameraStatus:
    """One camera. poses : names; valid : (P, h, w) bool decodes at reduced size; coverage : (GRID[1],
    GRID[0]) int poses per cell; distance_mm, tilt_x_deg, tilt_y_deg : (P,) from the seed (NaN where
    it failed); focal_guessed : fewer than 3 poses."""

    camera: str
    poses: list
    valid: np.ndarray
    coverage: np.ndarray
    distance_mm: np.ndarray
    tilt_x_deg: np.ndarray
    tilt_y_deg: np.ndarray
    focal_guessed: bool = False
    notes: list = field(default_factory=list)


def _decode_small(pose_dir: Path, sequence, scale: float):
    import cv2

    from patterns import decode_frames, frame_files, read_frame

    def frames():
        for index, path in frame_files(pose_dir, sequence):
            img = read_frame(path).astype(np.float32)
            h, w = img.shape
            size = (max(8, int(round(w * scale))), max(8, int(round(h * scale))))
            yield index, cv2.resize(img, size, interpolation=cv2.INTER_AREA)

    dec = decode_frames(sequence, frames())
    return dec.screen_xy, dec.valid


def _pose_decoding(capdir: Path, camera: str, pose: str, sequence, scale: float):
    cache = capdir / camera / ".status" / f"{pose}.npz"
    meta = capdir / camera / f"{pose}.capture.json"
    if cache.is_file() and (not meta.is_file() or cache.stat().st_mtime >= meta.stat().st_mtime):
        with np.load(cache) as z:
            if float(z["scale"]) == scale:
                return z["screen_xy"], z["valid"]
    xy, valid = _decode_small(capdir / camera / pose, sequence, scale)
    from rigs.fileio import atomic_path

    with atomic_path(cache) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, screen_xy=xy.astype(np.float32), valid=valid, scale=scale)
    return xy, valid


def _seed(xys, valids, pitch_xy, image_size, points: int = 600, seed: int = 0):
    """(R (P,3,3), t (P,3), focal guessed) of every pose by calibrateCamera; NaN where too few points."""
    import cv2

    rng = np.random.default_rng(seed)
    w, h = image_size
    obj, img, used = [], [], []
    for k, (xy, valid) in enumerate(zip(xys, valids)):
        idx = np.flatnonzero(valid.ravel())
        if len(idx) < 50:
            continue
        idx = idx if len(idx) <= points else np.sort(rng.choice(idx, points, replace=False))
        v, u = np.divmod(idx, w)
        S = xy.reshape(-1, 2)[idx] * np.asarray(pitch_xy)
        obj.append(np.column_stack([S, np.zeros(len(S))]).astype(np.float32))
        img.append(np.column_stack([u, v]).astype(np.float32))
        used.append(k)
    P = len(xys)
    R = np.full((P, 3, 3), np.nan)
    t = np.full((P, 3), np.nan)
    if not used:
        return R, t, True
    f = 0.5 * w / math.tan(math.radians(27.5))
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    guessed = len(used) < 3
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
    if guessed:
        flags |= (cv2.CALIB_FIX_FOCAL_LENGTH | cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_ZERO_TANGENT_DIST
                  | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2)
    # OpenCV (docs/ARCHITECTURE.md, Optimisers): the same seed as calib generic's, a pinhole from planar views
    _, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, (w, h), K, np.zeros(5), flags=flags)
    for k, rv, tv in zip(used, rvecs, tvecs):
        R[k] = cv2.Rodrigues(np.asarray(rv, float))[0]
        t[k] = np.asarray(tv, float).ravel()
    return R, t, guessed


def camera_status(capdir, camera: str, sequence, pitch_xy, *, scale: float = 0.25, progress=None) -> CameraStatus:
    """Decode every complete pose of ``camera`` (cached) and measure coverage, distances and tilts."""
    from .pattern_capture import read_pose_metadata

    capdir = Path(capdir)
    folder = capdir / camera
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such camera folder")
    poses, notes = [], []
    for meta_path in sorted(folder.glob("*.capture.json")):
        meta = read_pose_metadata(meta_path)
        if meta["complete"]:
            poses.append(meta["pose"])
        else:
            notes.append(f"pose {meta['pose']} incomplete ({len(meta['frames'])} of {meta['sequence']['frames']} frames): "
                         f"resume it with capture patterns")
    if not poses:
        raise ValueError(f"{folder}: no complete pose (no <pose>.capture.json with every frame)")
    xys, valids = [], []
    for pose in poses:
        xy, valid = _pose_decoding(capdir, camera, pose, sequence, scale)
        xys.append(xy)
        valids.append(valid)
        if progress is not None:
            progress(1)
    valid = np.stack(valids)
    h, w = valid.shape[1:]
    gw, gh = GRID
    cells = np.zeros((len(poses), gh, gw))
    for j in range(gh):
        for i in range(gw):
            block = valid[:, j * h // gh:(j + 1) * h // gh, i * w // gw:(i + 1) * w // gw]
            cells[:, j, i] = block.mean(axis=(1, 2))
    coverage = (cells >= 0.5).sum(axis=0)
    # pitch at the decoded resolution: screen coordinates are the sequence's pixels whatever the camera's scale
    R, t, guessed = _seed(xys, valids, pitch_xy, (w, h))
    centre = np.array([(sequence.screen_size[0] - 1) / 2 * pitch_xy[0], (sequence.screen_size[1] - 1) / 2 * pitch_xy[1], 0])
    distance = np.array([np.linalg.norm(Rk @ centre + tk) for Rk, tk in zip(R, t)])
    normal = R[:, :, 2]
    tilt_x = np.degrees(np.arctan2(normal[:, 1], normal[:, 2]))
    tilt_y = np.degrees(np.arctan2(normal[:, 0], normal[:, 2]))
    return CameraStatus(camera, poses, valid, coverage, distance, tilt_x, tilt_y, guessed, notes)


def _max_relative_tilt_deg(R_normals: np.ndarray) -> float:
    n = R_normals[np.isfinite(R_normals).all(axis=1)]
    if len(n) < 2:
        return 0.0
    cos = np.clip(n @ n.T, -1, 1)
    return float(np.degrees(np.arccos(cos)).max())


def missing(status: CameraStatus) -> list[str]:
    """What calib generic still lacks for this camera (empty: well posed)."""
    out = []
    n = len(status.poses)
    if n < MIN_POSES:
        out.append(f"{MIN_POSES - n} more pose(s): {n} captured, calib generic needs 3 and {MIN_POSES}+ constrain the "
                   f"model well")
    h, w = status.valid.shape[1:]
    ch, cw = max(1, int(h * CORNER)), max(1, int(w * CORNER))
    corners = {"top-left": (slice(0, ch), slice(0, cw)), "top-right": (slice(0, ch), slice(w - cw, w)),
               "bottom-left": (slice(h - ch, h), slice(0, cw)), "bottom-right": (slice(h - ch, h), slice(w - cw, w))}
    for name, (sv, su) in corners.items():
        seen = int((status.valid[:, sv, su].mean(axis=(1, 2)) >= 0.5).sum())
        if seen < 2:
            out.append(f"the {name} image corner: seen by {seen} pose(s), needs 2 (move the monitor so that it fills "
                       f"that corner)")
    thin = float((status.coverage < 2).mean())
    if thin > 0.1:
        out.append(f"{100 * thin:.0f} % of the image seen by fewer than 2 poses (status.png)")
    tx, ty = status.tilt_x_deg, status.tilt_y_deg
    ok = np.isfinite(tx) & np.isfinite(ty)
    if ok.sum() >= 2:
        normals = np.column_stack([np.tan(np.radians(ty)), np.tan(np.radians(tx)), np.ones_like(tx)])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        if _max_relative_tilt_deg(normals[ok]) < PARALLEL_DEG:
            out.append(f"the poses are parallel (within {PARALLEL_DEG:g} deg: the stage configuration): give calib "
                       f"generic --stage-positions-mm, or tilt the monitor for free poses")
        else:
            for axis, v in (("x", tx[ok]), ("y", ty[ok])):
                span = float(v.max() - v.min())
                if span < MIN_TILT_RANGE_DEG:
                    out.append(f"tilt about the camera's {axis} axis spans {span:.0f} deg, needs {MIN_TILT_RANGE_DEG:g} "
                               f"(tilt the monitor {'up/down' if axis == 'x' else 'left/right'} by +-{MIN_TILT_RANGE_DEG / 2:g} deg)")
    return out


def status_text(status: CameraStatus) -> str:
    lines = [f"{status.camera}: {len(status.poses)} pose(s)" + (" (focal length guessed: distances approximate)"
                                                                 if status.focal_guessed else "")]
    lines.append("  pose        distance (mm)  tilt x (deg)  tilt y (deg)  decoded")
    for k, pose in enumerate(status.poses):
        lines.append(f"  {pose:10s} {status.distance_mm[k]:12.0f} {status.tilt_x_deg[k]:13.1f} {status.tilt_y_deg[k]:13.1f}"
                     f"  {100 * status.valid[k].mean():6.1f} %")
    lines.append(f"  coverage: {100 * float((status.coverage >= 1).mean()):.0f} % of the image seen, "
                 f"{100 * float((status.coverage >= 2).mean()):.0f} % by 2+ poses")
    lines += [f"  note: {n}" for n in status.notes]
    todo = missing(status)
    lines += [f"  missing: {m}" for m in todo] or ["  calib generic: well posed (nothing missing)"]
    return "\n".join(lines)


def write_status_png(statuses: list[CameraStatus], path) -> None:
    """One panel per camera: the coverage map (poses per cell), written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rigs.fileio import atomic_path

    fig, axes = plt.subplots(1, len(statuses), figsize=(4.2 * len(statuses), 3.4), squeeze=False)
    top = max(int(s.coverage.max()) for s in statuses) or 1
    for ax, s in zip(axes[0], statuses):
        im = ax.imshow(s.coverage, cmap="viridis", vmin=0, vmax=top, interpolation="nearest")
        for (j, i), v in np.ndenumerate(s.coverage):
            ax.text(i, j, str(v), ha="center", va="center", fontsize=6, color="w" if v < top / 2 else "k")
        ax.set_title(f"{s.camera}: poses per image cell ({len(s.poses)} poses)", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
