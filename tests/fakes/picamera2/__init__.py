"""A fake of picamera2 for tests: the documented API that capture/camera_picamera2.py uses, with a
free-running simulated IMX477 behind it (nothing here talks to hardware).

Followed from the Picamera2 manual: ``Picamera2(camera_num)``, ``camera_properties``
(``Model``, ``PixelArraySize``), ``sensor_modes`` (``format``, ``unpacked``, ``bit_depth``, ``size``),
``create_still_configuration(main, lores, raw, ..., buffer_count, queue, controls)`` -> dict,
``configure``, ``set_controls`` (controls take effect two frames later, as libcamera's pipeline
delays them), ``start``, ``capture_request()`` -> a request with ``make_array("raw")`` (uint8 rows
with a padded stride: the unpacked 16-bit samples), ``get_metadata()`` (``SensorTimestamp``
CLOCK_BOOTTIME ns at the start of exposure, ``ExposureTime``, ``AnalogueGain``, ``SensorBlackLevels``),
``save_dng(filename, name="raw")``, ``release()``; ``stop``, ``close``.

With ``queue=True`` (picamera2's default) ``capture_request`` returns the newest finished frame at
once - possibly exposed before the call -, with ``queue=False`` it waits for the next one.
The sensor size is ``FAKE_PICAMERA2_SIZE`` (``WxH``, default 256x192); its scene is a smooth
gradient whose level scales with exposure x gain, with Poisson-Gaussian noise. ``FAKE_PICAMERA2_LOG``
names a JSON-lines file where every set_controls call is appended (for tests across processes).
"""

import json
import os
import threading
import time

import numpy as np

__all__ = ["Picamera2"]

FRAME_S = 0.02          # 50 fps free-running
CONTROL_DELAY = 2       # frames until set_controls takes effect
BLACK_12 = 256
KNOWN_CONTROLS = {"ExposureTime", "AnalogueGain", "AeEnable", "AwbEnable", "NoiseReductionMode", "Sharpness",
                  "FrameDurationLimits", "ColourGains"}


def _now_ns():
    return time.clock_gettime_ns(getattr(time, "CLOCK_BOOTTIME", time.CLOCK_MONOTONIC))


def _size():
    w, h = (int(v) for v in os.environ.get("FAKE_PICAMERA2_SIZE", "256x192").split("x"))
    return w, h


class _Request:
    def __init__(self, cam, frame_no, start_ns, controls):
        self.cam, self.frame_no, self.start_ns, self.controls = cam, frame_no, start_ns, dict(controls)
        self.released = False
        w, h = cam.raw_size
        rng = np.random.default_rng(frame_no)
        yy, xx = np.mgrid[:h, :w]
        scene = 0.2 + 0.6 * (xx / max(1, w - 1)) * (0.5 + 0.5 * yy / max(1, h - 1))
        electrons = scene * 8000.0 * self.controls["ExposureTime"] * self.controls["AnalogueGain"] / 20000.0
        dn = rng.poisson(np.maximum(electrons, 0)) * (4095 - BLACK_12) / 10000.0 + BLACK_12 + rng.normal(0, 2, (h, w))
        self.mosaic = np.clip(np.rint(dn), 0, 4095).astype(np.uint16)

    def make_array(self, name):
        if self.released:
            raise RuntimeError("request already released")
        if name != "raw":
            raise RuntimeError(f"fake picamera2: only the raw stream is configured, not {name!r}")
        h, w = self.mosaic.shape
        stride = 2 * w + 32   # padded rows, as the ISP's buffers are
        out = np.zeros((h, stride), np.uint8)
        out[:, :2 * w] = self.mosaic.astype("<u2").view(np.uint8).reshape(h, 2 * w)
        return out

    def get_metadata(self):
        return {"SensorTimestamp": self.start_ns, "ExposureTime": int(self.controls["ExposureTime"]),
                "AnalogueGain": float(self.controls["AnalogueGain"]), "SensorBlackLevels": [BLACK_12 << 4] * 4,
                "FrameDuration": int(FRAME_S * 1e6)}

    def save_dng(self, filename, name="raw"):
        from dng_writer import write_dng

        write_dng(filename, self.mosaic, BLACK_12, 4095)

    def release(self):
        self.released = True
        self.cam.outstanding -= 1


