"""raxel calib extrinsic end to end on rendered robot-cell images (1/8-scale non-central Pi HQ rig,
8 robot poses), the calibrated rig in raxel triangulate and raxel validate aruco, and bad input."""

import json
import shutil

import numpy as np
import pytest

import cli
from calib.extrinsic_icp.synthetic import pose_errors, render_captures, robot_cell
from rigs import Rig, RigCamera, load_rig, save_rig, save_target
from rigs.capture import write_sensor_image
from rigs.images import read_grey


pytestmark = pytest.mark.usefixtures("quiet")   # conftest.quiet: no progress bars in the output read


@pytest.fixture(scope="module")
def cell_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cell")
    cell = robot_cell(scale=0.125, n_poses=8, seed=1)
    render_captures(cell, root / "cap", np.random.default_rng(2), supersample=1, dpi=150)
    save_target(cell.target, root / "target.toml")
    save_rig(Rig({n: RigCamera(n, c.model) for n, c in cell.rig.cameras.items()}), root / "rig.toml")  # no poses
    return root, cell


def _run(root, capdir, out, *extra, target=None):
    return cli.main(["calib", "extrinsic", "--rig", str(root / "rig.toml"), "--target", str(target or root / "target.toml"),
                     "--robot-poses", str(root / "cap" / "poses.json"), str(capdir), "-o", str(out), *extra])


def test_cli_calibrates_the_rig_and_it_triangulates_and_validates(cell_files, tmp_path, capsys):
    root, cell = cell_files
    out = tmp_path / "rig_cal.toml"
    assert _run(root, root / "cap", out, "--plots", str(tmp_path / "plots")) == 0
    text = capsys.readouterr().out
    assert "camera     views corners ICP iter  RMSE mm   max mm" in text
    rig = load_rig(out)
    for name in cell.rig.names:
        dt, dr = pose_errors(cell.rig.rig_from_camera(name), rig.rig_from_camera(name))
        assert dt < 0.6 and dr < 0.06, (name, dt, dr)  # 1/8 scale, 30 px markers, no supersampling
        cal = rig[name].calibration
        # 8 poses; a view seen at a grazing angle may lose every corner to the detector's rejection
        assert cal["method"] == "extrinsic-icp" and 7 <= cal["views"] <= 8 and 0 < cal["rmse_mm"] < cal["max_mm"] < 1.0
        assert f"{name} " in text
    summary = json.loads((tmp_path / "plots" / "summary.json").read_text())
    assert set(summary["cameras"]) == set(cell.rig.names)
    # the last line is the verdict (the simulated robot is exact: far below the default 0.5 mm's prediction)
    assert summary["verdict"]["status"] == "within the noise" and summary["verdict"]["normalized_rms"] < 1.0
    assert text.strip().splitlines()[-1] == f"verdict: {summary['verdict']['text']}"
    assert (tmp_path / "plots" / "view_residuals.png").stat().st_size > 1000

    # raxel triangulate takes the calibrated rig directly
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-80, 80, 4), rng.uniform(-60, 60, 4), rng.uniform(0, 100, 4)])
    cams = {n: {f"p{i}": uv.tolist() for i, uv in enumerate(cell.rig.project(n, X))} for n in cell.rig.names}
    (tmp_path / "kp.json").write_text(json.dumps({"format": "raxel.keypoints", "version": 1, "cameras": cams}))
    assert cli.main(["triangulate", "--rig", str(out), str(tmp_path / "kp.json"), "-o", str(tmp_path / "pts.json")]) == 0
    pts = json.loads((tmp_path / "pts.json").read_text())["points"]
    assert max(np.linalg.norm(np.array(pts[f"p{i}"]["xyz"]) - X[i]) for i in range(4)) < 0.3
    # and raxel validate aruco: the robot-held target images are validation shots as well
    assert cli.main(["validate", "aruco", "--rig", str(out), "--target", str(root / "target.toml"),
                     str(root / "cap"), "-o", str(tmp_path / "val")]) == 0


def _copy(root, tmp_path):
    cap = tmp_path / "cap"
    shutil.copytree(root / "cap", cap)
    return cap


def _blank(path):
    write_sensor_image(path, np.full(read_grey(path).shape, 600, np.uint16), 12)


def _fails(capsys, code, *phrases, out=None):
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2, err
    assert err.startswith("raxel: error:"), err
    for p in phrases:
        assert p in err, (p, err)
    if out is not None:
        assert not out.exists() and not out.with_name(out.stem + "-report").exists()


