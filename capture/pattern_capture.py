"""``raxel capture patterns``: one monitor pose, every frame of the sequence, every camera together.

For each frame (display order): the player shows it (the answer comes once it is presented, with
its presentation time), the settle time passes from that presentation, every camera is triggered at once (one thread each), and each capture is
checked and written ``CAPDIR/<camera>/<pose>/<name>`` atomically (temporary ``.NAME.*.part``, then
renamed), with ``<name>`` the sequence's file name of the frame (``NNNN.png`` by default) - what
``raxel decode CAPDIR/<camera>`` reads. Checks and writes run on one thread per camera while the next
frame is shown and settles.

Beside the pose folder, ``CAPDIR/<camera>/<pose>.capture.json`` (``raxel.capture-pose`` v1, see
docs/FORMATS.md) holds the settings and every frame's metadata. It is written when the pose
starts (its settings, before any frame), every :data:`METADATA_EVERY` frames, at the pose's end
and when the run stops (a refused capture, Ctrl-C, a lost camera) - not after every frame (it
grows with the frames: rewriting it each time cost ~4 ms a frame at 96 frames). A pose is resumed
at its first frame missing in any camera's files or metadata: a run killed outright (no cleanup)
redoes the frames since the last write, to the same files. It is refused when the stored settings
(exposure, gain, sequence, file type) differ from the new ones, so one pose never mixes two
exposures.

Checks of every capture (:class:`CaptureChecks`); the first failure stops the run with
:class:`CaptureRefused` naming the camera, pose and frame, and the frame is not written:

- black: the 99.5th percentile below ``black_fraction`` of the full scale (not for the sequence's
  black frames): the player is not shown, the lens is capped, the exposure is far too short;
- frozen: the capture identical to the previous one (the camera returned a stale buffer), or its
  mean absolute change from the previous capture no more than ``frozen_ratio`` times that of two
  captures of the same frame (the noise, measured at the start of every run) although the pattern
  changed: the camera was not triggered, or the frame had not settled;
- clipped: more than ``max_clipped_pct`` % of the pixels at the camera's ceiling (``max_value``),
  beyond what the decoder's clipping test (``patterns.decode.CLIP_PIXELS``) lets through;
- exposure: the exposure or gain the camera reports differs by more than ``exposure_rtol`` from the
  pose's first capture.
"""

from __future__ import annotations

import hashlib
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .cameras import Camera, EncodedFrame

__all__ = ["CaptureChecks", "CaptureRefused", "PoseCapture", "capture_pose", "pose_metadata_path", "read_pose_metadata",
           "POSE_FORMAT", "trigger_all"]

POSE_FORMAT = "raxel.capture-pose"

#: the pose's metadata file is rewritten every this many frames (and at the pose's end or stop):
#: what a run killed outright redoes at most
METADATA_EVERY = 16


def _has_extension(name: str) -> bool:
    """Whether a sequence's file name already names its type (else the camera's extension is added)."""
    from patterns.captures import EXTENSIONS

    return Path(name).suffix.lower().lstrip(".") in EXTENSIONS


class CaptureRefused(ValueError):
    """A capture failed its checks or a pose cannot be resumed; the message names camera, pose and frame."""


@dataclass(frozen=True, kw_only=True)
class CaptureChecks:
    """Thresholds of the per-capture checks (module docstring); ``frozen=False`` turns that check off
    (only for experiments: e.g. to show the decoder's own test of unsettled frames)."""

    black_fraction: float = 0.02
    frozen_ratio: float = 1.5
    frozen: bool = True
    max_clipped_pct: float = 0.5
    exposure_rtol: float = 0.01


@dataclass
class PoseCapture:
    """What one run of :func:`capture_pose` did: frames captured now, frames found from an earlier
    run, seconds per frame (wall time of the loop), the settle time used, per camera the mean time of
    triggering all cameras together (the slowest sets it) and the mean time from asking the player
    for a frame to its presentation (the page fetches the frame and draws it). Per frame: player +
    settle + cameras + what the coordinator adds."""

    pose: str
    captured: int
    resumed_from: int
    total: int
    seconds_per_frame: float
    settle_s: float
    camera_seconds: dict
    show_seconds: float = 0.0


def pose_metadata_path(capdir, camera: str, pose: str) -> Path:
    return Path(capdir) / camera / f"{pose}.capture.json"


def read_pose_metadata(path) -> dict:
    """A ``raxel.capture-pose`` v1 file; ValueError naming it when it is not one."""
    from rigs.fileio import check_format, read_json

    data = read_json(path, "capture metadata file")
    check_format(data, path, POSE_FORMAT, (1,))
    for key in ("camera", "pose", "settings", "sequence", "extension", "frames"):
        if key not in data:
            raise ValueError(f"{path}: {POSE_FORMAT} file without {key!r}")
    return data


