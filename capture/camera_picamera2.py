"""``picamera2`` backend: a Raspberry Pi camera (the Pi HQ's IMX477) at full resolution, raw.

Spec ``picamera2:N?format=png|dng`` (N: the camera number, default 0). What it does, in picamera2's
documented API:

- ``Picamera2(N)``; the largest sensor mode of ``sensor_modes`` with its *unpacked* raw format
  (e.g. ``SRGGB12``: 16-bit containers); ``create_still_configuration(raw={"format", "size"},
  buffer_count=2, queue=False)`` (no frame queued before the request), ``configure``, ``start``;
- ``configure(exposure_us, gain)``: ``set_controls`` with ``AeEnable`` and ``AwbEnable`` False,
  ``ExposureTime`` (us, int), ``AnalogueGain``, ``NoiseReductionMode`` 0 (off), ``Sharpness`` 0 and
  ``FrameDurationLimits`` that allow the exposure; then requests are read until their metadata report
  those values (controls take effect a few frames later) - an error when they never do;
- ``capture()``: ``capture_request()`` until a frame whose ``SensorTimestamp`` (CLOCK_BOOTTIME ns,
  the start of its exposure) is after the trigger; ``make_array("raw")`` viewed as uint16 and cropped
  to the mode's width is the Bayer mosaic as the sensor read it (no demosaicing, no denoise, no
  sharpening: nothing of the ISP touches the raw stream), stored as a 16-bit PNG with the values
  left-aligned (``<< (16 - bit_depth)``); with ``format=dng`` the request's ``save_dng`` file is
  stored instead (read by ``raxel decode`` through rawpy); ``release()`` every request.

Metadata: ``ExposureTime``, ``AnalogueGain`` and ``SensorTimestamp`` of the frame, plus
``SensorBlackLevels`` when given. Tested here only against a fake that follows the documented API
(tests/fakes/picamera2): it has never run on a Pi in this repository.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from .cameras import Camera, CameraError, EncodedFrame, check_settings, encode_png, option

__all__ = ["Picamera2Camera"]

#: frames to wait for the controls to take effect / for a frame exposed after the trigger
MAX_WAIT_FRAMES = 12


def _clock_ns() -> int:
    """The clock of libcamera's SensorTimestamp (CLOCK_BOOTTIME; monotonic where it is missing)."""
    return time.clock_gettime_ns(getattr(time, "CLOCK_BOOTTIME", time.CLOCK_MONOTONIC))


