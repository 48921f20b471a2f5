"""The verdict of ``raxel calib extrinsic`` (both modes; ``rigs.verdict``): every camera's
point-to-ray residuals against what the corner noise and the robot's stated accuracy predict
(the chi-square test of :mod:`.robot_checks`), the worst camera's figure, and beyond the noise
the likeliest cause - a misreading of the robot data or a wrong target size when the diagnosis
(:func:`.robot_checks.diagnose`) finds one that fits, bad robot poses when the per-pose correction
names them, else the robot's own error or a detection bias."""

from __future__ import annotations

import numpy as np

from rigs.verdict import noise_verdict

__all__ = ["extrinsic_verdict", "diagnose_beyond", "diagnosis_cause", "verdict_limit", "VERDICT_LIMIT"]

#: the normalised RMS still within the noise (the corner sigma is a model good to ~1.3x), or the
#: chi-square's 0.1 % quantile when that is larger (few degrees of freedom)
VERDICT_LIMIT = 1.5


def verdict_limit(dof: int) -> float:
    """The normalised RMS within the noise at ``dof`` degrees of freedom."""
    from scipy.stats import chi2

    return float(max(VERDICT_LIMIT, np.sqrt(chi2.isf(1e-3, dof) / dof)))


def diagnosis_cause(diagnosis) -> str:
    """The likeliest cause in a few words from a :class:`.robot_checks.Diagnosis`."""
    if diagnosis.explains is not None:
        what = "the target size" if diagnosis.explains.name == "target size" else "the robot data"
        return f"{what}: {diagnosis.explains.advice} (the data fit when read so)"
    return ("not a misreading of the robot data (none of the readings tried fits): the robot's own pose error beyond "
            "the stated accuracy (its kinematics; --correct-robot-poses names bad poses), or a detection bias / camera "
            "models that do not fit the images")


def diagnose_beyond(result, rig, target, poses, observations, options):
    """The :func:`.robot_checks.diagnose` of an eye-to-hand result some camera of which is beyond
    the verdict's limit (None otherwise): a reading explains the data when it brings every camera
    within the refusal bound (a refused result) or within the verdict's limit (a written one)."""
    from .calibrate import icp_fit
    from .robot_checks import diagnose

    tests = {n: c.consistency for n, c in result.cameras.items() if c.consistency is not None}
    if not any(t.rmse_mm > verdict_limit(t.dof) * t.expected_rmse_mm for t in tests.values()):
        return None
    refused = not all(t.consistent for t in tests.values())
    limits = {n: t.rmse_limit_mm if refused else verdict_limit(t.dof) * t.expected_rmse_mm for n, t in tests.items()}
    return diagnose(icp_fit(rig, target, observations, options), poses, limits, estimate_mount=options.estimate_mount,
                    marker_side=target.type == "aruco-grid",
                    target_mm=target.marker_mm if target.type == "aruco-grid" else target.square_mm)


def extrinsic_verdict(cameras, sigma_mm: float, sigma_deg: float, *, diagnosis=None, bad_poses=None) -> dict:
    """The verdict record of an extrinsic calibration.

    cameras : {name: CameraExtrinsics} (each with its ``consistency``)
    sigma_mm, sigma_deg : the robot accuracy the prediction used
    diagnosis : the :class:`.robot_checks.Diagnosis` when one was run (beyond the noise)
    bad_poses : robot pose indices a per-pose correction found beyond 3 sigma, if any
    """
    tests = {n: c.consistency for n, c in cameras.items() if c.consistency is not None}
    if not tests:
        return {"status": "no verdict", "normalized_rms": None, "chi2": None, "dof": None, "limit": None, "cause": None,
                "text": "no verdict: no camera was tested against the noise"}
    worst = max(tests, key=lambda n: tests[n].chi2 / tests[n].dof)
    t = tests[worst]
    nrms = float(np.sqrt(t.chi2 / t.dof))
    limit = verdict_limit(t.dof)
    refused_above = float(np.sqrt(t.limit / t.dof))
    cause = None
    if nrms > limit:
        if bad_poses:
            cause = (f"bad robot poses {', '.join(map(str, sorted(bad_poses)))} (their correction is beyond 3 sigma of "
                     "the stated accuracy)")
        elif diagnosis is not None:
            cause = diagnosis_cause(diagnosis)
        else:
            cause = ("the robot poses beyond the stated accuracy (a misread file - metres, inverse poses, indices off "
                     "by one - or the robot's kinematics: --correct-robot-poses corrects every pose and names bad ones), "
                     "a wrong target size, or a detection bias / camera models that do not fit the images")
    by = f"the corner noise and the robot accuracy ({sigma_mm:g} mm, {sigma_deg:g} deg)"
    note = f"worst camera {worst!r}: RMSE {t.rmse_mm:.3g} mm, {t.expected_rmse_mm:.3g} mm predicted" if len(tests) > 1 \
        else f"RMSE {t.rmse_mm:.3g} mm, {t.expected_rmse_mm:.3g} mm predicted"
    if nrms > limit and all(c.consistent for c in tests.values()):
        note += (f"; below the refusal bound ({refused_above:.3g}: the corner sigma and the stated accuracy may each be "
                 "off by 2x), so the rig is written")
    if nrms < 0.3:
        note += (f"; the residuals are {nrms:.2f}x the prediction: the robot is more accurate than stated (a smaller "
                 "--robot-sigma-mm / -deg makes this test sharper)")
    v = noise_verdict(nrms, limit, chi2=t.chi2, dof=t.dof, cause=cause, predicted_by=by, note=note)
    v["camera"] = worst
    v["cameras"] = {n: {"normalized_rms": round(float(np.sqrt(c.chi2 / c.dof)), 6), "chi2": c.chi2, "dof": c.dof,
                        "limit": c.limit, "consistent": c.consistent} for n, c in tests.items()}
    return v
