"""Phase-shift sequences: what each displayed frame shows, and the file that describes it.

A phase frame on axis ``a`` with ``periods`` p and shift ``delta`` shows, at screen coordinate
``c`` along that axis (x = i is the centre of screen column i, y = j the centre of row j)::

    value(c) = mean + amplitude * cos(sign * 2 pi * p * (c - origin_a) / length_a + phase_offset + delta)

so the phase a decoder recovers from the frames of one (axis, periods) group is
``theta = sign * 2 pi p (c - origin) / length + phase_offset`` (mod 2 pi). ``sign``,
``phase_offset``, the per-axis ``origin`` and ``length`` and any list of shifts per group describe
captures made by other generators too (sine instead of cosine: ``phase_offset = -pi/2``; phase
decreasing along the axis: ``sign = -1``). Frames may come in any order; ``white`` and ``black``
frames carry no phase.

Captured files: frame ``index`` of a pose is the file its own ``file`` entry names, else the name
the file-name pattern (``files``, e.g. ``"{axis}_p{periods:g}_s{step+1}.bmp"``; default
``"{index:04d}"``) gives it; a name without an image extension matches any (see
:data:`NAME_FIELDS` and :meth:`PhaseSequence.file_names`).

File: ``sequence.json``, format ``"raxel.phase-sequence"`` version 1 (``files``, ``file`` and
optional ``mean`` / ``amplitude`` are optional fields of version 1: files without them mean what
they meant before).
"""

from __future__ import annotations

import json
import math
import re
import string
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

__all__ = ["Frame", "PhaseSequence", "load_sequence", "FORMAT", "VERSION"]

FORMAT = "raxel.phase-sequence"
VERSION = 1
AXES = ("x", "y")
KINDS = ("phase", "white", "black")
#: file names of the frames when neither the frame nor the sequence names them: ``0000.png`` ...
DEFAULT_FILES = "{index:04d}"
#: fields of a file-name pattern (``str.format`` syntax, e.g. ``{index:04d}``, ``{periods:g}``):
#: index (the frame's index), kind, axis, periods (an int when whole), step (0-based position of
#: the frame in its (axis, periods) group, in display order); integer fields take an offset,
#: ``{step+1}``, ``{index-1:03d}``
NAME_FIELDS = ("index", "kind", "axis", "periods", "step")


@dataclass(frozen=True, kw_only=True)
class Frame:
    """One displayed frame.

    index : frame number (file ``NNNN.ext`` of a capture)
    kind : "phase", "white" or "black"
    axis : "x" (fringes vary along screen columns) or "y" (along rows); phase frames only
    periods : fringe periods across the axis length (may be fractional); phase frames only
    shift : phase shift delta, radians; phase frames only
    file : the frame's file in a pose folder (relative, "/" separated); None: named by the pattern
    """

    index: int
    kind: str = "phase"
    axis: str | None = None
    periods: float | None = None
    shift: float | None = None
    file: str | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"frame {self.index}: kind must be one of {KINDS}, got {self.kind!r}")
        if self.kind == "phase":
            if self.axis not in AXES:
                raise ValueError(f"frame {self.index}: axis must be 'x' or 'y', got {self.axis!r}")
            if self.periods is None or not (float(self.periods) > 0 and math.isfinite(float(self.periods))):
                raise ValueError(f"frame {self.index}: periods must be a positive number, got {self.periods!r}")
            if self.shift is None or not math.isfinite(float(self.shift)):
                raise ValueError(f"frame {self.index}: shift must be a finite number (radians), got {self.shift!r}")
            object.__setattr__(self, "periods", float(self.periods))
            object.__setattr__(self, "shift", float(self.shift))
        if self.file is not None:
            object.__setattr__(self, "file", _check_name(self.file, f"frame {self.index}: file"))

    def to_dict(self) -> dict:
        out = {"index": self.index, "kind": self.kind}
        if self.kind == "phase":
            out.update(axis=self.axis, periods=self.periods, shift=self.shift)
        if self.file is not None:
            out["file"] = self.file
        return out


def _check_name(name, what: str) -> str:
    """A relative "/"-separated file name inside a pose folder (no "..", not absolute)."""
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"{what} must be a non-empty file name, got {name!r}")
    path = PurePosixPath(name)
    if path.is_absolute() or ".." in path.parts or "\\" in name or "\0" in name:
        raise ValueError(f"{what} must be a relative name inside the pose folder (\"/\" separated, no \"..\"), got {name!r}")
    return name


class _Missing(Exception):
    """A pattern field the frame has not (e.g. axis of a white frame)."""


