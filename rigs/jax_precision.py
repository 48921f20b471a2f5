"""jax in double precision for raxel's solvers, without changing jax for the application.

Calibration needs float64, and jax computes in float32 unless its 64-bit mode is on. Turning the
mode on globally (``jax.config.update("jax_enable_x64", True)``) would change every other jax
computation of the process, so the solvers' public entry points are decorated with
:func:`float64`: the mode is on (for the calling thread) while they run and is restored when they
return; the arrays they return are numpy arrays. The solvers' internals get jax through
:func:`jax_x64`, which refuses to run outside such an entry point instead of silently computing
in float32. jit caches functions traced in 64-bit mode apart from those traced without it.
jax is imported on first use (``raxel --help`` imports none of it).
"""

from __future__ import annotations

import functools

__all__ = ["float64", "jax_x64"]


def _x64_on():
    """A context manager in which jax's 64-bit mode is on."""
    import jax

    enable = getattr(jax, "enable_x64", None)
    if enable is None:  # jax < 0.8 has it as jax.experimental.enable_x64 only
        from jax.experimental import enable_x64 as enable
    return enable(True)


def float64(fn):
    """Decorator of a function (or method) that runs jax: it runs with jax's 64-bit mode on, and
    the mode is as before (the application's choice) once it returns or raises."""

    @functools.wraps(fn)
    def in_float64(*args, **kwargs):
        with _x64_on():
            return fn(*args, **kwargs)

    return in_float64


def jax_x64():
    """``(jax, jax.numpy)`` for code that runs inside a :func:`float64` entry point.

    Raises RuntimeError when 64-bit mode is off (an entry point that lacks the decorator).
    """
    import jax
    import jax.numpy as jnp

    if not jax.config.jax_enable_x64:
        raise RuntimeError("raxel's jax solvers need 64-bit mode: call them through a function decorated "
                           "with rigs.jax_precision.float64")
    return jax, jnp