class Picamera2Camera(Camera):
    backend = "picamera2"

    def __init__(self, target: str, options: dict[str, str]):
        super().__init__(target or "0", options)
        spec = f"picamera2:{self.target}"
        unknown = sorted(set(options) - {"format"})
        if unknown:
            raise ValueError(f"camera spec {spec!r}: unknown option {unknown[0]!r} (known: format=png|dng)")
        self.format = options.get("format", "png")
        if self.format not in ("png", "dng"):
            raise ValueError(f"camera spec {spec!r}: format must be png or dng, got {self.format!r}")
        self.extension = self.format
        self.number = option({"n": self.target}, "n", int, 0, spec, lambda v: v >= 0)
        self.cam = None
        self.mode = None
        self.settings = None

    def open(self) -> "Picamera2Camera":
        try:
            from picamera2 import Picamera2
        except ImportError:
            raise CameraError(f"{self.camera_id}: the picamera2 module is not installed (on Raspberry Pi OS: "
                              f"sudo apt install python3-picamera2)") from None
        self.cam = Picamera2(self.number)
        modes = [m for m in self.cam.sensor_modes if m.get("unpacked")]
        if not modes:
            raise CameraError(f"{self.camera_id}: no sensor mode with an unpacked raw format")
        self.mode = max(modes, key=lambda m: (m["size"][0] * m["size"][1], m.get("bit_depth", 0)))
        config = self.cam.create_still_configuration(raw={"format": self.mode["unpacked"], "size": tuple(self.mode["size"])},
                                                     buffer_count=2, queue=False)
        self.cam.configure(config)
        self.cam.start()
        return self

    def configure(self, exposure_us: float, gain: float, **extra) -> dict:
        check_settings(exposure_us, gain, self.camera_id)
        if self.cam is None:
            self.open()
        exposure = int(round(exposure_us))
        frame_us = exposure + 2000
        self.cam.set_controls({"AeEnable": False, "AwbEnable": False, "ExposureTime": exposure,
                               "AnalogueGain": float(gain), "NoiseReductionMode": 0, "Sharpness": 0.0,
                               "FrameDurationLimits": (frame_us, max(frame_us, 100_000))})
        for _ in range(MAX_WAIT_FRAMES):
            request = self.cam.capture_request()
            try:
                md = request.get_metadata()
            finally:
                request.release()
            if abs(md.get("ExposureTime", -1) - exposure) <= max(0.01 * exposure, 100) and \
                    abs(md.get("AnalogueGain", -1) - gain) <= 0.02 * gain:
                break
        else:
            raise CameraError(f"{self.camera_id}: the camera reports exposure {md.get('ExposureTime')} us, gain "
                              f"{md.get('AnalogueGain')} after {MAX_WAIT_FRAMES} frames, not the {exposure} us, {gain:g} asked")
        self.settings = {"exposure_us": float(md["ExposureTime"]), "gain": float(md["AnalogueGain"]),
                         "sensor_mode": {"format": self.mode["unpacked"], "size": list(self.mode["size"]),
                                         "bit_depth": int(self.mode.get("bit_depth", 16))}}
        return dict(self.settings)

    def _fresh_request(self):
        """(request, trigger time, metadata) of the first frame exposed after now."""
        if self.settings is None:
            raise CameraError(f"{self.camera_id}: capture before configure")
        trigger, trigger_ns = time.time(), _clock_ns()
        for _ in range(MAX_WAIT_FRAMES):
            request = self.cam.capture_request()
            md = request.get_metadata()
            if md.get("SensorTimestamp", 0) >= trigger_ns:
                return request, trigger, md
            request.release()
        raise CameraError(f"{self.camera_id}: no frame exposed after the trigger within {MAX_WAIT_FRAMES} frames")

    def _metadata(self, md: dict, trigger: float) -> dict:
        bits = self.settings["sensor_mode"]["bit_depth"]
        out = {"exposure_us": float(md["ExposureTime"]), "gain": float(md["AnalogueGain"]),
               "sensor_timestamp_ns": int(md["SensorTimestamp"]), "trigger_time": trigger, "backend": self.backend,
               "camera_id": self.camera_id, "bit_depth": bits,
               "max_value": (2**bits - 1) << (16 - bits) if self.format == "png" else 2**bits - 1}
        if "SensorBlackLevels" in md:
            out["black_levels"] = [int(v) for v in md["SensorBlackLevels"]]
        return out

    def _mosaic(self, request) -> np.ndarray:
        raw = request.make_array("raw")
        w, h = self.settings["sensor_mode"]["size"]
        mosaic = np.ascontiguousarray(raw).view(np.uint16)[:h, :w]
        return mosaic

    def capture(self) -> tuple[np.ndarray, dict]:
        return self._capture()[1:]

    def _capture(self):
        request, trigger, md = self._fresh_request()
        try:
            mosaic = self._mosaic(request)
            bits = self.settings["sensor_mode"]["bit_depth"]
            data = None
            if self.format == "dng":
                fd, tmp = tempfile.mkstemp(suffix=".dng")
                os.close(fd)
                try:
                    request.save_dng(tmp)
                    data = Path(tmp).read_bytes()
                finally:
                    os.unlink(tmp)
                image = mosaic.copy()
            else:
                image = (mosaic << (16 - bits)).astype(np.uint16)
        finally:
            request.release()
        return data, image, self._metadata(md, trigger)

    def capture_encoded(self) -> EncodedFrame:
        data, image, meta = self._capture()
        return EncodedFrame(data if data is not None else encode_png(image), self.format, image, meta)

    def close(self) -> None:
        if self.cam is not None:
            try:
                self.cam.stop()
            finally:
                self.cam.close()
                self.cam = None
