"""The verdict of ``raxel validate aruco`` (``rigs.verdict``): the triangulated boards against their
nominal shape (:mod:`triangulate.board_fit`) against what the corners' covariances predict, and
beyond the noise the likeliest cause - a scale error (the slope of length error against length),
rays that do not meet (camera models or poses not of this rig), many rejected corners, or a board
that is not the declared one."""

from __future__ import annotations

import numpy as np

from rigs.verdict import noise_verdict

__all__ = ["VALIDATION_LIMIT", "validation_verdict"]

#: the normalised RMS still within the noise: the corner sigma is a model, good to ~1.3x (issue 19)
VALIDATION_LIMIT = 1.5
REJECTED_FRACTION = 0.2  # beyond this fraction of corners rejected, the rejection is a cause


def _cause(result, limit: float) -> str:
    shape, scale = result.shape_fit, result.scale_fit
    chi2, dof = result.ray_chi2
    ray = float(np.sqrt(chi2 / dof)) if dof > 0 else 0.0
    significant = scale is not None and scale.significant
    if ray > limit:  # first: a rig whose rays do not meet also bends and scales the board
        return (f"the rays do not meet ({ray:.1f}x the ray-to-point distance the noise predicts): camera models or poses "
                "not of this rig, or the rig moved since its calibration"
                + (f" (it shows as a {scale.text()} too)" if significant else ""))
    causes = []
    if significant:
        rest = shape.normalized_rms_similarity if shape is not None else float("nan")
        causes.append(f"a {scale.text()}: the target's size in its TOML (marker_mm, separation_mm / square_mm), the "
                      "print's scaling (measure it), or the rig's scale"
                      + ("" if rest <= limit else f"; without it still {rest:.1f}x the noise"))
        if rest <= limit:
            return causes[0]
    n_obs = int(np.sum(result.n_cameras))
    n_rej = int(sum(result.rejected.values()))
    if n_obs and n_rej / (n_obs + n_rej) > REJECTED_FRACTION:
        top = max(result.rejected, key=result.rejected.get)
        causes.append(f"{100 * n_rej / (n_obs + n_rej):.0f} % of the corners rejected by the detector (most: {top}): "
                      "blurred or grazing views, whose remaining corners may be biased")
    if not causes or causes[-1].startswith("a scale error"):
        causes.append("the board is not the declared shape (a warped or mis-printed target, a wrong separation_mm) "
                      "or the corner sigma is optimistic for these images (lossy files, motion)")
    return "; ".join(causes)


def validation_verdict(result, limit: float = VALIDATION_LIMIT) -> dict:
    """``rigs.verdict.noise_verdict`` of a :class:`~triangulate.validation.ValidationResult`; a
    "no verdict" record when there is no shape fit (fewer than 4 corners in every shot)."""
    shape = result.shape_fit
    if shape is None or shape.dof <= 0:
        return {"status": "no verdict", "normalized_rms": None, "chi2": None, "dof": None, "limit": limit,
                "cause": None, "text": "no verdict: no shot has 4 triangulated corners to compare with the board"}
    lacking = result.uncertainty.get("cameras_without_covariance") if result.uncertainty else None
    by = ("the corner noise alone (the models carry no calibration covariance)" if lacking else
          "the corner noise and the calibration covariance")
    nrms = shape.normalized_rms
    note = "" if result.scale_fit is None or nrms > limit else result.scale_fit.text()
    return noise_verdict(nrms, limit, chi2=shape.chi2, dof=shape.dof, predicted_by=by,
                         cause=None if nrms <= limit else _cause(result, limit), note=note)
