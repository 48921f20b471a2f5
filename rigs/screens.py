"""Textured planes the cameras look at: monitors showing patterns and printed targets.

Texture pixel (x, y) sits at (x * pitch_x, y * pitch_y, 0) in the plane's frame (x right,
y down, z away from a viewer in front), so pixel centres are at integer coordinates. A monitor
is a physical object too (:mod:`rigs.screen_optics`): its emitters may lie on a bowed surface
(``bow_mm``) under a cover glass (``glass_mm``, ``glass_index``) that refracts every camera ray,
and on an RGB-stripe panel the red and blue emitters of a pixel sit a third of a pixel left and
right of the green (``subpixels``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .fileio import check_format, read_toml

__all__ = ["Plane", "load_screen", "screen_names", "SCREENS_FILE", "SUBPIXEL_LAYOUTS", "subpixel_offset_px"]

#: sub-pixel layouts: the x offset (texture pixels) of the red, green and blue emitters from the pixel centre
SUBPIXEL_LAYOUTS = {"none": (0.0, 0.0, 0.0), "rgb-stripe": (-1 / 3, 0.0, 1 / 3), "bgr-stripe": (1 / 3, 0.0, -1 / 3)}


def subpixel_offset_px(layout: str, weights) -> float:
    """x offset (texture pixels) of the emitter a reader with colour ``weights`` (r, g, b) sees:
    the weighted mean of the layout's emitter offsets (grey Rec. 709: 0.03 px on an RGB stripe)."""
    if layout not in SUBPIXEL_LAYOUTS:
        raise ValueError(f"unknown sub-pixel layout {layout!r} (known: {', '.join(SUBPIXEL_LAYOUTS)})")
    w = np.asarray(weights, dtype=float)
    if w.shape != (3,) or not np.isfinite(w).all() or w.sum() <= 0:
        raise ValueError(f"colour weights must be 3 finite numbers with a positive sum, got {weights}")
    return float(np.dot(SUBPIXEL_LAYOUTS[layout], w) / w.sum())

SCREENS_FILE = Path(__file__).with_name("screens.toml")