def sequence_digest(sequence) -> str:
    return hashlib.sha256(sequence.to_json().encode()).hexdigest()[:16]


def trigger_all(cameras: dict[str, Camera], pool: ThreadPoolExecutor) -> dict[str, EncodedFrame]:
    """Trigger every camera at once (one pool thread each); their frames by name. A failing camera
    raises its error naming it."""
    futures = {name: pool.submit(cam.capture_encoded) for name, cam in cameras.items()}
    out = {}
    for name, fut in futures.items():
        try:
            out[name] = fut.result()
        except (OSError, RuntimeError, ValueError) as err:
            raise CaptureRefused(f"camera {name}: capture failed ({err})") from None
    return out


def _grey(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float32) if image.ndim == 2 else image.astype(np.float32).mean(axis=2)


def _change(a: np.ndarray, b: np.ndarray) -> float:
    step = max(1, int(math.sqrt(a.size / 250_000)))  # at most ~250k pixels: fast at 12 Mpx
    return float(np.mean(np.abs(_grey(a[::step, ::step]) - _grey(b[::step, ::step]))))


class _CameraWriter:
    """Checks and writes one camera's captures of one pose, in order (runs on its own thread)."""

    def __init__(self, name, pose, folder: Path, meta_path: Path, meta: dict, names: dict[int, str],
                 checks: CaptureChecks, noise: float):
        self.name, self.pose, self.folder, self.meta_path, self.meta = name, pose, folder, meta_path, meta
        self.names, self.checks, self.noise = names, checks, noise
        self.previous = None   # (frame, image) of the previous capture of this run
        self.unsaved = 0       # frames written since the metadata file was

    def where(self, frame) -> str:
        return f"camera {self.name}, pose {self.pose}, frame {frame.index:04d}"

    def check(self, frame, enc: EncodedFrame, changed: bool) -> None:
        c, img, m = self.checks, enc.image, enc.metadata
        top = float(m.get("max_value") or (np.iinfo(img.dtype).max if np.issubdtype(img.dtype, np.integer) else 1.0))
        reported = self.meta.get("reported")
        if reported:
            for key, unit in (("exposure_us", " us"), ("gain", "")):
                if key in m and reported.get(key) and abs(m[key] - reported[key]) > c.exposure_rtol * abs(reported[key]):
                    raise CaptureRefused(f"{self.where(frame)}: {key} changed to {m[key]:g}{unit} from {reported[key]:g}{unit} "
                                         f"at the pose's first frame (an automatic exposure or gain is on)")
        if frame.kind != "black":
            p = float(np.percentile(img[::4, ::4], 99.5))
            if p < c.black_fraction * top:
                raise CaptureRefused(f"{self.where(frame)}: black frame (99.5th percentile {p:.0f} of {top:.0f}): is the "
                                     f"player full screen on the monitor, the lens uncapped, the exposure long enough?")
        clipped = int(np.count_nonzero(img >= top)) / (img.shape[2] if img.ndim == 3 else 1)
        from patterns.decode import CLIP_PIXELS

        if clipped > max(CLIP_PIXELS, c.max_clipped_pct / 100 * img.shape[0] * img.shape[1]):
            pct = 100 * clipped / (img.shape[0] * img.shape[1])
            raise CaptureRefused(f"{self.where(frame)}: {pct:.2f} % of the pixels clipped at {top:.0f} (limit "
                                 f"{c.max_clipped_pct:g} %): lower --exposure-us or --gain, or the monitor's brightness")
        if self.previous is not None and c.frozen:
            prev_frame, prev = self.previous
            if prev.shape == img.shape and np.array_equal(prev, img):
                raise CaptureRefused(f"{self.where(frame)}: identical to frame {prev_frame.index:04d}: the camera returned "
                                     f"a stale image (not triggered)")
            d = _change(prev, img)
            if changed and d <= c.frozen_ratio * self.noise:
                raise CaptureRefused(f"{self.where(frame)}: no change from frame {prev_frame.index:04d} although the pattern "
                                     f"changed (mean change {d:.1f}, noise {self.noise:.1f}): the camera was not triggered "
                                     f"or the frame had not settled (longer --settle-ms; raxel capture latency)")

    def write(self, frame, enc: EncodedFrame, changed: bool) -> None:
        from rigs.fileio import atomic_path

        self.check(frame, enc, changed)
        name = self.names[frame.index]
        if not _has_extension(name):
            name = f"{name}.{enc.ext}"
        path = self.folder / name
        with atomic_path(path) as tmp:
            tmp.write_bytes(enc.data)
        m = enc.metadata
        if not self.meta.get("reported"):
            self.meta["reported"] = {k: m[k] for k in ("exposure_us", "gain") if k in m}
        self.meta["frames"][f"{frame.index:04d}"] = {"file": name, **m}
        self.meta["complete"] = len(self.meta["frames"]) == len(self.names)
        self.unsaved += 1
        if self.unsaved >= METADATA_EVERY or self.meta["complete"]:
            self.save()
        self.previous = (frame, enc.image)

    def save(self) -> None:
        """Write the pose's metadata file (atomically) with every frame written so far."""
        from rigs.fileio import write_json

        write_json(self.meta_path, self.meta)
        self.unsaved = 0


