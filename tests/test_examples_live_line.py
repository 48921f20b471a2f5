"""live-line: masks -> RANSAC lines -> binocular ranging, the camera-to-conductor rotation, PnP, against truth."""

from examples import live_line


def test_live_line_against_truth():
    result = live_line.run(2)
    rep = live_line.report(result)
    t = rep["truth"]
    assert 55 < t["rotvec_x_deg"] < 70 and 10 < t["rotvec_z_deg"] < 20  # the paper's kind of angles (63.21, 15.02)
    for name, m in rep["methods"].items():
        # the masks' boundary noise (~0.5 px) over a ~500 px line: direction to ~0.1 deg, distance to ~1 %
        assert abs(m["distance_err_mm"]) < 0.01 * t["distance_mm"], name
        assert m["direction_err_deg"] < 0.5, name
    # 0.3 px on 4 points 200 mm apart at ~600 mm: ~1 mm in depth, ~1 deg in rotation
    assert rep["pnp"]["sqpnp"]["translation_err_mm"] < 5 and rep["pnp"]["sqpnp"]["rotation_err_deg"] < 3
    assert rep["pnp"]["epnp"]["translation_err_mm"] < 30  # four points: EPnP + LM can stop in a local minimum
