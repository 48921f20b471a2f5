"""Rotations in jax, for the solvers that differentiate through poses (generic intrinsics, extrinsics).

jax is imported on first use. The functions compute in the caller's precision: raxel's solvers
call them inside a :func:`rigs.jax_precision.float64` entry point, so in float64.
"""

from __future__ import annotations

__all__ = ["rotation_from_rotvec"]


def rotation_from_rotvec(w):
    """(..., 3, 3) rotation matrices of rotation vectors ``w`` (..., 3) (radians), in jax.

    Rodrigues' formula with its Taylor series below 1e-6 rad, so gradients are finite at ``w = 0``
    (written with ``norm(w)`` they are NaN there, and a least-squares solver then fails).
    """
    import jax.numpy as jnp

    t2 = jnp.sum(w * w, axis=-1)[..., None, None]
    small = t2 < 1e-12
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    A = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    B = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / t2s)
    zero = jnp.zeros_like(w[..., 0])
    K = jnp.stack([jnp.stack([zero, -w[..., 2], w[..., 1]], -1),
                   jnp.stack([w[..., 2], zero, -w[..., 0]], -1),
                   jnp.stack([-w[..., 1], w[..., 0], zero], -1)], -2)
    return jnp.eye(3) + A * K + B * (K @ K)
