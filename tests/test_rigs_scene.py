"""rigs/scene.py and rigs/scene_plots.py, and raxel show-geometry: frusta against closed forms, non-central
lenses, the PNG and the PLY mesh, bad input."""

import json

import numpy as np
import pytest

import cli
from rigs import PinholeCamera, load_rig, load_target, make_transform, rotvec_to_matrix, save_rig
from rigs.camera import CameraModel
from rigs.rig import DEFAULT_RIG, Rig, RigCamera
from rigs.robot_poses import read_robot_poses
from rigs.scene import axes_segments, build_scene, camera_frustum, read_points, target_corners
from rigs.scene_plots import MARKER_TRIANGLES, MARKER_VERTICES, PRISM_TRIANGLES, PRISM_VERTICES, scene_mesh_arrays

W, H, FX, FY, CX, CY = 640, 480, 500.0, 520.0, 330.0, 236.0
TARGET_TOML = """format = "raxel.target"
version = 1
type = "aruco-grid"
dictionary = "DICT_4X4_50"
markers = [4, 3]
marker_mm = 40.0
separation_mm = 10.0
"""


def _pinhole():
    return PinholeCamera((W, H), [[FX, 0, CX], [0, FY, CY], [0, 0, 1]])


def _pose():
    return make_transform(rotvec_to_matrix([0.3, -1.1, 2.0]), [120.0, -45.0, 610.0])


def test_pinhole_frustum_matches_closed_form():
    T, L = _pose(), 75.0
    f = camera_frustum(_pinhole(), T, L)
    corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]])
    assert np.array_equal(f.pixels[:4], corners) and np.array_equal(f.pixels[4], [(W - 1) / 2, (H - 1) / 2])
    # apex: every ray starts at the camera centre in the rig frame
    assert np.allclose(f.origins, T[:3, 3], atol=1e-9)
    # corner rays at the pinhole's angles from the optical axis, in the right directions
    xy = (np.vstack([corners, f.pixels[4]]) - [CX, CY]) / [FX, FY]
    d_cam = np.column_stack([xy, np.ones(5)])
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    assert np.allclose(f.directions, d_cam @ T[:3, :3].T, atol=1e-12)
    axis = T[:3, 2]
    angles = np.arccos(np.clip(f.directions @ axis, -1, 1))
    assert np.allclose(angles, np.arctan(np.hypot(xy[:, 0], xy[:, 1])), atol=1e-10)
    assert np.degrees(angles[0]) == pytest.approx(np.degrees(np.arctan(np.hypot(330.5 / FX, 236.5 / FY))), abs=1e-9)
    # far ends L along each ray; the horizontal opening between TL and TR is atan((w - 0.5 - cx) / fx) + atan((cx + 0.5) / fx) at v = -0.5
    assert np.allclose(np.linalg.norm(f.ends - f.origins, axis=1), L)
    top = np.arccos(np.clip(f.directions[0] @ f.directions[1], -1, 1))
    n = np.hypot(1.0, (CY + 0.5) / FY)
    assert top == pytest.approx(np.arctan((W - 0.5 - CX) / (FX * n)) + np.arctan((CX + 0.5) / (FX * n)), abs=1e-12)
    # central: 4 corner rays + 4 far edges + centre ray, no near edges
    segs = f.segments()
    assert segs.shape == (9, 2, 3)
    assert np.allclose(segs[:4, 0], T[:3, 3]) and np.allclose(segs[4:8, 0], f.ends[:4]) and np.allclose(segs[4:8, 1], np.roll(f.ends[:4], -1, 0))


def test_axes_and_target_corners_closed_form():
    T = _pose()
    ax = axes_segments(T, 40.0)
    assert np.allclose(ax[:, 0], T[:3, 3]) and np.allclose(ax[:, 1] - ax[:, 0], 40.0 * T[:3, :3].T)
    pts = np.array([[0.0, 0, 0], [10, 0, 0], [0, 20, 0]])
    ee_from_target = make_transform(np.eye(3), [0, 0, 5.0])
    base_from_ee = np.stack([make_transform(np.eye(3), [100.0, 0, 0]), make_transform(rotvec_to_matrix([0, 0, np.pi / 2]), [0, 0, 0])])
    c = target_corners(pts, ee_from_target, base_from_ee)
    assert c.shape == (2, 3, 3)
    assert np.allclose(c[0], pts + [100, 0, 5]) and np.allclose(c[1], [[0, 0, 5], [0, 10, 5], [-20, 0, 5]])


