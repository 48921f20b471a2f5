"""wire-insertion: the column-wise wire extraction, the label decision and the end pose, on rendered pixels."""

import numpy as np
import pytest

from examples import wire_insertion
from examples.scenes import render_wire, wire_scene
from rigs import transform_points
from triangulate import (LABEL_POSITIONS, WireOptions, extract_wire, label_features, label_normal, label_position,
                         wire_end_frame)

SENSOR = wire_insertion.SENSOR


def _traced(seed, pose=0, **scene_options):
    rng = np.random.default_rng(seed)
    scene = wire_scene(rng, **scene_options)
    img = render_wire(scene, pose, rng, sensor=SENSOR) / SENSOR.max_dn
    uv = scene.camera.project(transform_points(scene.camera_from_camera0(pose), scene.centreline))
    return scene, img, extract_wire(img), uv


@pytest.mark.parametrize("case", [dict(gradient=0.0, shadow=0.0, band=0.0), dict(gradient=0.5, shadow=0.0, band=0.0),
                                  dict(gradient=0.0, shadow=0.25, band=0.35)], ids=["plain", "gradient", "shadows"])
def test_extraction_follows_the_true_axis_to_the_end(case):
    scene, img, axis, uv = _traced(3, label="none", **case)
    truth_v = np.interp(axis.columns, uv[:, 0], uv[:, 1])
    # 0.15 px of axis noise (sensor noise over a ~10 px wire) plus the ~0.3 px threshold bias of an anti-aliased edge
    err = axis.centre - truth_v
    assert np.percentile(np.abs(err), 95) < 0.6 and np.abs(err).max() < 1.0
    assert axis.stopped == "threshold" and axis.end_u == pytest.approx(uv[-1, 0], abs=0.7)
    true_diam = 2 * scene.camera.K[0, 0] * scene.radius_mm / np.interp(axis.columns, uv[:, 0], scene.centreline[:, 2])
    assert np.median(np.abs(axis.diameter_px - true_diam)) < 0.7


def test_no_wire_fails_the_diameter_check():
    rng = np.random.default_rng(1)
    scene = wire_scene(rng)
    panel = render_wire(scene, 0, rng, sensor=SENSOR, wire=False) / SENSOR.max_dn
    with pytest.raises(ValueError, match="column 0 has no intensity variation above 0.05"):
        extract_wire(panel)
    texture = 0.6 + 0.3 * np.random.default_rng(2).random(panel.shape)  # structure, but no wire
    with pytest.raises(ValueError, match="diameter not consistent over the first 10 columns"):
        extract_wire(texture)
    with pytest.raises(ValueError, match=r"dn = 2 rows must lie in"):
        extract_wire(panel, WireOptions(dn=2))


@pytest.mark.parametrize("label", sorted(LABEL_POSITIONS))
def test_label_decision(label):
    _, img, axis, _ = _traced(5, label=label)
    features = label_features(img, axis)
    assert label_position(features) == label
    # a plugged-in classifier replaces the rule
    assert label_position(features, classifier=lambda v: "top") == "top"
    with pytest.raises(ValueError, match="classifier returned"):
        label_position(features, classifier=lambda v: "sideways")


def test_end_pose_against_truth_three_methods():
    result = wire_insertion.run(1)
    rep = wire_insertion.report(result)
    assert rep["label"] == rep["label_truth"]
    f, b, z = result.scene.camera.K[0, 0], result.scene.baseline_mm, result.truth.end[2]
    # depth noise of one axis point: Z^2 / (f b) * 0.2 px of disparity noise; the end column is known to ~0.5 px
    sigma_mm = z**2 / (f * b) * 0.2 + 0.5 * z / f
    for name, m in rep["methods"].items():
        assert m["end_mm"] < 5 * sigma_mm, name
        assert m["tangent_deg"] < 3.0, name  # quadratic end fit over 30 mm of ~0.2 mm depth noise: ~1 deg
        assert max(m["sigma_w_axes_deg"]) < 3.0, name
    est = result.estimates["parallel Z = f b / d"]
    np.testing.assert_allclose(est.sigma_w[:3, :3].T @ est.sigma_w[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(est.sigma_w[:3, 2] @ label_normal(result.label), np.linalg.norm(
        label_normal(result.label) - (label_normal(result.label) @ est.tangent) * est.tangent), atol=1e-12)
    np.testing.assert_allclose(wire_end_frame(est.end, est.tangent, LABEL_POSITIONS["centred"]), est.sigma_s)