def _first_missing(sequence, cameras, capdir: Path, pose: str, names: dict[int, str], metas: dict) -> int:
    """Position (display order) of the first frame missing in any camera's pose folder or metadata
    (a run killed between a frame's file and its metadata entry redoes that frame)."""
    for k, frame in enumerate(sequence.frames):
        for cam in cameras:
            if f"{frame.index:04d}" not in metas[cam]["frames"]:
                return k
            folder = capdir / cam / pose
            name = names[frame.index]
            stored = metas[cam]["frames"][f"{frame.index:04d}"].get("file", name)
            if not (folder / stored).is_file():
                return k
    return len(sequence.frames)


def _pose_meta(capdir: Path, name: str, cam: Camera, spec: str, pose: str, sequence, sequence_path, settings: dict,
               applied: dict) -> dict:
    """The pose's metadata: the stored one when resuming (refused if its settings differ), else new."""
    path = pose_metadata_path(capdir, name, pose)
    folder = capdir / name / pose
    new = {"format": POSE_FORMAT, "version": 1, "camera": name, "spec": spec, "camera_id": cam.camera_id, "pose": pose,
           "sequence": {"path": str(sequence_path), "frames": len(sequence.frames), "screen_size": list(sequence.screen_size),
                        "digest": sequence_digest(sequence)},
           "settings": settings, "applied": applied, "extension": cam.extension, "reported": None, "frames": {},
           "complete": False}
    if not path.is_file():
        if folder.is_dir() and any(not p.name.startswith(".") for p in folder.iterdir()):
            raise CaptureRefused(f"{folder}: holds files but no {path.name}: its settings are unknown, so it cannot be "
                                 f"resumed (move it away to capture pose {pose} again)")
        return new
    old = read_pose_metadata(path)
    what = []
    for key in ("exposure_us", "gain"):
        if not math.isclose(float(old["settings"].get(key, math.nan)), float(settings[key]), rel_tol=1e-9):
            what.append(f"{key} {old['settings'].get(key)} (now {settings[key]})")
    if old["sequence"].get("digest") != new["sequence"]["digest"]:
        what.append(f"another sequence ({old['sequence'].get('path')})")
    if old["extension"] != cam.extension:
        what.append(f"{old['extension']} files (now {cam.extension})")
    if what:
        raise CaptureRefused(f"{path}: pose {pose} was captured with {', '.join(what)}; resuming would mix two settings in "
                             f"one pose (give the same options, or move {folder} and {path.name} away to capture it again)")
    old["applied"], old["spec"] = applied, spec
    return old


