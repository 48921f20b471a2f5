"""Flat textured planes the cameras look at: monitors showing patterns and printed targets.

Texture pixel (x, y) sits at (x * pitch_mm, y * pitch_mm, 0) in the plane's frame (x right,
y down, z away from a viewer in front), so pixel centres are at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .fileio import check_format, read_toml

__all__ = ["Plane", "load_screen", "screen_names", "SCREENS_FILE"]

SCREENS_FILE = Path(__file__).with_name("screens.toml")


@dataclass(frozen=True)
class Plane:
    """A screen or printed target.

    resolution : (width, height) texture pixels
    pitch_mm : size of one texture pixel, mm
    gamma : display gamma (luminance = black + (1 - black) * value**gamma); 1 for print
    black : relative luminance of value 0 (monitor black or ink reflectance)
    """

    name: str
    resolution: tuple[int, int]
    pitch_mm: float
    gamma: float = 2.2
    black: float = 0.01
    description: str = ""

    def __post_init__(self):
        if len(self.resolution) != 2 or min(self.resolution) < 2:
            raise ValueError(f"plane {self.name!r}: resolution must be (width, height) >= 2, got {self.resolution}")
        if not self.pitch_mm > 0:
            raise ValueError(f"plane {self.name!r}: pitch_mm must be > 0, got {self.pitch_mm}")
        object.__setattr__(self, "resolution", tuple(int(r) for r in self.resolution))

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the active area, mm."""
        return self.resolution[0] * self.pitch_mm, self.resolution[1] * self.pitch_mm

    @property
    def centre_mm(self) -> tuple[float, float]:
        """Plane-frame position of the centre of the active area, mm."""
        w, h = self.resolution
        return (w - 1) / 2 * self.pitch_mm, (h - 1) / 2 * self.pitch_mm

    def scaled(self, factor: float) -> "Plane":
        """Same physical plane with ``factor`` times the pixel count (pitch divided by ``factor``)."""
        res = tuple(max(2, int(round(r * factor))) for r in self.resolution)
        pitch = self.size_mm[0] / res[0]
        return Plane(self.name, res, pitch, self.gamma, self.black, self.description)


def _read_screens(path: Path = SCREENS_FILE) -> dict[str, Plane]:
    data = read_toml(path, "screens file")
    check_format(data, path, "raxel.screens", (1,))
    screens = {}
    for name, t in data.get("screens", {}).items():
        try:
            screens[name] = Plane(name, tuple(t["resolution"]), float(t["pitch_mm"]), float(t.get("gamma", 2.2)),
                                  float(t.get("black", 0.01)), str(t.get("description", "")))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: [screens.{name}]: {err}") from None
    return screens


def screen_names() -> list[str]:
    """Names of the shipped screens."""
    return list(_read_screens())


def load_screen(name_or_path) -> Plane:
    """A shipped screen by name (see ``screens.toml``), ``WIDTHxHEIGHT@PITCH_MM`` (e.g.
    ``1920x1080@0.311``; gamma 2.2, black 0.002), or the first screen of a screens TOML file."""
    import re

    shipped = _read_screens()
    text = str(name_or_path).strip()
    if text in shipped:
        return shipped[text]
    if m := re.fullmatch(r"(\d+)\s*[xX]\s*(\d+)(?:\s*@\s*(\S+?)\s*(?:mm)?)?", text):
        if m.group(3) is None:
            raise ValueError(f"screen {text!r}: give the pixel pitch too, WIDTHxHEIGHT@PITCH_MM (e.g. {text}@0.311), "
                             f"or a shipped screen ({', '.join(shipped)})")
        try:
            pitch = float(m.group(3))
        except ValueError:
            raise ValueError(f"screen {text!r}: pitch {m.group(3)!r} is not a number of mm") from None
        if not (pitch > 0 and pitch < 1e3):
            raise ValueError(f"screen {text!r}: pitch must be a finite number of mm > 0, got {m.group(3)}")
        return Plane(text, (int(m.group(1)), int(m.group(2))), pitch, 2.2, 0.002, f"{text} mm pitch")
    path = Path(text)
    if path.suffix == ".toml" and path.exists():
        screens = _read_screens(path)
        if not screens:
            raise ValueError(f"{path}: no [screens.NAME] table")
        return next(iter(screens.values()))
    raise ValueError(f"unknown screen {text!r} (shipped: {', '.join(shipped)}; WIDTHxHEIGHT@PITCH_MM; or a screens .toml file)")