@pytest.mark.slow  # > 100 s of a worker in the default suite (make test-slow)
def test_cli_bad_captures_name_camera_and_images(cell_files, tmp_path, capsys):
    root, _ = cell_files
    out = tmp_path / "o" / "rig.toml"
    cap = _copy(root, tmp_path)
    shutil.copy(cap / "cam0" / "0001.png", cap / "cam0" / "0099.png")
    (cap / "cam1" / "0003.png").unlink()
    _fails(capsys, _run(root, cap, out), "camera 'cam0': image(s) without a robot pose: 0099.png",
           "camera 'cam1': robot pose index 3 without an image", out=out)
    (cap / "cam0" / "0099.png").unlink()
    shutil.copy(cap / "cam0" / "0003.png", cap / "cam1" / "0003.png")
    # images without the target are normal in a cell: left out by default and listed (--skip-empty is accepted)
    _blank(cap / "cam2" / "0002.png")
    _blank(cap / "cam2" / "0005.png")
    for extra in ((), ("--skip-empty",)):
        assert _run(root, cap, out, *extra) == 0
        assert "cam2: target not seen in 2 image(s), left out: 0002.png, 0005.png" in capsys.readouterr().out
    summary = json.loads((out.with_name("rig-report") / "summary.json").read_text())
    assert summary["skipped_images"] == {"cam2": ["0002.png", "0005.png"]}
    shutil.rmtree(out.parent)
    # a camera keeping fewer views than it needs is an error naming the camera, the images and why
    for i in (0, 1, 3, 4, 6):
        _blank(cap / "cam2" / f"{i:04d}.png")
    _fails(capsys, _run(root, cap, out), "camera 'cam2': no target corners in 0000.png, 0001.png",
           "(no DICT_4X4_50 marker found in any of the 7 images, nor markers of any other predefined dictionary",
           "in 3 of them: is the target in view, lit and in focus?); the target is found in 1 of 8 images, the camera "
           "needs 3", out=out)


def test_cli_image_of_another_size_names_image_and_model(cell_files, tmp_path, capsys):
    import cv2

    root, _ = cell_files
    out = tmp_path / "rig.toml"
    cap = _copy(root, tmp_path)
    for small in sorted((cap / "cam1").glob("*.png")):   # every image of the camera: said once, not 8 times
        cv2.imwrite(str(small), cv2.resize(cv2.imread(str(small), cv2.IMREAD_UNCHANGED), (300, 200)))
    model = load_rig(root / "rig.toml")["cam1"].model_path
    code = _run(root, cap, out)
    err = capsys.readouterr().err
    assert code == 2 and err.count("300x200") == 1 and len(err.strip().splitlines()) == 1, err
    assert "camera 'cam1': 8 of 8 images are 300x200 pixels" in err and f"camera model 'cam1' ({model}) is 507x380" in err
    assert "0002.png" in err and not out.exists()


def test_cli_unwritable_outputs_are_refused_before_the_work(cell_files, tmp_path, capsys):
    root, _ = cell_files
    (tmp_path / "afile").write_text("not a folder")
    out = tmp_path / "rig.toml"
    _fails(capsys, _run(root, root / "cap", out, "--plots", str(tmp_path / "afile" / "r")),
           f"--plots {tmp_path / 'afile' / 'r'}: {tmp_path / 'afile'} is a file, not a folder", out=out)
    _fails(capsys, _run(root, root / "cap", tmp_path / "afile" / "rig.toml"), "is a file, not a folder")


def test_cli_wrong_target_files_are_diagnosed(cell_files, tmp_path, capsys):
    root, cell = cell_files
    out = tmp_path / "rig.toml"
    text = (root / "target.toml").read_text()
    (tmp_path / "dict.toml").write_text(text.replace("DICT_4X4_50", "DICT_5X5_100"))
    _fails(capsys, _run(root, root / "cap", out, target=tmp_path / "dict.toml"),
           "camera 'cam0': no target corners in 0000.png", "no DICT_5X5_100 marker found in any of the 8 images; "
           "DICT_4X4_50 finds 36 markers in 3 images: is the target TOML's dictionary right?", out=out)
    (tmp_path / "ids.toml").write_text(text.replace("first_id = 0", "first_id = 20"))
    _fails(capsys, _run(root, root / "cap", out, target=tmp_path / "ids.toml"), "not on the target", out=out)


