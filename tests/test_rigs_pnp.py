"""PnP for any central camera model (rigs.pnp.solve_pnp)."""

import numpy as np
import pytest

from rigs import PinholeCamera, transform_from_rotvec, transform_points
from rigs.pnp import solve_pnp


@pytest.mark.parametrize("method", ["sqpnp", "epnp", "iterative"])
def test_pnp_recovers_the_pose_with_distortion(method, rng):
    K = np.array([[900.0, 0, 320], [0, 900.0, 240], [0, 0, 1]])
    model = PinholeCamera((640, 480), K, [-0.15, 0.03, 0, 0, 0])
    obj = np.column_stack([rng.uniform(0, 150, 30), rng.uniform(0, 100, 30), np.zeros(30)])
    T = transform_from_rotvec([0.2, -0.3, 0.1], [-60, -40, 500])
    uv = model.project(transform_points(T, obj))
    T_est, rms = solve_pnp(model, obj, uv, method)
    np.testing.assert_allclose(T_est, T, atol=1e-5)
    assert rms < 1e-5
    with pytest.raises(ValueError, match="method must be one of"):
        solve_pnp(model, obj, uv, "dlt")
    with pytest.raises(ValueError, match=">= 4 matching"):
        solve_pnp(model, obj[:3], uv[:3])
