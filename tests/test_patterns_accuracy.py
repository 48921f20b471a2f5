"""patterns.decode_errors: a decoding against the truth (the demo's and bench_decode's metric)."""

import numpy as np
import pytest

from patterns import DecodeErrors, decode_errors


def test_counts_and_errors():
    truth = np.full((2, 3, 2), np.nan)
    truth[0] = [[0, 0], [1, 1], [2, 2]]            # the first row sees the screen
    xy = np.zeros((2, 3, 2))
    xy[0] = [[0.1, 0], [1, 1.2], [9, 2]]            # the third pixel is a wrong fringe order
    valid = np.array([[True, True, True], [True, False, False]])   # one valid pixel off the screen
    sigma = np.full((2, 3, 2), 0.1)
    e = decode_errors(xy, valid, truth, fine_period_px=(4.0, 4.0), sigma=sigma)
    assert (e.visible, e.covered, e.gross, e.valid_off_screen) == (3, 3, 1, 1)
    np.testing.assert_allclose(e.error_px, [0.1, 0.2, 7.0])
    np.testing.assert_allclose(e.z, [[1, 0], [0, 2], [70, 0]])
    both = DecodeErrors.merge([e, e])
    assert both.visible == 6 and len(both.error_px) == 6 and both.coverage_pct == 100.0
    s = both.summary()
    assert s["median_px"] == pytest.approx(0.2) and s["gross"] == 2 and s["valid_offscreen"] == 2
    assert s["sigma_median_px"] == pytest.approx(np.hypot(0.1, 0.1))
    assert "z_ratio_xy" not in decode_errors(xy, valid, truth, 4.0).summary()