def test_non_central_shipped_rig_keeps_every_ray_origin():
    rig = load_rig()
    assert not any(c.model.is_central for c in rig.cameras.values())
    for name in rig.names:
        f = camera_frustum(rig[name].model, rig.rig_from_camera(name), 80.0)
        o, d = rig.rays(name, f.pixels)  # the rig's own rays of the same pixels
        assert np.allclose(f.origins, o, atol=1e-12) and np.allclose(f.directions, d, atol=1e-12)
        centre = rig.rig_from_camera(name)[:3, 3]
        assert np.allclose(f.origins[4], centre, atol=1e-9)  # pupil on the axis for the centre pixel
        shift = np.linalg.norm(f.origins[:4] - centre, axis=1)
        assert np.all(shift > 0.05)  # the corners' pupils moved: no common origin assumed
        assert np.allclose(f.ends, f.origins + 80.0 * f.directions)
        assert f.segments().shape == (13, 2, 3)  # + the near quadrilateral between the corner origins


class _HolesAtCorners(CameraModel):
    """A pinhole without rays within 20 px of the image corners (like a raxel model's invalid rim)."""

    format_name = "test.holes"

    def __init__(self):
        self.inner = _pinhole()
        self.image_size = self.inner.image_size

    @property
    def is_central(self):
        return True

    def pixel_to_ray(self, uv):
        o, d = self.inner.pixel_to_ray(uv)
        bad = (np.minimum(uv[:, 0], W - 1 - uv[:, 0]) < 20) & (np.minimum(uv[:, 1], H - 1 - uv[:, 1]) < 20)
        d[bad] = np.nan
        return o, d

    def project(self, points):
        return self.inner.project(points)

    def to_dict(self):
        return {}


def test_corner_without_ray_moves_inward():
    f = camera_frustum(_HolesAtCorners(), None, 50.0)
    assert np.isfinite(f.ends).all()
    inward = f.pixels[:4] - [[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]]
    assert np.all(np.linalg.norm(inward, axis=1) > 20) and np.all(np.linalg.norm(inward, axis=1) < 40)


def _write_inputs(tmp_path, n_poses=5, n_points=30):
    (tmp_path / "target.toml").write_text(TARGET_TOML)
    poses = [{"index": 10 + i, "base_from_ee": make_transform(rotvec_to_matrix([np.pi, 0.1 * i, 0]), [20.0 * i, -30, 150 + 10 * i]).tolist()}
             for i in range(n_poses)]
    (tmp_path / "poses.json").write_text(json.dumps({"format": "raxel.robot-poses", "version": 1,
                                                     "ee_from_target": make_transform(np.eye(3), [0, 0, 12.0]).tolist(), "poses": poses}))
    rng = np.random.default_rng(3)
    table = {f"k{i}": {"xyz": rng.normal(0, 50, 3).round(3).tolist(), "rmse_mm": 0.1, "n_rays": 3, "cameras": ["cam0", "cam1", "cam2"], "status": "ok"}
             for i in range(n_points)}
    table["lost"] = {"xyz": None, "rmse_mm": None, "n_rays": 1, "cameras": ["cam0"], "status": "too_few_rays"}
    (tmp_path / "points.json").write_text(json.dumps({"format": "raxel.points", "version": 1, "frame": "rig", "units": "mm", "points": table}))