class _NameFormatter(string.Formatter):
    """``str.format`` with named fields only (:data:`NAME_FIELDS`) and ``{field+N}`` offsets."""

    def get_field(self, field_name, args, kwargs):
        m = re.fullmatch(r"([A-Za-z_]\w*)(?:\s*([+-])\s*(\d+))?", field_name)
        if not m or m.group(1) not in NAME_FIELDS:
            raise ValueError(f"unknown field {{{field_name}}} (fields: {', '.join(NAME_FIELDS)})")
        key = m.group(1)
        value = kwargs[key]
        if value is None:
            raise _Missing(key)
        if m.group(2):
            if not isinstance(value, int):
                raise ValueError(f"{{{field_name}}}: only integer fields (index, step, whole periods) take an offset")
            value = value + int(m.group(3)) * (1 if m.group(2) == "+" else -1)
        return value, key


_NAMES = _NameFormatter()


@dataclass(frozen=True, kw_only=True)
class PhaseSequence:
    """A phase-shift sequence (see the module docstring for the intensity convention).

    screen_size : (width, height), screen pixels
    frames : frames in display order (indices unique)
    sign : +1 or -1, direction of increasing phase along each axis
    phase_offset : radians added to every frame's phase
    origin : {"x": .., "y": ..} screen coordinate where the phase is zero (default 0, column 0's centre)
    length : {"x": .., "y": ..} screen pixels over which ``periods`` periods are counted (default
        the screen width / height)
    mean, amplitude : displayed value = mean + amplitude * cos(...), as the generator states
        them (raxel's: in [0, 1] of full scale); optional and informational - the decoder does not
        use them, :func:`patterns.render_frame` does (0.5, 0.5 when absent)
    gamma : display gamma the frames were pre-compensated for (None: linear values)
    bit_depth : 8 or 16, bits of the frame images
    files : file-name pattern of the frames in a pose folder (see :meth:`file_names`); None: the
        default ``"{index:04d}"`` (any image extension)
    """

    screen_size: tuple[int, int]
    frames: tuple[Frame, ...]
    sign: int = 1
    phase_offset: float = 0.0
    origin: dict = field(default_factory=dict)
    length: dict = field(default_factory=dict)
    mean: float | None = None
    amplitude: float | None = None
    gamma: float | None = None
    bit_depth: int = 8
    files: str | None = None

    def __post_init__(self):
        w, h = (int(v) for v in self.screen_size)
        if w < 2 or h < 2:
            raise ValueError(f"screen_size must be (width, height) >= 2, got {self.screen_size}")
        object.__setattr__(self, "screen_size", (w, h))
        object.__setattr__(self, "frames", tuple(self.frames))
        if self.sign not in (1, -1):
            raise ValueError(f"sign must be +1 or -1, got {self.sign!r}")
        if self.bit_depth not in (8, 16):
            raise ValueError(f"bit_depth must be 8 or 16, got {self.bit_depth!r}")
        for name in ("mean", "amplitude"):
            value = getattr(self, name)
            if value is not None:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ValueError(f"{name} must be a finite number or absent, got {value!r}")
                object.__setattr__(self, name, float(value))
        if self.gamma is not None and not (self.gamma > 0 and math.isfinite(self.gamma)):
            raise ValueError(f"gamma must be a finite number > 0 or None, got {self.gamma!r}")
        extent = dict(zip(AXES, (w, h)))
        origin = {a: float(self.origin.get(a, 0.0)) for a in AXES}
        length = {a: float(self.length.get(a, extent[a])) for a in AXES}
        if unknown := set(self.origin) - set(AXES) | set(self.length) - set(AXES):
            raise ValueError(f"origin/length keys must be 'x' or 'y', got {sorted(unknown)}")
        if any(not v > 0 for v in length.values()):
            raise ValueError(f"length must be > 0 per axis, got {length}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "length", length)
        seen = set()
        for f in self.frames:
            if f.index in seen:
                raise ValueError(f"frame index {f.index} appears twice")
            seen.add(f.index)
        if not any(f.kind == "phase" for f in self.frames):
            raise ValueError("a sequence needs at least one phase frame")
        if self.files is not None:
            _check_name(self.files, "files")
        self.file_names()   # every frame gets a distinct name

    # -- queries -------------------------------------------------------------------------------

    def extent(self, axis: str) -> int:
        """Screen pixels along ``axis`` (width for x, height for y)."""
        return self.screen_size[AXES.index(axis)]

    @property
    def axes(self) -> tuple[str, ...]:
        """Axes with phase frames, in the order x, y."""
        return tuple(a for a in AXES if any(f.kind == "phase" and f.axis == a for f in self.frames))

    def groups(self) -> dict[tuple[str, float], list[Frame]]:
        """Phase frames grouped by ``(axis, periods)``, each list in display order."""
        out: dict[tuple[str, float], list[Frame]] = {}
        for f in self.frames:
            if f.kind == "phase":
                out.setdefault((f.axis, f.periods), []).append(f)
        return out

    @property
    def indices(self) -> tuple[int, ...]:
        return tuple(f.index for f in self.frames)

    def file_names(self, pattern: str | None = None) -> dict[int, str]:
        """``{index: file name}`` of every frame, in display order.

        A frame's own ``file`` wins; the others are named by ``pattern`` (e.g. a command line
        override), else the sequence's ``files``, else :data:`DEFAULT_FILES` - a ``str.format``
        pattern over :data:`NAME_FIELDS`. A name without an image extension (such as the default
        ``0000``) stands for that name with any supported extension. ValueError when the pattern
        is malformed, uses a field a frame has not (axis of a white frame: give it a ``file``) or
        names two frames alike.
        """
        pattern = pattern if pattern is not None else self.files if self.files is not None else DEFAULT_FILES
        _check_name(pattern, "file-name pattern")
        steps: dict = {}
        names: dict[int, str] = {}
        owner: dict[str, int] = {}
        for f in self.frames:
            step = None
            if f.kind == "phase":
                step = steps[(f.axis, f.periods)] = steps.get((f.axis, f.periods), -1) + 1
            if f.file is not None:
                name = f.file
            else:
                periods = None if f.periods is None else int(f.periods) if f.periods.is_integer() else f.periods
                try:
                    name = _NAMES.format(pattern, index=f.index, kind=f.kind, axis=f.axis, periods=periods, step=step)
                except _Missing as err:
                    raise ValueError(f"file-name pattern {pattern!r}: frame {f.index} ({f.kind}) has no {err}; "
                                     f"give it its own \"file\"") from None
                except (ValueError, IndexError, KeyError, TypeError) as err:
                    raise ValueError(f"file-name pattern {pattern!r}: {err}") from None
                name = _check_name(name, f"file-name pattern {pattern!r} for frame {f.index}")
            if name in owner:
                raise ValueError(f"frames {owner[name]} and {f.index} both have the file name {name!r} "
                                 f"(file-name pattern {pattern!r})")
            owner[name] = f.index
            names[f.index] = name
        return names

    # -- serialisation -------------------------------------------------------------------------

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "screen_size": list(self.screen_size),
            "convention": {
                "intensity": "mean + amplitude * cos(sign * 2 pi periods (c - origin) / length + phase_offset + shift)",
                "coordinate": "screen pixels; x = i is the centre of column i, y = j the centre of row j",
                "sign": self.sign,
                "phase_offset": self.phase_offset,
                "origin": self.origin,
                "length": self.length,
            },
            **({} if self.mean is None else {"mean": self.mean}),
            **({} if self.amplitude is None else {"amplitude": self.amplitude}),
            "gamma": self.gamma,
            "bit_depth": self.bit_depth,
            **({} if self.files is None else {"files": self.files}),
            "frames": [f.to_dict() for f in self.frames],
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_dict(cls, data: dict, source: str = "sequence") -> "PhaseSequence":
        """Build from a ``sequence.json`` dictionary; ValueError naming ``source`` when it is not one."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"{source}: format is {got!r}, expected {FORMAT!r}")
        if data.get("version") != VERSION:
            raise ValueError(f"{source}: {FORMAT} version {data.get('version')!r} is not supported (this raxel reads [{VERSION}])")
        try:
            conv = data.get("convention", {})
            frames = [
                Frame(index=_index(f["index"]), kind=str(f.get("kind", "phase")), axis=f.get("axis"),
                      periods=f.get("periods"), shift=f.get("shift"), file=f.get("file"))
                for f in data["frames"]
            ]
            return cls(
                screen_size=tuple(data["screen_size"]),
                frames=frames,
                sign=int(conv.get("sign", 1)),
                phase_offset=float(conv.get("phase_offset", 0.0)),
                origin=dict(conv.get("origin", {})),
                length=dict(conv.get("length", {})),
                mean=data.get("mean"),
                amplitude=data.get("amplitude"),
                gamma=None if data.get("gamma") is None else float(data["gamma"]),
                bit_depth=int(data.get("bit_depth", 8)),
                files=data.get("files"),
            )
        except (KeyError, TypeError, ValueError) as err:
            detail = f"missing key {err}" if isinstance(err, KeyError) else str(err)
            raise ValueError(f"{source}: invalid phase sequence ({detail})") from None

    def save(self, path) -> None:
        """Write ``sequence.json`` atomically."""
        from ._files import atomic_path

        with atomic_path(path) as tmp:
            tmp.write_text(self.to_json() + "\n")


def _index(value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value < 0:
        raise ValueError(f"frame index must be an integer >= 0, got {value!r}")
    return int(value)


def load_sequence(path) -> PhaseSequence:
    """Read a ``sequence.json`` (format "raxel.phase-sequence" v1); ValueError/OSError naming the file."""
    path = Path(path)
    if path.is_dir():
        path = path / "sequence.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such sequence file") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a valid JSON file ({err})") from None
    return PhaseSequence.from_dict(data, str(path))
