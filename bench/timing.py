"""Timing helper shared by the bench scripts."""

import time


def best_of(fn, repeat: int = 3):
    """``(fastest wall time in s, result of the last call)`` of ``repeat`` calls of ``fn()``."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out