def test_readers_and_scene_counts(tmp_path):
    _write_inputs(tmp_path)
    poses = read_robot_poses(tmp_path / "poses.json")
    assert poses.indices.tolist() == [10, 11, 12, 13, 14] and poses.base_from_ee.shape == (5, 4, 4)
    ids, xyz = read_points(tmp_path / "points.json")
    assert len(ids) == 30 and "lost" not in ids and xyz.shape == (30, 3)
    corners = load_target(tmp_path / "target.toml").features()[1]
    scene = build_scene(load_rig(), 80.0, corners, poses, xyz)
    segs, colors = scene.segments()
    assert segs.shape == (3 * (13 + 3) + 3, 2, 3) and colors.shape == (len(segs), 3)
    pts, _ = scene.all_points()
    assert len(pts) == 5 * 48 + 30
    assert [l.text for l in scene.labels] == ["cam0", "cam1", "cam2", "rig"]
    assert np.allclose(scene.points[0].xyz, target_corners(corners, poses.ee_from_target, poses.base_from_ee[:1])[0])


def test_mesh_prisms_are_closed_and_outward():
    scene = build_scene(Rig({"c": RigCamera("c", _pinhole(), _pose())}), 60.0, points=np.array([[1.0, 2, 3]]))
    v, t, c = scene_mesh_arrays(scene, line_width_mm=2.0, point_size_mm=4.0)
    k = len(scene.segments()[0])
    assert len(v) == PRISM_VERTICES * k + MARKER_VERTICES and len(t) == PRISM_TRIANGLES * k + MARKER_TRIANGLES
    for first, n in ((0, PRISM_TRIANGLES), (PRISM_TRIANGLES * k, MARKER_TRIANGLES)):  # first prism, the marker
        tri = v[t[first:first + n]]
        volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
        assert volume > 0  # outward winding
    seg = scene.segments()[0][0]
    assert volume == pytest.approx(4 / 3 * 2.0 ** 3)  # octahedron of 4 mm tip to tip
    tri = v[t[:PRISM_TRIANGLES]]
    assert np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6 == pytest.approx(4.0 * np.linalg.norm(seg[1] - seg[0]))
    assert np.allclose(v[-MARKER_VERTICES:].mean(axis=0), [1, 2, 3])


def test_command_writes_png_and_ply(tmp_path, capsys):
    import matplotlib.image
    import open3d as o3d

    _write_inputs(tmp_path)
    out = tmp_path / "out" / "scene.png"
    args = ["show-geometry", str(DEFAULT_RIG), "--target", str(tmp_path / "target.toml"), "--robot-poses", str(tmp_path / "poses.json"),
            "--points", str(tmp_path / "points.json"), "--frustum-mm", "60", "-o", str(out)]
    assert cli.main(args) == 0
    assert "3 cameras" in capsys.readouterr().out
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(out)
    assert img.shape[1] > 1.5 * img.shape[0] > 500  # two views side by side
    mesh = o3d.io.read_triangle_mesh(str(out.with_suffix(".ply")))
    n_lines, n_points = 3 * (13 + 3) + 3, 5 * 48 + 30
    assert len(mesh.vertices) == PRISM_VERTICES * n_lines + MARKER_VERTICES * n_points
    assert len(mesh.triangles) == PRISM_TRIANGLES * n_lines + MARKER_TRIANGLES * n_points
    assert mesh.has_vertex_colors()
    # the triangulated points are the last markers' centres
    v = np.asarray(mesh.vertices)[-MARKER_VERTICES * 30:].reshape(30, MARKER_VERTICES, 3).mean(axis=1)
    assert np.allclose(v, read_points(tmp_path / "points.json")[1], atol=1e-4)
    assert not list(tmp_path.glob("**/*.part*"))


def test_command_rig_only(tmp_path, capsys):
    import open3d as o3d

    rig = Rig({"left": RigCamera("left", _pinhole(), _pose()), "right": RigCamera("right", _pinhole(), make_transform(np.eye(3), [100.0, 0, 0]))})
    save_rig(rig, tmp_path / "rig.toml")
    assert cli.main(["show-geometry", str(tmp_path / "rig.toml"), "-o", str(tmp_path / "s.png")]) == 0
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "s.ply"))
    assert len(mesh.vertices) == PRISM_VERTICES * (2 * (9 + 3) + 3)


