"""Small file helpers shared by every saver: atomic writes and versioned-format checks."""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "atomic_dir", "check_output_dir", "remove_stale_parts", "OUTPUT_MANIFEST", "write_json", "json_default", "read_json", "read_toml", "check_format"]


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path ``.NAME.PID.XXXXXXXX.part`` beside ``path``; rename it onto ``path``
    only if the block succeeds.

    A failed write never leaves a half-written ``path`` behind. A run killed with SIGKILL (which no
    program can catch) can leave only its temporary ``.NAME.*.part``; the next write of ``path``
    removes those whose process is gone (:func:`remove_stale_parts`). Errors name ``path``, not
    the temporary file.
    """
    path = Path(path)
    _create_parent(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder, cannot write a file there")
    remove_stale_parts(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".part", dir=path.parent)
    except OSError as err:
        raise type(err)(f"{path}: cannot write in {path.parent} ({err.strerror or err})") from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():  # mkstemp makes the file 0600: give it the permissions a plain open() would
            os.chmod(tmp, 0o666 & ~_umask())
        try:
            os.replace(tmp, path)
        except OSError as err:
            raise type(err)(f"{path}: cannot write it ({err.strerror or err})") from None
    finally:
        if tmp.exists():
            tmp.unlink()


def json_default(value):
    """``json.dumps(..., default=json_default)``: numpy arrays as lists, numpy (and jax) scalars as numbers."""
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TypeError(f"not JSON-serialisable: {type(value).__name__}") from None


def _dumps(data) -> str:
    """Indented JSON with lists of numbers kept on one line (numpy values converted)."""
    text = json.dumps(data, indent=2, default=json_default)
    return re.sub(r"\[[\s\d.eE+\-,]*\]", lambda m: re.sub(r"\s+", " ", m.group(0)).replace("[ ", "[").replace(" ]", "]"), text)


def write_json(path, data: dict) -> None:
    """Write ``data`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(_dumps(data) + "\n")


def _read_text(path: Path, what: str) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, expected a {what}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None


def read_json(path, what: str = "file") -> dict:
    """Read a JSON object, raising ``ValueError``/``FileNotFoundError`` that name the file (a ``what``)."""
    path = Path(path)
    try:
        data = json.loads(_read_text(path, what))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not a valid JSON file ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level")
    return data


def read_toml(path, what: str = "file") -> dict:
    """Read a TOML file, raising ``ValueError``/``FileNotFoundError`` that name the file (a ``what``)."""
    import tomllib

    path = Path(path)
    try:
        return tomllib.loads(_read_text(path, what))
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not a valid TOML file ({err})") from None


#: The file :func:`atomic_dir` writes into every folder it creates: the list of raxel's own files there.
OUTPUT_MANIFEST = ".raxel-output.json"
#: Files that mark a folder as written by a raxel before the manifest existed (simulator ground truth).
_LEGACY_MARKERS = ("truth.h5", "truth.json")


def _owned_files(path: Path) -> set[Path] | None:
    """Files (relative) that raxel wrote in the existing folder ``path``, or None if raxel did not
    write it (no manifest and no legacy truth file)."""
    manifest = path / OUTPUT_MANIFEST
    if manifest.is_file():
        try:
            data = json.loads(manifest.read_text())
            return {Path(f) for f in data["files"] if isinstance(f, str) and not Path(f).is_absolute() and ".." not in Path(f).parts}
        except (OSError, ValueError, KeyError, TypeError):
            raise ValueError(f"{path}: its raxel manifest {OUTPUT_MANIFEST} is unreadable; remove the folder or choose another output") from None
    if any((path / m).is_file() for m in _LEGACY_MARKERS):  # an older raxel's output: its known file names
        known = re.compile(r"^(truth\.h5|truth\.json|camera\.json|[^/]+/\d+\.png|[^/]+/shot_\d+\.png)$")
        return {f.relative_to(path) for f in path.rglob("*") if f.is_file() and known.match(f.relative_to(path).as_posix())}
    return None


def _file_parent(path: Path) -> Path | None:
    """The nearest existing parent of ``path`` when it is a file (nothing can be created below
    it), else None."""
    parent = next((p for p in path.parents if p.exists()), None)
    return parent if parent is not None and not parent.is_dir() else None


def check_output_dir(path, overwrite: bool = False) -> None:
    """Raise ``ValueError`` naming ``path`` unless raxel may write the output folder ``path``: it does
    not exist, is empty, or raxel wrote it (its manifest or truth file is in it) - or ``overwrite``.
    Writing there never deletes a file raxel did not write (see :func:`atomic_dir`)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path}: output folder exists and is a file")
    if (blocking := _file_parent(path)) is not None:
        raise ValueError(f"{path}: cannot create the output folder, {blocking} is a file")
    if overwrite or not path.is_dir() or not any(path.iterdir()):
        return
    if _owned_files(path) is None:
        raise ValueError(f"{path}: output folder is not empty and was not written by raxel (no {OUTPUT_MANIFEST}); "
                         "choose another output or pass --overwrite (only raxel's own files are replaced)")


def check_output_file(path, overwrite: bool = False, *, option: str = "-o/--output") -> None:
    """Raise ``ValueError`` naming ``path`` unless raxel may write the output file ``path``: it does
    not exist (its folder exists or can be made) - or ``overwrite`` and it is a file. For outputs that
    gather a whole session (a registration of every pose), which a repeated command must not replace
    with a part of it by accident."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option}: {path} is a folder, expected a file name")
    if (blocking := _file_parent(path)) is not None:
        raise ValueError(f"{option}: cannot create {path}, {blocking} is a file")
    if path.exists() and not overwrite:
        raise ValueError(f"{option}: {path} exists; pass --overwrite to replace it, or choose another name")


def _process_gone(pid: int) -> bool:
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, OSError):
        return False
    return False


def remove_stale_parts(path, min_age_s: float = 3600.0) -> list[Path]:
    """Remove the temporary names that :func:`atomic_path` (``.NAME.PID.XXXXXXXX.part``) and
    :func:`atomic_dir` (``.NAME.part/``) use for the output ``path`` and that a killed run (SIGKILL,
    power loss) left behind; return what was removed.

    A file is stale when its process ``PID`` is gone; one without a PID (written by an older raxel)
    when it is older than ``min_age_s``; the ``.NAME.part`` folder of :func:`atomic_dir` is always
    stale (a second run on the same output folder would clash anyway). Nothing else is touched.
    """
    import shutil
    import time

    path = Path(path)
    if not path.parent.is_dir():
        return []
    removed = []
    file_part = re.compile(r"^\." + re.escape(path.name) + r"\.(?:(\d+)\.)?[A-Za-z0-9_]{8}\.part$")
    for p in path.parent.iterdir():
        if p.name == f".{path.name}.part" and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
            continue
        m = file_part.match(p.name)
        if not m or not p.is_file() or p.is_symlink():
            continue
        try:
            stale = _process_gone(int(m.group(1))) if m.group(1) else time.time() - p.stat().st_mtime > min_age_s
        except OSError:
            continue
        if stale:
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def _create_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ValueError(f"{path}: cannot create its folder, {next(p for p in path.parents if p.exists())} is a file") from None
    except OSError as err:
        raise type(err)(f"{path}: cannot create the folder {path.parent} ({err.strerror or err})") from None


@contextlib.contextmanager
def atomic_dir(path, overwrite: bool = False) -> Iterator[Path]:
    """Yield an empty temporary folder ``.NAME.part`` beside ``path``; its files land in ``path`` only
    if the block succeeds, with a manifest (:data:`OUTPUT_MANIFEST`) listing them.

    ``path`` must not exist, be empty or have been written by raxel (:func:`check_output_dir`;
    ``overwrite`` allows any folder). Of an existing folder only raxel's own files (those of its
    manifest, or the ones the new output replaces) are removed: whatever else is in it stays.
    A stale ``.NAME.part`` of a killed run is removed first.
    """
    import shutil

    path = Path(path)
    check_output_dir(path, overwrite)
    _create_parent(path)
    tmp = path.with_name(f".{path.name}.part")
    remove_stale_parts(path)
    try:
        tmp.mkdir()
    except OSError as err:
        raise type(err)(f"{path}: cannot write in {path.parent} ({err.strerror or err})") from None
    try:
        yield tmp
        new = sorted(f.relative_to(tmp) for f in tmp.rglob("*") if f.is_file() and f.name != OUTPUT_MANIFEST)
        (tmp / OUTPUT_MANIFEST).write_text(json.dumps({"format": "raxel.output", "version": 1,
                                                       "files": [f.as_posix() for f in new]}, indent=1) + "\n")
        if not path.exists():
            tmp.rename(path)
            return
        check_output_dir(path, overwrite)
        old = _owned_files(path) or set()
        for rel in sorted(old - set(new)):  # raxel's files of the last run that this one does not write
            (path / rel).unlink(missing_ok=True)
            for d in (path / rel).parents:  # and the folders that become empty
                if d == path or any(d.iterdir()):
                    break
                d.rmdir()
        for rel in new + [Path(OUTPUT_MANIFEST)]:
            dest = path / rel
            if dest.is_dir() and not dest.is_symlink():
                raise ValueError(f"{path}: {rel} is a folder, raxel would write a file there")
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp / rel, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def check_format(data: dict, path, expected: str, versions: tuple[int, ...]) -> int:
    """Check ``data['format'] == expected`` and a known ``data['version']``; return the version."""
    fmt = data.get("format")
    if fmt != expected:
        raise ValueError(f"{path}: format is {fmt!r}, expected {expected!r}")
    version = data.get("version")
    if version not in versions:
        raise ValueError(
            f"{path}: {expected} version {version!r} is not supported (this raxel reads {list(versions)})"
        )
    return version


def _umask() -> int:
    """The process umask, read without changing it where the system tells it (Linux); the fallback
    sets it for an instant to 077, never to 0 (another thread's new file would get mode 0666)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0o077)
    os.umask(umask)
    return umask
