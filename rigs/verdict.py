"""The one line a person acts on at the end of a calibration or a validation: the fit against what
the noise predicts, and a verdict.

Every command that fits data whose noise it predicts (``calib generic``, ``calib extrinsic``,
``validate aruco``) ends with ``verdict: <text>`` and writes the same record as ``verdict`` in its
``summary.json`` / ``validation.json``::

    {"status": "within the noise" | "beyond the noise",
     "normalized_rms": 1.04,        # RMS of the residuals over the RMS the noise predicts
     "chi2": 2871.3, "dof": 2650,   # the same as a chi-square and its degrees of freedom (or None)
     "limit": 1.5,                  # the normalised RMS still called "within the noise"
     "cause": None | "likeliest cause ...",
     "text": "within the noise (normalised RMS 1.04, chi-square 2871 / 2650 dof ...)"}

"N x beyond it" is the normalised RMS: the residuals are N times what the noise predicts.
"""

from __future__ import annotations

import math

__all__ = ["noise_verdict", "verdict_line"]


def noise_verdict(normalized_rms: float, limit: float, *, chi2: float | None = None, dof: int | None = None,
                  cause: str | None = None, predicted_by: str = "the noise model", note: str = "") -> dict:
    """The verdict record (module docstring).

    normalized_rms : RMS of the residuals over the RMS the noise predicts (1 = as predicted)
    limit : the largest ``normalized_rms`` still within the noise (the allowance for a noise model
        that is somewhat off)
    chi2, dof : the sum of squared normalised residuals and its degrees of freedom, when known
    cause : the likeliest cause (used only beyond the noise; a generic phrase when None)
    predicted_by : what the prediction is, for the text ("the corner noise", ...)
    note : appended to the text after "; " (e.g. what the test cannot see)
    """
    nrms = float(normalized_rms)
    if not math.isfinite(nrms):
        raise ValueError(f"the normalised RMS must be finite, got {normalized_rms!r}")
    within = nrms <= limit
    stat = f", chi-square {chi2:.5g} / {dof} dof" if chi2 is not None and dof else ""
    if within:
        text = f"within the noise (normalised RMS {nrms:.2f}{stat}, of what {predicted_by} predicts; {limit:.3g} allowed)"
        cause = None
    else:
        cause = cause or "unknown: the noise model is too optimistic for these data, or the model does not fit them"
        text = (f"{nrms:.1f}x beyond the noise (normalised RMS {nrms:.2f} > {limit:.3g} allowed{stat}, of what "
                f"{predicted_by} predicts); likeliest cause: {cause}")
    if note:
        text += f"; {note}"
    return {"status": "within the noise" if within else "beyond the noise", "normalized_rms": round(nrms, 6),
            "chi2": None if chi2 is None else round(float(chi2), 6), "dof": None if dof is None else int(dof),
            "limit": float(limit), "cause": cause, "text": text}


def verdict_line(verdict: dict) -> str:
    """The line a command prints last: ``verdict: <text>``."""
    return f"verdict: {verdict['text']}"