@dataclass(frozen=True)
class Plane:
    """A screen or printed target.

    resolution : (width, height) texture pixels
    pitch_mm : size of one texture pixel along x, mm
    gamma : display gamma (luminance = black + (1 - black) * value**gamma); 1 for print
    black : relative luminance of value 0 (monitor black or ink reflectance)
    pitch_y_mm : size along y, mm (None: square pixels, ``pitch_mm``)
    glass_mm : thickness of the cover glass and films over the emitters, mm (0: none)
    glass_index : its refractive index
    bow_mm : (x, y) how far the edges of the active area come toward the viewer from the centre,
        mm (parabolic; negative: the centre bulges toward the viewer); see :mod:`rigs.screen_optics`
    subpixels : ``"none"``, ``"rgb-stripe"`` or ``"bgr-stripe"`` (:data:`SUBPIXEL_LAYOUTS`)
    """

    name: str
    resolution: tuple[int, int]
    pitch_mm: float
    gamma: float = 2.2
    black: float = 0.01
    description: str = ""
    pitch_y_mm: float | None = None
    glass_mm: float = 0.0
    glass_index: float = 1.52
    bow_mm: tuple[float, float] = (0.0, 0.0)
    subpixels: str = "none"

    def __post_init__(self):
        if len(self.resolution) != 2 or min(self.resolution) < 2:
            raise ValueError(f"plane {self.name!r}: resolution must be (width, height) >= 2, got {self.resolution}")
        if not (self.pitch_mm > 0 and np.isfinite(self.pitch_mm)):
            raise ValueError(f"plane {self.name!r}: pitch_mm must be a finite number > 0, got {self.pitch_mm}")
        if self.pitch_y_mm is not None and not (self.pitch_y_mm > 0 and np.isfinite(self.pitch_y_mm)):
            raise ValueError(f"plane {self.name!r}: pitch_y_mm must be a finite number > 0, got {self.pitch_y_mm}")
        if not (0 <= self.glass_mm < 20):
            raise ValueError(f"plane {self.name!r}: glass_mm must be in [0, 20) mm, got {self.glass_mm}")
        if not (1 <= self.glass_index < 4):
            raise ValueError(f"plane {self.name!r}: glass_index must be in [1, 4), got {self.glass_index}")
        bow = tuple(float(b) for b in self.bow_mm)
        if len(bow) != 2 or not all(np.isfinite(bow)) or max(abs(b) for b in bow) > 0.05 * min(self.size_mm):
            raise ValueError(f"plane {self.name!r}: bow_mm must be (x, y) mm, each under 5 % of the screen size, got {self.bow_mm}")
        if self.subpixels not in SUBPIXEL_LAYOUTS:
            raise ValueError(f"plane {self.name!r}: unknown subpixels {self.subpixels!r} (known: {', '.join(SUBPIXEL_LAYOUTS)})")
        object.__setattr__(self, "resolution", tuple(int(r) for r in self.resolution))
        object.__setattr__(self, "bow_mm", bow)

    @property
    def pitch_xy(self) -> tuple[float, float]:
        """(x, y) size of one texture pixel, mm."""
        return float(self.pitch_mm), float(self.pitch_mm if self.pitch_y_mm is None else self.pitch_y_mm)

    @property
    def is_ideal(self) -> bool:
        """Flat, without glass: texture pixels on the plane z = 0."""
        return self.glass_mm == 0 and self.bow_mm == (0.0, 0.0)

    def optics(self) -> dict:
        """Keyword arguments of :func:`rigs.screen_optics.apparent_points` for this screen."""
        (cx, cy), (w, h) = self.centre_mm, self.size_mm
        return {"glass_mm": float(self.glass_mm), "index": float(self.glass_index), "bow_mm": self.bow_mm,
                "centre_mm": (cx, cy), "half_size_mm": (w / 2, h / 2)}

    def replace(self, **changes) -> "Plane":
        """A copy with ``changes`` (dataclass fields)."""
        import dataclasses

        return dataclasses.replace(self, **changes)

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the active area, mm."""
        px, py = self.pitch_xy
        return self.resolution[0] * px, self.resolution[1] * py

    @property
    def centre_mm(self) -> tuple[float, float]:
        """Plane-frame position of the centre of the active area, mm."""
        w, h = self.resolution
        px, py = self.pitch_xy
        return (w - 1) / 2 * px, (h - 1) / 2 * py

    def scaled(self, factor: float) -> "Plane":
        """Same physical plane with ``factor`` times the pixel count (pitch divided by ``factor``)."""
        res = tuple(max(2, int(round(r * factor))) for r in self.resolution)
        w, h = self.size_mm
        py = None if self.pitch_y_mm is None else h / res[1]
        return self.replace(resolution=res, pitch_mm=w / res[0], pitch_y_mm=py)


def _read_screens(path: Path = SCREENS_FILE) -> dict[str, Plane]:
    data = read_toml(path, "screens file")
    check_format(data, path, "raxel.screens", (1,))
    screens = {}
    for name, t in data.get("screens", {}).items():
        try:
            screens[name] = _plane_from_table(name, t)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: [screens.{name}]: {err}") from None
    return screens


_KEYS = {"description", "resolution", "pitch_mm", "size_mm", "gamma", "black", "glass_mm", "glass_index", "bow_mm", "subpixels"}


def _plane_from_table(name: str, t: dict) -> Plane:
    unknown = set(t) - _KEYS
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(sorted(unknown))} (known: {', '.join(sorted(_KEYS))})")
    if "pitch_mm" not in t and "size_mm" not in t:
        raise ValueError("give pitch_mm (the pixel pitch) or size_mm (the active area [width, height] mm), or both")
    resolution = tuple(t["resolution"])
    size = _size_mm(t["size_mm"], resolution) if "size_mm" in t else None
    pitch = t["pitch_mm"] if "pitch_mm" in t else [w / r for w, r in zip(size, resolution)]
    if isinstance(pitch, (list, tuple)):
        if len(pitch) != 2:
            raise ValueError(f"pitch_mm must be a number or [x, y] mm, got {pitch}")
        px, py = float(pitch[0]), float(pitch[1])
    else:
        px, py = float(pitch), None
    if size is not None:
        _check_size(size, resolution, (px, px if py is None else py))
    return Plane(name, tuple(t["resolution"]), px, float(t.get("gamma", 2.2)), float(t.get("black", 0.01)),
                 str(t.get("description", "")), pitch_y_mm=py, glass_mm=float(t.get("glass_mm", 0.0)),
                 glass_index=float(t.get("glass_index", 1.52)), bow_mm=tuple(t.get("bow_mm", (0.0, 0.0))),
                 subpixels=str(t.get("subpixels", "none")))


#: relative difference between size_mm and resolution x pitch_mm that a datasheet's rounding allows
SIZE_TOLERANCE = 0.005


def _size_mm(value, resolution) -> tuple[float, float]:
    if not (isinstance(value, (list, tuple)) and len(value) == 2):
        raise ValueError(f"size_mm must be the active area [width, height] mm, got {value!r}")
    size = tuple(float(v) for v in value)
    if not all(np.isfinite(v) and v > 0 for v in size):
        raise ValueError(f"size_mm must be two finite lengths > 0 mm, got {value!r}")
    if len(resolution) != 2:
        raise ValueError(f"resolution must be (width, height), got {resolution}")
    return size


def _check_size(size, resolution, pitch) -> None:
    """The declared active area against resolution x pitch: a mismatch means one of the three is
    wrong (a full-HD resolution for a 4K panel halves every length in the calibration)."""
    got = [r * p for r, p in zip(resolution, pitch)]
    if any(abs(g - s) > SIZE_TOLERANCE * s for g, s in zip(got, size)):
        fit = " x ".join(f"{s / p:.0f}" for s, p in zip(size, pitch))
        raise ValueError(f"resolution {resolution[0]}x{resolution[1]} x pitch {pitch[0]:g} mm = {got[0]:.1f} x {got[1]:.1f} mm, "
                         f"but size_mm says {size[0]:g} x {size[1]:g} mm: one of them is wrong (at this pitch the panel "
                         f"would have {fit} pixels)")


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
