"""``registration.h5``: decoded screen coordinates per pose (format "raxel.registration" v2).

Layout::

    attrs: format, version, screen_size [w, h], sequence (the sequence.json text), units
    /<pose name>/screen_xy  (H, W, 2) float32, screen pixels, NaN where invalid
                /sigma      (H, W, 2) float32, screen pixels
                /valid      (H, W) bool
                /modulation (H, W) float32, intensity units
                /posterior  (H, W, 2) float32, fringe-order probability per axis
                /noise      (H, W) float32, intensity noise sigma
                attrs: image_size [W, H], source, reader (optional JSON: channel, weights, files),
                       decoding (JSON: agreement, orientation, scatter, fusion, model_error,
                       model_error_px, noise_px and bias per axis, modulation_ratio and fringe_px per
                       axis and period, blur_radius_px)

Version 2 added ``model_error_px`` and ``noise_px`` (:class:`~patterns.decode.PoseDecoding`) to
``decoding``; version 1 files are read, their poses' ``read.decoding`` lacking those two keys.

Datasets are chunked and gzip-compressed. The writer builds the file under a temporary name and
renames it only when every pose is written.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from ._files import atomic_path
from .decode import PoseDecoding
from .sequence import PhaseSequence

__all__ = ["RegistrationWriter", "read_registration", "open_registration", "FORMAT", "VERSION"]

FORMAT = "raxel.registration"
VERSION = 2
READABLE = (1, 2)  # versions the reader accepts
DATASETS = ("screen_xy", "sigma", "valid", "modulation", "posterior", "noise")


class RegistrationWriter:
    """Context manager writing poses into a new registration file.

    >>> with RegistrationWriter("registration.h5", sequence) as out:   # doctest: +SKIP
    ...     out.add("pose_00", decoding)
    """

    def __init__(self, path, sequence: PhaseSequence):
        self.path = Path(path)
        self.sequence = sequence
        self._h5 = None
        self._stack = contextlib.ExitStack()

    def __enter__(self):
        import h5py

        with self._stack as stack:  # a failure here leaves no temporary file behind
            tmp = stack.enter_context(atomic_path(self.path))
            self._h5 = stack.enter_context(h5py.File(tmp, "w"))
            self._h5.attrs.update(format=FORMAT, version=VERSION, screen_size=list(self.sequence.screen_size),
                                  sequence=self.sequence.to_json(), units="screen pixels (x = i: centre of column i)")
            self._stack = stack.pop_all()
        return self

    def add(self, name: str, decoding: PoseDecoding, source: str = "", reader: dict | None = None) -> None:
        """Write one pose as group ``name``; ``reader``: how its frames were read (kept as JSON text,
        e.g. ``{"channel": "g", "weights": [0, 1, 0], "files": "I{index}.bmp"}``)."""
        import json

        if name in self._h5:
            raise ValueError(f"{self.path}: pose {name!r} written twice")
        g = self._h5.create_group(name)
        h, w = decoding.valid.shape
        g.attrs.update(image_size=[w, h], source=str(source))
        if reader is not None:
            g.attrs["reader"] = json.dumps(reader)
        g.attrs["decoding"] = json.dumps(_summary(decoding))
        for key in DATASETS:
            data = getattr(decoding, key)
            chunks = (min(h, 256), min(w, 256)) + data.shape[2:]
            g.create_dataset(key, data=data, chunks=chunks, compression="gzip", compression_opts=1, shuffle=True)

    def __exit__(self, exc_type, exc, tb):
        # closes the HDF5 file, then renames it onto ``path`` only if no exception is passing
        return self._stack.__exit__(exc_type, exc, tb)


def _summary(decoding: PoseDecoding) -> dict:
    """The pose's decode statistics as JSON-ready values (NaN -> null; periods as text keys)."""
    import math

    def number(v):
        return None if not math.isfinite(v) else float(v)

    return {"agreement": number(decoding.agreement), "orientation": number(decoding.orientation),
            "scatter": number(decoding.scatter), "fusion": dict(decoding.fusion),
            "model_error": {axis: number(v) for axis, v in decoding.model_error.items()},
            "model_error_px": {axis: number(v) for axis, v in decoding.model_error_px.items()},
            "noise_px": {axis: number(v) for axis, v in decoding.noise_px.items()},
            "bias": {axis: {f"{p:g}": number(v) for p, v in row.items()} for axis, row in decoding.bias.items()},
            "modulation_ratio": {axis: {f"{p:g}": number(v) for p, v in row.items()}
                                 for axis, row in decoding.modulation_ratio.items()},
            "fringe_px": {axis: {f"{p:g}": number(v) for p, v in row.items()} for axis, row in decoding.fringe_px.items()},
            "blur_radius_px": number(decoding.blur_radius_px)}


def read_registration(path, datasets=None) -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    """Read a registration file: ``(attrs, {pose: {dataset: array}})``.

    ``attrs`` holds ``screen_size`` (w, h) and ``sequence`` (a :class:`PhaseSequence`).
    ``datasets`` (names) reads only those of every pose (each must be present), e.g.
    ``("screen_xy", "sigma", "valid")`` to save memory; None reads all.
    Raises ValueError naming the file when it is not a raxel.registration v1 or v2 file.
    """
    with open_registration(path) as (attrs, poses):
        return attrs, {name: read() for name, read in poses(datasets)}


@contextlib.contextmanager
def open_registration(path):
    """Open a registration file for reading pose by pose (to keep memory at one pose).

    Yields ``(attrs, poses)``; ``poses(datasets=None)`` iterates ``(name, read)`` in file order,
    where ``read()`` returns ``{dataset: array}`` of that pose, ``read.reader`` is how its frames
    were read (the JSON attribute, a dict, or None) and ``read.decoding`` its decode statistics
    (the ``decoding`` JSON attribute, a dict; ``{}`` when absent). Format errors raise ValueError
    naming the file.
    """
    import json

    import h5py

    path = Path(path)
    try:
        h5 = h5py.File(path, "r")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such registration file") from None
    except OSError as err:
        raise ValueError(f"{path}: not a readable HDF5 file ({err})") from None
    with h5:
        if h5.attrs.get("format") != FORMAT:
            raise ValueError(f"{path}: format is {h5.attrs.get('format')!r}, expected {FORMAT!r}")
        version = h5.attrs.get("version")
        if version not in READABLE:
            shown = version.item() if isinstance(version, np.generic) else version
            raise ValueError(f"{path}: {FORMAT} version {shown!r} is not supported (this raxel reads {list(READABLE)})")
        attrs = {"screen_size": tuple(int(v) for v in h5.attrs["screen_size"]),
                 "sequence": PhaseSequence.from_dict(json.loads(h5.attrs["sequence"]), f"{path}:sequence")}

        def poses(datasets=None):
            required = ("screen_xy", "sigma", "valid", "modulation") if datasets is None else tuple(datasets)
            for name, g in h5.items():
                missing = [k for k in required if k not in g]
                if missing:
                    raise ValueError(f"{path}: pose {name!r} lacks {missing}")
                keys = list(g) if datasets is None else required

                def read(g=g, keys=keys):
                    return {k: g[k][()] for k in keys}

                read.reader = json.loads(g.attrs["reader"]) if "reader" in g.attrs else None  # how its frames were read
                read.decoding = json.loads(g.attrs["decoding"]) if "decoding" in g.attrs else {}
                yield name, read

        yield attrs, poses
