"""``opencv`` backend: ``cv2.VideoCapture`` of a device index, a stream URL or a video file.

Specs: ``opencv:0`` (device 0), ``opencv:rtsp://cam/stream`` or ``opencv:http://...`` (a URL: its
query stays in the URL), ``opencv:/path/video.avi?exposure_unit_us=100`` (a file; options only for
devices and files).

- Exposure is locked where the driver allows it: ``CAP_PROP_AUTO_EXPOSURE`` set to manual (V4L2's
  1; other back-ends 0.25), ``CAP_PROP_EXPOSURE`` = exposure / ``exposure_unit_us`` (option, default
  100: V4L2's ``exposure_absolute`` counts 100 us), ``CAP_PROP_GAIN`` = gain, ``CAP_PROP_AUTO_WB``
  off. What the driver accepted is in the settings (``locked``: False when it refused - then the
  capture check of a changing exposure cannot see what the camera does).
- A capture is the first frame started after the trigger: a device or stream queues frames, so
  frames are grabbed until one whose grab had to wait for the sensor (at least half a frame
  interval, ``1 / CAP_PROP_FPS``), at most ``flush`` (default 8) frames; a video file gives its next
  frame. The image is stored as read (8-bit BGR or grey, 16-bit where the driver gives it).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .cameras import Camera, CameraError, check_settings, option

__all__ = ["OpenCVCamera"]


class OpenCVCamera(Camera):
    backend = "opencv"

    def __init__(self, target: str, options: dict[str, str]):
        super().__init__(target, options)
        spec = f"opencv:{target}"
        unknown = sorted(set(options) - {"exposure_unit_us", "flush"})
        if unknown:
            raise ValueError(f"camera spec {spec!r}: unknown option {unknown[0]!r} (known: exposure_unit_us, flush)")
        self.unit_us = option(options, "exposure_unit_us", float, 100.0, spec, lambda v: v > 0)
        self.flush = option(options, "flush", int, 8, spec, lambda v: v >= 0)
        self.is_file = "://" not in target and not target.isdigit()
        if self.is_file and not Path(target).is_file():
            raise ValueError(f"camera spec {spec!r}: expected a device index, a URL or a video file")
        self.cap = None
        self.settings = None

    def open(self) -> "OpenCVCamera":
        import cv2

        source = int(self.target) if self.target.isdigit() else self.target
        self.cap = cv2.VideoCapture(source)
        if not self.cap.isOpened():
            raise CameraError(f"{self.camera_id}: cv2.VideoCapture cannot open it")
        self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        return self

    def configure(self, exposure_us: float, gain: float, **extra) -> dict:
        import cv2

        check_settings(exposure_us, gain, self.camera_id)
        if self.cap is None:
            self.open()
        c = self.cap
        manual = c.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1) or c.set(cv2.CAP_PROP_AUTO_EXPOSURE, 0.25)
        exposed = c.set(cv2.CAP_PROP_EXPOSURE, exposure_us / self.unit_us)
        gained = c.set(cv2.CAP_PROP_GAIN, gain)
        c.set(cv2.CAP_PROP_AUTO_WB, 0)
        read = c.get(cv2.CAP_PROP_EXPOSURE)
        self.settings = {"exposure_us": float(read * self.unit_us) if exposed and read > 0 else float(exposure_us),
                         "gain": float(c.get(cv2.CAP_PROP_GAIN)) if gained else float(gain),
                         "locked": bool(manual and exposed), "gain_set": bool(gained)}
        return dict(self.settings)

    def _grab_fresh(self) -> None:
        import cv2

        if self.is_file:
            if not self.cap.grab():
                raise CameraError(f"{self.camera_id}: no more frames in the file")
            return
        fps = self.cap.get(cv2.CAP_PROP_FPS)
        wait = 0.5 / fps if fps and fps > 0 else 0.005
        for _ in range(self.flush + 1):
            t = time.perf_counter()
            if not self.cap.grab():
                raise CameraError(f"{self.camera_id}: the camera gave no frame (lost?)")
            if time.perf_counter() - t >= wait:
                return

    def capture(self) -> tuple[np.ndarray, dict]:
        import cv2

        if self.settings is None:
            raise CameraError(f"{self.camera_id}: capture before configure")
        trigger = time.time()
        self._grab_fresh()
        ok, image = self.cap.retrieve()
        if not ok or image is None:
            raise CameraError(f"{self.camera_id}: the camera gave no frame (lost?)")
        stamp_ms = self.cap.get(cv2.CAP_PROP_POS_MSEC)
        top = np.iinfo(image.dtype).max if np.issubdtype(image.dtype, np.integer) else 1.0
        meta = {"exposure_us": self.settings["exposure_us"], "gain": self.settings["gain"],
                "sensor_timestamp_ns": int(stamp_ms * 1e6) if stamp_ms and stamp_ms > 0 else int(trigger * 1e9),
                "trigger_time": trigger, "backend": self.backend, "camera_id": self.camera_id,
                "bit_depth": 8 * image.dtype.itemsize, "max_value": int(top)}
        return image, meta

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None
