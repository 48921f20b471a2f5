"""Temporal unwrapping: the probabilistic fast path against the exact enumeration, and the
hierarchical chain on period sets that do not fill the screen a whole number of times."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from patterns import unwrap
from patterns.unwrapping import _MAX_LEAD, TWO_PI, _exact, _greedy

# ----------------------------------------------------------------------------------------------
# the greedy fast path is a proof: it accepts only chains the exact enumeration confirms


def _fast_and_exact(phases, sigmas, periods, length, extent):
    """(fast path accepted, unwrap(...) of the pixels, _exact of each pixel) for phases (F, n) rad."""
    periods = np.asarray(periods, float)
    order = np.argsort(periods)
    lam = length / periods[order]
    phi = np.ascontiguousarray(np.mod(np.asarray(phases, float)[order], TWO_PI))
    sx = np.ascontiguousarray(np.asarray(sigmas, float)[order] * (lam / TWO_PI)[:, None])
    n = phi.shape[1]
    u, sd, post, chi2 = (np.empty(n) for _ in range(4))
    clear = np.empty(n, bool)
    _greedy(phi, sx, lam, float(extent[0]), float(extent[1]), u, sd, post, chi2, clear)
    exact = np.array([_exact(phi[:, j].copy(), sx[:, j].copy(), lam, float(extent[0]), float(extent[1]), np.empty((6, 64)))[:4]
                      for j in range(n)])
    return clear, unwrap(phases, sigmas, periods, length, extent), exact


def test_fast_path_does_not_accept_a_chain_that_loses():
    """A chain the old fast path accepted with posterior 0.99999937 while the exact posterior puts
    the coordinate 55 px away (posterior of the old answer 0.47), its chi-square (30.42, 3 dof)
    passing the decoder's p = 1e-6 gate (30.66) - a wrong fringe order the decoder reported valid.

    Built by hand on a 1000 px screen, sigmas 10 / 1 / 1 / 1 px (0.063 - 0.25 rad, within the
    decoder's 0.3 rad): the coarse fringe (1000 px) reads u* + 55 = 555 for the true u* = 500, the
    others (55, 29.45, 25.55 px) read u* exactly. Level 1 (55 px) takes the order at 555, its
    runner-up (the true one, 55 px away) is 55^2 / (2 (10^2 + 1^2)) = 14.98 log units behind, which
    the old path bounded alone (2 e^-14.98 < 1e-6). But 29.45 = (55 + e) / 2 and 25.55 = (55 - e) / 2
    with e = 3.9 px: the greedy chain at 555 meets the two finer fringes e px off on either side,
    a later misfit chi2 = 2 e^2 = 30.4, while the true chain pays only the coarse 55^2 / 10^2 =
    30.25 (x 300 / 301 for the fusion) = 30.15: the true chain wins by e^0.135.
    """
    length, u_true, e = 1000.0, 500.0, 3.9
    lam = np.array([1000.0, 55.0, (55 + e) / 2, (55 - e) / 2])
    sig_px = np.array([10.0, 1.0, 1.0, 1.0])
    reading = u_true + np.array([55.0, 0, 0, 0])
    phases = np.mod(TWO_PI * reading / lam, TWO_PI)[:, None]
    sigmas = (TWO_PI * sig_px / lam)[:, None]
    assert sigmas.max() < 0.3
    clear, got, exact = _fast_and_exact(phases, sigmas, length / lam, length, (-0.5, length - 0.5))
    u_exact, _, p_exact, chi2_exact = exact[0]
    assert abs(u_exact - u_true) < 0.5 and 0.5 < p_exact < 0.56 and chi2_exact < 30.2   # the truth wins
    assert not clear[0]                       # the fast path no longer claims it
    assert got.coordinate[0] == pytest.approx(u_exact, abs=1e-9)
    assert got.posterior[0] == pytest.approx(p_exact, abs=1e-12)


def test_fast_path_posterior_bounds_the_later_misfit():
    """The same construction with e = 3.8 px: the greedy chain (at 555) now wins, chi2 28.9 against
    30.15, but its exact posterior is 1 / (1 + e^-0.63) = 0.65, not the 0.99999937 the old fast path
    reported from the level-1 runner-up alone."""
    length, e = 1000.0, 3.8
    lam = np.array([1000.0, 55.0, (55 + e) / 2, (55 - e) / 2])
    reading = 500.0 + np.array([55.0, 0, 0, 0])
    phases = np.mod(TWO_PI * reading / lam, TWO_PI)[:, None]
    sigmas = (TWO_PI * np.array([10.0, 1, 1, 1]) / lam)[:, None]
    clear, got, exact = _fast_and_exact(phases, sigmas, length / lam, length, (-0.5, length - 0.5))
    assert abs(exact[0, 0] - 555) < 0.5 and 0.6 < exact[0, 2] < 0.7
    assert not clear[0]
    assert got.posterior[0] == pytest.approx(exact[0, 2], abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), periods=st.lists(st.floats(0.7, 80), min_size=2, max_size=5, unique=True),
       length=st.floats(200, 4000), noise=st.floats(0.005, 0.3), origin=st.floats(0, 1))
def test_fast_path_agrees_with_the_exact_enumeration(seed, periods, length, noise, origin):
    """Random period sets (fractional counts, heterodyne or not), sigmas, extents and coordinates
    (borders crowded, some phases shifted by a large error): wherever the fast path accepts, its
    coordinate is the exact enumeration's and its posterior is within 1e-6 below it (where the best
    chain's chi2 / 2 exceeds _MAX_LEAD the enumeration's posterior is itself only a lower bound)."""
    rng = np.random.default_rng(seed)
    periods = np.asarray(periods)
    n = 200
    lo = -origin * length - 0.5
    extent = (lo, lo + length)
    u = rng.uniform(*extent, n)
    u[:40] = extent[0] + rng.uniform(0, 0.02 * length, 40)
    u[40:80] = extent[1] - rng.uniform(0, 0.02 * length, 40)
    sig = noise * rng.uniform(0.3, 2.0, (len(periods), n))
    err = rng.normal(0, 1, sig.shape) * sig
    err[:, 80:120] += rng.choice([-1, 1], (len(periods), 40)) * rng.uniform(2, 8, (len(periods), 40)) * sig[:, 80:120]
    phases = np.mod(TWO_PI * periods[:, None] * u / length + err, TWO_PI)
    clear, got, exact = _fast_and_exact(phases, sig, periods, length, extent)
    sure = clear & (exact[:, 2] > 0.5)
    np.testing.assert_allclose(got.coordinate[sure], exact[sure, 0], atol=1e-9 * length)
    assert np.all(clear <= (exact[:, 2] > 1 - 1e-6))
    tight = clear & (exact[:, 3] / 2 < _MAX_LEAD)   # beyond, the exact search's posterior is a lower bound only
    assert np.all(got.posterior[tight] <= exact[tight, 2] + 1e-12)
    assert np.all(got.posterior[clear] >= exact[clear, 2] - 1e-6)
    np.testing.assert_allclose(got.posterior[~clear], exact[~clear, 2], atol=1e-12)


# ----------------------------------------------------------------------------------------------
# fractional period counts, phase decreasing along the axis, origin at the far end


def test_hierarchical_coarse_order_comes_from_the_extent():
    """0.9 periods over 800 px, coordinates measured from the far end (extent [-800, 0]): the
    coarse phase alone puts u in [0, 889), a coarse fringe beyond the screen; the chain started
    there one coarse fringe off and every finer level disagreed."""
    length, periods = 800.0, np.array([0.9, 3.9, 15.9, 63.9])
    extent = (-length, 0.0)
    u = np.array([-799.6, -700.0, -400.0, -88.0, -0.4])
    sig = np.full((4, len(u)), 0.01)
    phases = np.mod(TWO_PI * periods[:, None] * u / length, TWO_PI)
    for method in ("probabilistic", "hierarchical"):
        r = unwrap(phases, sig, periods, length, extent, method)
        np.testing.assert_allclose(r.coordinate, u, atol=1e-9, err_msg=method)
        assert np.all(r.posterior > 0.99) and np.all(r.chi2 < 1e-12), method


def _far_origin_capture(rng, periods=(0.9, 3.9, 15.9, 63.9), modulation=(0.4, 0.4, 0.4, 0.4), w=800, h=600):
    """A generator's own description: ``periods`` over the 800 x 600 screen, phase decreasing along
    each axis (sign -1) from the far edge (origin w - 0.5, h - 0.5), 8 shifts; an affine camera of
    200 x 150 pixels, 16-bit frames 4000 (0.5 + m cos) + N(0, 4 DN), ``m`` per period.
    Returns (sequence, [(index, image)], truth (150, 200, 2))."""
    from patterns import Frame, PhaseSequence

    shifts = TWO_PI * np.arange(8) / 8
    specs = [(a, p, d) for a in "xy" for p in periods for d in shifts]
    frames = [Frame(index=i, axis=a, periods=p, shift=d) for i, (a, p, d) in enumerate(specs)]
    seq = PhaseSequence(screen_size=(w, h), frames=frames, sign=-1, origin={"x": w - 0.5, "y": h - 0.5})
    v, u = np.mgrid[:150, :200]
    truth = np.stack([5 + 3.9 * u + 0.1 * v, 12 + 3.9 * v - 0.05 * u], axis=-1)
    images = []
    for f in frames:
        c = truth[..., "xy".index(f.axis)]
        theta = -TWO_PI * f.periods * (c - seq.origin[f.axis]) / seq.length[f.axis] + f.shift
        m = modulation[periods.index(f.periods)]
        val = 4000 * (0.5 + m * np.cos(theta)) + rng.normal(0, 4, c.shape)
        images.append((f.index, np.clip(np.rint(val), 0, 65535).astype(np.uint16)))
    return seq, images, truth


@pytest.mark.parametrize("method", ["probabilistic", "hierarchical"])
def test_fractional_periods_from_the_far_end_decode_with_either_method(rng, method):
    """Every pixel valid and within the noise: (decoded - truth) / sigma has a robust spread within
    20 % of 1, and no error beyond 6 sigma (30000 pixels x 2 axes: 5 sigma would be ~0.3 % likely
    to occur once). The hierarchical method refused these captures ("frequencies agree at 0.0 %")."""
    from patterns import DecodeOptions, decode_frames

    seq, images, truth = _far_origin_capture(rng)
    dec = decode_frames(seq, images, DecodeOptions(method=method))
    ok = dec.valid
    assert ok.mean() > 0.999 and dec.agreement > 0.97 and dec.joint_agreement == pytest.approx(dec.agreement, abs=0.02)
    z = (dec.screen_xy[ok] - truth[ok]) / dec.sigma[ok]
    assert 0.8 < np.median(np.abs(z)) / 0.6745 < 1.2 and np.abs(z).max() < 6
    assert np.abs(dec.screen_xy[ok] - truth[ok]).max() < 0.002 * 800 / 63.9   # within 0.002 of the finest fringe


def _write_capture(root, seq, images):
    import cv2

    seq.save(root / "frames" / "sequence.json")
    pose = root / "cap" / "pose_00"
    pose.mkdir(parents=True)
    for index, image in images:
        cv2.imwrite(str(pose / f"{index:04d}.png"), image)
    return root / "cap", root / "frames" / "sequence.json"


def test_cli_tells_a_failed_chain_from_a_mismatched_capture(rng, tmp_path, capsys, monkeypatch):
    """The 1.9-period groups shown at 1/160 of the contrast (phase sigma 0.2 rad, within
    --max-phase-sigma): the hierarchical chain takes the 63.9-period order from that frequency alone
    (its sigma 13 px against a 12.5 px fringe: 2 pixels in 3 off by a fringe or more) and its orders
    agree at ~36 %, while the joint orders (the 0.9-period fringe, 0.2 px, places the 63.9-period
    order) agree at 99 %: an unwrapping failure, said so.
    The same captures against a sequence of other periods: a mismatch, said so."""
    import cli
    from patterns import PhaseSequence

    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    seq, images, _ = _far_origin_capture(rng, periods=(0.9, 1.9, 63.9), modulation=(0.4, 0.0025, 0.4))
    cap, sequence = _write_capture(tmp_path, seq, images)
    assert cli.main(["decode", str(cap), "--sequence", str(sequence), "-o", str(tmp_path / "p.h5")]) == 0
    capsys.readouterr()
    assert cli.main(["decode", str(cap), "--sequence", str(sequence), "-o", str(tmp_path / "h.h5"), "--method", "hierarchical"]) == 2
    err = capsys.readouterr().err
    assert "pose_00: the fringe orders of --method hierarchical failed: the frequencies admit one screen coordinate at 9" in err, err
    assert "so the captures match the sequence" in err and "use --method probabilistic" in err, err
    other = PhaseSequence(screen_size=seq.screen_size, sign=-1, origin=seq.origin,
                          frames=[type(f)(index=f.index, axis=f.axis, periods={0.9: 0.9, 1.9: 2.4, 63.9: 55.0}[f.periods],
                                          shift=f.shift) for f in seq.frames])
    other.save(tmp_path / "other" / "sequence.json")
    for method in ("probabilistic", "hierarchical"):
        assert cli.main(["decode", str(cap), "--sequence", str(tmp_path / "other" / "sequence.json"), "-o",
                         str(tmp_path / "o.h5"), "--method", method]) == 2
        err = capsys.readouterr().err
        assert "pose_00: the captures do not match the sequence" in err and "the frequencies agree at only" in err, err
        assert ("with the joint fringe orders of --method probabilistic" in err) == (method == "hierarchical"), err
