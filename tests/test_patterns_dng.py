"""DNG captures: read through rawpy as the linear, black-subtracted raw mosaic, and decoded like PNGs."""

import cv2
import numpy as np
import pytest

import cli
from dng_writer import write_dng
from patterns import make_sequence, read_frame, read_registration, render_frame
from rigs import load_rig, load_screen
from rigs.capture import simulate_stage_captures
from rigs.simulate import Sensor

BLACK, WHITE = 64, 4095


def test_read_dng_subtracts_black_and_flags_white(tmp_path):
    rng = np.random.default_rng(0)
    mosaic = rng.integers(BLACK, WHITE, (30, 40)).astype(np.uint16)
    mosaic[3, 5] = WHITE
    write_dng(tmp_path / "0000.dng", mosaic, BLACK, WHITE)
    img = read_frame(tmp_path / "0000.dng")
    assert img.shape == (30, 40) and img[3, 5] == np.inf
    ok = np.isfinite(img)
    assert ok.sum() == mosaic.size - (mosaic >= WHITE).sum()
    np.testing.assert_array_equal(img[ok], mosaic[ok].astype(np.float32) - BLACK)
    (tmp_path / "bad.dng").write_bytes(b"II*\0garbage")
    with pytest.raises(ValueError, match="bad.dng: cannot read DNG"):
        read_frame(tmp_path / "bad.dng")


def test_dng_captures_decode_like_png(tmp_path):
    screen = load_screen("monitor-27in-4k").scaled(0.125)
    seq = make_sequence(screen.resolution, periods=(1, 4, 16), shifts=6, gamma=2.2)
    seq.save(tmp_path / "sequence.json")
    frames = [(f.index, render_frame(seq, f)) for f in seq.frames]
    cam = load_rig()["cam1"].model.scaled(1 / 16)
    sensor = Sensor(exposure=0.7)
    simulate_stage_captures(cam, screen, frames, [280.0], sensor, tmp_path / "png", np.random.default_rng(1))
    dng_pose = tmp_path / "dng" / "pose_00"
    dng_pose.mkdir(parents=True)
    for png in sorted((tmp_path / "png" / "pose_00").glob("*.png")):
        dn = cv2.imread(str(png), cv2.IMREAD_UNCHANGED) >> 4  # 12-bit values, left-aligned in the PNG
        write_dng(dng_pose / f"{png.stem}.dng", np.minimum(dn.astype(np.uint16) + BLACK, WHITE), BLACK, WHITE)
    for name in ("png", "dng"):
        assert cli.main(["decode", str(tmp_path / name), "--sequence", str(tmp_path / "sequence.json"),
                         "-o", str(tmp_path / f"{name}.h5"), "--plots", str(tmp_path / f"{name}-plots")]) == 0
        assert cv2.imread(str(tmp_path / f"{name}-plots" / "pose_00.png")).shape[2] == 3
    a = read_registration(tmp_path / "png.h5")[1]["pose_00"]
    b = read_registration(tmp_path / "dng.h5")[1]["pose_00"]
    both = a["valid"] & b["valid"]
    assert both.sum() > 0.95 * max(a["valid"].sum(), b["valid"].sum()) > 0
    # the same samples up to an offset and a scale: the decoded coordinates agree
    assert np.nanmax(np.abs(a["screen_xy"][both] - b["screen_xy"][both])) < 1e-3


def test_registration_writer_leaves_nothing_when_it_fails(tmp_path):
    from patterns import RegistrationWriter, make_sequence

    seq = make_sequence((64, 32), periods=(1, 4), shifts=4)
    with pytest.raises(RuntimeError, match="boom"):
        with RegistrationWriter(tmp_path / "out.h5", seq):
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with RegistrationWriter(tmp_path / "ok.h5", seq):
        pass
    assert [p.name for p in tmp_path.iterdir()] == ["ok.h5"]


