"""Small file helpers shared by every saver: atomic writes and versioned-format checks."""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "atomic_dir", "write_json", "read_json", "read_toml", "check_format"]


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    A failed write never leaves a half-written ``path`` behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():  # mkstemp makes the file 0600: give it the permissions a plain open() would
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _dumps(data) -> str:
    """Indented JSON with lists of numbers kept on one line."""
    text = json.dumps(data, indent=2)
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


@contextlib.contextmanager
def atomic_dir(path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path``; it replaces ``path`` only if the block succeeds."""
    import shutil

    path = Path(path)
    tmp = path.with_name(f".{path.name}.part")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        tmp.rename(path)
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
