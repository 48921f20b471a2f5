"""raxel's jax solvers compute in float64 without changing jax for the application: the 64-bit
mode is on only while a solver runs (rigs.jax_precision.float64), whatever the application chose."""

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from rigs import invert, look_at, make_transform, rotvec_to_matrix
from rigs.jax_precision import float64, jax_x64

# the solvers' errors on the noise-free problems below: 6e-14 and 3e-13 mm in float64, 3e-5 mm
# in float32 (eps 6e-8 of ~500 mm coordinates; measured with the 64-bit mode forced off), so
# 1e-8 mm fails a float32 solve by 3000x and passes the float64 one by 30000x
EXACT_MM = 1e-8


def _extrinsic_error_mm() -> float:
    """Largest camera-position error (mm) of the joint extrinsic refinement on exact rays: two
    non-central cameras, a 4 x 3 grid on a robot at 5 poses, started 5 mm / 1 degree off."""
    from calib.extrinsic_icp.refine import RayRows, refine_rig_extrinsics

    rng = np.random.default_rng(0)
    eyes = ((400.0, 0.0, 300.0), (0.0, -400.0, 350.0))
    camera_from_base = np.array([invert(look_at(eye, (0.0, 0.0, 0.0))) for eye in eyes])
    ee_from_target = make_transform(rotvec_to_matrix([0.0, 0.1, 0.05]), [5.0, -3.0, 40.0])
    X = np.array([[x, y, 0.0] for x in (-60.0, -20.0, 20.0, 60.0) for y in (-40.0, 0.0, 40.0)])
    rows = []
    for _ in range(5):
        base_from_ee = make_transform(rotvec_to_matrix(rng.normal(scale=0.3, size=3)),
                                      rng.normal(scale=30.0, size=3) + [0.0, 0.0, 100.0])
        p_base = (base_from_ee @ ee_from_target @ np.c_[X, np.ones(len(X))].T).T
        for c, T in enumerate(camera_from_base):
            p = (T @ p_base.T).T[:, :3]
            o = rng.normal(scale=2.0, size=p.shape)  # non-central: every ray its own origin
            d = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
            rows.append((np.full(len(X), c), o, d, X, np.repeat(base_from_ee[None], len(X), 0)))
    cam, o, d, Xs, B = (np.concatenate(a) for a in zip(*rows))
    start = np.array([make_transform(rotvec_to_matrix(rng.normal(scale=0.01, size=3)), [5.0, 0.0, 0.0]) @ T
                      for T in camera_from_base])
    ref = refine_rig_extrinsics(RayRows(cam, o, d, Xs, B, np.full(len(cam), 0.1)), start, ee_from_target, loss="linear")
    return float(np.abs(ref.camera_from_base[:, :3, 3] - camera_from_base[:, :3, 3]).max())


def _generic_error_mm() -> tuple[float, str]:
    """Largest screen-position error (mm) of the generic calibration's pose solve on exact screen
    points (200 random non-central pixel lines, 4 tilted screen poses, pose 0 held), and the dtype
    of the point changes of its covariance."""
    from calib.intrinsic_generic.poses import refine_screen_poses

    rng = np.random.default_rng(1)
    n, K = 200, 4
    origins = np.c_[rng.normal(scale=1.0, size=(n, 2)), np.zeros(n)]
    dirs = np.c_[rng.uniform(-0.4, 0.4, size=(n, 2)), np.ones(n)]
    R = np.array([rotvec_to_matrix(w) for w in rng.normal(scale=0.15, size=(K, 3))])
    t = np.c_[rng.normal(scale=20.0, size=(K, 2)), 300.0 + 60.0 * np.arange(K)]
    # the pixel line's hit on each screen plane, in screen coordinates (mm)
    normal, depth = R[:, :, 2], np.einsum("ki,ki->k", R[:, :, 2], t)
    lam = (depth[:, None] - normal @ origins.T) / (normal @ dirs.T)  # (K, n)
    P = origins[None] + lam[..., None] * dirs[None]
    S = np.einsum("kji,knj->kni", R, P - t[:, None])[..., :2]
    R0 = np.array([R[0]] + [rotvec_to_matrix(rng.normal(scale=0.01, size=3)) @ Rk for Rk in R[1:]])
    t0 = t + np.r_[[np.zeros(3)], rng.normal(scale=3.0, size=(K - 1, 3))]
    sol = refine_screen_poses(S, np.full((K, n, 2), 1e-4), np.ones((K, n), bool), R0, t0, covariance=True)
    dP = sol.point_changes(S, dirs / np.linalg.norm(dirs, axis=1, keepdims=True), np.eye(sol.covariance.shape[0])[:, :2])
    return float(np.abs(sol.t - t).max()), str(dP.dtype)


def _application(preset: str) -> None:
    """An application: jax with its own x64 choice, then every raxel module, then the solvers
    (with the application's float32 both; with its float64 the extrinsic one). Prints a JSON line."""
    import importlib
    import json

    import jax

    from test_architecture import module_names

    if preset == "on":
        jax.config.update("jax_enable_x64", True)
    for name in module_names(ROOT):
        importlib.import_module(name)
    out = {"after_import": jax.config.jax_enable_x64, "extrinsic_mm": _extrinsic_error_mm()}
    if preset == "off":
        out["generic_mm"], out["point_changes_dtype"] = _generic_error_mm()
    out |= {"after_solve": jax.config.jax_enable_x64, "default_dtype": str(jax.numpy.zeros(1).dtype)}
    print("RESULT " + json.dumps(out))


@pytest.mark.parametrize("preset", ["off", "on"])
def test_raxel_leaves_jax_precision_to_the_application_and_solves_in_float64(preset):
    code = f"import sys; sys.path.insert(0, 'tests'); import test_rigs_jax_precision as t; t._application({preset!r})"
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.split("RESULT ")[-1])
    on = preset == "on"
    assert out["after_import"] is on and out["after_solve"] is on, f"raxel changed the application's x64 mode: {out}"
    assert out["default_dtype"] == ("float64" if on else "float32")
    assert out["extrinsic_mm"] < EXACT_MM, out
    if not on:
        assert out["generic_mm"] < EXACT_MM and out["point_changes_dtype"] == "float64", out


def test_float64_is_scoped_to_the_call_and_restored_on_errors():
    import jax

    assert not jax.config.jax_enable_x64  # the test process is an application that left it off

    @float64
    def solver(fail=False):
        _, jnp = jax_x64()
        if fail:
            raise ValueError("bad input")
        return str(jnp.asarray(1.0).dtype), float(jnp.float64(1.0) + 1e-12) - 1.0

    dtype, small = solver()
    assert dtype == "float64" and small == pytest.approx(1e-12, rel=1e-3)
    assert not jax.config.jax_enable_x64 and str(jax.numpy.zeros(1).dtype) == "float32"
    with pytest.raises(ValueError, match="bad input"):
        solver(fail=True)
    assert not jax.config.jax_enable_x64
    assert solver.__name__ == "solver"


def test_jax_outside_a_float64_entry_point_is_refused():
    with pytest.raises(RuntimeError, match="64-bit mode"):
        jax_x64()