def test_cli_duplicate_marker_is_an_error(cell_files, tmp_path, capsys):
    from rigs.detection import detect_target

    root, cell = cell_files
    cap = _copy(root, tmp_path)
    path = cap / "cam0" / "0004.png"
    img = read_grey(path)
    det = detect_target(img, cell.target)
    quad = det.marker_corners[0]
    (x0, y0), (x1, y1) = np.floor(quad.min(0) - 6).astype(int), np.ceil(quad.max(0) + 6).astype(int)
    patch = img[y0:y1, x0:x1].copy()
    h, w = img.shape
    board = np.concatenate(det.marker_corners)
    for y, x in ((4, 4), (4, w - patch.shape[1] - 4), (h - patch.shape[0] - 4, 4), (h - patch.shape[0] - 4, w - patch.shape[1] - 4)):
        inside = (board[:, 0] > x - 20) & (board[:, 0] < x + patch.shape[1] + 20) & (board[:, 1] > y - 20) & (board[:, 1] < y + patch.shape[0] + 20)
        if not inside.any():
            img[y:y + patch.shape[0], x:x + patch.shape[1]] = patch
            break
    write_sensor_image(path, img >> 4, 12)
    out = tmp_path / "rig.toml"
    _fails(capsys, _run(root, cap, out), "camera 'cam0': one marker id seen twice in 0004.png", out=out)


def test_cli_bad_option_files(cell_files, tmp_path, capsys):
    root, _ = cell_files
    out = tmp_path / "rig.toml"
    _fails(capsys, _run(root, tmp_path / "nope", out), "no such capture folder", out=out)
    _fails(capsys, _run(root, root / "cap", tmp_path / "rig.json"), "give -o NAME.toml")
    csv = tmp_path / "poses.csv"
    csv.write_text("index,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n")
    code = cli.main(["calib", "extrinsic", "--rig", str(root / "rig.toml"), "--target", str(root / "target.toml"),
                     "--robot-poses", str(csv), str(root / "cap"), "-o", str(out)])
    _fails(capsys, code, "poses.csv: a CSV of robot poses has no mount", out=out)


@pytest.mark.slow
def test_quarter_scale_images_meet_the_accuracy_goal(tmp_path, capsys):
    """1/4 scale (1014x760, 60 px markers), 14 poses, 2x2 supersampled renders: within 0.3 mm and 0.02 deg."""
    cell = robot_cell(scale=0.25, n_poses=14, seed=0)
    render_captures(cell, tmp_path / "cap", np.random.default_rng(0))
    save_target(cell.target, tmp_path / "target.toml")
    save_rig(Rig({n: RigCamera(n, c.model) for n, c in cell.rig.cameras.items()}), tmp_path / "rig.toml")
    assert cli.main(["calib", "extrinsic", "--rig", str(tmp_path / "rig.toml"), "--target", str(tmp_path / "target.toml"),
                     "--robot-poses", str(tmp_path / "cap" / "poses.json"), str(tmp_path / "cap"),
                     "-o", str(tmp_path / "out.toml")]) == 0
    rig = load_rig(tmp_path / "out.toml")
    for name in cell.rig.names:
        dt, dr = pose_errors(cell.rig.rig_from_camera(name), rig.rig_from_camera(name))
        assert dt < 0.3 and dr < 0.02, (name, dt, dr)


def _write_poses(path, cell, mistake=None):
    """The cell's true poses as a user's file: a named-column CSV or raxel JSON, with ``mistake``."""
    from rigs import invert, matrix_to_rotvec
    from rigs.robot_poses import matrix_to_quaternion

    T = cell.poses.base_from_ee
    if mistake == "metres":    # metres under columns that say mm
        rows = [f"{i},{','.join(repr(float(v)) for v in (*t[:3, 3] / 1000, *matrix_to_quaternion(t[:3, :3])))}"
                for i, t in zip(cell.poses.indices, T)]
        path.write_text("index,x,y,z,qw,qx,qy,qz\n" + "\n".join(rows) + "\n")
    elif mistake == "xyzw":    # the quaternion written scalar last under a scalar-first header
        rows = [f"{i},{','.join(repr(float(v)) for v in (*t[:3, 3], *np.roll(matrix_to_quaternion(t[:3, :3]), -1)))}"
                for i, t in zip(cell.poses.indices, T)]
        path.write_text("index,x,y,z,qw,qx,qy,qz\n" + "\n".join(rows) + "\n")
    elif mistake == "ur":      # a UR export: metres and rotation vectors, named so
        rows = [f"{i},{','.join(repr(float(v)) for v in (*t[:3, 3] / 1000, *matrix_to_rotvec(t[:3, :3])))}"
                for i, t in zip(cell.poses.indices, T)]
        path.write_text("index,x_m,y_m,z_m,rx,ry,rz\n" + "\n".join(rows) + "\n")
    else:
        from rigs import make_transform, rotvec_to_matrix

        mount = cell.poses.ee_from_target
        if mistake == "index":
            T = np.roll(T, -1, axis=0)
        elif mistake == "inverse":
            T = np.array([invert(t) for t in T])
        elif mistake == "mount":
            mount = mount @ make_transform(rotvec_to_matrix([0.02, -0.03, 0.05]), [4.0, -3.0, 6.0])
        path.write_text(json.dumps({"format": "raxel.robot-poses", "version": 1, "ee_from_target": mount.tolist(),
                                    "poses": [{"index": int(i), "base_from_ee": t.tolist()}
                                              for i, t in zip(cell.poses.indices, T)]}))
    (path.parent / "mount.json").write_text(json.dumps({"ee_from_target": cell.poses.ee_from_target.tolist()}))
    return path


