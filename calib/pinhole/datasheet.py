"""Pinhole models from a sensor datasheet and a lens focal length (no images needed).

The principal point is put at the centre of the read-out window and the focal length in pixels
is ``focal_length_mm / pixel_pitch_mm``; binning and cropping act as on the sensor: a crop
selects a window of full-resolution pixels, binning by ``b`` merges ``b x b`` pixels into one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigs import PinholeCamera

__all__ = ["SensorSpec", "SENSORS", "datasheet_camera", "pi_hq_camera"]


@dataclass(frozen=True, kw_only=True)
class SensorSpec:
    """An image sensor from its datasheet.

    resolution : (width, height) active pixels at full resolution
    pixel_pitch_mm : pixel size, mm (square pixels)
    """

    name: str
    resolution: tuple[int, int]
    pixel_pitch_mm: float


#: Shipped sensors by short name.
SENSORS = {
    "rpi-hq": SensorSpec(name="Raspberry Pi HQ camera (Sony IMX477)", resolution=(4056, 3040), pixel_pitch_mm=0.00155),
    "rpi-v2": SensorSpec(name="Raspberry Pi camera v2 (Sony IMX219)", resolution=(3280, 2464), pixel_pitch_mm=0.00112),
    "rpi-v3": SensorSpec(name="Raspberry Pi camera module 3 (Sony IMX708)", resolution=(4608, 2592), pixel_pitch_mm=0.0014),
}


def datasheet_camera(
    sensor: SensorSpec,
    focal_length_mm: float,
    *,
    binning: int = 1,
    crop: tuple[int, int, int, int] | None = None,
) -> PinholeCamera:
    """Distortion-free pinhole model of ``sensor`` behind a lens of ``focal_length_mm``.

    Parameters
    ----------
    sensor : the sensor (full resolution, pixel pitch in mm)
    focal_length_mm : lens focal length, mm
    binning : read-out binning factor (1, 2, ...); the image has ``crop_size // binning`` pixels
    crop : (x0, y0, width, height) read-out window in full-resolution pixels, or None for the
        whole sensor; the optical axis is assumed to meet the sensor at its centre

    Returns
    -------
    PinholeCamera with fx = fy = focal_length_mm / pixel_pitch_mm / binning, principal point at
    the sensor centre in the image's pixel coordinates, and no distortion.
    """
    w_full, h_full = (int(v) for v in sensor.resolution)
    if not (focal_length_mm > 0 and np.isfinite(focal_length_mm)):
        raise ValueError(f"focal_length_mm must be > 0, got {focal_length_mm}")
    if not sensor.pixel_pitch_mm > 0:
        raise ValueError(f"sensor {sensor.name!r}: pixel_pitch_mm must be > 0, got {sensor.pixel_pitch_mm}")
    if int(binning) != binning or binning < 1:
        raise ValueError(f"binning must be a positive integer, got {binning}")
    x0, y0, w, h = (0, 0, w_full, h_full) if crop is None else (int(v) for v in crop)
    if x0 < 0 or y0 < 0 or w < 1 or h < 1 or x0 + w > w_full or y0 + h > h_full:
        raise ValueError(f"crop {crop} does not fit the {w_full}x{h_full} sensor {sensor.name!r}")
    if w < binning or h < binning:
        raise ValueError(f"crop {w}x{h} is smaller than the binning {binning}")
    b = int(binning)
    f = focal_length_mm / sensor.pixel_pitch_mm / b
    # the sensor centre in full-resolution pixel coordinates, then in the cropped, binned image:
    # binned pixel i covers full pixels b*i .. b*i+b-1, centred at b*i + (b-1)/2
    cx = ((w_full - 1) / 2 - x0 - (b - 1) / 2) / b
    cy = ((h_full - 1) / 2 - y0 - (b - 1) / 2) / b
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return PinholeCamera((w // b, h // b), K)


def pi_hq_camera(focal_length_mm: float = 6.0, *, binning: int = 1, crop=None) -> PinholeCamera:
    """The Raspberry Pi HQ camera (4056x3040, 1.55 um) with a ``focal_length_mm`` lens (6 mm shipped).

    f = 6 / 0.00155 = 3871 px at full resolution; see :func:`datasheet_camera`.
    """
    return datasheet_camera(SENSORS["rpi-hq"], focal_length_mm, binning=binning, crop=crop)
