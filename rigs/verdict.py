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

"N x beyond it" is the normalised RMS: the residuals are N times what the noise predicts. A fit
judged by more than one figure (``calib generic``: the fit, the held-out poses, the two halves of
the poses against each other) gives the others as ``figures``: it is within the noise only when
every figure is within its limit, N is the largest figure beyond its limit, and the record adds
``"figures": {"fit": 1.04, "held-out poses": 1.31, ...}``.
"""

from __future__ import annotations

import math

__all__ = ["noise_verdict", "verdict_line"]


def noise_verdict(normalized_rms: float, limit: float, *, chi2: float | None = None, dof: int | None = None,
                  cause: str | None = None, predicted_by: str = "the noise model", note: str = "",
                  figures: dict[str, tuple[float, float]] | None = None) -> dict:
    """The verdict record (module docstring).

    normalized_rms : RMS of the residuals over the RMS the noise predicts (1 = as predicted)
    limit : the largest ``normalized_rms`` still within the noise (the allowance for a noise model
        that is somewhat off)
    chi2, dof : the sum of squared normalised residuals and its degrees of freedom, when known
    cause : the likeliest cause (used only beyond the noise; a generic phrase when None)
    predicted_by : what the prediction is, for the text ("the corner noise", ...)
    note : appended to the text after "; " (e.g. what the test cannot see)
    figures : further normalised figures of the same data, {name: (value, its limit)} (None values
        are left out); the record's ``normalized_rms`` is then the worst figure (the largest beyond
        its limit, else the largest), and ``figures`` holds them all under their names ("fit" for
        ``normalized_rms``)
    """
    nrms = float(normalized_rms)
    extra = {str(k): (float(v), float(lim)) for k, (v, lim) in (figures or {}).items() if v is not None}
    for value in [nrms] + [v for v, _ in extra.values()]:
        if not math.isfinite(value):
            raise ValueError(f"the normalised RMS must be finite, got {value!r}")
    every = {"fit": (nrms, float(limit)), **extra}
    beyond = {k: v for k, (v, lim) in every.items() if v > lim}
    within = not beyond
    worst = max(beyond.values()) if beyond else max(v for v, _ in every.values())
    stat = f", chi-square {chi2:.5g} / {dof} dof" if chi2 is not None and dof else ""
    label = "normalised RMS of the fit" if extra else "normalised RMS"
    others = "".join(f"; {k} {v:.2f} {'>' if v > lim else '<='} {lim:.3g} allowed" for k, (v, lim) in extra.items())
    if within:
        text = (f"within the noise ({label} {nrms:.2f}{stat}, of what {predicted_by} predicts; {limit:.3g} allowed"
                f"{others})")
        cause = None
    else:
        cause = cause or "unknown: the noise model is too optimistic for these data, or the model does not fit them"
        text = (f"{worst:.1f}x beyond the noise ({label} {nrms:.2f} {'>' if nrms > limit else '<='} {limit:.3g} "
                f"allowed{stat}, of what {predicted_by} predicts{others}); likeliest cause: {cause}")
    if note:
        text += f"; {note}"
    out = {"status": "within the noise" if within else "beyond the noise", "normalized_rms": round(worst, 6),
           "chi2": None if chi2 is None else round(float(chi2), 6), "dof": None if dof is None else int(dof),
           "limit": float(limit), "cause": cause, "text": text}
    if extra:
        out["figures"] = {k: round(v, 6) for k, (v, _) in every.items()}
    return out


def verdict_line(verdict: dict) -> str:
    """The line a command prints last: ``verdict: <text>``."""
    return f"verdict: {verdict['text']}"