def _assert_fails(tmp_path, capsys, args, *needles):
    assert cli.main(["show-geometry", *args, "-o", str(tmp_path / "scene.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("raxel: error:"), err
    for needle in needles:
        assert needle in err, err
    assert not (tmp_path / "scene.png").exists() and not (tmp_path / "scene.ply").exists()
    assert not list(tmp_path.glob("**/*.part*"))


def test_bad_input(tmp_path, capsys):
    _write_inputs(tmp_path)
    rig, target, poses, points = str(DEFAULT_RIG), str(tmp_path / "target.toml"), str(tmp_path / "poses.json"), str(tmp_path / "points.json")
    _assert_fails(tmp_path, capsys, [str(tmp_path / "missing.toml")], "missing.toml", "no such rig file")
    # a rig without rig_from_camera
    uncalibrated = tmp_path / "uncalibrated.toml"
    save_rig(Rig({"a": RigCamera("a", _pinhole(), _pose()), "b": RigCamera("b", _pinhole())}), uncalibrated)
    _assert_fails(tmp_path, capsys, [str(uncalibrated)], str(uncalibrated), "'b' has no rig_from_camera")
    # points files
    _assert_fails(tmp_path, capsys, [rig, "--points", str(tmp_path / "nope.json")], "nope.json", "no such points file")
    bad = tmp_path / "bad_points.json"
    bad.write_text('{"format": "raxel.points", "version": 1, "points": {"a": {"xyz": [1, 2]}}}')
    _assert_fails(tmp_path, capsys, [rig, "--points", str(bad)], str(bad), "points.a.xyz must be [x, y, z]")
    bad.write_text('{"format": "raxel.points", "version": 1, "points": [[1, 2, 3]]}')
    _assert_fails(tmp_path, capsys, [rig, "--points", str(bad)], str(bad), "'points' must be an object")
    bad.write_text('{"format": "raxel.points", "version": 1, "points": {"a": {"xyz": [1, 2, ')
    _assert_fails(tmp_path, capsys, [rig, "--points", str(bad)], str(bad), "not a valid JSON file")
    bad.write_text('{"format": "raxel.keypoints", "version": 1, "cameras": {}}')
    _assert_fails(tmp_path, capsys, [rig, "--points", str(bad)], str(bad), "expected 'raxel.points'")
    # robot poses
    _assert_fails(tmp_path, capsys, [rig, "--target", target], "--robot-poses")
    _assert_fails(tmp_path, capsys, [rig, "--robot-poses", poses], "--target")
    bad_poses = tmp_path / "bad_poses.json"
    data = json.loads((tmp_path / "poses.json").read_text())
    data["poses"][2]["base_from_ee"] = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    bad_poses.write_text(json.dumps(data))
    _assert_fails(tmp_path, capsys, [rig, "--target", target, "--robot-poses", str(bad_poses)], str(bad_poses), "base_from_ee", "4x4")
    del data["ee_from_target"]
    bad_poses.write_text(json.dumps(data))
    _assert_fails(tmp_path, capsys, [rig, "--target", target, "--robot-poses", str(bad_poses)], str(bad_poses), "ee_from_target")
    _assert_fails(tmp_path, capsys, [rig, "--target", str(tmp_path / "t.toml"), "--robot-poses", poses], "t.toml", "no such target file")
    # options
    _assert_fails(tmp_path, capsys, [rig, "--frustum-mm", "0"], "--frustum-mm")
    assert cli.main(["show-geometry", rig, "-o", str(tmp_path / "scene.jpg")]) == 2
    assert "scene.jpg" in capsys.readouterr().err and not list(tmp_path.glob("scene*"))
    # the valid inputs alone work
    assert cli.main(["show-geometry", rig, "--target", target, "--robot-poses", poses, "--points", points, "-o", str(tmp_path / "ok.png")]) == 0


def test_failed_write_leaves_nothing(tmp_path, capsys, monkeypatch):
    import open3d as o3d

    monkeypatch.setattr(o3d.io, "write_triangle_mesh", lambda *a, **k: False)
    _assert_fails(tmp_path, capsys, [str(DEFAULT_RIG)], "could not write the PLY")
