"""The whole-chain scene of issue 17: rendered phase-shift captures of a physical monitor, with truth.

A camera (the Pi HQ of the built-in rig with its 6 mm lens, resampled to the chosen image size)
looks at a 27-inch 4K monitor at 10 tilted poses (up to ~30 deg, 220-420 mm, as
``calib.intrinsic_generic.synthetic.tilted_poses``). The monitor is a physical object: 0.9 mm of
cover glass (n = 1.52) over a panel bowed by 0.4 / 0.2 mm (x / y), a display gamma of 2.4 while
the 8-bit frames are pre-compensated for 2.2. The camera integrates over each pixel's area (3 x 3 rays),
is defocused by a pillbox of radius 1.2 px at 640x480 (7.6 px at 4056x3040, scaled with the
width) and records 12 bits with shot and read noise. Each effect can be switched off
(:meth:`ChainScene.ideal` switches all of them off: flat screen without glass, matched gamma, no
defocus - the baseline of the same poses, camera, sensor and noise).

:func:`render_chain_scene` writes what a real capture session leaves behind::

    CAPDIR/sequence.json          the displayed sequence (raxel.phase-sequence)
    CAPDIR/pose_NN/NNNN.png       16-bit PNG captures (12-bit data, left-aligned)
    CAPDIR/truth.h5               raxel.sim-truth v1: per pose the true screen_xy (centre ray,
                                  texture pixels of the emitter seen) and camera_from_screen
    CAPDIR/camera.json            the true camera model
    CAPDIR/screen.toml            the true screen (raxel.screens: glass, bow, gamma)
    CAPDIR/scene.json             the ChainScene parameters

so that ``raxel decode CAPDIR --sequence CAPDIR/sequence.json`` and ``raxel calib generic`` run on
it unchanged. ``rigs`` imports nothing of raxel (docs/ARCHITECTURE.md), so the caller hands in the
pattern generator::

    from patterns import make_sequence, render_frame
    scene = ChainScene(image_size=(640, 480))          # or scene.ideal() for the baseline
    truth = render_chain_scene(scene, "cap", make_sequence(**scene.sequence_args()), render_frame)
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .camera import CameraModel, load_camera
from .screens import Plane, load_screen
from .transforms import make_transform, rotvec_to_matrix

__all__ = ["ChainScene", "ChainTruth", "tilted_poses", "glass_displacement_mm", "render_chain_scene",
           "read_chain_truth", "PI_HQ_SIZE"]

#: the full image of the Raspberry Pi HQ camera the scene's camera is resampled from
PI_HQ_SIZE = (4056, 3040)
_CAMERA_FILE = Path(__file__).with_name("models") / "rpi_hq_cam0.json"


def tilted_poses(plane: Plane, n: int = 10, *, distances_mm=(220.0, 420.0), max_tilt_deg: float = 30.0,
                 seed: int = 0) -> list[np.ndarray]:
    """``camera_from_screen`` (4, 4) of ``n`` tilted screen poses, the screen centre near the optical
    axis at distances spread over ``distances_mm`` (also ``calib.intrinsic_generic.synthetic.tilted_poses``)."""
    rng = np.random.default_rng(seed)
    c = np.array([*plane.centre_mm, 0.0])
    out = []
    for i, dist in enumerate(np.linspace(*distances_mm, n)):
        tilt = np.radians(max_tilt_deg) * np.array([np.cos(2.4 * i), np.sin(2.4 * i), 0.1 * rng.standard_normal()])
        R = rotvec_to_matrix(tilt * rng.uniform(0.5, 1.0))
        centre = np.array([rng.uniform(-15, 15), rng.uniform(-10, 10), dist])
        out.append(make_transform(R, centre - R @ c))
    return out


def glass_displacement_mm(directions, glass_mm: float, index: float) -> np.ndarray:
    """Closed form for a flat panel under parallel glass: (n, 2) mm, in the screen plane, from where
    a ray of direction ``directions`` (n, 3, screen frame, toward the screen) crosses the emitter
    plane z = 0 if there were no glass, to the emitter it sees through the glass (front face at
    z = -t): ``-t (tan(theta) - tan(theta')) u``, u the ray's unit direction within the plane,
    ``sin(theta') = sin(theta) / n``.

    Its part linear in ``tan(theta)``, ``-t (1 - 1/n) tan(theta) u``, is the same as moving the
    emitter plane by ``t (1 - 1/n)`` toward the viewer (absorbed by a pose); the rest,
    ``-t (tan(theta') - tan(theta) / n) u`` - about ``t (n^2 - 1) / (2 n^3) tan^3(theta)`` - bends the rays.
    """
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    lateral = np.linalg.norm(d[..., :2], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(lateral[..., None] > 0, d[..., :2] / lateral[..., None], 0.0)
        tan_t = lateral / d[..., 2]
        sin_g = lateral / index
        tan_g = sin_g / np.sqrt(1.0 - sin_g**2)
    return -(glass_mm * (tan_t - tan_g))[..., None] * u


@dataclass(frozen=True, kw_only=True)
class ChainScene:
    """The whole-chain scene; every field has the issue's value as its default.

    image_size : camera image (width, height); the Pi HQ 4056x3040 resampled by width / 4056, so
        the aspect must be 4:3 (640x480, 320x240, 160x120, 1014x760, ...)
    poses, distances_mm, max_tilt_deg, pose_seed : the tilted monitor poses (:func:`tilted_poses`)
    screen : shipped screen name (its resolution and pitch)
    glass_mm, glass_index, bow_mm : the monitor's cover glass and bow (0: an ideal flat screen)
    display_gamma : the monitor's gamma; frames_gamma : the gamma the frames pre-compensate
    periods, shifts : the phase-shift sequence (both axes)
    frames_bit_depth : bits of the displayed frames (8: what ``raxel patterns generate`` writes by
        default and a monitor shows; 16 for frames free of quantisation)
    defocus_radius_px : pillbox defocus radius, camera pixels; None: 1.2 px x width / 640
    supersample : k x k rays per camera pixel (pixel-area integration)
    bit_depth, noise, exposure : the sensor (Poisson shot noise + 3 e- read noise, 10 000 e- full well)
    seed : the noise
    """

    image_size: tuple[int, int] = (640, 480)
    poses: int = 10
    distances_mm: tuple[float, float] = (220.0, 420.0)
    max_tilt_deg: float = 30.0
    pose_seed: int = 0
    screen: str = "monitor-27in-4k"
    glass_mm: float = 0.9
    glass_index: float = 1.52
    bow_mm: tuple[float, float] = (0.4, 0.2)
    display_gamma: float = 2.4
    frames_gamma: float = 2.2
    periods: tuple[float, ...] = (1, 4, 16, 64)
    shifts: int = 12
    frames_bit_depth: int = 8
    defocus_radius_px: float | None = None
    supersample: int = 3
    bit_depth: int = 12
    noise: bool = True
    exposure: float = 0.8
    seed: int = 0

    def __post_init__(self):
        w, h = (int(v) for v in self.image_size)
        if round(PI_HQ_SIZE[1] * w / PI_HQ_SIZE[0]) != h:
            raise ValueError(f"image_size {w}x{h}: the Pi HQ camera resamples to {w}x{round(PI_HQ_SIZE[1] * w / PI_HQ_SIZE[0])} "
                             "at that width (4:3)")
        if self.poses < 3:
            raise ValueError(f"need at least 3 poses, got {self.poses}")
        if self.frames_bit_depth not in (8, 16):
            raise ValueError(f"frames_bit_depth must be 8 or 16, got {self.frames_bit_depth}")
        if self.supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {self.supersample}")
        object.__setattr__(self, "image_size", (w, h))
        object.__setattr__(self, "bow_mm", tuple(float(b) for b in self.bow_mm))
        object.__setattr__(self, "distances_mm", tuple(float(d) for d in self.distances_mm))
        object.__setattr__(self, "periods", tuple(float(p) for p in self.periods))

    # ------------------------------------------------------------------ variants

    def replace(self, **changes) -> "ChainScene":
        return dataclasses.replace(self, **changes)

    def ideal(self) -> "ChainScene":
        """The same scene with every physical effect off: flat screen without glass, display gamma
        matched by the frames, no defocus (pixel-area integration and sensor noise stay)."""
        return self.replace(glass_mm=0.0, bow_mm=(0.0, 0.0), display_gamma=self.frames_gamma, defocus_radius_px=0.0)

    def without(self, *effects: str) -> "ChainScene":
        """Switch off some of ``"glass"``, ``"bow"``, ``"gamma"``, ``"defocus"``, ``"supersample"``, ``"noise"``."""
        off = {"glass": {"glass_mm": 0.0}, "bow": {"bow_mm": (0.0, 0.0)}, "gamma": {"display_gamma": self.frames_gamma},
               "defocus": {"defocus_radius_px": 0.0}, "supersample": {"supersample": 1}, "noise": {"noise": False}}
        if bad := [e for e in effects if e not in off]:
            raise ValueError(f"unknown effect(s) {', '.join(bad)} (known: {', '.join(off)})")
        changes: dict = {}
        for e in effects:
            changes |= off[e]
        return self.replace(**changes)

    # ------------------------------------------------------------------ the parts

    @property
    def defocus_px(self) -> float:
        """The pillbox radius used, camera pixels."""
        return 1.2 * self.image_size[0] / 640 if self.defocus_radius_px is None else float(self.defocus_radius_px)

    def plane(self) -> Plane:
        """The monitor as rendered (glass, bow, display gamma)."""
        return load_screen(self.screen).replace(glass_mm=float(self.glass_mm), glass_index=float(self.glass_index),
                                                bow_mm=self.bow_mm, gamma=float(self.display_gamma))

    def declared_plane(self) -> Plane:
        """The monitor as its datasheet declares it (flat, no glass; the frames' gamma): what a
        calibration that does not model the screen assumes."""
        return load_screen(self.screen).replace(gamma=float(self.frames_gamma))

    def camera(self) -> CameraModel:
        """The true camera: the built-in rig's Pi HQ cam0 (6 mm lens, pupil shift) at ``image_size``."""
        cam = load_camera(_CAMERA_FILE)
        return cam if self.image_size == PI_HQ_SIZE else cam.scaled(self.image_size[0] / PI_HQ_SIZE[0])

    def camera_from_screen(self) -> list[np.ndarray]:
        return tilted_poses(self.plane(), self.poses, distances_mm=self.distances_mm, max_tilt_deg=self.max_tilt_deg,
                            seed=self.pose_seed)

    def sequence_args(self) -> dict:
        """Keyword arguments of ``patterns.make_sequence`` for the displayed sequence: both axes x
        ``periods`` x ``shifts``, ``frames_bit_depth`` frames pre-compensated for ``frames_gamma``,
        at the monitor's full resolution (the texture)."""
        return {"screen_size": load_screen(self.screen).resolution, "periods": self.periods, "shifts": self.shifts,
                "gamma": self.frames_gamma, "bit_depth": self.frames_bit_depth}

    def sensor(self):
        from .simulate import Sensor

        return Sensor(bit_depth=self.bit_depth, noise=self.noise, exposure=self.exposure,
                      defocus_radius_px=self.defocus_px)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {"format": "raxel.chain-scene", "version": 1, **{k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()},
                "defocus_px_used": self.defocus_px}


@dataclass(frozen=True)
class ChainTruth:
    """What :func:`render_chain_scene` wrote and knows: the capture folder and the truth.

    screen_xy : (K, H, W, 2) true texture coordinates of the emitter each pixel's centre ray sees
    camera_from_screen : (K, 4, 4) mm
    seconds : rendering time (frames, sampling, sensor, PNG writing)
    sequence : the sequence object rendered (None when read back: load ``sequence_file``)
    """

    folder: Path
    scene: ChainScene
    camera: CameraModel
    plane: Plane
    sequence: object
    camera_from_screen: np.ndarray
    screen_xy: np.ndarray
    seconds: float

    @property
    def sequence_file(self) -> Path:
        return self.folder / "sequence.json"

    @property
    def pose_names(self) -> tuple[str, ...]:
        return tuple(f"pose_{i:02d}" for i in range(len(self.camera_from_screen)))


@dataclass(frozen=True, eq=False)
class _Margin(CameraModel):
    """``base`` on an image ``margin`` pixels larger on every side: pixel (u, v) here is pixel
    (u - margin, v - margin) of ``base``. Rendered so that a PSF near the image border integrates
    what the lens images beyond it, as a real sensor does, not a reflection of the image."""

    format_name = "raxel.camera.chain-margin"
    base: CameraModel
    margin: int

    @property
    def image_size(self):
        w, h = self.base.image_size
        return w + 2 * self.margin, h + 2 * self.margin

    @property
    def is_central(self) -> bool:
        return self.base.is_central

    def pixel_to_ray(self, uv):
        from .camera import as_pixels

        return self.base.pixel_to_ray(as_pixels(uv) - self.margin)

    def project(self, points):
        return self.base.project(points) + self.margin

    def to_dict(self) -> dict:
        return {"format": self.format_name, "version": 1, "margin": self.margin, "base": self.base.to_dict()}


def _margin_sensor(sensor, size, margin: int):
    """``sensor`` for the image with ``margin``: the same vignetting at every pixel of the inner image
    (it is quadratic in the radius over the half-diagonal, and the centre does not move)."""
    w, h = size
    inner = ((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2
    outer = ((w + 2 * margin - 1) / 2) ** 2 + ((h + 2 * margin - 1) / 2) ** 2
    return dataclasses.replace(sensor, vignetting=sensor.vignetting * outer / inner)


def _screen_toml(plane: Plane) -> str:
    px, py = plane.pitch_xy
    pitch = f"{px!r}" if plane.pitch_y_mm is None else f"[{px!r}, {py!r}]"
    return (f'format = "raxel.screens"\nversion = 1\n\n[screens.{plane.name}]\n'
            f'description = "{plane.description} (chain scene: glass {plane.glass_mm:g} mm, bow {plane.bow_mm[0]:g}/{plane.bow_mm[1]:g} mm, '
            f'gamma {plane.gamma:g})"\nresolution = [{plane.resolution[0]}, {plane.resolution[1]}]\npitch_mm = {pitch}\n'
            f"gamma = {plane.gamma!r}\nblack = {plane.black!r}\nglass_mm = {plane.glass_mm!r}\nglass_index = {plane.glass_index!r}\n"
            f"bow_mm = [{plane.bow_mm[0]!r}, {plane.bow_mm[1]!r}]\nsubpixels = \"{plane.subpixels}\"\n")


def render_chain_scene(scene: ChainScene, out_dir, sequence, render_frame: Callable, *, overwrite: bool = False,
                       progress: Callable[[int], object] | None = None) -> ChainTruth:
    """Render every frame of ``sequence`` at every pose into ``out_dir`` (see the module
    docstring for the layout); the folder appears complete or not at all (:func:`rigs.fileio.atomic_dir`).

    ``sequence`` is a ``patterns.PhaseSequence`` (normally ``make_sequence(**scene.sequence_args())``:
    its ``frames`` with ``index``, ``kind`` and ``axis``, and ``save(path)``), ``render_frame(sequence,
    frame)`` the (h, w) values shown (``patterns.render_frame``); both come from the caller, since
    ``rigs`` does not import ``patterns``.

    The pixel rays (k x k per pixel) are traced once and every pose's view once; per frame the
    displayed luminance (the frame through the display gamma) is formed once and sampled by
    every pose. With defocus the image is rendered ``ceil(r) + 1`` pixels beyond its border and
    cropped, so that border pixels blur what the lens sees there (the simulator's filter would
    reflect the image at its border: a one-sided PSF that moved the decoded points of the
    outermost pixels by up to 4 screen px at 640x480). ``progress(1)`` after each rendered image.
    """
    import h5py

    from .capture import write_sensor_image
    from .fileio import atomic_dir
    from .simulate import pixel_rays, texture_luminance, view_plane

    t0 = time.perf_counter()
    camera, plane, seq, sensor = scene.camera(), scene.plane(), sequence, scene.sensor()
    if tuple(seq.screen_size) != plane.resolution:
        raise ValueError(f"the sequence is for a {seq.screen_size[0]}x{seq.screen_size[1]} screen, the scene's "
                         f"{plane.name} has {plane.resolution[0]}x{plane.resolution[1]} pixels")
    poses = scene.camera_from_screen()
    rng = np.random.default_rng(scene.seed)
    # the defocus PSF reaches ceil(r) pixels: render that much beyond the image, then crop
    m = int(np.ceil(scene.defocus_px)) + 1 if scene.defocus_px > 0 else 0
    rays = pixel_rays(_Margin(camera, m) if m else camera, scene.supersample)
    views = [view_plane(rays, T, plane) for T in poses]
    inner = (slice(m, m + camera.image_size[1]), slice(m, m + camera.image_size[0]))
    capture = _margin_sensor(sensor, camera.image_size, m) if m else sensor
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite) as tmp:
        seq.save(tmp / "sequence.json")
        camera.save(tmp / "camera.json")
        (tmp / "screen.toml").write_text(_screen_toml(plane))
        (tmp / "scene.json").write_text(json.dumps(scene.to_dict(), indent=1) + "\n")
        with h5py.File(tmp / "truth.h5", "w") as h5:
            h5.attrs.update(format="raxel.sim-truth", version=1, screen=plane.name, pitch_mm=plane.pitch_mm,
                            bit_depth=sensor.bit_depth, screen_size=list(plane.resolution), glass_mm=plane.glass_mm,
                            glass_index=plane.glass_index, bow_mm=list(plane.bow_mm), display_gamma=plane.gamma,
                            frames_gamma=scene.frames_gamma, defocus_radius_px=scene.defocus_px,
                            supersample=scene.supersample, scene=json.dumps(scene.to_dict()))
            for i, (T, view) in enumerate(zip(poses, views)):
                g = h5.create_group(f"pose_{i:02d}")
                g.create_dataset("screen_xy", data=view.screen_xy[inner].astype(np.float32), compression="gzip", compression_opts=1)
                g.attrs["camera_from_screen"] = T
        for i in range(len(poses)):
            (tmp / f"pose_{i:02d}").mkdir()
        for f in seq.frames:
            values = render_frame(seq, f)
            # the display's response is per texel and a phase frame is one profile repeated:
            # through the gamma once per profile, then one contiguous texture that every pose samples
            kind, axis = getattr(f, "kind", None), getattr(f, "axis", None)
            profile = values[:1] if (kind, axis) == ("phase", "x") else values[:, :1] if (kind, axis) == ("phase", "y") else values
            lum = np.ascontiguousarray(np.broadcast_to(texture_luminance(profile, plane), values.shape))
            for i, view in enumerate(views):
                dn = capture.capture(view.sample(lum, 0.02), rng)[inner]
                write_sensor_image(tmp / f"pose_{i:02d}" / f"{f.index:04d}.png", dn, sensor.bit_depth)
                if progress:
                    progress(1)
    return ChainTruth(out_dir, scene, camera, plane, seq, np.stack(poses), np.stack([v.screen_xy[inner] for v in views]),
                      time.perf_counter() - t0)


def read_chain_truth(folder) -> ChainTruth:
    """Read back what :func:`render_chain_scene` wrote in ``folder`` (``seconds`` is NaN, ``sequence``
    None: ``patterns.load_sequence(truth.sequence_file)``)."""
    from .capture import read_truth

    folder = Path(folder)
    data = json.loads((folder / "scene.json").read_text())
    fields = {f.name for f in dataclasses.fields(ChainScene)}
    scene = ChainScene(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items() if k in fields})
    truth = read_truth(folder / "truth.h5")
    names = sorted(truth)
    return ChainTruth(folder, scene, load_camera(folder / "camera.json"), load_screen(folder / "screen.toml"),
                      None, np.stack([truth[n]["camera_from_screen"] for n in names]),
                      np.stack([truth[n]["screen_xy"] for n in names]), float("nan"))