def _mosaic_frames(seq, shape, rng):
    """RGGB mosaics of an affine view of the screen: R and B photosites with half the green contrast."""
    h, w = shape
    v, u = np.mgrid[:h, :w].astype(np.float64)
    truth = np.stack([50 + 4.0 * u + 0.1 * v, 30 + 3.0 * v - 0.1 * u], axis=-1)
    gain = np.where((u % 2 == 1) == (v % 2 == 0), 1.0, 0.5)   # greens at (even row, odd col), (odd row, even col)
    frames = {}
    for f in seq.frames:
        a = "xy".index(f.axis)
        phase = 2 * np.pi * f.periods * truth[..., a] / seq.length[f.axis] + f.shift
        dn = BLACK + gain * (1500 + 1200 * np.cos(phase)) + rng.normal(0, 3, u.shape)
        frames[f.index] = np.clip(np.rint(dn), 0, WHITE).astype(np.uint16)
    return truth, frames


@pytest.mark.parametrize("channel, photosites", [("g", {1, 3}), ("r", {0}), ("b", {2}), ("grey", {0, 1, 2, 3})])
def test_dng_cfa_channel_keeps_that_colours_photosites(tmp_path, monkeypatch, capsys, channel, photosites):
    """--channel g on a Bayer DNG: the green photosites decode (the others NaN -> invalid), the image
    keeps the sensor's size and pixel grid, the noise pooling copes with the holes, the coordinates
    are right; a photosite clipped in red does not invalidate a green decode."""
    monkeypatch.setenv("RAXEL_PROGRESS", "0")
    seq = make_sequence((640, 360), periods=(1, 4, 16), shifts=6)
    seq.save(tmp_path / "sequence.json")
    truth, frames = _mosaic_frames(seq, (96, 128), np.random.default_rng(5))
    for index in frames:
        frames[index][10, 20] = WHITE      # an R photosite (even row, even column) clipped in every frame
    pose = tmp_path / "cap" / "pose_00"
    pose.mkdir(parents=True)
    for index, mosaic in frames.items():
        write_dng(pose / f"{index:04d}.dng", mosaic, BLACK, WHITE)
    out = tmp_path / "r.h5"
    assert cli.main(["decode", str(tmp_path / "cap"), "--sequence", str(tmp_path / "sequence.json"), "-o", str(out),
                     "--channel", channel]) == 0, capsys.readouterr().err
    dec = read_registration(out)[1]["pose_00"]
    assert dec["valid"].shape == (96, 128)
    v, u = np.mgrid[:96, :128]
    colour = np.array([[0, 1], [3, 2]])[v % 2, u % 2]   # RGGB: R, G / G2, B
    kept = np.isin(colour, list(photosites))
    assert not dec["valid"][~kept].any()
    inner = np.zeros(kept.shape, bool)
    inner[3:-3, 3:-3] = True                             # (the pooling window reaches over the border)
    assert dec["valid"][kept & inner].mean() > (0.99 if channel != "r" else 0.98)
    if channel in ("r", "grey"):
        assert not dec["valid"][10, 20]                                  # clipped
    if channel in ("g", "grey"):
        assert dec["valid"][10, 21] and dec["valid"][11, 20]            # its green neighbours are not
    # per-pixel normalised errors: R and B photosites have half the contrast, so twice the sigma of G
    z = (dec["screen_xy"][dec["valid"]] - truth[dec["valid"]]) / dec["sigma"][dec["valid"]]
    assert np.all(np.abs(np.median(z, axis=0)) < 0.2) and np.all(np.abs(z).max(axis=0) < 6)
    assert np.all(np.abs(np.std(z, axis=0) - 1) < 0.25)
    with pytest.raises(ValueError, match=r"0000.dng: --weights apply to colour frames"):
        from patterns import ReaderOptions

        read_frame(pose / "0000.dng", ReaderOptions(weights=(1, 1, 1)))
