"""A phase-periodic bias (issue 18): an S-shaped display response at 4 shifts, from images to rays.

``rigs.chain_scene`` renders the ideal monitor at 10 tilted poses, 160x120, periods 1/4/16 (the
finest fringe ~17 camera px, so the pixel area keeps its harmonics), 16-bit frames, once as
displayed (a linear response) and once through a logistic S-curve of steepness 3 on the
luminance. 4 shifts alias its 3rd harmonic into every phase: the decoder sizes that bias from the
frequencies' disagreement and carries it in sigma (``model_error_px`` ~3x ``noise_px``). Measured:
the decoded bias 1.15 px x against 0.44 px of noise; the rays of the biased capture at 450 mm 135
um RMS from the truth against 51 um for the linear one, normalised by the reported ray sigma 0.83
(0.97 linear) - the bias averages over a pixel's tilted poses like noise, and sigma says so; the
model-error rule leaves such poses out unless kept. Mixed (poses 7-9 S-shaped): left out, 86 um
(normalised ~1); kept (down-weighted by their larger sigma), 75 um, normalised 0.94.
"""

import json

import numpy as np
import pytest

from calib.intrinsic_generic import GenericOptions, calibrate_generic, read_observations
from calib.intrinsic_generic.observations import PoseModelError, biased_poses
from patterns import RegistrationWriter, decode_pose_folder, make_sequence, pose_folders, render_frame
from rigs.chain_scene import ChainScene, render_chain_scene
from conftest import ray_error_over_sigma

SCENE = ChainScene(image_size=(160, 120), poses=10, shifts=4, periods=(1, 4, 16), frames_bit_depth=16).ideal()
STEEPNESS = 3.0
BIASED = (7, 8, 9)  # the poses of the mixed registration taken from the S-shaped capture


def _s_shaped(sequence, frame):
    """The frame a display with a logistic S-shaped response (steepness 3, on the luminance) shows
    as its frames' gamma expects it."""
    v = render_frame(sequence, frame)
    top = np.iinfo(v.dtype).max
    s = lambda t: 1 / (1 + np.exp(-STEEPNESS * (t - 0.5)))   # noqa: E731
    lum = (s((v / top) ** sequence.gamma) - s(0)) / (s(1) - s(0))
    return np.rint(lum ** (1 / sequence.gamma) * top).astype(v.dtype)


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """Decodings of both captures and three registrations: linear, S-shaped, mixed (BIASED from the S)."""
    tmp = tmp_path_factory.mktemp("moderr")
    seq = make_sequence(**SCENE.sequence_args())
    out = {}
    for name, frames in (("linear", render_frame), ("s", _s_shaped)):
        truth = render_chain_scene(SCENE, tmp / name, seq, frames)
        out[name] = [decode_pose_folder(p, seq) for p in pose_folders(tmp / name)]
    out["truth"] = truth
    for name, pick in (("linear", lambda k: "linear"), ("s", lambda k: "s"),
                       ("mixed", lambda k: "s" if k in BIASED else "linear")):
        with RegistrationWriter(tmp / f"{name}.h5", seq) as w:
            for k in range(SCENE.poses):
                w.add(f"pose_{k:02d}", out[pick(k)][k])
        out[f"{name}.h5"] = tmp / f"{name}.h5"
    return out


def _normalised_ray_error(result, truth, depth=450.0):
    """(RMS ray error at ``depth``, um; that over the RMS the reported covariance predicts)."""
    rms, ratio = ray_error_over_sigma(result.camera, truth.camera, depth)
    return rms * 1e3, ratio


@pytest.mark.slow  # > 100 s of a worker in the default suite (make test-slow)
def test_the_decoder_sizes_the_bias_and_the_noise(captures):
    """``noise_px`` is the linear capture's error against the truth; ``model_error_px`` the S-shaped
    capture's beyond that noise (measured 1.17-1.27x: the decoder's eps is a little pessimistic)."""
    truth = captures["truth"]
    for k in range(SCENE.poses):
        lin, s = captures["linear"][k], captures["s"][k]
        hit = np.isfinite(truth.screen_xy[k][..., 0])
        for a, axis in enumerate("xy"):
            e_lin = (lin.screen_xy[..., a] - truth.screen_xy[k][..., a])[lin.valid & hit]
            e_s = (s.screen_xy[..., a] - truth.screen_xy[k][..., a])[s.valid & hit]
            noise = np.median(np.abs(e_lin)) / 0.6745   # the edge pixels' larger errors aside
            assert lin.model_error_px[axis] == 0 and 0.85 < lin.noise_px[axis] / noise < 1.15, (k, axis)
            assert 0.85 < s.noise_px[axis] / lin.noise_px[axis] < 1.15
            bias = np.sqrt(max(np.mean(e_s ** 2) - np.mean(e_lin ** 2), 0.0))
            assert 0.9 < s.model_error_px[axis] / bias < 1.5, (k, axis, s.model_error_px[axis], bias)
            assert s.model_error_px[axis] > 2 * s.noise_px[axis]


