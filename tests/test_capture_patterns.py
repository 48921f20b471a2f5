"""``raxel capture patterns`` / ``capture latency`` end to end on loopback: the player (server + headless
page, its own process), sim cameras (two through ``raxel camera-agent`` processes) -> ``raxel decode``
-> ``raxel calib generic``; resume after a kill; the latency against what the sim was given; the
checks that stop a capture (black, frozen / not settled, clipped, changed exposure)."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from capture_rig import agent_process, player_process
from conftest import ROOT, ray_error_over_sigma, run_cli
from patterns import make_sequence
from patterns.generate import write_sequence
from rigs import load_rig, load_screen

SCALE = 0.0625                      # 1/16 of the Pi HQ: 253 x 190
SCREEN = load_screen("monitor-27in-4k").scaled(0.125)   # the player's frames: 480 x 270, the monitor's size
FAST = f"scale={SCALE}&display_latency_ms=10&capture_ms=5"


def sim(camera: str, options: str = FAST) -> str:
    return f"sim:{camera}?{options}"


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    folder = tmp_path_factory.mktemp("frames")
    seq = make_sequence(SCREEN.resolution, periods=(1, 4, 16), shifts=6, gamma=2.2, white_black=True)
    write_sequence(seq, folder)
    return folder


@pytest.fixture(scope="module")
def player(frames):
    with player_process(frames) as url:
        yield url


def capture(player, frames, capdir, pose, cameras: dict, *extra):
    argv = ["capture", "patterns", "--sequence", str(frames / "sequence.json"), "--player", player, "--pose", pose,
            "-o", str(capdir)]
    for name, spec in cameras.items():
        argv += ["--camera", f"{name}={spec}"]
    return run_cli(argv + list(extra))


@pytest.mark.slow   # 6 poses x 3 cameras, two decodes and calibrations: ~60 s on an idle machine
def test_capture_decode_calibrate_end_to_end(frames, player, tmp_path):
    """Six monitor poses, three cameras (cam1, cam2 through camera-agent processes), then raxel decode
    and raxel calib generic of cam0 and cam1: rays within the error their covariance predicts."""
    capdir = tmp_path / "cap"
    with agent_process(sim("cam1")) as url1, agent_process(sim("cam2")) as url2:
        cameras = {"cam0": sim("cam0"), "cam1": f"remote:{url1}", "cam2": f"remote:{url2}"}
        for k in range(6):
            code, out, err = capture(player, frames, capdir, f"pose_{k:02d}", cameras, "--settle-ms", "25")
            assert code == 0, err
            assert f"pose pose_{k:02d}: 38 frames x 3 camera(s)" in out
    meta = json.loads((capdir / "cam1" / "pose_03.capture.json").read_text())
    assert meta["format"] == "raxel.capture-pose" and meta["complete"] and len(meta["frames"]) == 38
    assert meta["settings"] == {"exposure_us": 20000.0, "gain": 1.0, "settle_ms": 25.0}
    assert meta["applied"]["pose_index"] == 3 and meta["frames"]["0005"]["backend"] == "sim"
    truth = load_rig()
    for name in ("cam0", "cam1"):
        reg = tmp_path / f"{name}.h5"
        code, out, err = run_cli(["decode", str(capdir / name), "--sequence", str(frames / "sequence.json"), "-o", str(reg)])
        assert code == 0, err
        model = tmp_path / f"{name}-model.h5"
        code, out, err = run_cli(["calib", "generic", str(reg), "--pitch-mm", str(SCREEN.pitch_mm), "--cross-validate", "0",
                                  "-o", str(model)])
        assert code == 0, err
        from rigs import load_camera

        rms, ratio = ray_error_over_sigma(load_camera(model), truth[name].model.scaled(SCALE), 500.0)
        print(f"{name}: rays at 500 mm: RMS {rms:.4f} mm, {ratio:.2f} x the covariance's prediction")
        # the calibration from captured files is as good as its covariance says (measured 0.97 for
        # both; 1 = honest), and the rays' RMS at 500 mm is what was measured (0.095 mm, ~0.08 px of
        # this 1/16-scale camera) within 3x
        assert 0.7 < ratio < 1.5 and rms < 0.3, (name, rms, ratio)


def test_three_cameras_two_through_agents_decode_to_the_truth(frames, player, tmp_path):
    """One pose with cam0 here and cam1, cam2 in camera-agent processes: each camera's folder decodes
    (raxel decode's reader and decoder) to the screen points the sim's monitor pose puts in front of
    it - frames, names and cameras not mixed up anywhere on the way."""
    from patterns import decode_pose_folder, load_sequence
    from rigs.chain_scene import tilted_poses
    from rigs.simulate import view_plane

    capdir = tmp_path / "cap"
    with agent_process(sim("cam1")) as url1, agent_process(sim("cam2")) as url2:
        code, out, err = capture(player, frames, capdir, "pose_04", {"cam0": sim("cam0"), "cam1": f"remote:{url1}",
                                                                     "cam2": f"remote:{url2}"}, "--settle-ms", "25")
    assert code == 0, err
    seq = load_sequence(frames / "sequence.json")
    pose = tilted_poses(SCREEN, 8, distances_mm=(220.0, 420.0), seed=0)[4]
    rig = load_rig().scaled(SCALE)
    for name in ("cam0", "cam1", "cam2"):
        dec = decode_pose_folder(capdir / name / "pose_04", seq)
        truth = view_plane(rig[name].model, pose, SCREEN).screen_xy
        ok = dec.valid & np.isfinite(truth[..., 0])
        err_px = np.linalg.norm(dec.screen_xy[ok] - truth[ok], axis=1)
        # measured: 99 % decoded, median 0.041 screen px, 99th percentile 0.12 (the 16-period fringes are
        # 30 px); asserted within ~3x
        assert ok.mean() > 0.95 and np.median(err_px) < 0.12 and np.percentile(err_px, 99) < 0.4, (name, np.median(err_px))


def _files(capdir):
    return sorted(str(p.relative_to(capdir)) for p in capdir.rglob("*") if p.is_file())


def test_killed_mid_pose_resumes_to_the_same_files(frames, player, tmp_path):
    from patterns import frame_files, load_sequence

    capdir, ref = tmp_path / "cap", tmp_path / "ref"

    def args(out):
        return ["capture", "patterns", "--sequence", str(frames / "sequence.json"), "--player", player, "--pose", "pose_00",
                "-o", str(out), "--settle-ms", "25", "--camera", f"cam0={sim('cam0')}", "--camera", f"cam1={sim('cam1')}"]

    from capture.pattern_capture import METADATA_EVERY

    proc = subprocess.Popen([sys.executable, "-m", "cli"] + args(capdir), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    def saved(cam):   # frames the metadata file lists (written every METADATA_EVERY frames)
        try:
            return len(json.loads((capdir / cam / "pose_00.capture.json").read_text())["frames"])
        except (OSError, ValueError, KeyError):
            return 0

    deadline = time.time() + 120
    while min(saved("cam0"), saved("cam1")) < METADATA_EVERY and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)   # no cleanup at all: the worst case
    proc.wait()
    done = len(list((capdir / "cam0" / "pose_00").glob("*.png")))
    assert METADATA_EVERY <= done < 38
    code, out, err = run_cli(args(capdir))
    assert code == 0, err
    # the frames since the metadata's last write (every METADATA_EVERY frames) are redone, to the same files
    resumed = int(out.split("resumed at frame ")[1].split()[0].rstrip(",);"))
    assert METADATA_EVERY <= resumed <= done
    # the files an uninterrupted capture writes, nothing else (no temporaries), read by raxel decode
    code, out, err = run_cli(args(ref))
    assert code == 0, err
    assert _files(capdir) == _files(ref)
    assert len(frame_files(capdir / "cam0" / "pose_00", load_sequence(frames / "sequence.json"))) == 38
    # once complete, a rerun does nothing; another exposure is refused (never two in one pose)
    code, out, err = run_cli(args(capdir))
    assert code == 0 and "already captured" in out
    code, out, err = run_cli(args(capdir) + ["--exposure-us", "10000"])
    assert code == 2 and "pose_00.capture.json: pose pose_00 was captured with exposure_us 20000.0 (now 10000.0)" in err


@pytest.mark.parametrize("case, options, settle, message", [
    ("black", FAST, "25", "camera cam0, pose pose_00, frame 0000: black frame"),
    ("clipped", FAST, "25", "% of the pixels clipped"),
    ("not settled", f"scale={SCALE}&display_latency_ms=200&capture_ms=5", "100",
     "camera cam0, pose pose_00, frame 0001: no change from frame 0000 although the pattern changed"),
])
def test_bad_captures_stop_naming_camera_and_frame(frames, player, tmp_path, case, options, settle, message):
    exposure = {"black": "100", "clipped": "200000"}.get(case, "20000")
    code, out, err = capture(player, frames, tmp_path / "cap", "pose_00", {"cam0": sim("cam0", options)},
                             "--settle-ms", settle, "--exposure-us", exposure)
    assert code == 2 and message in err, err
    assert err.count("\n") == 1   # one line
    # the refused frame is not written; the ones before it are, and resume from there
    written = sorted(p.name for p in (tmp_path / "cap" / "cam0" / "pose_00").glob("*.png")) \
        if (tmp_path / "cap" / "cam0" / "pose_00").is_dir() else []
    assert written == [f"{i:04d}.png" for i in range(len(written))] and len(written) <= 1


def test_changed_exposure_stops_the_pose(frames, player, tmp_path, monkeypatch):
    """An automatic exposure that kicks in mid-pose (the fake picamera2's controls changed under the
    capture) stops it at the first frame with the other exposure."""
    from capture.cameras import open_camera
    from capture.pattern_capture import CaptureChecks, CaptureRefused, capture_pose
    from capture.player_client import PlayerClient
    from patterns import load_sequence

    from capture_rig import FAKES

    monkeypatch.syspath_prepend(str(FAKES))
    monkeypatch.setenv("FAKE_PICAMERA2_SIZE", "64x48")
    sys.modules.pop("picamera2", None)
    seq = load_sequence(frames / "sequence.json")
    with open_camera("picamera2:0") as cam:
        def progress(n, seen=[0]):
            seen[0] += n
            if seen[0] == 3:
                cam.cam.set_controls({"ExposureTime": 10000})
        with pytest.raises(CaptureRefused, match=r"camera pi, pose pose_00, frame 00\d\d: exposure_us changed to 10000 us "
                                                 r"from 20000 us"):
            # the fake sees no monitor: its frames do not follow the pattern, so that check is off here
            capture_pose(PlayerClient(player), {"pi": cam}, {"pi": "picamera2:0"}, seq, frames / "sequence.json",
                         tmp_path, "pose_00", settle_s=0.0, exposure_us=20000, gain=1.0,
                         checks=CaptureChecks(frozen=False), progress=progress)
    sys.modules.pop("picamera2", None)


def test_latency_within_10_percent_of_the_simulated(frames, player, tmp_path):
    with agent_process(sim("cam1", f"scale={SCALE}&display_latency_ms=60&capture_ms=20")) as url:
        cameras = ["--camera", f"cam0={sim('cam0', f'scale={SCALE}&display_latency_ms=40&capture_ms=20')}",
                   "--camera", f"cam1=remote:{url}"]
        code, out, err = run_cli(["capture", "latency", "--player", player, "-o", str(tmp_path)] + cameras)
        assert code == 0, err
        data = json.loads((tmp_path / "latency.json").read_text())
        assert data["format"] == "raxel.capture-latency"
        for name, given in (("cam0", 40.0), ("cam1", 60.0)):
            got = data["cameras"][name]["latency_ms"]
            print(f"{name}: given {given} ms, measured {got:.1f} ms, bracket {data['cameras'][name]['bracket_ms']}")
            assert abs(got - given) < 0.1 * given, (name, got, data["cameras"][name])   # measured: 40.7, 60.6 ms
        # capture patterns takes its default settle time from it: the slowest camera + 25 % - and says so
        code, out, err = capture(player, frames, tmp_path, "pose_00", {"cam0": sim("cam0", f"scale={SCALE}&display_latency_ms=40&capture_ms=20"),
                                                                       "cam1": f"remote:{url}"})
        assert code == 0, err
        worst = max(data["cameras"][n]["latency_ms"] for n in ("cam0", "cam1"))
        assert f"settle {1.25 * worst:.1f} ms from latency.json" in out and "spread" in out


def test_unsettled_captures_fail_the_decoders_frequency_checks(frames, player, tmp_path):
    """Frames captured before they settled (settle 0 against a 300 ms display latency: every capture
    sees the previous frame - a latency far above a loaded machine's scheduling delays, which at 40 ms
    let some captures settle by accident) pass the per-capture checks only with the frozen test off -
    and then the decoder's inter-frequency agreement shows them; the settled pose agrees."""
    from capture.cameras import open_camera
    from capture.pattern_capture import CaptureChecks, capture_pose
    from capture.player_client import PlayerClient
    from patterns import decode_pose_folder, load_sequence

    seq = load_sequence(frames / "sequence.json")
    client = PlayerClient(player)
    results = {}
    for pose, settle in (("pose_00", 0.33), ("pose_01", 0.0)):
        with open_camera(sim("cam0", f"scale={SCALE}&display_latency_ms=300&capture_ms=5&pose=0")) as cam:
            capture_pose(client, {"cam0": cam}, {"cam0": "sim"}, seq, frames / "sequence.json", tmp_path, pose,
                         settle_s=settle, exposure_us=20000, gain=1.0, checks=CaptureChecks(frozen=False, black_fraction=0.0))
        results[pose] = decode_pose_folder(tmp_path / "cam0" / pose, seq)
    good, bad = results["pose_00"], results["pose_01"]
    print(f"settled: agreement {good.agreement:.3f}, valid {good.valid.mean():.3f}; not settled: agreement "
          f"{bad.agreement:.3f}, valid {bad.valid.mean():.3f}")
    # measured: settled 0.991 agreement, 100 % decoded; not settled (300 ms) 0 % decoded (the decoder's
    # frequency checks refuse every pixel; its agreement statistic, 0.65-0.94 over pixels that are
    # then refused, says nothing once none is valid); at 40 ms, when every capture missed its frame,
    # 0.22 and 2 %
    assert good.agreement > 0.95 and good.valid.mean() > 0.9
    assert bad.valid.mean() < 0.1 * good.valid.mean(), (bad.agreement, bad.valid.mean())


@pytest.mark.slow  # > 100 s of a worker in the default suite (make test-slow)
def test_status_distances_tilts_and_whats_missing(frames, player, tmp_path):
    """Three poses: capture status's seed PnP gives the simulated poses' distances and tilts, the
    coverage map counts the poses per cell, and what calib generic still needs is listed."""
    from rigs.chain_scene import tilted_poses

    capdir = tmp_path / "cap"
    for k in range(3):
        code, out, err = capture(player, frames, capdir, f"pose_{k:02d}", {"cam0": sim("cam0")}, "--settle-ms", "25",
                                 *(["--status"] if k == 2 else []))
        assert code == 0, err
    assert "cam0: 3 pose(s)" in out and (capdir / "status.png").read_bytes()[:4] == b"\x89PNG"
    truth = tilted_poses(SCREEN, 8, distances_mm=(220.0, 420.0), seed=0)[:3]   # the sim's monitor poses
    rows = [ln.split() for ln in out.splitlines() if ln.strip().startswith("pose_0")]
    centre = np.array([*SCREEN.centre_mm, 0.0])
    for k, row in enumerate(rows):
        T = truth[k]
        n = T[:3, 2]
        dist, tx, ty = float(row[1]), float(row[2]), float(row[3])
        # a 63 x 48 decode (1/4 of the 1/16-scale camera): measured within 0.2 % and 0.05 deg of the
        # truth (the printed 1 mm / 0.1 deg rounding included); asserted within 1 % and 0.5 deg
        assert abs(dist / np.linalg.norm(T[:3, :3] @ centre + T[:3, 3]) - 1) < 0.01, (k, row)
        assert abs(tx - np.degrees(np.arctan2(n[1], n[2]))) < 0.5 and abs(ty - np.degrees(np.arctan2(n[0], n[2]))) < 0.5, (k, row)
    assert "missing: 3 more pose(s)" in out
    # the cached decodes make a second status instant, and it says the same
    code, again, err = run_cli(["capture", "status", str(capdir)])
    assert code == 0 and again.split("coverage maps")[0] in out


def test_pose_metadata_written_at_start_every_n_frames_and_on_stop(frames, player, tmp_path, monkeypatch):
    """The pose's metadata file is not rewritten after every frame (it grows with them: ~4 ms a frame
    at 96 frames): at the start (the settings), every METADATA_EVERY frames, at the end - and when
    the run stops (here Ctrl-C after 20 frames) with every frame written, so the resume starts
    right after them and the pose ends complete."""
    from pathlib import Path

    import rigs.fileio
    from capture.cameras import open_camera
    from capture.pattern_capture import METADATA_EVERY, CaptureChecks, capture_pose, pose_metadata_path, read_pose_metadata
    from capture.player_client import PlayerClient
    from patterns import load_sequence

    from capture_rig import FAKES

    monkeypatch.syspath_prepend(str(FAKES))
    monkeypatch.setenv("FAKE_PICAMERA2_SIZE", "64x48")
    sys.modules.pop("picamera2", None)
    seq = load_sequence(frames / "sequence.json")
    writes = []
    real = rigs.fileio.write_json
    monkeypatch.setattr(rigs.fileio, "write_json", lambda path, data: (writes.append(Path(path).name), real(path, data))[1])
    meta_path = pose_metadata_path(tmp_path, "pi", "pose_00")

    def run(stop_after=None):
        def progress(n, seen=[0]):
            seen[0] += n
            if seen[0] == stop_after:
                raise KeyboardInterrupt
        # the fake sees no monitor: its frames do not follow the pattern, so that check is off here
        return capture_pose(PlayerClient(player), {"pi": cam}, {"pi": "picamera2:0"}, seq, frames / "sequence.json",
                            tmp_path, "pose_00", settle_s=0.0, exposure_us=20000, gain=1.0,
                            checks=CaptureChecks(frozen=False), progress=progress)

    with open_camera("picamera2:0") as cam:
        with pytest.raises(KeyboardInterrupt):
            run(stop_after=20)
        meta = read_pose_metadata(meta_path)
        assert sorted(meta["frames"]) == sorted(f"{f.index:04d}" for f in seq.frames[:20]) and not meta["complete"]
        assert len(list((tmp_path / "pi" / "pose_00").iterdir())) == 20
        assert writes.count(meta_path.name) == 1 + 20 // METADATA_EVERY + 1   # start, frame 16, the stop
        writes.clear()
        done = run()
        assert done.resumed_from == 20 and done.captured == len(seq.frames) - 20
        assert writes.count(meta_path.name) == 1 + (len(seq.frames) - 20) // METADATA_EVERY + 1   # start, 16, the end
    assert read_pose_metadata(meta_path)["complete"] and len(read_pose_metadata(meta_path)["frames"]) == len(seq.frames)
    sys.modules.pop("picamera2", None)
