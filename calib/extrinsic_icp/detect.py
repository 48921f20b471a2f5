"""Target corners in the capture folder: ``CAPDIR/<camera>/NNNN.png`` is camera <camera>'s image at
robot pose index NNNN (PNG or TIFF, 8 or 16 bit; any number of digits; a suffix after an
underscore is allowed, e.g. ``12_Color.png``). A rig of one camera may have its images directly
in CAPDIR (no camera folder).

Every image is read with ``rigs.images.read_grey`` and searched with
``rigs.detection.detect_target`` using the camera's model (marker sides straight in space).
Problems are collected over all cameras and reported in one ``ValueError`` that names every
camera and image concerned: a missing camera folder, images not named by a pose index, pose
indices without an image and images without a pose, images in which no target marker is found
(with a diagnosis: markers of another dictionary, or ids not on the target) when a camera keeps
fewer views than it needs, and images holding one marker id twice. Images without the target are
otherwise normal in a cell (not every camera sees every pose): they are left out and listed in
the result's ``skipped``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from rigs.images import is_image_file

__all__ = ["capture_paths", "detect_captures", "diagnose_images", "Detections"]

_IMAGE = re.compile(r"^(\d+)(?:_[A-Za-z0-9-]+)?\.[A-Za-z0-9]+$")
PROBED_IMAGES = 3  # images without the target kept per camera for the diagnosis


def _names(paths, limit: int = 8) -> str:
    paths = list(paths)
    text = ", ".join(Path(p).name for p in paths[:limit])
    return text + (f" and {len(paths) - limit} more" if len(paths) > limit else "")


def capture_paths(capdir, cameras: Sequence[str], indices=None) -> dict[str, dict[int, Path]]:
    """``{camera: {pose index: image path}}`` of ``capdir``.

    Parameters
    ----------
    capdir : the capture folder
    cameras : camera names (each must have a folder)
    indices : optional robot pose indices: then every camera must have exactly one image per index

    Raises ``FileNotFoundError`` / ``ValueError`` naming the cameras and images at fault.
    """
    capdir = Path(capdir)
    if not capdir.is_dir():
        raise FileNotFoundError(f"{capdir}: no such capture folder")
    want = None if indices is None else {int(i) for i in np.asarray(indices).ravel()}
    problems, out = [], {}
    for cam in cameras:
        folder = capdir / cam
        if not folder.is_dir() and len(cameras) == 1 and any(is_image_file(p) for p in capdir.iterdir()):
            folder = capdir  # one camera, its images directly in CAPDIR
        if not folder.is_dir():
            problems.append(f"camera {cam!r}: no folder {folder}")
            continue
        views: dict[int, Path] = {}
        bad_names, dup = [], []
        for p in sorted(folder.iterdir()):
            if not p.is_file() or not is_image_file(p):
                continue
            m = _IMAGE.match(p.name)
            if not m:
                bad_names.append(p)
                continue
            i = int(m.group(1))
            if i in views:
                dup.append(p)
            views[i] = p
        if bad_names:
            problems.append(f"camera {cam!r}: image names are not robot pose indices (NNNN.png): {_names(bad_names)}")
        if dup:
            problems.append(f"camera {cam!r}: two images for one pose index: {_names(dup)}")
        if not views and not bad_names:
            problems.append(f"camera {cam!r}: {folder} holds no images (NNNN.png, .tif, .jpg, .bmp, .dng, .npy ...)")
        if want is not None and views:
            no_image = sorted(want - set(views))
            no_pose = sorted(set(views) - want)
            if no_image:
                problems.append(f"camera {cam!r}: robot pose index {', '.join(map(str, no_image[:12]))}"
                                f"{' ...' if len(no_image) > 12 else ''} without an image in {folder}")
            if no_pose:
                problems.append(f"camera {cam!r}: image(s) without a robot pose: {_names(views[i] for i in no_pose)}")
        out[cam] = views
    if problems:
        raise ValueError(f"{capdir}: " + "; ".join(problems))
    return out


def diagnose_images(images, target, where: str) -> str:
    """Why ``target`` is not found in ``images`` (a few of the images without it; ``where`` names
    them all, e.g. "any of the 5 images"): markers with ids not on the target, or no marker of its
    dictionary and which other dictionary finds markers (``rigs.dictionary_probe``). One phrase."""
    import cv2

    from rigs.dictionary_probe import no_marker_message, probe_dictionaries
    from rigs.images import to_uint8

    if target.type == "chessboard":
        return f"no chessboard of {target.inner_corners[0]}x{target.inner_corners[1]} inner corners in {where}"
    on = set(target.marker_ids.tolist())
    for image in images:
        _, ids, _ = cv2.aruco.ArucoDetector(target.cv_dictionary()).detectMarkers(to_uint8(image))
        unknown = sorted({int(i) for i in np.ravel(ids)} - on) if ids is not None else []
        if unknown:
            return (f"markers with ids {unknown[:6]} not on the target (its ids are {min(on)}..{max(on)}; "
                    "wrong target file or first_id?)")
    return no_marker_message(target.dictionary, where, probe_dictionaries(images, exclude=target.dictionary), len(images))


class Detections(dict):
    """``{camera: {pose index: rigs.detection.TargetDetection}}`` (only images with corners), and
    ``skipped``: ``{camera: [image paths]}`` of the images in which the target was not found."""

    def __init__(self, found=(), skipped=None):
        super().__init__(found)
        self.skipped: dict[str, list[Path]] = dict(skipped or {})


def detect_captures(capdir, rig, target, progress: Callable | None = None, *, indices=None, options=None,
                    skip_empty: bool = True, min_views: int = 3) -> Detections:
    """Detect the target in every image of ``capdir`` for every camera of ``rig``.

    Parameters
    ----------
    capdir : capture folder (``CAPDIR/<camera>/NNNN.png``)
    rig : the rig (camera names and models; the model straightens the marker sides)
    target : the robot-held target (``rigs.target.Target``)
    progress : optional ``progress(total=..., desc=..., unit=...)`` bar factory (``cli.progress``)
    indices : optional robot pose indices the images must match one to one
    options : ``rigs.detection.DetectionOptions``
    skip_empty : leave images without any target corner out (listed in ``skipped``) and fail only
        when a camera keeps fewer than ``min_views``; False: fail on any such image
    min_views : views a camera needs

    Returns
    -------
    :class:`Detections`: ``{camera: {pose index: rigs.detection.TargetDetection}}`` (only images
    with corners), ``.skipped`` the images without the target per camera

    Raises
    ------
    ValueError naming every camera and image at fault (see the module docstring)
    """
    from rigs.detection import detect_target
    from rigs.images import read_grey

    paths = capture_paths(capdir, rig.names, indices)
    total = sum(len(v) for v in paths.values())
    bar = progress(total=total, desc="detect", unit="image") if progress else None
    out, problems, skipped = {}, [], {}
    try:
        for cam, views in paths.items():
            model = rig[cam].model
            model_path = getattr(rig[cam], "model_path", None)
            model_name = f"{cam!r}" + (f" ({model_path})" if model_path else "")
            found, empty, dup, first_empty = {}, [], [], []
            wrong_size = []
            for i, path in views.items():
                img = read_grey(path)
                if tuple(img.shape[1::-1]) != tuple(model.image_size):
                    wrong_size.append((path, img.shape[1::-1]))
                    if bar is not None:
                        bar.update(1)
                    continue
                det = detect_target(img, target, model)
                mids = np.asarray(det.marker_ids, dtype=int).ravel()
                u, c = np.unique(np.asarray(det.ids, dtype=int), return_counts=True)
                if (c > 1).any() or len(np.unique(mids)) < len(mids):
                    twice = sorted(set(u[c > 1].tolist()) | {int(m) for m in mids if (mids == m).sum() > 1})
                    dup.append(f"{path.name} (id {twice[:4]})")
                elif len(det.ids) == 0:
                    empty.append(path)
                    if len(first_empty) < PROBED_IMAGES:  # only the first few are diagnosed: keep no other in memory
                        first_empty.append((img, det))
                else:
                    found[int(i)] = det
                if bar is not None:
                    bar.update(1)
            if wrong_size:   # one sentence per camera, however many images
                sizes = sorted({f"{w}x{h}" for _, (w, h) in wrong_size})
                mw, mh = model.image_size
                problems.append(f"camera {cam!r}: {len(wrong_size)} of {len(views)} images are {' / '.join(sizes)} pixels but "
                                f"camera model {model_name} is {mw}x{mh} ({_names(p for p, _ in wrong_size)}; images of "
                                "another camera, or resized / binned?)")
                continue
            if dup:
                problems.append(f"camera {cam!r}: one marker id seen twice in {', '.join(dup[:6])}")
            if empty:
                skipped[cam] = empty
            if empty and (not skip_empty or len(found) < min_views):
                img0, det0 = first_empty[0]
                if det0.rejected:
                    top = sorted(det0.rejected_counts().items(), key=lambda kv: -kv[1])[:2]
                    why = (f"the detector rejected all {len(det0.rejected)} corners of {empty[0].name}: "
                           + "; ".join(f"{n} x {r}" for r, n in top))
                else:
                    why = diagnose_images([im for im, _ in first_empty], target,
                                          f"{'any of the ' if len(empty) > 1 else ''}{len(empty)} image"
                                          f"{'s' if len(empty) > 1 else ''}")
                kept = f"; the target is found in {len(found)} of {len(views)} images, the camera needs {min_views}" \
                    if skip_empty else ""
                problems.append(f"camera {cam!r}: no target corners in {_names(empty)} ({why}){kept}")
            out[cam] = found
    finally:
        if bar is not None:
            bar.close()
    if problems:
        raise ValueError(f"{capdir}: " + "; ".join(problems))
    return Detections(out, skipped)
