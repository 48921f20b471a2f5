"""Interpolating the poses' covariance between grid pixels: exact enough where accepted, exact elsewhere."""

import numpy as np
from hypothesis import given, settings, strategies as st

from calib.intrinsic_generic.grid_fill import _lateral, fill_from_grid, grid_pixels


def _field(h, w, coef, jump_col=None):
    """Packed covariances (h*w, 10) of lines whose 4x4 covariance is A A^T with A smooth in the pixel
    (a closed form); to the right of ``jump_col`` the field is 3x larger (a weight jump, same masks)."""
    y, x = np.mgrid[0:h, 0:w]
    u, v = x.ravel() / w, y.ravel() / h
    A = np.zeros((h * w, 4, 4))
    for i in range(4):
        for j in range(4):
            c = coef[i, j]
            A[:, i, j] = c[0] + c[1] * u + c[2] * v + c[3] * np.sin(3 * u + c[4]) * np.cos(2 * v)
    A[:, 2:, :] *= 1e-3  # slopes: lateral variances at 450-650 mm of a similar size as the origins'
    C = A @ A.transpose(0, 2, 1) + np.eye(4)[None] * np.array([1.0, 1.0, 1e-6, 1e-6])[None, :, None]
    if jump_col is not None:
        C[x.ravel() >= jump_col] *= 3.0
    iu = np.triu_indices(4)
    return C[:, iu[0], iu[1]]


def _fill(exact, have, masks, h, w, stride, rtol):
    values = np.zeros_like(exact)
    g = grid_pixels(h, w, stride)
    values[g] = exact[g]
    todo = fill_from_grid(values, have, masks, h, w, stride, rtol)
    interpolated = have.copy()
    interpolated[g] = False
    interpolated[todo] = False
    values[todo] = exact[todo]
    return values, interpolated


def _relative_error(values, exact):
    a, b = _lateral(values), _lateral(exact)
    return np.abs(a - b) / np.abs(b)


def test_smooth_field_is_interpolated_within_the_tolerance_and_jumps_are_computed_exactly():
    h, w, stride, rtol = 90, 130, 4, 1e-3
    rng = np.random.default_rng(3)
    exact = _field(h, w, rng.normal(size=(4, 4, 5)) * 0.3 + 1.0, jump_col=61)
    have = np.ones(h * w, bool)
    have[rng.choice(h * w, 20, replace=False)] = False  # pixels without a line: no value, never corners
    masks = np.ones((3, h * w), bool)
    yy, xx = np.divmod(np.arange(h * w), w)
    masks[1] = (xx - 40) ** 2 + (yy - 50) ** 2 > 25**2  # a pose that misses a disc of the image
    exact[~masks[1]] *= 1.5  # where it is missing, the covariance is larger: a step at the disc's edge
    values, interpolated = _fill(exact, have, masks, h, w, stride, rtol)
    assert interpolated.mean() > 0.5  # most of the image is interpolated
    err = _relative_error(values[interpolated], exact[interpolated])
    assert err.max() <= 2 * rtol  # the bound h^2 f''/8 < rtol, with its second-difference estimate (the disc's step too)
    jump_cells = have & (xx // stride == 60 // stride) & (np.abs(xx - 61) < stride)
    assert not interpolated[jump_cells].any()  # the weight jump was noticed, not smoothed over
    edge = have & (np.abs(np.hypot(xx - 40, yy - 50) - 25) < 1.0)
    assert interpolated[edge].mean() < 0.5  # at the disc's edge most cells mix masks: computed exactly
    assert np.array_equal(values[~have], np.zeros_like(values[~have]))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), stride=st.integers(2, 6), rtol=st.sampled_from([3e-4, 1e-3, 3e-3]),
       h=st.integers(20, 70), w=st.integers(20, 70))
def test_interpolation_error_is_bounded_by_the_tolerance(seed, stride, rtol, h, w):
    rng = np.random.default_rng(seed)
    exact = _field(h, w, rng.normal(size=(4, 4, 5)) * 0.3 + 1.0)
    have = np.ones(h * w, bool)
    masks = np.broadcast_to(rng.random((2, 1)) < 0.5, (2, h * w))  # uniform masks: the whole field is smooth
    values, interpolated = _fill(exact, have, masks, h, w, stride, rtol)
    if interpolated.any():
        assert _relative_error(values[interpolated], exact[interpolated]).max() <= 2 * rtol
    assert np.array_equal(values[~interpolated], exact[~interpolated])


def test_stride_one_computes_everything():
    h, w = 12, 9
    exact = _field(h, w, np.ones((4, 4, 5)))
    values, interpolated = _fill(exact, np.ones(h * w, bool), np.ones((1, h * w), bool), h, w, 1, 1e-3)
    assert not interpolated.any() and np.array_equal(values, exact)


def test_packed_lateral_variances_are_j_c_jt():
    from rigs.raxel_camera import packed_lateral_variances

    rng = np.random.default_rng(1)
    A = rng.normal(size=(7, 4, 4))
    C = A @ A.transpose(0, 2, 1)
    iu = np.triu_indices(4)
    z = 530.0
    J = np.array([[1, 0, z, 0], [0, 1, 0, z]], float)
    full = np.einsum("ij,njk,lk->nil", J, C, J)
    vx, vy = packed_lateral_variances(C[:, iu[0], iu[1]], z)
    assert np.allclose(vx, full[:, 0, 0], rtol=1e-12) and np.allclose(vy, full[:, 1, 1], rtol=1e-12)
