"""The camera backends behind capture.cameras: picamera2 (against a fake that follows its documented
API, tests/fakes/picamera2), opencv (a video file written here), remote (a real ``raxel camera-agent``
subprocess on loopback) and sim (the simulated rig looking at the player's current frame)."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from capture.cameras import CameraError, open_camera, parse_spec
from conftest import ROOT

FAKES = ROOT / "tests" / "fakes"
TESTS = ROOT / "tests"


@pytest.fixture
def fake_picamera2(monkeypatch, tmp_path):
    """The fake picamera2 importable in this process, its control log in tmp_path."""
    monkeypatch.syspath_prepend(str(FAKES))
    monkeypatch.setenv("FAKE_PICAMERA2_SIZE", "160x120")
    monkeypatch.setenv("FAKE_PICAMERA2_LOG", str(tmp_path / "controls.jsonl"))
    sys.modules.pop("picamera2", None)
    yield tmp_path / "controls.jsonl"
    sys.modules.pop("picamera2", None)


def test_spec_parsing_and_errors():
    assert parse_spec("picamera2:0") == ("picamera2", "0", {})
    assert parse_spec("sim:cam1?scale=0.0625&pose=2") == ("sim", "cam1", {"scale": "0.0625", "pose": "2"})
    assert parse_spec("remote:http://pi1:8766") == ("remote", "http://pi1:8766", {})
    assert parse_spec("opencv:rtsp://cam/stream?x=1") == ("opencv", "rtsp://cam/stream?x=1", {})
    with pytest.raises(ValueError, match="BACKEND:TARGET"):
        parse_spec("usb:0")
    with pytest.raises(ValueError, match="unknown option 'colour'"):
        open_camera("sim:cam0?colour=1")
    with pytest.raises(ValueError, match="scale='2' is out of range"):
        open_camera("sim:cam0?scale=2")
    with pytest.raises(ValueError, match="remote:http://HOST:PORT"):
        open_camera("remote:pi1:8766")


def test_picamera2_raw_full_resolution_manual_exposure(fake_picamera2):
    with open_camera("picamera2:0") as cam:
        applied = cam.configure(exposure_us=15000, gain=2.0)
        t_before = time.time()
        image, meta = cam.capture()
    # the largest mode, unpacked, the padded stride removed; 12-bit values left-aligned in 16 bits
    assert image.shape == (120, 160) and image.dtype == np.uint16
    assert applied["sensor_mode"] == {"format": "SRGGB12", "size": [160, 120], "bit_depth": 12}
    assert np.all(image % 16 == 0) and image.max() <= 4095 << 4
    assert meta["exposure_us"] == 15000 and meta["gain"] == 2.0 and meta["bit_depth"] == 12
    assert meta["max_value"] == 4095 << 4 and meta["black_levels"] == [4096] * 4
    # a frame exposed after the trigger: its sensor timestamp (boot clock) is after the call
    assert meta["trigger_time"] >= t_before
    boot_now = time.clock_gettime_ns(getattr(time, "CLOCK_BOOTTIME", time.CLOCK_MONOTONIC))
    assert boot_now - 200_000_000 < meta["sensor_timestamp_ns"] <= boot_now
    # AE/AWB off, no denoise, no sharpening, the exposure and gain asked
    controls = [json.loads(line) for line in fake_picamera2.read_text().splitlines()]
    assert controls[-1]["AeEnable"] is False and controls[-1]["AwbEnable"] is False
    assert controls[-1]["NoiseReductionMode"] == 0 and controls[-1]["Sharpness"] == 0
    assert controls[-1]["ExposureTime"] == 15000 and controls[-1]["AnalogueGain"] == 2.0


def test_picamera2_level_follows_exposure_and_dng(fake_picamera2, tmp_path):
    from patterns import read_frame

    with open_camera("picamera2:0?format=dng") as cam:
        cam.configure(exposure_us=10000, gain=1.0)
        low = cam.capture_encoded()
        cam.configure(exposure_us=20000, gain=1.0)
        high = cam.capture_encoded()
    assert low.ext == high.ext == "dng" and cam.extension == "dng"
    # the fake's scene: level above black proportional to exposure x gain (shot noise: 1 % of the mean)
    ratio = (high.image.mean() - 256) / (low.image.mean() - 256)
    assert abs(ratio - 2) < 0.05, ratio
    path = tmp_path / "0000.dng"
    path.write_bytes(high.data)
    raw = read_frame(path)   # what raxel decode reads: the mosaic minus black
    ok = np.isfinite(raw)
    np.testing.assert_allclose(raw[ok], high.image[ok].astype(np.float32) - 256)


def test_picamera2_refuses_bad_settings_and_missing_module(fake_picamera2, monkeypatch):
    with open_camera("picamera2:0") as cam:
        with pytest.raises(ValueError, match="exposure must be > 0"):
            cam.configure(exposure_us=0, gain=1.0)
        with pytest.raises(ValueError, match="gain must be >= 1"):
            cam.configure(exposure_us=1000, gain=0.5)
    monkeypatch.setitem(sys.modules, "picamera2", None)   # not installed
    with pytest.raises(CameraError, match="picamera2 module is not installed"):
        open_camera("picamera2:0").open()


def _write_video(path, frames):
    import cv2

    h, w = frames[0].shape
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 25.0, (w, h), isColor=False)
    assert out.isOpened()
    for f in frames:
        out.write(f)
    out.release()


def test_opencv_reads_a_video_frame_by_frame(tmp_path):
    frames = [np.full((48, 64), 20 * k + 10, np.uint8) for k in range(5)]
    for k, f in enumerate(frames):
        f[:, k * 8:(k + 1) * 8] = 250   # a bar that moves: each frame is itself
    path = tmp_path / "video.avi"
    _write_video(path, frames)
    with open_camera(f"opencv:{path}") as cam:
        settings = cam.configure(exposure_us=8000, gain=1.0)
        assert settings["exposure_us"] == 8000 and settings["locked"] is False   # a file has no exposure to lock
        got = [cam.capture() for _ in frames]
        with pytest.raises(CameraError, match="no more frames"):
            cam.capture()
    for k, (image, meta) in enumerate(got):
        grey = image if image.ndim == 2 else image[:, :, 0]
        np.testing.assert_array_equal(grey, frames[k])   # FFV1: lossless
        assert meta["backend"] == "opencv" and meta["max_value"] == 255 and meta["bit_depth"] == 8
    with pytest.raises(ValueError, match="a device index, a URL or a video file"):
        open_camera(f"opencv:{tmp_path / 'missing.avi'}")


def _agent(backend: str, env_extra: dict):
    """A ``raxel camera-agent`` subprocess on a free loopback port: (process, URL)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(FAKES), str(TESTS), str(ROOT)]), **env_extra}
    proc = subprocess.Popen([sys.executable, "-m", "cli", "camera-agent", "--backend", backend, "--host", "127.0.0.1",
                             "--port", "0"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if " at http://" not in line:
        proc.kill()
        raise AssertionError(f"camera-agent did not start: {line!r} {proc.stderr.read()}")
    return proc, line.strip().split(" at ")[-1]


def test_remote_camera_through_a_camera_agent_process(tmp_path):
    proc, url = _agent("picamera2:0", {"FAKE_PICAMERA2_SIZE": "96x64", "FAKE_PICAMERA2_LOG": str(tmp_path / "log")})
    try:
        with open_camera(f"remote:{url}") as cam:
            assert cam.health["backend"] == "picamera2" and cam.extension == "png"
            settings = cam.configure(exposure_us=12000, gain=1.5)
            assert settings["exposure_us"] == 12000 and settings["gain"] == 1.5
            frame = cam.capture_encoded()
            with pytest.raises(ValueError, match="gain must be >= 1"):
                cam.configure(exposure_us=12000, gain=0.1)
        # the agent's PNG bytes are stored as sent; image and metadata as the camera gave them
        assert frame.ext == "png" and frame.data[:4] == b"\x89PNG"
        assert frame.image.shape == (64, 96) and frame.image.dtype == np.uint16
        assert frame.metadata["exposure_us"] == 12000 and frame.metadata["backend"] == "picamera2"
        assert frame.metadata["requested_time"] <= frame.metadata["trigger_time"] + 0.05
        assert "AeEnable" in (tmp_path / "log").read_text()
    finally:
        proc.terminate()
        proc.wait(10)
    with pytest.raises(CameraError, match="GET /health failed"):
        open_camera(f"remote:{url}").open()   # the agent is gone: one line naming it


# -- capture target: robot poses + every camera -> what calib extrinsic reads -----------------------------


def _target_video(path, target, model, camera_from_target):
    """Images of ``target`` at the poses (rigs.simulate, noise-free) as a lossless video."""
    from rigs import invert, render_target
    from rigs.simulate import Sensor, render, view_plane

    printed = render_target(target, dpi=150)
    frames = []
    for T in camera_from_target:
        view = view_plane(model, T @ invert(printed.plane_from_target), printed.plane)
        dn = render(view, printed.texture, Sensor(exposure=0.7, noise=False, vignetting=0.0), background=0.3)
        frames.append((dn >> 4).astype(np.uint8))
    _write_video(path, frames)


def test_capture_target_writes_what_calib_extrinsic_reads(tmp_path):
    from calib.extrinsic_icp.detect import capture_paths
    from rigs import load_rig, make_transform, rotvec_to_matrix, save_rig
    from rigs.robot_poses import read_robot_poses
    from rigs.target import parse_target

    spec = "aruco:4x3:40mm:10mm:DICT_4X4_50"
    target = parse_target(spec)
    rig = load_rig().scaled(0.125)
    model = rig["cam0"].model
    tilts = (0.0, 25.0, 40.0)   # degrees about the target's x axis: the view angles to find
    centre = target.features()[1].mean(axis=0)
    poses = []
    for tilt in tilts:
        R = rotvec_to_matrix(np.radians([tilt, 0.0, 0.0]))
        poses.append(make_transform(R, np.array([0.0, 0.0, 400.0]) - R @ centre))
    _target_video(tmp_path / "cam0.avi", target, model, poses)
    base_from_ee = [make_transform(rotvec_to_matrix(np.array([0.1 * k, 0.0, 0.2])), np.array([400.0, 10.0 * k, 300.0]))
                    for k in range(3)]
    np.save(tmp_path / "poses.npy", np.array(base_from_ee))
    (tmp_path / "robot.py").write_text(
        "import numpy as np\n"
        f"POSES = np.load({str(tmp_path / 'poses.npy')!r})\n"
        "def move(index):\n"
        "    return POSES[index] if index < len(POSES) else None\n")
    save_rig(rig, tmp_path / "rig.toml")
    capdir = tmp_path / "cap"
    from conftest import run_cli

    code, out, err = run_cli(["capture", "target", "--camera", f"cam0=opencv:{tmp_path / 'cam0.avi'}", "--robot",
                              f"{tmp_path / 'robot.py'}:move", "--target", spec, "--rig", str(tmp_path / "rig.toml"),
                              "-o", str(capdir)])
    assert code == 0, err
    # the folder calib extrinsic reads: CAPDIR/<camera>/NNNN.png at the robot pose indices, poses.json
    read = read_robot_poses(capdir / "poses.json", require_mount=False)
    assert not read.mount_given and list(read.indices) == [0, 1, 2]
    np.testing.assert_allclose(read.base_from_ee, np.array(base_from_ee), atol=1e-12)
    assert sorted(capture_paths(capdir, ["cam0"], read.indices)["cam0"]) == [0, 1, 2]
    assert "--estimate-mount" in out
    # the detection after each pose: every marker, the corners the detector trusts (its sigma cut
    # keeps about half of the 48 of these renders), and the view angle of the truth within 3 deg
    # (measured 2, 2, 0 deg off at 0, 25, 40 deg: the detection between poses is the fast one,
    # without the model; calib extrinsic detects again with it)
    for k, tilt in enumerate(tilts):
        line = next(ln for ln in out.splitlines() if ln.startswith(f"pose {k:04d}:"))
        assert "(12 markers)" in line and int(line.split("cam0 ")[1].split(" corners")[0]) >= 12, line
        angle = float(line.split("view ")[1].split(" deg")[0])
        truth = np.degrees(np.arccos(abs(poses[k][:3, 2] @ (poses[k][:3, :3] @ centre + poses[k][:3, 3]))
                                     / np.linalg.norm(poses[k][:3, :3] @ centre + poses[k][:3, 3])))
        assert abs(angle - truth) <= 3.0, (angle, truth)


def test_manual_robot_poses_parse_and_refuse():
    from capture.target_capture import parse_manual_pose

    T = parse_manual_pose("100 200 300 0 0 1.5707963267948966")
    np.testing.assert_allclose(T[:3, 3], [100, 200, 300])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_array_equal(parse_manual_pose(" ".join(map(str, np.eye(4).ravel()))), np.eye(4))
    with pytest.raises(ValueError, match="expected 6 numbers"):
        parse_manual_pose("1 2 3")


# -- sim: what the simulated rig's camera sees of the player's monitor ------------------------------------


@pytest.fixture(scope="module")
def small_player(tmp_path_factory):
    from capture_rig import player_process
    from patterns import make_sequence
    from patterns.generate import write_sequence
    from rigs import load_screen

    folder = tmp_path_factory.mktemp("frames")
    write_sequence(make_sequence(load_screen("monitor-27in-4k").scaled(0.125).resolution, periods=(1, 4), shifts=4), folder)
    with player_process(folder) as url:
        yield url


def test_sim_sees_the_previous_frame_until_the_display_latency_passed(small_player):
    from capture.player_client import PlayerClient

    player = PlayerClient(small_player)
    with open_camera(f"sim:cam1?scale=0.0625&display_latency_ms=150&capture_ms=0&player={small_player}") as cam:
        applied = cam.configure(exposure_us=20000, gain=1.0, pose="pose_03")
        assert applied["pose_index"] == 3   # the monitor pose follows the capture's pose name
        player.show_level(255)
        time.sleep(0.2)
        bright = cam.capture()[0].astype(float).mean()
        player.show_level(0)
        early = cam.capture()[0].astype(float).mean()        # within 150 ms: still the bright level
        time.sleep(0.2)
        dark, meta = cam.capture()
    assert meta["shown"] == "level 0" and meta["bit_depth"] == 12 and meta["max_value"] == 4095 << 4
    assert abs(early - bright) < 0.02 * bright and dark.astype(float).mean() < 0.2 * bright
    with pytest.raises(ValueError, match="monitor pose 9 but the simulation has poses 0-7"):
        open_camera("sim:cam0?scale=0.0625").configure(20000, 1.0, pose="pose_09")


def test_sim_image_is_the_monitor_where_the_true_model_projects_it(small_player):
    """Independent of the simulator's ray tracing: project the screen corners through the true
    model (the camera's ``project``) and check the lit region of a white capture is inside them."""
    from capture.player_client import PlayerClient
    from rigs import load_rig, load_screen, transform_points
    from rigs.chain_scene import tilted_poses

    player = PlayerClient(small_player)
    with open_camera(f"sim:cam0?scale=0.0625&display_latency_ms=0&capture_ms=0&noise=0&pose=5&player={small_player}") as cam:
        cam.configure(exposure_us=20000, gain=1.0)
        player.show_level(255)
        time.sleep(0.05)
        image = cam.capture()[0].astype(float)
    plane = load_screen("monitor-27in-4k").scaled(0.125)
    T = tilted_poses(plane, 8, distances_mm=(220.0, 420.0), seed=0)[5]
    model = load_rig()["cam0"].model.scaled(0.0625)
    w, h = plane.size_mm
    # points 3 % inside the screen's edges are lit, points 3 % outside are dark (the background)
    import cv2

    for inset, lit in ((0.03, True), (-0.03, False)):
        pts = np.array([[w * inset, h * inset], [w * (1 - inset), h * inset], [w * (1 - inset), h * (1 - inset)],
                        [w * inset, h * (1 - inset)]])
        uv = model.project(transform_points(T, np.column_stack([pts, np.zeros(4)])))
        mask = np.zeros(image.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.round(uv).astype(np.int32), 1)
        inside = image[mask > 0]
        if lit:
            assert inside.min() > 0.3 * image.max()
        else:
            assert (image[mask == 0] < 0.1 * image.max()).mean() > 0.99


def test_sim_of_scene_records_what_the_demo_rendered_directly(small_player):
    """Built in process with a scene's stage poses, sensor and noise generator (the demo's), the sim
    camera records, through the player, exactly the image of rendering that frame directly; the
    exposure x gain scales the sensor's own exposure."""
    from capture.camera_sim import SimCamera
    from capture.player_client import PlayerClient
    from rigs import load_rig, load_screen
    from rigs.simulate import Sensor, render, stage_poses, view_plane

    player = PlayerClient(small_player)
    plane = load_screen("monitor-27in-4k").scaled(0.125)
    poses = stage_poses(plane, [250.0, 380.0])
    model = load_rig()["cam2"].model.scaled(0.0625)
    sensor = Sensor(bit_depth=10, exposure=0.6)
    cam = SimCamera.of_scene("cam2", model, plane, poses, sensor, np.random.default_rng(7), player=small_player)
    assert cam.camera_id == "sim:cam2"
    cam.configure(exposure_us=cam.ref_exposure_us, gain=1.0, pose="pose_01")
    player.show(5)
    image, meta = cam.capture()
    expected = render(view_plane(model, poses[1], plane), player.frame(5), sensor, np.random.default_rng(7))
    assert meta["shown"] == "frame 5" and meta["max_value"] == 1023 << 6
    np.testing.assert_array_equal(image >> 6, expected)
    quiet = SimCamera.of_scene("cam2", model, plane, poses, Sensor(noise=False), np.random.default_rng(0), player=small_player)
    levels = []
    for exposure_us in (quiet.ref_exposure_us / 4, quiet.ref_exposure_us / 2):
        quiet.configure(exposure_us=exposure_us, gain=1.0, pose="pose_00")
        levels.append(float(quiet.capture()[0].astype(float).mean()))
    assert levels[1] == pytest.approx(2 * levels[0], rel=0.01)
    with pytest.raises(ValueError, match="monitor pose 2 but the simulation has poses 0-1"):
        quiet.configure(exposure_us=20000, gain=1.0, pose="pose_02")


# -- the player's clock from its show answers ---------------------------------------------------------------

from hypothesis import given, strategies as st  # noqa: E402


@given(offset=st.floats(-5.0, 5.0), delays=st.lists(st.tuples(st.floats(0.0, 0.05), st.floats(0.0, 0.05)),
                                                     min_size=1, max_size=30))
def test_player_clock_is_within_the_shortest_round_trip(offset, delays):
    """Presentations at unknown points of each request's round trip (request delay a, answer delay b):
    the estimated offset of the player's clock is within half the shortest round trip of the truth."""
    from capture.latency import PlayerClock

    clock = PlayerClock()
    t = 1000.0
    for a, b in delays:
        sent = t
        presented_local = sent + a
        clock.add(sent, presented_local + b, presented_local + offset)
        t += 0.2
    shortest = min(a + b for a, b in delays)
    assert abs(clock.offset - offset) <= shortest / 2 + 1e-9
    assert abs(clock.local(1234.5 + offset) - 1234.5) <= shortest / 2 + 1e-9