@pytest.mark.slow  # > 100 s of a worker in the default suite (make test-slow)
def test_registration_stores_the_sizes_and_reads_version_1(captures, tmp_path):
    """v2 stores model_error_px and noise_px per pose; a v1 file (eps only) is read, its sizes
    derived from eps and the finest fringe (within 25 % of the stored ones)."""
    import h5py

    obs = read_observations(captures["s.h5"], SCENE.declared_plane().pitch_mm)
    stored = obs.model_errors["pose_03"]
    assert stored.bias_px == captures["s"][3].model_error_px and not stored.derived and stored.ratio > 2
    old = tmp_path / "v1.h5"
    old.write_bytes(captures["s.h5"].read_bytes())
    with h5py.File(old, "r+") as h5:
        h5.attrs["version"] = 1
        for g in h5.values():
            d = json.loads(g.attrs["decoding"])
            del d["model_error_px"], d["noise_px"]
            g.attrs["decoding"] = json.dumps(d)
    derived = read_observations(old, SCENE.declared_plane().pitch_mm).model_errors["pose_03"]
    assert derived.derived and derived.eps_rad == stored.eps_rad
    for axis in "xy":
        assert derived.bias_px[axis] == pytest.approx(stored.bias_px[axis], rel=0.25)
        assert derived.noise_px[axis] == pytest.approx(stored.noise_px[axis], rel=0.25)
    with h5py.File(old, "r+") as h5:
        h5.attrs["version"] = 3
    with pytest.raises(ValueError, match=r"v1.h5: raxel.registration version 3 is not supported \(this raxel reads \[1, 2\]\)"):
        read_observations(old, 0.1554)


def test_the_rule():
    """Bias over max_ratio x noise on an axis, or a disagreement sigma does not hold: left out."""
    from calib.intrinsic_generic.observations import Observations

    errors = {"a": PoseModelError({"x": 0.0, "y": 0.0}, {"x": 0.0, "y": 0.0}, {"x": 0.4, "y": 0.2}, 1.0),
              "b": PoseModelError({"x": 0.01, "y": 0.01}, {"x": 0.3, "y": 0.1}, {"x": 0.4, "y": 0.2}, 1.8),
              "c": PoseModelError({"x": 0.03, "y": 0.03}, {"x": 0.3, "y": 0.5}, {"x": 0.4, "y": 0.2}, 9.0),
              "d": PoseModelError({"x": 0.0, "y": 0.0}, {"x": 0.0, "y": 0.0}, {"x": 0.4, "y": 0.2}, 9.0)}
    z = np.zeros((5, 1, 1))
    obs = Observations(np.zeros((5, 1, 1, 2)), np.ones((5, 1, 1, 2)), z > -1, ("a", "b", "c", "d", "e"), 0.1, model_errors=errors)
    flagged = biased_poses(obs)
    assert list(flagged) == ["c", "d"]
    assert "0.5 px (y) = 2.5x its noise 0.2 px > 1x" in flagged["c"] and "no model error" in flagged["d"]
    assert list(biased_poses(obs, max_ratio=3.0)) == ["d"] and list(biased_poses(obs, max_ratio=0.5)) == ["b", "c", "d"]


@pytest.fixture(scope="module")
def biased_kept(captures):
    obs = read_observations(captures["s.h5"], SCENE.declared_plane().pitch_mm)
    return calibrate_generic(obs, GenericOptions(compare=(), keep_biased_poses=True))


@pytest.mark.slow   # two whole-chain calibrations (~5 min on 2 cores): make test-slow
def test_every_pose_biased_is_refused_unless_kept_and_then_sigma_says_it(captures, biased_kept):
    """All 10 poses S-shaped: refused by default (naming the poses and the way out); kept, the rays
    are 2.7x farther from the truth than the linear capture's, and their reported sigma grows with
    them (error / sigma measured 0.83; the decoder's eps is 17 % pessimistic). Before issue 18 the
    same sigma, with no pose named."""
    obs = read_observations(captures["s.h5"], SCENE.declared_plane().pitch_mm)
    with pytest.raises(ValueError, match=r"s.h5: the model-error rule leaves 0 of 10 poses .*pose_00: model error .* "
                                         r"\(--keep-biased-poses"):
        calibrate_generic(obs, GenericOptions(compare=()))
    info = biased_kept.info["model_error"]
    assert info["excluded"] == [] and len(biased_kept.pose_names) == 10
    assert set(info["poses"]) == set(obs.pose_names) and all(p["flagged"] and p["ratio"] > 2 for p in info["poses"].values())
    rms, normalised = _normalised_ray_error(biased_kept, captures["truth"])
    assert 0.7 < normalised < 1.2, (rms, normalised)


@pytest.mark.slow   # two whole-chain calibrations (~5 min on 2 cores): make test-slow
def test_biased_poses_of_a_mixed_capture_are_left_out(captures, biased_kept, capsys):
    """Poses 7-9 S-shaped, 0-6 linear: the rule names and leaves out exactly 7-9; the rays are then
    those of the 7 linear poses - honest (error / sigma ~1) and below the all-biased ones (measured
    86 um at 450 mm against 135 um; the 7 nearest poses lose the far ones' lever arm: 10 linear
    poses give 51 um)."""
    from calib.intrinsic_generic.commands import _print_model_error

    result = calibrate_generic(read_observations(captures["mixed.h5"], SCENE.declared_plane().pitch_mm),
                               GenericOptions(compare=()))
    names = [f"pose_{k:02d}" for k in BIASED]
    info = result.summary()["model_error"]
    assert info["excluded"] == names and set(info["poses"]) == set(names)
    assert result.pose_names == tuple(f"pose_{k:02d}" for k in range(10) if k not in BIASED)
    assert len(result.camera_from_screen) == 7
    rms, normalised = _normalised_ray_error(result, captures["truth"])
    assert 0.75 < normalised < 1.25, (rms, normalised)
    rms_biased, _ = _normalised_ray_error(biased_kept, captures["truth"])
    assert rms < 0.8 * rms_biased, (rms, rms_biased)   # measured 0.64
    json.dumps(result.summary())
    _print_model_error(info)
    out = capsys.readouterr().out
    assert "3 pose(s) left out: pose_07, pose_08, pose_09" in out and out.count(": left out - model error") == 3