def capture_pose(player, cameras: dict[str, Camera], specs: dict[str, str], sequence, sequence_path, capdir, pose: str,
                 *, settle_s: float, exposure_us: float, gain: float, checks: CaptureChecks = CaptureChecks(),
                 extra: dict | None = None, progress: Callable[[int], object] | None = None,
                 on_resume: Callable[[int], object] | None = None) -> PoseCapture:
    """Capture every frame of ``sequence`` shown by ``player`` (a ``PlayerClient``) with every camera.

    cameras : {name: opened Camera}; specs : {name: spec string} (stored in the metadata)
    settle_s : seconds from the frame's presentation (the player's ``presented_at`` in this host's
        clock, :class:`capture.latency.PlayerClock`) to the trigger
    extra : passed to every camera's ``configure`` besides ``pose`` and ``player``
    progress : called with 1 after each frame; on_resume : called with the first frame's position

    Raises :class:`CaptureRefused` (a check, a pose that cannot be resumed, a camera failing).
    """
    capdir = Path(capdir)
    if not (settle_s >= 0 and math.isfinite(settle_s)):
        raise ValueError(f"settle time must be >= 0 s, got {settle_s}")
    _check_player(player, sequence)
    names = sequence.file_names()
    settings = {"exposure_us": float(exposure_us), "gain": float(gain), "settle_ms": round(1000 * settle_s, 3)}
    conf = {"pose": pose, "player": getattr(player, "url", None), **(extra or {})}
    applied = {name: cam.configure(exposure_us, gain, **conf) for name, cam in cameras.items()}
    metas = {name: _pose_meta(capdir, name, cam, specs[name], pose, sequence, sequence_path,
                              {"exposure_us": settings["exposure_us"], "gain": settings["gain"]}, applied[name])
             for name, cam in cameras.items()}
    start = _first_missing(sequence, cameras, capdir, pose, names, metas)
    for name in cameras:   # entries from the first missing frame on are redone
        metas[name]["frames"] = {key: v for key, v in metas[name]["frames"].items()
                                 if key in {f"{f.index:04d}" for f in sequence.frames[:start]}}
    total = len(sequence.frames)
    if on_resume is not None:
        on_resume(start)
    if start == total:
        return PoseCapture(pose, 0, start, total, 0.0, settle_s, {})
    for name in cameras:
        metas[name]["settings"]["settle_ms"] = settings["settle_ms"]
    frames = sequence.frames
    cam_seconds = {name: 0.0 for name in cameras}
    show_seconds = 0.0
    from .latency import PlayerClock, show_timed

    clock = PlayerClock()
    with ThreadPoolExecutor(len(cameras), thread_name_prefix="trigger") as pool:
        # the noise of each camera: two captures of the first frame, long settled
        show_timed(player, clock, index=frames[start].index)
        time.sleep(2 * settle_s + 0.05)
        a = trigger_all(cameras, pool)
        b = trigger_all(cameras, pool)
        noise = {name: _change(a[name].image, b[name].image) for name in cameras}
        writers = {name: _CameraWriter(name, pose, capdir / name / pose, pose_metadata_path(capdir, name, pose), metas[name],
                                       names, checks, noise[name]) for name in cameras}
        for w in writers.values():   # the settings before any frame: a run killed from here on can be resumed
            w.save()
        write_pools = {name: ThreadPoolExecutor(1, thread_name_prefix=f"write-{name}") for name in cameras}
        pending = []
        try:
            t0 = time.perf_counter()
            for k in range(start, total):
                frame = frames[k]
                changed = k == start or _pattern(frames[k - 1]) != _pattern(frame)
                if k > start:
                    t_show = time.time()
                    presented = show_timed(player, clock, index=frame.index)
                    show_seconds += max(0.0, presented - t_show)
                    _sleep_until(presented + settle_s)
                t_trigger = time.perf_counter()
                got = a if k == start else trigger_all(cameras, pool)
                if k > start:
                    dt = time.perf_counter() - t_trigger
                    for name in cameras:
                        cam_seconds[name] += dt
                for fut in pending:      # the previous frame's checks and writes: stop at the first failure
                    fut.result()
                pending = [write_pools[name].submit(writers[name].write, frame, got[name], changed) for name in cameras]
                if progress is not None:
                    progress(1)
            for fut in pending:
                fut.result()
            elapsed = time.perf_counter() - t0
        finally:
            for p in write_pools.values():
                p.shutdown(wait=True)
            for w in writers.values():   # stopped or done: the metadata of every frame written
                if w.unsaved:
                    w.save()
    n = total - start
    return PoseCapture(pose, n, start, total, elapsed / n, settle_s,
                       {name: s / max(1, n - 1) for name, s in cam_seconds.items()}, show_seconds / max(1, n - 1))


def _pattern(frame) -> tuple:
    d = asdict(frame)
    d.pop("index"), d.pop("file")
    return tuple(sorted(d.items()))


def _sleep_until(t: float) -> None:
    """Sleep until ``time.time()`` reaches ``t``."""
    while True:
        left = t - time.time()
        if left <= 0:
            return
        time.sleep(left if left > 0.002 else 0)


def _check_player(player, sequence) -> None:
    """The player shows this sequence at 1:1 on a connected page; CaptureRefused saying what is wrong."""
    state = player.state()
    if not state.get("page_connected", True):
        raise CaptureRefused(f"player {player.url}: no page is connected (open the player's URL full screen on the monitor)")
    if not state.get("display_ok", False):
        raise CaptureRefused(f"player {player.url}: the page is not shown 1:1 ({state.get('problem') or 'display not ok'})")
    theirs = player.sequence()
    if theirs.get("frames") is not None and len(theirs["frames"]) != len(sequence.frames) or \
            list(theirs.get("screen_size", sequence.screen_size)) != list(sequence.screen_size):
        raise CaptureRefused(f"player {player.url}: serves another sequence ({len(theirs.get('frames', []))} frames, "
                             f"screen {theirs.get('screen_size')}) than --sequence ({len(sequence.frames)} frames, "
                             f"screen {list(sequence.screen_size)})")