def _run_poses(root, poses, out, *extra, target=None):
    return cli.main(["calib", "extrinsic", "--rig", str(root / "rig.toml"), "--target", str(target or root / "target.toml"),
                     "--robot-poses", str(poses), str(root / "cap"), "-o", str(out), *extra])


MISTAKES = {"metres": "the translations are in metres", "index": "the pose indices are off by one: image NNNN matches "
            "the file's robot pose NNNN-1", "inverse": "the file holds ee_from_base", "xyzw": "the quaternion columns "
            "hold x,y,z,w", "target45": "the marker side is 0.88", "mount": "the mount ee_from_target is wrong"}


@pytest.mark.parametrize("mistake", [pytest.param(m, marks=() if m == "metres" else pytest.mark.slow) for m in MISTAKES])
def test_cli_refuses_wrong_robot_data_and_names_the_cause(cell_files, tmp_path, capsys, mistake):
    root, cell = cell_files
    out = tmp_path / "o" / "rig.toml"
    suffix = ".csv" if mistake in ("metres", "xyzw") else ".json"
    poses = _write_poses(tmp_path / f"poses{suffix}", cell, None if mistake == "target45" else mistake)
    target = None
    if mistake == "target45":
        target = tmp_path / "target45.toml"
        target.write_text((root / "target.toml").read_text().replace("marker_mm = 40.0", "marker_mm = 45.0"))
    extra = ("--ee-from-target", str(tmp_path / "mount.json")) if suffix == ".csv" else ()
    _fails(capsys, _run_poses(root, poses, out, *extra, target=target), f"{poses}: the robot poses do not fit the images",
           "x beyond the noise)", "is expected", MISTAKES[mistake], "no rig written", out=out)
    if mistake == "metres":  # and written anyway when the user says so, the verdict naming the cause
        assert _run_poses(root, poses, out, *extra, "--accept-inconsistent") == 0
        text = capsys.readouterr().out
        assert "warning: the residuals are beyond" in text
        summary = json.loads((out.with_name("rig-report") / "summary.json").read_text())
        assert summary["consistent"] is False and summary["verdict"]["status"] == "beyond the noise"
        assert MISTAKES[mistake] in summary["verdict"]["cause"]
        last = text.strip().splitlines()[-1]
        assert last.startswith("verdict: ") and "x beyond the noise" in last and "likeliest cause: the robot data" in last


@pytest.mark.slow  # > 100 s of a worker in the default suite (make test-slow)
def test_cli_reads_a_ur_export_estimates_the_mount_and_corrects_the_poses(cell_files, tmp_path, capsys):
    """A UR export (metres, rotation vectors, named columns), --estimate-mount with no mount file,
    --correct-robot-poses: Table 1 before and after, the cross-validation in summary.json."""
    root, cell = cell_files
    out = tmp_path / "rig.toml"
    poses = _write_poses(tmp_path / "ur.csv", cell, "ur")
    assert _run_poses(root, poses, out, "--estimate-mount", "--correct-robot-poses", "--robot-sigma-mm", "0.05",
                      "--robot-sigma-deg", "0.01") == 0
    text = capsys.readouterr().out
    assert "no mount given: seeded by robot-world hand-eye" in text
    assert "leave-one-pose-out (8 folds)" in text and "Table 1 before -> after" in text
    rig = load_rig(out)
    for name in cell.rig.names:
        dt, dr = pose_errors(cell.rig.rig_from_camera(name), rig.rig_from_camera(name))
        assert dt < 0.6 and dr < 0.06, (name, dt, dr)
    summary = json.loads((tmp_path / "rig-report" / "summary.json").read_text())
    assert summary["robot_rotation"] == "rotation vector" and summary["consistent"] is True
    cv = summary["cross_validation"]
    assert cv["method"] == "leave-one-pose-out" and cv["folds"] == 8 and set(cv["cameras"]) == set(cell.rig.names)
    for c in cv["cameras"].values():
        # held out: within 1.3x of the in-sample RMSE on a noise-free robot (8 poses, 48 corners each)
        assert c["in_sample_rmse_mm"] <= c["rmse_mm"] < 1.3 * c["in_sample_rmse_mm"] and c["rmse_px"] > 0
    k = summary["kinematic_correction"]
    assert set(k["poses"]) == {str(i) for i in range(8)} and k["bad_poses"] == {}
    assert pose_errors(cell.poses.ee_from_target, np.array(summary["ee_from_target"]))[0] < 0.5
