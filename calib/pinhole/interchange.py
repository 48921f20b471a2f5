"""Moving pinhole models between tools: raxel JSON, OpenCV YAML/XML (``cv2.FileStorage``) and
mrcal ``.cameramodel`` files (read and written without mrcal).

OpenCV files hold ``image_width``, ``image_height``, ``camera_matrix`` (3x3) and
``distortion_coefficients`` (0/4/5/8/12/14). mrcal files are a Python dict literal with
``lensmodel`` (LENSMODEL_PINHOLE or LENSMODEL_OPENCV4/5/8/12), ``intrinsics`` = fx, fy, cx, cy,
distortion..., ``extrinsics`` = rt_fromref (rotation vector, translation: camera_from_ref) and
``imagersize``. Both tools use pixel centres at integers, as raxel does, so no offsets apply.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

from rigs import PinholeCamera, load_camera, matrix_to_rotvec, transform_from_rotvec
from rigs.fileio import atomic_path

__all__ = ["save_opencv", "load_opencv", "save_mrcal", "load_mrcal", "load_mrcal_pose",
           "save_pinhole", "load_pinhole", "MRCAL_MODELS"]

#: mrcal lens model name by number of OpenCV coefficients.
MRCAL_MODELS = {0: "LENSMODEL_PINHOLE", 4: "LENSMODEL_OPENCV4", 5: "LENSMODEL_OPENCV5", 8: "LENSMODEL_OPENCV8",
                12: "LENSMODEL_OPENCV12"}
_OPENCV_SUFFIXES = (".yml", ".yaml", ".xml")


# ----------------------------------------------------------------------------------------------
# OpenCV FileStorage


def save_opencv(camera: PinholeCamera, path, model_from_pinhole=None) -> None:
    """Write ``camera`` as an OpenCV YAML (``.yml``/``.yaml``) or XML (``.xml``) file, atomically.

    ``model_from_pinhole`` (4, 4) mm, when given, is written as the extra key ``model_from_pinhole``
    (with a comment): where a fitted pinhole sits in the frame of the model it approximates."""
    import cv2

    path = Path(path)
    if path.suffix.lower() not in _OPENCV_SUFFIXES:
        raise ValueError(f"{path}: OpenCV camera files end in {', '.join(_OPENCV_SUFFIXES)}")
    with atomic_path(path) as tmp:
        target = tmp.with_name(tmp.name + path.suffix)  # FileStorage picks the format by suffix
        fs = cv2.FileStorage(str(target), cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("image_width", int(camera.image_size[0]))
            fs.write("image_height", int(camera.image_size[1]))
            fs.write("camera_matrix", camera.K)
            fs.write("distortion_coefficients", camera.dist.reshape(1, -1) if camera.dist.size else np.zeros((1, 0)))
            if model_from_pinhole is not None:
                fs.writeComment("raxel convert --fit-centre: the pinhole's pose in the approximated model's frame, mm "
                                "(rig_from_pinhole = rig_from_camera @ model_from_pinhole)")
                fs.write("model_from_pinhole", np.asarray(model_from_pinhole, dtype=float))
        finally:
            fs.release()
        target.replace(tmp)


def load_opencv(path, image_size: tuple[int, int] | None = None) -> PinholeCamera:
    """Read an OpenCV YAML/XML camera file (keys ``camera_matrix``, ``distortion_coefficients``,
    ``image_width``, ``image_height``; ``image_size`` (width, height) fills in a missing size)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such OpenCV camera file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:  # OpenCV's parser raises SystemError on some garbage
        raise ValueError(f"{path}: not an OpenCV FileStorage file ({getattr(err, 'err', err)})") from None
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: not an OpenCV FileStorage file")
        K = fs.getNode("camera_matrix").mat()
        if K is None:
            raise ValueError(f"{path}: no camera_matrix")
        dnode = fs.getNode("distortion_coefficients")
        dist = dnode.mat() if not dnode.empty() else None
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        size = (int(w.real()), int(h.real())) if not (w.empty() or h.empty()) else image_size
    except (cv2.error, SystemError) as err:
        raise ValueError(f"{path}: unreadable OpenCV camera file ({getattr(err, 'err', err)})") from None
    finally:
        fs.release()
    if size is None:
        missing = " and ".join(k for k, node in (("image_width", w), ("image_height", h)) if node.empty())
        raise ValueError(f"{path}: no {missing} key (the image size, pixels): add 'image_width: W' and "
                         "'image_height: H' to the file")
    dist = np.zeros(0) if dist is None else np.asarray(dist, float).ravel()
    try:
        return PinholeCamera(size, np.asarray(K, float), dist)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


# ----------------------------------------------------------------------------------------------
# mrcal .cameramodel


