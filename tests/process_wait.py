"""Waiting on a CLI subprocess in the signal tests."""

import time


def wait_for(predicate, proc, timeout: float = 120.0) -> bool:
    """Poll ``predicate()`` every 50 ms until it is true (True), the process ``proc`` ended or
    ``timeout`` s passed (False)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if predicate():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False
