"""``raxel capture latency``: how long after the player's "presented" answer each camera sees a new frame.

Method: full-screen flat levels alternate (``low`` settled, then ``high``); from the moment the
player says ``high`` was presented (its ``presented_at`` in this host's clock, :class:`PlayerClock`),
every camera captures as fast as it can (each on its own
thread) until its image mean crosses halfway from the settled ``low`` image to the settled ``high``
one. The trigger times of the last capture still dark and the first bright one bracket the latency
(the camera's own trigger time in the coordinator's clock - a remote agent's clock offset is
measured when it is opened -, else the time of the call). Trial k starts its captures
``k / trials`` of a capture period late, so the brackets of the trials interleave: their
intersection narrows the bracket to about ``period / trials``. The latency reported is its middle
(when the trials' brackets do not intersect - jitter -, the median of their middles).

The latency is what ``capture patterns`` must wait between the frame's presentation and the trigger
(display pipeline, the monitor's response and the camera's own delay to the start of exposure);
stored as ``raxel.capture-latency`` v1 (docs/FORMATS.md), from which ``capture patterns`` takes its
default settle time (:func:`settle_from_latency`).
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .cameras import Camera

__all__ = ["measure_latency", "write_latency", "read_latency", "settle_from_latency", "LATENCY_FORMAT", "PlayerClock",
           "show_timed"]

LATENCY_FORMAT = "raxel.capture-latency"
#: settle = the slowest camera's latency + max(MARGIN_S, MARGIN_FRACTION x it)
MARGIN_S = 0.010
MARGIN_FRACTION = 0.25


class PlayerClock:
    """The player's clock against this host's, from its show answers: the frame was presented between
    sending the request and receiving the answer, so ``presented_at - t_received <= offset <=
    presented_at - t_sent``; the tightest bounds over the answers so far give the offset (their
    middle; the median of the answers' midpoints when jitter makes them cross). On one machine the
    offset is ~0; across machines it removes the clocks' difference and the answer's delay."""

    def __init__(self):
        self.lower, self.upper, self.mids = -math.inf, math.inf, []

    def add(self, sent: float, received: float, presented_at: float) -> None:
        self.lower = max(self.lower, presented_at - received)
        self.upper = min(self.upper, presented_at - sent)
        self.mids.append(presented_at - (sent + received) / 2)

    @property
    def offset(self) -> float:
        if self.lower <= self.upper:
            return (self.lower + self.upper) / 2
        return float(np.median(self.mids)) if self.mids else 0.0

    def local(self, presented_at: float) -> float:
        """A player time in this host's ``time.time()``."""
        return presented_at - self.offset


def show_timed(player, clock: PlayerClock, *, index: int | None = None, level: int | None = None) -> float:
    """Show a frame (or a flat level), feed the clock, return its presentation in this host's time."""
    sent = time.time()
    state = player.show(index, timeout_s=10) if level is None else player.show_level(level, timeout_s=10)
    received = time.time()
    presented = state.get("presented_at")
    if presented is None:
        return received
    clock.add(sent, received, float(presented))
    return min(received, clock.local(float(presented)))


def _mean(image: np.ndarray) -> float:
    step = max(1, int(math.sqrt(image.size / 100_000)))
    return float(np.mean(image[::step, ::step], dtype=np.float64))


def _probe(cam: Camera, t0: float, delay_s: float, deadline_s: float, threshold: float) -> list[tuple[float, bool, float]]:
    """[(trigger offset s, bright?)] of one camera's captures from ``t0 + delay_s`` (``time.time()``)
    until it sees bright. The offset is the camera's own trigger time (``trigger_time_local`` or
    ``trigger_time``, this host's clock) when it reports one, else the time of the call: a loaded
    machine or network may delay the trigger after the call, and the bracket must hold the trigger."""
    out = []
    wait = t0 + delay_s - time.time()
    if wait > 0:
        time.sleep(wait)
    while True:
        called = time.time()
        image, meta = cam.capture()
        t = float(meta.get("trigger_time_local", meta.get("trigger_time", called))) - t0
        bright = _mean(image) > threshold
        out.append((t, bright, t - (called - t0)))
        if bright or t > deadline_s:
            return out


def measure_latency(player, cameras: dict[str, Camera], *, trials: int = 8, low: int = 0, high: int = 255,
                    max_latency_s: float = 0.25, progress=None) -> dict:
    """Latency per camera, seconds, from ``trials`` dark-to-bright switches of the player.

    Returns ``{name: {"latency_ms", "bracket_ms": [lo, hi], "trials": [[lo, hi] per trial],
    "capture_ms": mean capture duration, "contrast": settled bright - dark mean}}``. ValueError when a
    camera never sees the change within ``max_latency_s`` or sees no contrast between the levels.
    Every trial captures the settled ``low`` level first (its dark reference).
    """
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    names = list(cameras)
    brackets = {n: [] for n in names}
    delays = {n: [] for n in names}     # from each capture call to the camera's trigger, s
    durations = {n: [] for n in names}
    contrast = {}
    clock = PlayerClock()
    with ThreadPoolExecutor(len(names), thread_name_prefix="latency") as pool:
        def settled(level):
            show_timed(player, clock, level=level)
            time.sleep(max_latency_s)
            got = {}
            for n, fut in {n: pool.submit(_timed, cameras[n]) for n in names}.items():
                img, dt = fut.result()
                got[n] = _mean(img)
                durations[n].append(dt)
            return got

        dark = settled(low)
        bright = settled(high)
        for n in names:
            contrast[n] = bright[n] - dark[n]
            if not contrast[n] > 0:
                raise ValueError(f"camera {n}: the image is not brighter at level {high} than at {low} (mean "
                                 f"{bright[n]:.1f} against {dark[n]:.1f}): does it see the monitor?")
        for k in range(trials):
            dark = settled(low)    # also what a camera that sees the monitor only when it captures needs to see
            t0 = show_timed(player, clock, level=high)
            futures = {n: pool.submit(_probe, cameras[n], t0, _next_delay(brackets[n], delays[n]), max_latency_s,
                                      (dark[n] + bright[n]) / 2) for n in names}
            for n, fut in futures.items():
                shots = fut.result()
                first_new = next((t for t, b, _ in shots if b), None)
                if first_new is None:
                    raise ValueError(f"camera {n}: no change seen within {1000 * max_latency_s:.0f} ms of the "
                                     f"presentation (a longer --max-latency-ms?)")
                old = [t for t, b, _ in shots if not b]
                brackets[n].append((max(old) if old else 0.0, first_new))
                delays[n] += [d for _, _, d in shots]
            if progress is not None:
                progress(1)
    out = {}
    for n in names:
        b = np.array(brackets[n])
        latency, lo, hi = _estimate(b)
        out[n] = {"latency_ms": 1000 * latency, "bracket_ms": [1000 * lo, 1000 * hi],
                  "trials": (1000 * b).round(3).tolist(), "capture_ms": 1000 * float(np.mean(durations[n])),
                  "contrast": contrast[n]}
    return out


def _estimate(b: np.ndarray) -> tuple[float, float, float]:
    """(latency, lo, hi) s from the trials' brackets (T, 2): the middle of their intersection, or -
    when jitter makes them cross - the median of their middles."""
    lo, hi = float(b[:, 0].max()), float(b[:, 1].min())
    return ((lo + hi) / 2 if lo <= hi else float(np.median(b.mean(axis=1)))), lo, hi


def _next_delay(brackets: list, delays: list) -> float:
    """When the next trial's first capture is called: so that its trigger lands in the middle of the
    bracket so far (a bisection), the call-to-trigger delay measured so far taken off; 0 at first."""
    if not brackets:
        return 0.0
    target, _, _ = _estimate(np.array(brackets))
    return max(0.0, target - (float(np.median(delays)) if delays else 0.0))


def _timed(cam: Camera):
    t = time.perf_counter()
    image, _ = cam.capture()
    return image, time.perf_counter() - t


def write_latency(path, cameras: dict, player_url: str, specs: dict[str, str]) -> None:
    from rigs.fileio import write_json

    write_json(path, {"format": LATENCY_FORMAT, "version": 1, "player": player_url, "measured_at": time.time(),
                      "cameras": {n: {"spec": specs.get(n), **v} for n, v in cameras.items()}})


def read_latency(path) -> dict:
    """A ``raxel.capture-latency`` v1 file; ValueError naming it when it is not one."""
    from rigs.fileio import check_format, read_json

    data = read_json(path, "latency file")
    check_format(data, path, LATENCY_FORMAT, (1,))
    try:
        for name, row in data["cameras"].items():
            float(row["latency_ms"])
    except (KeyError, TypeError, ValueError, AttributeError):
        raise ValueError(f"{path}: {LATENCY_FORMAT} file without a latency_ms for every camera") from None
    return data


def settle_from_latency(data: dict, cameras, path="latency file") -> tuple[float, str]:
    """(settle s, one-line description with the spread) for ``cameras`` from a latency file's data."""
    missing = [n for n in cameras if n not in data["cameras"]]
    if missing:
        raise ValueError(f"{path}: no latency of camera {missing[0]} (run raxel capture latency with every camera, "
                         f"or give --settle-ms)")
    lat = {n: float(data["cameras"][n]["latency_ms"]) / 1000 for n in cameras}
    worst = max(lat.values())
    settle = worst + max(MARGIN_S, MARGIN_FRACTION * worst)
    text = (f"settle {1000 * settle:.1f} ms from {Path(str(path)).name}: latency "
            f"{1000 * min(lat.values()):.1f}-{1000 * worst:.1f} ms over {len(lat)} camera(s) "
            f"(spread {1000 * (worst - min(lat.values())):.1f} ms)")
    return settle, text