def save_mrcal(camera: PinholeCamera, path, camera_from_ref=None) -> None:
    """Write ``camera`` as an mrcal ``.cameramodel`` (LENSMODEL_PINHOLE / OPENCV4/5/8/12).

    camera_from_ref : (4, 4) mm, the pose stored as mrcal's ``extrinsics`` (rt_fromref);
        identity if None.

    Raises ``ValueError`` for models mrcal cannot hold: skew, or 14 coefficients (tilted sensor).
    """
    path = Path(path)
    if camera.K[0, 1] != 0:
        raise ValueError(f"{path}: mrcal models have no skew (K[0, 1] = {camera.K[0, 1]:g})")
    n = camera.dist.size
    if n not in MRCAL_MODELS:
        raise ValueError(f"{path}: mrcal has no model with {n} OpenCV coefficients (use 4, 5, 8 or 12)")
    T = np.eye(4) if camera_from_ref is None else np.asarray(camera_from_ref, float)
    rt = np.concatenate([matrix_to_rotvec(T[:3, :3]), T[:3, 3]])
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    intr = [fx, fy, cx, cy, *camera.dist]
    fmt = lambda values: ", ".join(repr(float(v)) for v in values)  # noqa: E731 - repr keeps every digit
    text = (
        "# generated by raxel\n{\n"
        f"    'lensmodel':  '{MRCAL_MODELS[n]}',\n\n"
        "    # intrinsics are fx,fy,cx,cy,distortion0,distortion1,....\n"
        f"    'intrinsics': [ {fmt(intr)} ],\n\n"
        "    # extrinsics are rt_fromref\n"
        f"    'extrinsics': [ {fmt(rt)} ],\n\n"
        f"    'imagersize': [ {int(camera.image_size[0])}, {int(camera.image_size[1])} ],\n"
        "}\n"
    )
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _not_literal(text: str) -> str:
    """Where ``text`` (a Python expression that is not a literal) first uses something else."""
    literal = (ast.Expression, ast.Dict, ast.List, ast.Tuple, ast.Set, ast.Constant, ast.Load, ast.UnaryOp,
               ast.USub, ast.UAdd, ast.BinOp, ast.Add, ast.Sub)
    try:
        tree = ast.parse(text, mode="eval")
    except (SyntaxError, ValueError, MemoryError, RecursionError) as err:
        return f"not a Python dict literal: {err}"
    for node in ast.walk(tree):
        if not isinstance(node, literal):
            code = ast.get_source_segment(text, node) or type(node).__name__
            return (f"line {node.lineno}: {code[:60]!r} is not a literal value (only numbers, strings, lists and dicts; "
                    "NaN and infinity cannot be written)")
    return "not a Python dict literal"


def _read_mrcal(path) -> dict:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such mrcal .cameramodel file") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text .cameramodel file") from None
    try:
        data = ast.literal_eval(text)
    except ValueError:  # a non-literal expression such as float('nan'): name it and its line
        raise ValueError(f"{path}: not an mrcal .cameramodel ({_not_literal(text)})") from None
    except (SyntaxError, MemoryError, RecursionError) as err:
        raise ValueError(f"{path}: not an mrcal .cameramodel (not a Python dict literal: {err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not an mrcal .cameramodel (top level is not a dict)")
    missing = [k for k in ("lensmodel", "intrinsics", "imagersize") if k not in data]
    if missing:
        raise ValueError(f"{path}: mrcal .cameramodel lacks {', '.join(missing)}")
    return data


def load_mrcal(path) -> PinholeCamera:
    """Read an mrcal ``.cameramodel`` with a pinhole or OpenCV lens model."""
    data = _read_mrcal(path)
    lens = str(data["lensmodel"]).replace("DISTORTION", "LENSMODEL")
    by_name = {v: k for k, v in MRCAL_MODELS.items()}
    if lens not in by_name:
        raise ValueError(f"{path}: lens model {lens!r} has no OpenCV equivalent (raxel reads {', '.join(by_name)})")
    intr = np.asarray(data["intrinsics"], float).ravel()
    if intr.size != 4 + by_name[lens]:
        raise ValueError(f"{path}: {lens} needs {4 + by_name[lens]} intrinsics, got {intr.size}")
    fx, fy, cx, cy = intr[:4]
    try:
        return PinholeCamera(tuple(int(v) for v in data["imagersize"]), [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], intr[4:])
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: {err}") from None


def load_mrcal_pose(path) -> np.ndarray:
    """``camera_from_ref`` (4, 4) of an mrcal ``.cameramodel`` (its ``extrinsics`` rt_fromref)."""
    data = _read_mrcal(path)
    rt = np.asarray(data.get("extrinsics", np.zeros(6)), float).ravel()
    if rt.size != 6 or not np.all(np.isfinite(rt)):
        raise ValueError(f"{path}: extrinsics must be 6 numbers (rt_fromref), got {rt.size}")
    return transform_from_rotvec(rt[:3], rt[3:])


# ----------------------------------------------------------------------------------------------
# by file name


def save_pinhole(camera: PinholeCamera, path, *, model_from_pinhole=None) -> None:
    """Save by suffix: ``.json`` raxel, ``.yml``/``.yaml``/``.xml`` OpenCV, ``.cameramodel`` mrcal.

    ``model_from_pinhole`` (4, 4) mm: the pose of a pinhole fitted off the origin of the model it
    approximates (``raxel convert --fit-centre``), stored with the model - raxel JSON: the extra
    field ``model_from_pinhole`` (4x4) and ``centre_mm``; OpenCV: the extra key ``model_from_pinhole``
    (a 4x4 matrix, with a comment); mrcal: ``extrinsics`` = rt_fromref with the approximated
    model's frame as the reference (camera_from_ref = inverse(model_from_pinhole)).
    """
    from rigs.fileio import write_json

    path = Path(path)
    suffix = path.suffix.lower()
    T = None if model_from_pinhole is None else np.asarray(model_from_pinhole, dtype=float)
    if suffix == ".json":
        if T is None:
            camera.save(path)
        else:
            write_json(path, dict(camera.to_dict(), model_from_pinhole=T.tolist(), centre_mm=T[:3, 3].tolist()))
    elif suffix in _OPENCV_SUFFIXES:
        save_opencv(camera, path, T)
    elif suffix == ".cameramodel":
        save_mrcal(camera, path, None if T is None else np.linalg.inv(T))
    else:
        raise ValueError(f"{path}: unknown camera file type (use .json, .yml, .yaml, .xml or .cameramodel)")


def load_pinhole(path):
    """Load by suffix (see :func:`save_pinhole`); ``.json``/``.h5`` may hold any raxel camera model."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in _OPENCV_SUFFIXES:
        return load_opencv(path)
    if suffix == ".cameramodel":
        return load_mrcal(path)
    return load_camera(path)
