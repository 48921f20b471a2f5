"""The physical monitor's optics against closed forms: Snell's law on a flat glass, the bowed
surface's sag, and the forward trace (simulator) against the inverse map (calibration)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigs import Plane, load_screen
from rigs.screen_optics import apparent_points, trace_to_emitter
from rigs.screens import subpixel_offset_px

SCREEN = Plane("t", (3840, 2160), 0.1554, glass_mm=0.9, bow_mm=(0.4, 0.2))


def test_flat_glass_displacement_is_snell_closed_form():
    """A ray at incidence theta through t mm of glass lands t (tan theta - tan theta') short of
    where the unrefracted ray would (flat panel)."""
    t, n = 1.2, 1.52
    for theta_deg in (0, 10, 30, 50, 70):
        th = np.radians(theta_deg)
        d = np.array([[np.sin(th), 0.0, np.cos(th)]])
        o = np.array([[0.0, 0.0, -300.0]])
        xy = trace_to_emitter(o, d, pitch_mm=(1.0, 1.0), glass_mm=t, index=n)
        thp = np.arcsin(np.sin(th) / n)
        unrefracted_x = 300.0 * np.tan(th)
        assert xy[0, 0] == pytest.approx(unrefracted_x - t * (np.tan(th) - np.tan(thp)), abs=1e-9)
        assert xy[0, 1] == pytest.approx(0.0, abs=1e-12)


def test_no_glass_no_bow_is_the_plane_hit():
    o = np.array([[10.0, -5.0, -200.0]])
    d = np.array([[0.1, 0.2, 1.0]])
    xy = trace_to_emitter(o, d, pitch_mm=(0.5, 0.25))
    assert xy[0] == pytest.approx([(10 + 20) / 0.5, (-5 + 40) / 0.25])


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.9, 0.9), st.floats(-0.9, 0.9), st.floats(-0.8, 0.8), st.floats(-0.8, 0.8),
       st.floats(0.0, 2.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))
def test_trace_and_apparent_point_are_inverse(u, v, a, b, glass, bx, by):
    """The emitter the forward trace finds, mapped back with the ray's direction, gives a point on
    that ray (the calibration's collinearity holds exactly for the simulator's screen)."""
    plane = SCREEN.replace(glass_mm=glass, bow_mm=(bx, by))
    opt = plane.optics()
    cx, cy = opt["centre_mm"]
    hx, hy = opt["half_size_mm"]
    target = np.array([cx + u * hx, cy + v * hy, 0.0])
    d = np.array([[a, b, 1.0]])
    o = target[None] - 350.0 * d
    xy = trace_to_emitter(o, d, pitch_mm=plane.pitch_xy, **opt)
    X, Y = xy[:, 0] * plane.pitch_xy[0], xy[:, 1] * plane.pitch_xy[1]
    Q = apparent_points(np, X, Y, d, **opt)
    off = Q - o
    cross = np.cross(off, d / np.linalg.norm(d))
    assert np.linalg.norm(cross) < 1e-7
    # the front face lies glass_mm (along the normal) in front of the emitter surface
    sag = -(bx * ((X - cx) / hx) ** 2 + by * ((Y - cy) / hy) ** 2)
    assert Q[0, 2] == pytest.approx(sag[0] - glass, abs=2e-3 * glass + 1e-9)


def test_bow_sag_at_the_edges():
    opt = SCREEN.optics()
    (cx, cy), (hx, hy) = opt["centre_mm"], opt["half_size_mm"]
    Q = apparent_points(np, np.array([cx, cx + hx, cx]), np.array([cy, cy, cy + hy]), np.array([[0, 0, 1.0]] * 3),
                        **(opt | {"glass_mm": 0.0}))
    assert Q[:, 2] == pytest.approx([0.0, -0.4, -0.2])


def test_subpixel_offsets():
    assert subpixel_offset_px("rgb-stripe", (1, 0, 0)) == pytest.approx(-1 / 3)
    assert subpixel_offset_px("bgr-stripe", (1, 0, 0)) == pytest.approx(1 / 3)
    assert subpixel_offset_px("rgb-stripe", (0, 1, 0)) == 0
    assert subpixel_offset_px("none", (0.2126, 0.7152, 0.0722)) == 0
    with pytest.raises(ValueError, match="layout"):
        subpixel_offset_px("pentile", (1, 0, 0))


def test_screen_toml_fields(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('format = "raxel.screens"\nversion = 1\n[screens.m]\nresolution = [1920, 1080]\n'
                 'pitch_mm = [0.311, 0.3112]\nglass_mm = 1.1\nglass_index = 1.5\nbow_mm = [0.5, -0.1]\n'
                 'subpixels = "rgb-stripe"\n')
    s = load_screen(p)
    assert s.pitch_xy == (0.311, 0.3112) and s.glass_mm == 1.1 and s.bow_mm == (0.5, -0.1)
    assert s.subpixels == "rgb-stripe" and not s.is_ideal
    assert s.scaled(0.5).pitch_xy == pytest.approx((0.622, 0.6224))
    p.write_text('format = "raxel.screens"\nversion = 1\n[screens.m]\nresolution = [1920, 1080]\npitch_mm = 0.3\n'
                 'glas_mm = 1\n')
    with pytest.raises(ValueError, match="glas_mm"):
        load_screen(p)


def test_subpixel_offsets_are_applied_per_channel(tmp_path):
    """A red-channel registration of an RGB-stripe panel sees columns 1/3 px right of where the
    emitters sit: read_observations moves them back by the layout's offset."""
    from calib.intrinsic_generic.observations import read_observations
    from patterns import PoseDecoding, RegistrationWriter, make_sequence

    path = tmp_path / "r.h5"
    xy = np.full((4, 5, 2), 100.0, np.float32)
    z = np.zeros((4, 5), np.float32)
    with RegistrationWriter(path, make_sequence((1920, 1080))) as out:
        for k in range(3):
            out.add(f"pose_{k}", PoseDecoding(xy, np.full(xy.shape, 0.02, np.float32), np.ones((4, 5), bool), z + 1,
                                              np.ones(xy.shape, np.float32), z), reader={"channel": "r", "weights": [1, 0, 0]})
    plain = read_observations(path, 0.5)
    stripe = read_observations(path, 0.5, "rgb-stripe")
    assert plain.screen_mm[0, 0, 0, 0] == pytest.approx(50.0)
    assert stripe.screen_mm[0, 0, 0, 0] == pytest.approx((100 - 1 / 3) * 0.5, abs=1e-4)
    assert stripe.screen_mm[0, 0, 0, 1] == pytest.approx(50.0)
