"""``sim`` backend: a camera of the simulated Pi HQ rig looking at the monitor that shows the
player's current frame, with a display latency and a capture time.

Spec ``sim:CAMERA?key=value&...`` (CAMERA: a camera of the rig, default ``cam0``); options:

    player=URL              the player (``raxel show``) whose current frame the monitor shows; else
                            the ``player`` the capture command passes to ``configure``
    scale=0.125             camera resolution factor of the rig (``Rig.scaled``)
    rig=PATH                rig TOML (default: the built-in Pi HQ rig)
    screen=monitor-27in-4k  the monitor (a shipped screen or screens TOML), resampled to the
                            player's frame size (same physical size)
    pose=K                  the monitor pose (index into ``poses`` tilted poses of
                            ``rigs.chain_scene.tilted_poses``, seeded by ``seed``); default: the
                            number at the end of the capture's pose name (``pose_03`` -> 3), else 0
    poses=8, near_mm=220, far_mm=420   the pose set
    display_latency_ms=40   a frame presented at t is on the monitor from t + this
    capture_ms=20           time a capture takes (the image is exposed at the trigger)
    ref_exposure_us=20000   exposure x gain at which luminance 1 in the image centre fills 80 % of
                            the full well
    noise=1, seed=0, bit_depth=12

The monitor shows what was presented ``display_latency_ms`` before the trigger: the camera remembers
the player states it has seen (frame index or flat level, with the player's presentation time) and
renders the newest one old enough, so a capture triggered too early sees the previous frame - what
``capture latency`` measures and the settle checks rely on. Times are the player's ``time.time()``
(the same clock on one machine). Images are 16-bit PNG values, sensor values left-aligned
(``value << (16 - bit_depth)``) like ``raxel simulate``'s. ``configure(..., pose_xy=...)`` is not
needed: the pose follows the capture's pose name, as a user moving the monitor.

Built in process (the demo), :meth:`SimCamera.of_scene` takes the scene's objects instead of the
spec's options: the camera model, the screen ``Plane`` (at the player's frame size), the monitor
poses (``camera_from_screen`` 4 x 4 mm, e.g. a linear stage's), the ``Sensor`` at the reference
exposure and the random generator of the noise.
"""

from __future__ import annotations

import dataclasses
import re
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from .cameras import Camera, CameraError, check_settings, option

if TYPE_CHECKING:
    from rigs.camera import CameraModel
    from rigs.screens import Plane
    from rigs.simulate import Sensor

__all__ = ["SimCamera"]

#: luminance around the screen (``rigs.simulate.render``'s default)
RENDER_BACKGROUND = 0.02


