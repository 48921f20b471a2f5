"""Phase-shift patterns: sequence generation, N-step decoding, temporal unwrapping, registration files.

Imports nothing of raxel (numpy, numba, scipy, cv2, h5py and rawpy only).

Typical use::

    seq = make_sequence((3840, 2160))                       # 2 axes x (1, 4, 16, 64) x 12 shifts
    write_sequence(seq, "frames/")                          # sequence.json + 0000.png ...
    dec = decode_pose_folder("cap/pose_00", load_sequence("frames/sequence.json"))
    dec.screen_xy, dec.sigma, dec.valid                     # (H, W, 2) screen pixels, (H, W)
"""

from .captures import decode_pose_folder, frame_files, pose_folders, read_frame
from .decode import DecodeOptions, PhaseDecoder, PoseDecoding, decode_frames
from .generate import make_sequence, render_frame, write_sequence
from .phase import ShiftDesign, fit_group, shift_design
from .registration import RegistrationWriter, read_registration
from .sequence import Frame, PhaseSequence, load_sequence
from .unwrap import UnwrapResult, unwrap

__all__ = [
    "Frame", "PhaseSequence", "load_sequence", "make_sequence", "render_frame", "write_sequence",
    "ShiftDesign", "shift_design", "fit_group", "UnwrapResult", "unwrap", "DecodeOptions", "PhaseDecoder",
    "PoseDecoding", "decode_frames", "read_frame", "pose_folders", "frame_files", "decode_pose_folder",
    "RegistrationWriter", "read_registration",
]
