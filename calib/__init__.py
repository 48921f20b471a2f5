"""Calibration: pinhole models (``calib.pinhole``), the generic per-pixel ray model
(``calib.intrinsic_generic``) and rig extrinsics by point-to-line ICP (``calib.extrinsic_icp``)."""
