"""Rotations in jax: the same matrices as rigs.rotvec_to_matrix, and finite gradients at zero."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from rigs import rotvec_to_matrix
from rigs.jax_precision import float64, jax_x64
from rigs.transforms_jax import rotation_from_rotvec


@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3), st.sampled_from([1.0, 1e-4, 1e-7, 1e-9]))
@float64
def test_matches_the_numpy_rotation(w, scale):
    w = np.asarray(w) * scale
    np.testing.assert_allclose(np.asarray(rotation_from_rotvec(w)), rotvec_to_matrix(w), atol=1e-12)


@float64
def test_gradient_is_finite_at_zero():
    jax, jnp = jax_x64()
    f = lambda w: jnp.sum(rotation_from_rotvec(w) @ jnp.array([1.0, 2.0, 3.0]))  # noqa: E731
    g = np.asarray(jax.grad(f)(jnp.zeros(3)))
    assert np.isfinite(g).all()
    # d/dw of R(w) v at 0 is -[v]x: sum over components of w x v
    np.testing.assert_allclose(g, np.cross([1.0, 2.0, 3.0], [1.0, 1.0, 1.0]), atol=1e-12)
