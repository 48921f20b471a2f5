"""Marker edges under a non-linear camera response (``DetectionOptions.response_gamma``,
``rigs.camera_response.linearise``): against a closed-form edge (blurred in linear light, then
encoded) and the independent area-coverage renderer of ``tests/render_targets.py``."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.special import erf

from rigs.camera_response import linearise
from rigs.marker_edges import fit_edge


def _encoded_edge(angle, offset, sigma, gamma, seed, dark=0.06, white=0.82, full=235.0):
    """A straight edge (normal at ``angle``, ``offset`` px from the centre) blurred by a Gaussian of
    ``sigma`` px in linear light, 1 DN of linear noise, then encoded ``full (L / full)^(1 / gamma)``."""
    rng = np.random.default_rng(seed)
    n = np.array([np.cos(angle), np.sin(angle)])
    yy, xx = np.mgrid[0:41, 0:41]
    s = (xx - 20.0) * n[0] + (yy - 20.0) * n[1] - offset
    lin = full * (dark + (white - dark) * 0.5 * (1 + erf(s / (np.sqrt(2) * sigma)))) + rng.normal(size=s.shape)
    return full * np.clip(lin / full, 0, None) ** (1 / gamma), n


def _offset(img, n):
    t = np.array([-n[1], n[0]])
    c = np.array([20.0, 20.0])
    fit = fit_edge(img, c - 12 * t, c + 12 * t, n, 3.5)
    return float(fit.offset(0.5)), float(np.sqrt(fit.cov[0, 0]))


@settings(max_examples=25, deadline=None)
@given(angle=st.floats(0, np.pi), offset=st.floats(-0.5, 0.5), sigma=st.floats(0.5, 1.5),
       gamma=st.floats(0.45, 2.6), seed=st.integers(0, 1000))
def test_linearised_edge_is_where_the_linear_light_put_it(angle, offset, sigma, gamma, seed):
    """Encoded with any gamma, the edge fitted in the image linearised with that gamma is within
    5 of its own sigma (and 0.02 px) of the truth; fitted in the encoded image, a gamma of 1.6 or
    more pulls it towards the dark by more than 0.05 px (the bias the linearisation removes)."""
    img, n = _encoded_edge(angle, offset, sigma, gamma, seed)
    found, sd = _offset(linearise(img, gamma), n)
    assert abs(found - offset) < max(5 * sd, 1e-3) and abs(found - offset) < 0.02, (found - offset, sd)
    if gamma >= 1.6:
        raw, _ = _offset(img, n)
        assert raw - offset < -0.05, raw - offset


def test_linearise_lut_matches_the_formula_and_refuses_a_bad_gamma_or_black():
    img = np.arange(256, dtype=np.uint8).reshape(16, 16)
    assert np.allclose(linearise(img, 2.2), 255 * (img / 255.0) ** 2.2, atol=1e-3)
    assert np.allclose(linearise(img.astype(float), 2.2), linearise(img, 2.2), atol=1e-3)
    assert linearise(img, 1.0).dtype == np.float32 and np.array_equal(linearise(img, 1.0), img)
    assert np.allclose(linearise(img, 2.2, 6.0), 255 * (np.clip(img - 6.0, 0, None) / 249.0) ** 2.2, atol=1e-3)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="gamma"):
            linearise(img, bad)
    for bad in (-1.0, 255.0, float("nan")):
        with pytest.raises(ValueError, match="black level"):
            linearise(img, 2.2, bad)


def test_dot_gain_under_a_gamma_is_measured_when_the_response_is_given():
    """A +30 um ink spread seen by a gamma-2.2 camera (area-coverage renderer, Gaussian blur 0.7 px,
    one view of 48 corners): linearised with the camera's gamma, the markers' edge growth is the
    print's dot gain (within 5 um of 30) and the corners' mean outward bias is below 0.003 px;
    taken as linear, the growth reads the response's pull instead (below -100 um).
    Measured: 29.6 um, bias +0.0011 px; as linear -150 um."""
    from render_targets import AreaRenderer, Look, outward_errors

    from calib.extrinsic_icp.synthetic import robot_cell
    from rigs import invert
    from rigs.detection import DetectionOptions, detect_target

    cell = robot_cell(n_poses=14, seed=0)
    cam = cell.rig.names[0]
    model = cell.rig[cam].model
    r = AreaRenderer(model, cell.target)
    T = invert(cell.rig.rig_from_camera(cam)) @ cell.base_from_target(int(cell.poses.indices[1]))
    img = r.render(T, np.random.default_rng(7), Look(blur=0.7, white=0.78, black=0.07, noise_dn=1.5, ink_mm=0.03, gamma=2.2))
    det = detect_target(img, cell.target, model, DetectionOptions(response_gamma=2.2))
    out = outward_errors(det, r.truth(T))[0]
    assert len(out) >= 40
    assert abs(det.edge_growth_mm - 0.030) < 0.005, det.edge_growth_mm
    assert abs(np.mean(out)) < 0.003, np.mean(out)
    assert detect_target(img, cell.target, model).edge_growth_mm < -0.100
