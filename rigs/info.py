"""``raxel info``: a short description of any file raxel reads or writes.

Built in (formats rigs reads itself): rigs (``raxel.rig`` TOML), camera models (JSON, raxel HDF5),
registrations (``raxel.registration`` HDF5 of ``raxel decode``), simulator truth (``raxel.sim-truth``
HDF5), targets and boards, screens, robot poses (JSON and CSV), phase sequences, output manifests
and any other ``raxel.*`` JSON, images (PNG/TIFF/NPY: size, bit depth, print resolution) and
capture folders.

Formats read by another package register a describer here, so that rigs imports none of them
(docs/ARCHITECTURE.md)::

    from rigs.info import register_describer
    register_describer((".yml", ".yaml"), describe_opencv_yaml)   # describe(path, as_json) -> str

Registered describers take precedence over the built-in ones for their suffixes. ``as_json``
(``raxel info --json``) asks for a camera model's JSON summary instead of its text.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["describe_file", "describe_model", "register_describer", "describer_suffixes"]

#: suffix (lower case, with the dot) -> describe(path) -> text, filled by other packages' commands
_DESCRIBERS: dict[str, Callable[[Path, bool], str]] = {}

#: formats that only another package can read, and which one (for the message when it has not registered)
_ELSEWHERE = {".yml": "OpenCV YAML camera models", ".yaml": "OpenCV YAML camera models", ".xml": "OpenCV XML camera models",
              ".cameramodel": "mrcal .cameramodel files"}


def register_describer(suffixes, describe: Callable[[Path, bool], str]) -> None:
    """Let ``raxel info`` describe files ending in ``suffixes`` (e.g. ``(".yml", ".yaml")``) with
    ``describe(path, as_json) -> text`` (``as_json``: a camera model as its JSON summary, see
    :func:`describe_model`); it raises ``ValueError``/``OSError`` naming the file on bad input."""
    for suffix in (suffixes,) if isinstance(suffixes, str) else suffixes:
        _DESCRIBERS[suffix.lower() if suffix.startswith(".") else "." + suffix.lower()] = describe


def describer_suffixes() -> list[str]:
    """Suffixes with a registered (non built-in) describer."""
    return sorted(_DESCRIBERS)


def describe_file(path, as_json: bool = False) -> str:
    """Text describing ``path``; ``ValueError``/``FileNotFoundError`` naming it when raxel cannot read it.

    as_json : a camera model as its JSON summary (``raxel info --json``) instead of text; other
        files are described as text either way
    """
    path = Path(path)
    if not path.exists():
        what = {".json": "camera model file (or other raxel JSON)", ".toml": "rig, target or screens file",
                ".h5": "registration, camera model or truth file"}.get(path.suffix.lower(), "file or folder")
        raise FileNotFoundError(f"{path}: no such {what}")
    if path.is_dir():
        return _describe_folder(path)
    suffix = path.suffix.lower()
    if suffix in _DESCRIBERS:
        return _DESCRIBERS[suffix](path, as_json)
    if suffix in _ELSEWHERE:
        raise ValueError(f"{path}: {_ELSEWHERE[suffix]} are read by calib.pinhole, whose describer is not registered "
                         "(raxel convert reads them)")
    with open(path, "rb") as f:
        magic = f.read(8)
    if magic == b"\x89HDF\r\n\x1a\n":
        return _describe_hdf5(path, as_json)
    if (magic.startswith((b"\x89PNG", b"\xff\xd8\xff", b"BM")) or magic[:4] in (b"II*\x00", b"MM\x00*")
            or suffix in (".npy", ".dng")):
        return _describe_image(path)
    if suffix == ".ply":
        return _describe_ply(path)
    if suffix == ".toml":
        return _describe_toml(path)
    if suffix == ".json":
        return _describe_json(path, as_json)
    if suffix == ".csv":
        from .robot_poses import read_robot_poses

        poses = read_robot_poses(path, require_mount=False)
        joints = f", {poses.joints_rad.shape[1]} joint angles" if poses.joints_rad is not None else ""
        return _describe_robot_poses(path, poses, f"CSV, rotations as {poses.rotation}{joints}")
    raise ValueError(f"{path}: not a file raxel reads (known: .toml rig/target/screens, .json, .h5, images (.png/.tif/.jpg/.bmp/.npy/.dng), .ply, "
                     f".csv robot poses{''.join(', ' + s for s in describer_suffixes())})")


def _describe_toml(path: Path) -> str:
    from .fileio import read_toml

    fmt = read_toml(path).get("format")
    if fmt == "raxel.rig":
        from .rig import load_rig

        rig = load_rig(path)
        lines = [f"rig {path}: {len(rig.cameras)} cameras"]
        for name, cam in rig.cameras.items():
            state = "calibrated" if cam.rig_from_camera is not None else "no rig_from_camera"
            lines.append(f"  {name}: {type(cam.model).__name__} {cam.model.image_size[0]}x{cam.model.image_size[1]} ({state})")
        return "\n".join(lines)
    if fmt in ("raxel.target", "raxel.board"):
        from .target import load_target

        t = load_target(path)
        w, h = t.size_mm
        return f"target {path} ({fmt}): {t.type} {t.spec}, {t.n_markers} markers, {w:g} x {h:g} mm, {len(t.features()[0])} features"
    if fmt == "raxel.screens":
        from .screens import _read_screens

        screens = _read_screens(path)
        return "\n".join([f"screens {path}: {len(screens)}"] + [
            f"  {s.name}: {s.resolution[0]}x{s.resolution[1]} px, pitch {s.pitch_mm:g} mm = {s.size_mm[0]:.1f} x "
            f"{s.size_mm[1]:.1f} mm, gamma {s.gamma:g}" for s in screens.values()])
    raise ValueError(f"{path}: format is {fmt!r}, expected 'raxel.rig' (or raxel.target, raxel.board, raxel.screens)")


def _describe_robot_poses(path: Path, poses, kind: str) -> str:
    t = np.array([T[:3, 3] for T in poses.base_from_ee]) if len(poses.indices) else np.zeros((0, 3))
    lines = [f"robot poses {path} ({kind}): {len(poses.indices)} poses, indices {poses.indices[0]}..{poses.indices[-1]}"
             if len(poses.indices) else f"robot poses {path} ({kind}): no poses"]
    if len(t):
        lines.append(f"  base_from_ee translation range x {t[:, 0].min():.1f}..{t[:, 0].max():.1f}, "
                     f"y {t[:, 1].min():.1f}..{t[:, 1].max():.1f}, z {t[:, 2].min():.1f}..{t[:, 2].max():.1f} mm")
    return "\n".join(lines)


def _describe_json(path: Path, as_json: bool) -> str:
    from .fileio import read_json

    data = read_json(path)
    fmt = str(data.get("format", ""))
    if fmt.startswith("raxel.camera."):
        from .camera import load_camera

        return describe_model(load_camera(path), path, fmt, as_json=as_json)
    if fmt == "raxel.robot-poses":
        from .robot_poses import read_robot_poses

        return _describe_robot_poses(path, read_robot_poses(path), "JSON")
    if fmt == "raxel.phase-sequence":
        frames = data.get("frames", [])
        kinds: dict[str, int] = {}
        for f in frames:
            kinds[str(f.get("kind", "phase"))] = kinds.get(str(f.get("kind", "phase")), 0) + 1
        periods = sorted({p for f in frames for p in np.atleast_1d(f.get("periods") or []).tolist()})
        size = data.get("screen_size", ["?", "?"])
        return (f"phase sequence {path}: screen {size[0]}x{size[1]}, {len(frames)} frames "
                f"({', '.join(f'{n} {k}' for k, n in kinds.items())}), periods {periods}, gamma {data.get('gamma')}")
    if fmt == "raxel.output":
        files = data.get("files", [])
        return f"raxel output manifest {path}: {len(files)} files written by raxel in {path.parent}"
    head = f"{fmt} v{data.get('version')} {path}:" if fmt.startswith("raxel.") else f"report {path} (JSON):"
    return "\n".join([head] + _values(data))


def _value(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        if v and len(v) <= 6 and all(isinstance(x, (int, float, str, bool)) or x is None for x in v):
            return "[" + ", ".join(_value(x) for x in v) + "]"
        return f"{len(v)} entries"
    if isinstance(v, dict):
        return f"{len(v)} fields ({', '.join(list(v)[:6])}{', ...' if len(v) > 6 else ''})"
    if isinstance(v, str) and "\n" in v.strip():  # an embedded file (e.g. a target's TOML): its first line
        text = v.strip().splitlines()
        return f"{text[0]} ... ({len(text)} lines)"
    return str(v)


def _values(data: dict, prefix: str = "", limit: int = 60) -> list[str]:
    """``key: value`` lines of a report: the values a person acts on (``recommended: smooth``), one
    level of nested fields spelled out as ``key.field``, longer lists as their length."""
    lines = []
    for k, v in data.items():
        if not prefix and k in ("format", "version"):
            continue
        if isinstance(v, dict) and not prefix and len(v) <= 12:
            lines += _values(v, f"{k}.", limit)
        else:
            lines.append(f"  {prefix}{k}: {_value(v)}")
        if len(lines) >= limit:
            return lines[:limit] + ["  ..."]
    return lines


def _describe_hdf5(path: Path, as_json: bool) -> str:
    import h5py

    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path}: not a readable HDF5 file ({err})") from None
    with h5:
        fmt = h5.attrs.get("format")
        fmt = fmt.decode() if isinstance(fmt, bytes) else str(fmt)
        if fmt == "raxel.registration":
            return _describe_registration(path, h5)
        if fmt == "raxel.sim-truth":
            lines = [f"simulator truth {path}: {len(h5)} poses, screen {h5.attrs.get('screen')} "
                     f"{'x'.join(str(int(v)) for v in h5.attrs.get('screen_size', []))} px, pitch {float(h5.attrs.get('pitch_mm', np.nan)):g} mm, "
                     f"{int(h5.attrs.get('bit_depth', 0))} bit"]
            for name, g in h5.items():
                T = np.asarray(g.attrs["camera_from_screen"])
                xy = g["screen_xy"]
                lines.append(f"  {name}: {xy.shape[1]}x{xy.shape[0]} px, screen at z {T[2, 3]:.1f} mm")
            return "\n".join(lines)
    from .camera import load_camera  # camera models in HDF5 (the raxel model) register their loader

    cam = load_camera(path)
    return describe_model(cam, path, cam.to_dict().get("format", ""), as_json=as_json)


def describe_model(cam, path, fmt: str = "", *, as_json: bool = False) -> str:
    """A camera model's text summary (:func:`rigs.camera_summary.describe_camera`), or with
    ``as_json`` (``raxel info --json``) its JSON summary (``cam.to_dict()``)."""
    if as_json:
        return json.dumps(cam.to_dict(), indent=1, default=str)
    from .camera_summary import describe_camera

    return describe_camera(cam, path, fmt)


def _describe_registration(path: Path, h5) -> str:
    screen = [int(v) for v in h5.attrs.get("screen_size", [0, 0])]
    try:
        n_frames = len(json.loads(h5.attrs["sequence"]).get("frames", []))
    except (KeyError, ValueError, TypeError, AttributeError):
        n_frames = "?"
    lines = [f"registration {path} (raxel.registration v{h5.attrs.get('version')}): {len(h5)} poses, "
             f"screen {screen[0]}x{screen[1]} px, sequence of {n_frames} frames"]
    for name, g in h5.items():
        if "valid" not in g:
            raise ValueError(f"{path}: pose {name!r} has no 'valid' dataset")
        valid = g["valid"][()]
        size = [int(v) for v in g.attrs.get("image_size", valid.shape[::-1])]
        line = f"  {name}: {size[0]}x{size[1]} px, {100 * valid.mean():.1f} % valid"
        if "sigma" in g and valid.any():
            sigma = g["sigma"][()][valid]
            line += f", median sigma {np.nanmedian(sigma[:, 0]):.3f} / {np.nanmedian(sigma[:, 1]):.3f} screen px (x / y)"
        lines.append(line)
    return "\n".join(lines)


def _describe_image(path: Path) -> str:
    import struct

    from .images import read_grey

    img = read_grey(path)
    text = f"image {path}: {img.shape[1]}x{img.shape[0]} px, {img.dtype}, values {int(img.min())}..{int(img.max())}"
    data = path.read_bytes()[:4096] if path.suffix.lower() == ".png" else b""
    if b"tEXtSoftware\x00Matplotlib" in data or b"tEXtSoftware\x00matplotlib" in data:
        return f"plot {path} (PNG, {img.shape[1]}x{img.shape[0]} px, drawn by matplotlib: a raxel report figure)"
    if (i := data.find(b"pHYs")) >= 0 and len(data) >= i + 13:
        ppm_x, _, unit = struct.unpack(">IIB", data[i + 4:i + 13])
        if unit == 1 and ppm_x > 0:
            text += (f", print resolution {ppm_x * 0.0254:.4f} dpi ({1000 / ppm_x * 1000:.4f} um/px) = "
                     f"{img.shape[1] * 1000 / ppm_x:.3f} x {img.shape[0] * 1000 / ppm_x:.3f} mm")
    return text


def _describe_ply(path: Path) -> str:
    with open(path, "rb") as f:
        header = f.read(4096).split(b"end_header")[0].decode("ascii", "replace").splitlines()
    if not header or header[0].strip() != "ply":
        raise ValueError(f"{path}: not a PLY file (no 'ply' header)")
    counts = {p[1]: int(p[2]) for p in (line.split() for line in header) if len(p) == 3 and p[0] == "element"}
    fmt = next((line.split()[1] for line in header if line.startswith("format")), "?")
    parts = ", ".join(f"{n} {'vertices' if name == 'vertex' else name + 's'}" for name, n in counts.items())
    return f"point cloud {path} (PLY, {fmt}): {parts or 'no elements'} (raxel writes scene.ply: the rig, targets, points)"


def _describe_folder(path: Path) -> str:
    from .fileio import OUTPUT_MANIFEST

    manifest = path / OUTPUT_MANIFEST
    files = [p for p in path.rglob("*") if p.is_file()]
    lines = [f"folder {path}: {len(files)} files" + (" (written by raxel)" if manifest.is_file() else "")]
    for name in ("truth.h5", "truth.json", "sequence.json", "registration.h5"):
        if (path / name).is_file():
            lines.append("  " + describe_file(path / name).replace("\n", "\n  "))
    if (path / "camera.json").is_file():
        from .camera import load_camera

        cam = load_camera(path / "camera.json")
        lines.append(f"  camera {path / 'camera.json'}: {type(cam).__name__} {cam.image_size[0]}x{cam.image_size[1]}")
    subdirs = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    if subdirs:
        def count(d: Path) -> str:
            files = sum(1 for f in d.rglob("*") if f.is_file())
            folders = sum(1 for f in d.iterdir() if f.is_dir())
            return f"{d.name} ({files} files" + (f" in {folders} folders)" if folders else ")")

        lines.append("  folders: " + ", ".join(count(d) for d in subdirs[:20]) + (" ..." if len(subdirs) > 20 else ""))
    return "\n".join(lines)
