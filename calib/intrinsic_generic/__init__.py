"""Generic (raxel) intrinsics: one ray per pixel from monitor registrations.

Typical use::

    obs = read_observations("registration.h5", pitch_mm=0.1554)
    result = calibrate_generic(obs, GenericOptions(stage_positions_mm=(0, 30, 60, 90)))
    result.camera.save("cam0.h5")          # a rigs.RaxelCamera, "raxel.camera.raxel" v1

``result.variants`` holds the per-pixel, central and smooth fits side by side; ``ray_errors``
measures any camera model against a true one. The names below are loaded on first use (PEP 562),
so that importing ``calib.intrinsic_generic.commands`` for ``raxel --help`` loads no heavy library.
"""

import importlib

#: public name -> the module of this package that defines it
_EXPORTS = {
    "GenericOptions": "estimate", "GenericCalibration": "estimate", "VariantFit": "estimate", "VARIANTS": "estimate",
    "calibrate_generic": "estimate",
    "RayErrors": "evaluate", "ray_errors": "evaluate", "align_rays": "evaluate",
    "Observations": "observations", "read_observations": "observations",
    "CrossValidation": "crossval", "cross_validate": "crossval",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'calib.intrinsic_generic' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value
