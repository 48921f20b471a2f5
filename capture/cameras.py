"""Cameras behind one small interface, opened from a spec string.

A :class:`Camera` is opened, configured once per pose (manual exposure and gain, nothing automatic)
and triggered; every capture returns the image as it is stored and its metadata::

    with open_camera("sim:cam0?scale=0.125") as cam:
        cam.configure(exposure_us=20000, gain=1.0)
        image, meta = cam.capture()

Specs (the part before the first ``:`` names the backend; its module is imported only then):

    picamera2:0                     the Pi camera 0 through picamera2 (raw Bayer mosaic, 16-bit PNG;
                                    ``picamera2:0?format=dng`` keeps the DNG)  capture/camera_picamera2.py
    opencv:0, opencv:rtsp://...     cv2.VideoCapture of a device index or URL    capture/camera_opencv.py
    sim:cam0?scale=0.125&...        a camera of the simulated Pi HQ rig looking at the monitor that
                                    shows the player's current frame              capture/camera_sim.py
    remote:http://host:8766         a camera served by ``raxel camera-agent``    capture/camera_remote.py

Metadata of every capture (:data:`METADATA_KEYS`, all backends): ``exposure_us`` and ``gain`` as the
camera reports them for this frame, ``sensor_timestamp_ns`` (the sensor's clock, or the host's when
the camera has none), ``trigger_time`` (host ``time.time()`` s when the capture was asked for),
``backend``, ``camera_id``, ``bit_depth`` (significant bits) and ``max_value`` (the ceiling of the
stored values: a pixel there is clipped).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from urllib.parse import parse_qsl

import numpy as np

__all__ = ["Camera", "CameraError", "EncodedFrame", "open_camera", "parse_spec", "BACKENDS", "METADATA_KEYS",
           "encode_png", "decode_image"]

#: backend name -> "module:class"
BACKENDS = {
    "picamera2": "capture.camera_picamera2:Picamera2Camera",
    "opencv": "capture.camera_opencv:OpenCVCamera",
    "sim": "capture.camera_sim:SimCamera",
    "remote": "capture.camera_remote:RemoteCamera",
}
METADATA_KEYS = ("exposure_us", "gain", "sensor_timestamp_ns", "trigger_time", "backend", "camera_id", "bit_depth",
                 "max_value")


class CameraError(OSError):
    """A camera failed (lost, not triggered, refused a setting, its library missing); the message
    names the camera. An OSError: the command line reports it in one line, like a missing file."""


@dataclass(frozen=True)
class EncodedFrame:
    """One capture as it is written: the file's bytes and extension (``png``, ``dng``), the image
    (H, W) or (H, W, 3) the checks look at, and the metadata."""

    data: bytes
    ext: str
    image: np.ndarray
    metadata: dict


def encode_png(image: np.ndarray, compression: int = 1) -> bytes:
    """PNG bytes of an 8- or 16-bit image; ``compression`` the zlib level (1: fast; 0: stored, no
    row filters - some 20 times faster, and a noisy sensor image grows only ~20 %)."""
    import cv2

    params = [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    if compression == 0:    # filters only help deflate
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image), params)
    if not ok:
        raise CameraError(f"cannot encode a {image.dtype} {image.shape} image as PNG")
    return buf.tobytes()


def decode_image(data: bytes, ext: str) -> np.ndarray:
    """The image of a frame file's bytes: PNG/TIFF as stored; DNG the raw mosaic (rawpy)."""
    if ext == "dng":
        import io

        import rawpy

        with rawpy.imread(io.BytesIO(data)) as raw:
            return raw.raw_image_visible.copy()
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CameraError(f"cannot decode a {len(data)}-byte {ext} frame")
    return img


class Camera:
    """The interface every backend implements (``open``, ``configure``, ``capture``, ``close``).

    ``name`` is the spec's target (device, URL, rig camera); ``extension`` the frame files'
    (``png`` unless the backend stores another format). A camera is a context manager
    (``open`` on enter, ``close`` on exit).
    """

    backend = "camera"
    extension = "png"
    png_compression = 1     # zlib level of the PNG files capture_encoded writes (encode_png)

    def __init__(self, target: str, options: dict[str, str]):
        self.target = target
        self.options = dict(options)

    @property
    def camera_id(self) -> str:
        return f"{self.backend}:{self.target}"

    def open(self) -> "Camera":
        return self

    def configure(self, exposure_us: float, gain: float, **extra) -> dict:
        """Lock exposure (microseconds) and analogue gain; nothing automatic stays on. ``extra``:
        what the capture command tells every camera (``pose``: the pose's name, ``player``: the
        player's URL); a backend uses what it knows and ignores the rest. Returns the settings as
        applied (JSON-serialisable: ``exposure_us``, ``gain`` and backend details)."""
        raise NotImplementedError

    def capture(self) -> tuple[np.ndarray, dict]:
        """Trigger now: (image as stored - (H, W) uint16 or uint8, or (H, W, 3) -, metadata)."""
        raise NotImplementedError

    def capture_encoded(self) -> EncodedFrame:
        """Trigger now and return the frame file's bytes (default: the image as 16/8-bit PNG)."""
        image, meta = self.capture()
        return EncodedFrame(encode_png(image, self.png_compression), "png", image, meta)

    def close(self) -> None:
        pass

    def __enter__(self) -> "Camera":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.camera_id}>"


def parse_spec(spec: str) -> tuple[str, str, dict[str, str]]:
    """``BACKEND:TARGET?key=value&...`` -> (backend, target, options). ``remote:`` and URL targets
    of ``opencv:`` keep their query string in the target (it belongs to the URL)."""
    backend, sep, rest = str(spec).partition(":")
    if not sep or backend not in BACKENDS:
        raise ValueError(f"camera spec {spec!r}: expected BACKEND:TARGET with BACKEND one of {', '.join(BACKENDS)} "
                         f"(e.g. picamera2:0, opencv:0, sim:cam0?scale=0.125, remote:http://pi1:8766)")
    if backend in ("remote", "opencv") and "://" in rest:
        return backend, rest, {}
    target, _, query = rest.partition("?")
    try:
        options = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
    except ValueError:
        raise ValueError(f"camera spec {spec!r}: options must be key=value&key=value, got {query!r}") from None
    return backend, target, options


def open_camera(spec: str) -> Camera:
    """The camera of ``spec`` (see the module docstring), not yet opened (use ``with`` or ``open()``)."""
    backend, target, options = parse_spec(spec)
    module, cls = BACKENDS[backend].split(":")
    return getattr(importlib.import_module(module), cls)(target, options)


def option(options: dict[str, str], key: str, kind, default, spec: str, check=None):
    """One spec option converted by ``kind`` (float, int, ...), ``default`` when absent; ValueError
    naming the spec and option when it does not convert or fails ``check``."""
    if key not in options:
        return default
    try:
        value = kind(options[key])
    except (TypeError, ValueError):
        raise ValueError(f"camera spec {spec!r}: {key}={options[key]!r} is not a {kind.__name__}") from None
    if check is not None and not check(value):
        raise ValueError(f"camera spec {spec!r}: {key}={options[key]!r} is out of range")
    return value


def check_settings(exposure_us: float, gain: float, camera: str) -> None:
    """Exposure > 0 us and gain >= 1, finite; ValueError naming the camera."""
    import math

    if not (math.isfinite(exposure_us) and exposure_us > 0):
        raise ValueError(f"{camera}: exposure must be > 0 us, got {exposure_us}")
    if not (math.isfinite(gain) and gain >= 1):
        raise ValueError(f"{camera}: analogue gain must be >= 1, got {gain}")
