"""Phase-shift patterns: sequence generation, N-step decoding, temporal unwrapping, registration files.

Imports nothing of raxel (numpy, numba, scipy, cv2, h5py and rawpy only).

Typical use::

    seq = make_sequence((3840, 2160))                       # 2 axes x (1, 4, 16, 64) x 12 shifts
    write_sequence(seq, "frames/")                          # sequence.json + 0000.png ...
    dec = decode_pose_folder("cap/pose_00", load_sequence("frames/sequence.json"))
    dec.screen_xy, dec.sigma, dec.valid                     # (H, W, 2) screen pixels, (H, W)
    decode_pose_folder("scan1", seq, files="{axis}_p{periods:g}_s{step}.png",   # third-party names,
                       reader=ReaderOptions(channel="g"))                     # green channel only

The names below are loaded on first use (PEP 562), so that importing ``patterns.commands`` for
``raxel --help`` does not load numba and scipy.
"""

import importlib

#: public name -> the module of this package that defines it
_EXPORTS = {
    "DecodeErrors": "accuracy", "decode_errors": "accuracy",
    "ReaderOptions": "captures", "decode_pose_folder": "captures", "frame_files": "captures", "pose_folders": "captures",
    "read_frame": "captures", "read_frames": "captures",
    "DecodeOptions": "decode", "PhaseDecoder": "decode", "PoseDecoding": "decode", "decode_frames": "decode",
    "make_sequence": "generate", "render_frame": "generate", "write_sequence": "generate",
    "ShiftDesign": "phase", "fit_group": "phase", "shift_design": "phase",
    "RegistrationWriter": "registration", "read_registration": "registration", "open_registration": "registration",
    "Frame": "sequence", "PhaseSequence": "sequence", "load_sequence": "sequence",
    "UnwrapResult": "unwrapping", "unwrap": "unwrapping",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'patterns' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