class SimCamera(Camera):
    backend = "sim"

    def __init__(self, target: str, options: dict[str, str]):
        super().__init__(target or "cam0", options)
        spec = f"sim:{self.target}"
        o = options
        known = {"player", "scale", "rig", "screen", "pose", "poses", "near_mm", "far_mm", "display_latency_ms",
                 "capture_ms", "ref_exposure_us", "noise", "seed", "bit_depth"}
        unknown = sorted(set(o) - known)
        if unknown:
            raise ValueError(f"camera spec {spec!r}: unknown option {unknown[0]!r} (known: {', '.join(sorted(known))})")
        self.scale = option(o, "scale", float, 0.125, spec, lambda v: 0 < v <= 1)
        self.rig_path = o.get("rig")
        self.screen_name = o.get("screen", "monitor-27in-4k")
        self.fixed_pose = option(o, "pose", int, None, spec, lambda v: v >= 0)
        self.n_poses = option(o, "poses", int, 8, spec, lambda v: v >= 1)
        self.near_mm = option(o, "near_mm", float, 220.0, spec, lambda v: v > 0)
        self.far_mm = option(o, "far_mm", float, 420.0, spec, lambda v: v > 0)
        self.display_latency_s = option(o, "display_latency_ms", float, 40.0, spec, lambda v: v >= 0) / 1000
        self.capture_s = option(o, "capture_ms", float, 20.0, spec, lambda v: v >= 0) / 1000
        self.ref_exposure_us = option(o, "ref_exposure_us", float, 20000.0, spec, lambda v: v > 0)
        self.noise = bool(option(o, "noise", int, 1, spec))
        self.seed = option(o, "seed", int, 0, spec)
        self.bit_depth = option(o, "bit_depth", int, 12, spec, lambda v: 8 <= v <= 16)
        self.player_url = o.get("player")
        self._player = None
        self._model = None
        self._rays = None
        self._plane = None      # the screen and the monitor poses: from the spec, or given (of_scene)
        self._poses = None
        self._sensor = None     # the Sensor at ref_exposure_us x gain 1; None: from noise and bit_depth
        self._pose = None
        self._views: dict = {}
        self._luts: dict = {}   # (value type, gamma, black) -> luminance of every value through the screen's gamma
        self._frames: dict[int, np.ndarray] = {}
        self._history: list[tuple[float, tuple]] = []  # (presented_at, ("frame", i) or ("level", v))
        self._settings = None
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(self.seed)

    @classmethod
    def of_scene(cls, name: str, model: "CameraModel", plane: "Plane", poses, sensor: "Sensor", rng: np.random.Generator,
                 *, display_latency_ms: float = 0.0, capture_ms: float = 0.0, player: str | None = None,
                 png_compression: int = 1) -> "SimCamera":
        """A sim camera of a scene built in process: ``model`` looks at ``plane`` (the screen at the
        player's frame size) at ``poses`` (camera_from_screen (4, 4) mm; the capture's pose name
        ``..._K`` picks pose K), recording with ``sensor`` (its exposure: the one at ``ref_exposure_us``
        and gain 1) and noise from ``rng``; ``png_compression`` the zlib level of its files
        (``cameras.encode_png``). Opened; its ``camera_id`` is ``sim:name``."""
        cam = cls(name, {"display_latency_ms": str(display_latency_ms), "capture_ms": str(capture_ms),
                         "poses": str(len(poses)), **({"player": player} if player else {})})
        cam._model, cam._plane, cam._poses, cam._sensor = model, plane, [np.asarray(T, float) for T in poses], sensor
        cam.bit_depth, cam._rng, cam.png_compression = sensor.bit_depth, rng, int(png_compression)
        return cam

    def open(self) -> "SimCamera":
        from rigs import DEFAULT_RIG, load_rig

        if self._model is not None:
            return self
        rig = load_rig(self.rig_path or DEFAULT_RIG)
        if self.target not in rig.cameras:
            raise ValueError(f"camera spec 'sim:{self.target}': the rig has cameras {', '.join(rig.cameras)}")
        self._model = rig[self.target].model.scaled(self.scale)
        return self

    def configure(self, exposure_us: float, gain: float, **extra) -> dict:
        check_settings(exposure_us, gain, self.camera_id)
        if self._model is None:
            self.open()
        if extra.get("player") and not self.player_url:
            self.player_url = str(extra["player"])
        pose = self.fixed_pose
        if pose is None:
            m = re.search(r"(\d+)$", str(extra.get("pose", "")))
            pose = int(m.group(1)) if m else 0
        if pose >= self.n_poses:
            raise ValueError(f"{self.camera_id}: monitor pose {pose} but the simulation has poses 0-{self.n_poses - 1} "
                             f"(spec option poses=N)")
        self._pose = pose
        self._settings = {"exposure_us": float(exposure_us), "gain": float(gain), "pose_index": pose}
        return dict(self._settings)

    # what the monitor shows -------------------------------------------------------------------

    def _client(self):
        if self._player is None:
            if not self.player_url:
                raise CameraError(f"{self.camera_id}: no player URL (spec option player=URL, or the capture's --player)")
            from .player_client import PlayerClient

            self._player = PlayerClient(self.player_url)
        return self._player

    def _shown(self, t: float):
        """What the monitor shows at time ``t`` (player clock): ("frame", i), ("level", v) or None."""
        state = self._client().state()
        if state.get("presented_at") is not None:
            what = ("level", int(state["level"])) if state.get("level") is not None else \
                ("frame", int(state["index"])) if state.get("index") is not None else None
            if what is not None and (not self._history or self._history[-1] != (float(state["presented_at"]), what)):
                self._history.append((float(state["presented_at"]), what))
                self._history = self._history[-16:]
        shown = None
        for presented_at, what in self._history:
            if presented_at + self.display_latency_s <= t:
                shown = what
        return shown

    def _scene(self, size: tuple[int, int]):
        """The screen plane at the player's frame size and the monitor poses."""
        from rigs import load_screen
        from rigs.chain_scene import tilted_poses

        if self._plane is not None:
            if tuple(self._plane.resolution) != size:
                raise CameraError(f"{self.camera_id}: the player's frames are {size[0]}x{size[1]}, the scene's screen "
                                  f"{self._plane.resolution[0]}x{self._plane.resolution[1]}")
            return self._plane, self._poses
        base = load_screen(self.screen_name)
        plane = base.scaled(size[0] / base.resolution[0])
        if plane.resolution != size:
            raise CameraError(f"{self.camera_id}: the player's frames are {size[0]}x{size[1]}, not the aspect of "
                              f"screen {self.screen_name!r} ({base.resolution[0]}x{base.resolution[1]})")
        return plane, tilted_poses(plane, self.n_poses, distances_mm=(self.near_mm, self.far_mm), seed=self.seed)

    def _view(self, size: tuple[int, int]):
        from rigs.simulate import pixel_rays, view_plane

        key = (self._pose, size)
        if key not in self._views:
            plane, poses = self._scene(size)
            if self._rays is None:
                self._rays = pixel_rays(self._model)
            self._views[key] = view_plane(self._rays, poses[self._pose], plane)
        return self._views[key]

    def _texture(self, what) -> np.ndarray:
        client = self._client()
        if what[0] == "frame":
            if what[1] not in self._frames:
                self._frames[what[1]] = client.frame(what[1])
            return self._frames[what[1]]
        w, h = client.state()["screen"]
        return np.full((int(h), int(w)), what[1], np.uint8)

    def _luminance(self, texture: np.ndarray, plane) -> np.ndarray:
        """``rigs.simulate.texture_luminance`` of the frame, through a look-up table kept per value type."""
        from rigs.simulate import texture_luminance

        if texture.dtype not in (np.uint8, np.uint16):
            return texture_luminance(texture, plane)
        key = (texture.dtype, plane.gamma, plane.black)
        if key not in self._luts:
            self._luts[key] = texture_luminance(np.arange(np.iinfo(texture.dtype).max + 1, dtype=texture.dtype), plane)
        return self._luts[key][texture]

    def capture(self) -> tuple[np.ndarray, dict]:
        from rigs.simulate import Sensor

        if self._settings is None:
            raise CameraError(f"{self.camera_id}: capture before configure")
        with self._lock:
            trigger = time.time()
            done = trigger + self.capture_s
            what = self._shown(trigger)
            s = self._settings
            ref = self._sensor or Sensor(exposure=0.8, noise=self.noise, bit_depth=self.bit_depth)
            sensor = dataclasses.replace(ref, exposure=ref.exposure * s["exposure_us"] * s["gain"] / self.ref_exposure_us)
            if what is None:   # nothing presented long enough: the monitor is dark
                w, h = self._model.image_size
                dn = sensor.capture(np.zeros((h, w), np.float32), self._rng)
            else:
                texture = self._texture(what)
                view = self._view((texture.shape[1], texture.shape[0]))
                dn = sensor.capture(view.sample(self._luminance(texture, view.plane), RENDER_BACKGROUND), self._rng)
            image = (dn.astype(np.uint16) << (16 - self.bit_depth)).astype(np.uint16)
            wait = done - time.time()
            if wait > 0:
                time.sleep(wait)
        meta = {"exposure_us": s["exposure_us"], "gain": s["gain"], "sensor_timestamp_ns": int(trigger * 1e9),
                "trigger_time": trigger, "backend": self.backend, "camera_id": self.camera_id,
                "bit_depth": self.bit_depth, "max_value": int(sensor.max_dn) << (16 - self.bit_depth),
                "shown": None if what is None else f"{what[0]} {what[1]}"}
        return image, meta

    def close(self) -> None:
        self._player = None