class Picamera2:
    def __init__(self, camera_num=0):
        if camera_num != 0:
            raise IndexError(f"fake picamera2: no camera {camera_num} (one camera)")
        w, h = _size()
        self.camera_properties = {"Model": "imx477", "PixelArraySize": (w, h)}
        self.sensor_modes = [
            {"format": "SRGGB10_CSI2P", "unpacked": "SRGGB10", "bit_depth": 10, "size": (w // 2, h // 2)},
            {"format": "SRGGB12_CSI2P", "unpacked": "SRGGB12", "bit_depth": 12, "size": (w, h)},
        ]
        self.controls = {"ExposureTime": 10000, "AnalogueGain": 1.0, "AeEnable": True, "AwbEnable": True}
        self.pending = []     # (frame number from which it applies, controls)
        self.config = None
        self.started = None
        self.raw_size = None
        self.outstanding = 0
        self.lock = threading.Lock()

    def create_still_configuration(self, main=None, lores=None, raw=None, transform=None, colour_space=None,
                                   buffer_count=1, queue=True, controls=None, display=None, encode=None, sensor=None):
        return {"use_case": "still", "main": dict(main or {"size": self.camera_properties["PixelArraySize"]}),
                "raw": dict(raw) if raw is not None else None, "buffer_count": buffer_count, "queue": queue,
                "controls": dict(controls or {})}

    def configure(self, config):
        raw = config.get("raw")
        if not raw or raw.get("format") not in [m["unpacked"] for m in self.sensor_modes] + [m["format"] for m in self.sensor_modes]:
            raise RuntimeError(f"fake picamera2: unsupported raw stream {raw!r}")
        self.config = config
        self.raw_size = tuple(raw.get("size") or self.camera_properties["PixelArraySize"])

    def set_controls(self, controls):
        bad = set(controls) - KNOWN_CONTROLS
        if bad:
            raise RuntimeError(f"fake picamera2: unknown control(s) {sorted(bad)}")
        log = os.environ.get("FAKE_PICAMERA2_LOG")
        if log:
            with open(log, "a") as f:
                f.write(json.dumps(controls, default=list) + "\n")
        with self.lock:
            self.pending.append((self._frame_at(_now_ns()) + CONTROL_DELAY, dict(controls)))

    def start(self):
        if self.config is None:
            raise RuntimeError("fake picamera2: start before configure")
        self.started = _now_ns()

    def _frame_at(self, t_ns):
        return 0 if self.started is None else max(0, (t_ns - self.started) // int(FRAME_S * 1e9))

    def _controls_for(self, frame_no):
        for when, ctrl in self.pending:
            if when <= frame_no:
                self.controls.update(ctrl)
        self.pending = [(w, c) for w, c in self.pending if w > frame_no]
        return self.controls

    def capture_request(self, wait=None, flush=None):
        if self.started is None:
            raise RuntimeError("fake picamera2: capture_request before start")
        if self.outstanding >= self.config["buffer_count"]:
            raise RuntimeError("fake picamera2: every buffer is held by an unreleased request")
        period = int(FRAME_S * 1e9)
        now = _now_ns()
        k = self._frame_at(now)
        if self.config["queue"] and k > 0:
            frame_no = k - 1          # the newest finished frame, exposed before this call
        else:
            frame_no = k + 1          # the next frame to start exposing; it finishes a period later
            done = self.started + (frame_no + 1) * period
            time.sleep(max(0, done - _now_ns()) / 1e9)
        with self.lock:
            controls = self._controls_for(frame_no)
        self.outstanding += 1
        return _Request(self, frame_no, self.started + frame_no * period, controls)

    def stop(self):
        self.started = None

    def close(self):
        self.config = None
