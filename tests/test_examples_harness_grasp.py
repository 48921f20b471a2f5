"""harness-grasp: wrong-view dropping by RMSE, the grasp pose and the gripper-width check, against truth."""

import numpy as np
import pytest

from examples import harness_grasp
from examples.scenes import harness_scene
from rigs import load_rig
from triangulate import drop_inconsistent_views, from_pixels, grasp_clearance_mm, grasp_pose


@pytest.fixture(scope="module")
def rig():
    return load_rig().scaled(0.25)


def test_wrong_view_is_dropped_by_rmse(rig):
    rng = np.random.default_rng(7)
    n_wrong = 0
    for _ in range(12):
        scene = harness_scene(rig, rng, p_wrong=0.5)
        sel = drop_inconsistent_views(rig, scene.detections, harness_grasp.SIGMA_PX)
        assert sel.dropped == ((scene.wrong_camera,) if scene.wrong_camera else ())
        assert sel.rmse_ratio < 5
        n_wrong += scene.wrong_camera is not None
        if scene.wrong_camera:
            all_points, _ = from_pixels(rig, scene.detections)
            assert np.abs(sel.points - scene.keypoints).max() < np.abs(all_points - scene.keypoints).max()
        # 0.5 px at ~600 mm (0.3 mm per ray): every keypoint within 5 sigma
        assert np.linalg.norm(sel.points - scene.keypoints, axis=1).max() < 1.5
    assert n_wrong >= 3


def test_grasp_width_check():
    c = np.array([10.0, 20.0, 5.0])
    T = grasp_pose(c, c + [30.0, 0.0, 4.0])  # grasp 20 mm from the connector
    assert grasp_clearance_mm(T, c, 30.0) == pytest.approx(20.0 - 15.0)
    assert grasp_clearance_mm(T, c, 50.0) < 0  # jaws 25 mm each side: they would close on the connector
    with pytest.raises(ValueError, match="gripper_width_mm must be > 0"):
        grasp_clearance_mm(T, c, 0.0)


def test_harness_grasp_over_random_bins():
    rep = harness_grasp.report(harness_grasp.run(3, trials=20))
    assert rep["wrong_view"]["dropped_correctly"] == rep["wrong_view"]["configurations"] > 0
    assert rep["wrong_view"]["dropped_falsely"] == 0
    assert rep["width_check"]["agrees_with_truth"] >= 19 and rep["width_check"]["rejected"] >= 1
    assert rep["position_err_mm"]["max"] < harness_grasp.TOLERANCE_MM
    assert rep["success"]["rate_of_accepted"] == 1.0


def test_two_views_are_kept_and_options_checked(rig):
    scene = harness_scene(rig, np.random.default_rng(4), p_wrong=0.0)
    two = {n: scene.detections[n] for n in rig.names[:2]}
    two[rig.names[1]] = two[rig.names[1]] + 20.0  # wrong, but two views cannot say which
    sel = drop_inconsistent_views(rig, two, harness_grasp.SIGMA_PX)
    assert sel.dropped == () and sel.rmse_ratio > 5 and sel.cameras == tuple(rig.names[:2])
    with pytest.raises(ValueError, match="min_cameras >= 2"):
        drop_inconsistent_views(rig, scene.detections, 0.5, min_cameras=1)
    with pytest.raises(ValueError, match="sigma_px must be > 0"):
        drop_inconsistent_views(rig, scene.detections, 0.0)
