"""A fuzzed command line: every subcommand through ``cli.main`` with generated option values and
generated / corrupted input files.

For every example: the exit code is 0 or 2 (argparse's ``SystemExit(2)`` included) and never an
uncaught exception; after a failure nothing is left under the output name and no ``.part`` file
anywhere; no file outside the example's own output folder is created, changed or removed (the
inputs live in a sandbox that is snapshotted before and compared after every example, and the
working directory is an empty folder that must stay empty).

Inputs are tiny (a 64x48 pinhole model, a 32x24 registration, a 1/8-scale robot cell with 4 poses,
and the scenes of ``raxel simulate``: 1/16-scale robot-held target captures with their poses and
rig, validation shots, free monitor poses; a raxel HDF5 model from ``calib generic`` and a rig of
raxel models) so that `make test` runs a few examples per command in about a minute; `make test-slow` runs
many more (``test_fuzz_slow``). Known tracebacks in code that is being fixed elsewhere are listed
in ``KNOWN`` (command, exception, message) with the case that shows them: a matching example is
accepted and counted, and ``test_known_case`` re-runs each listed case as a strict xfail so that
the list is emptied when the fix lands.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import os
import re
import shutil
import traceback
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cli

# ----------------------------------------------------------------------------------------------
# known tracebacks (code owned by other work in progress for issue 13): (command, exception type,
# message regex, the exact case that shows it). Each is accepted by the fuzz test and re-run by
# test_known_case as a strict xfail.

KNOWN: list[tuple[str, str, str, list[str]]] = []

#: Cases the fuzzer once found with a traceback, fixed since: each must now end in a clean exit 2.
REGRESSIONS: list[list[str]] = [
    # rigs/target.py render_target: int(round(margin_mm / pitch)) of a huge margin (OverflowError)
    ["target", "render", "@target.toml", "--dpi=97", "--margin=1e308", "-o", "OUT.png"],
]


# ----------------------------------------------------------------------------------------------
# the sandbox: valid tiny inputs and corrupted copies of them


def _write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    (path.write_bytes if isinstance(data, bytes) else path.write_text)(data)
    return path


def _corrupt(path: Path) -> dict[str, Path]:
    """Corrupted siblings of ``path``: empty, truncated, wrong format, NaN / huge / negative numbers."""
    raw = path.read_bytes()
    stem, ext = path.stem, path.suffix
    out = {"empty": _write(path.with_name(f"{stem}.empty{ext}"), b""),
           "truncated": _write(path.with_name(f"{stem}.truncated{ext}"), raw[: max(1, len(raw) // 2)]),
           "binary": _write(path.with_name(f"{stem}.binary{ext}"), bytes(range(256)) * 4)}
    if ext in (".json", ".toml"):
        text = raw.decode()
        nan = "NaN" if ext == ".json" else "nan"
        number = re.compile(r"(?<![\w.\"-])-?\d+\.?\d*(?:[eE][-+]?\d+)?(?![\w\"])")

        def sub(value, count=3):
            if "version" not in text:
                return number.sub(value, text, count=count)
            head, _, body = text.partition("version")
            head2, nl, body = body.partition("\n")  # the rest of the version line stays
            return head + "version" + head2 + nl + number.sub(value, body, count=count)

        out["nan"] = _write(path.with_name(f"{stem}.nan{ext}"), sub(nan))
        out["huge"] = _write(path.with_name(f"{stem}.huge{ext}"), sub("1e308"))
        out["negative"] = _write(path.with_name(f"{stem}.negative{ext}"), sub("-7"))
        out["zero"] = _write(path.with_name(f"{stem}.zero{ext}"), sub("0", 0))
        out["future"] = _write(path.with_name(f"{stem}.future{ext}"),
                               re.sub(r'("?version"?\s*[=:]\s*)1', r"\g<1>99", text, count=1))
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(sandbox, {name: path}): every kind of input file, valid and corrupted."""
    from calib.extrinsic_icp.synthetic import render_captures, robot_cell
    from calib.intrinsic_generic.synthetic import tilted_poses, wavy_pupil_lens, write_registration
    from rigs import Rig, RigCamera, load_rig, load_screen, save_rig, save_target

    os.environ["RAXEL_PROGRESS"] = "0"
    box = tmp_path_factory.mktemp("sandbox")
    f: dict[str, Path] = {}
    quiet = contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO())
    with quiet[0], quiet[1]:
        assert cli.main(["calib", "datasheet", "--resolution", "64x48", "--pitch-um", "50", "--focal-mm", "3",
                         "-o", str(box / "cam.json")]) == 0
        f["cam.json"] = box / "cam.json"
        plane = load_screen("monitor-27in-4k")
        write_registration(box / "reg.h5", wavy_pupil_lens((32, 24)), plane, tilted_poses(plane, 4), seed=1)
        f["reg.h5"] = box / "reg.h5"

        cell = robot_cell(scale=0.125, n_poses=4, seed=1)
        render_captures(cell, box / "cap", np.random.default_rng(2), supersample=1, dpi=150)
        f["cap"] = box / "cap"
        f["poses.json"] = box / "cap" / "poses.json"
        save_target(cell.target, box / "target.toml")
        f["target.toml"] = box / "target.toml"
        save_rig(Rig({n: RigCamera(n, c.model) for n, c in cell.rig.cameras.items()}), box / "rig_unposed.toml")
        f["rig_unposed.toml"] = box / "rig_unposed.toml"
        save_rig(cell.rig, box / "rig.toml")
        f["rig.toml"] = box / "rig.toml"
        cell.rig["cam0"].model.save(box / "cam0.json")  # the capture's own camera (its image size)
        f["cam0.json"] = box / "cam0.json"
        # a rig of the 64x48 pinhole (mismatched with the captures)
        (box / "rig_small.toml").write_text('format = "raxel.rig"\nversion = 1\n\n[cameras.cam0]\nmodel = "cam.json"\n'
                                            "rig_from_camera = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n\n"
                                            '[cameras.cam1]\nmodel = "cam.json"\n'
                                            "rig_from_camera = [[1,0,0,50],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n")
        f["rig_small.toml"] = box / "rig_small.toml"

        X = np.array([[0.0, 0.0, 90.0], [20.0, -10.0, 80.0], [-15.0, 12.0, 100.0]])
        cams = {n: {f"p{i}": [float(v) for v in uv] for i, uv in enumerate(cell.rig.project(n, X))} for n in cell.rig.names}
        f["kp.json"] = _write(box / "kp.json", json.dumps({"format": "raxel.keypoints", "version": 1, "cameras": cams}))
        assert cli.main(["triangulate", "--rig", str(f["rig.toml"]), str(f["kp.json"]), "-o", str(box / "points.json")]) == 0
        f["points.json"] = box / "points.json"

        assert cli.main(["patterns", "generate", "--screen", "64x36", "--periods", "1,4", "--shifts", "4",
                         "-o", str(box / "frames")]) == 0
        f["frames"] = box / "frames"
        f["sequence.json"] = box / "frames" / "sequence.json"
        f["screen.toml"] = _write(box / "screen.toml", 'format = "raxel.screens"\nversion = 1\n\n[screens.tiny]\n'
                                  "resolution = [64, 36]\npitch_mm = 9.3\ngamma = 2.2\nblack = 0.002\n")
        # captures of the frames themselves (the screen's own pixels): decodes to the identity
        for frame in sorted((box / "frames").glob("*.png")):
            _write(box / "screencap" / "pose_00" / frame.name, frame.read_bytes())
        f["screencap"] = box / "screencap"
        f["image.png"] = _write(box / "image.png", next((box / "cap" / "cam0").glob("*.png")).read_bytes())
        # the simulator's scenes, as a user rehearses the chain with them
        assert cli.main(["simulate", "target", "--scale", "0.0625", "--robot-poses", "3", "--supersample", "1",
                         "-o", str(box / "simcell")]) == 0
        f["simcell"] = box / "simcell"
        for name in ("poses.json", "rig.toml", "target.toml", "truth.json"):
            f[f"simcell/{name}"] = box / "simcell" / name
        assert cli.main(["simulate", "validation", "--scale", "0.0625", "--shots", "2", "--supersample", "1",
                         "-o", str(box / "simval")]) == 0
        f["simval"] = box / "simval"
        f["simval/rig.toml"] = box / "simval" / "rig.toml"
        assert cli.main(["simulate", "--frames", str(box / "frames"), "--screen", str(f["screen.toml"]), "--rig",
                         str(f["rig.toml"]), "--camera", "cam0", "--poses", "free:2", "--scale", "0.125",
                         "-o", str(box / "simfree")]) == 0
        f["simfree"] = box / "simfree" / "cam0"
        # a raxel HDF5 model (calib generic of the registration) and a rig of raxel models of the cell's cameras
        assert cli.main(["calib", "generic", str(f["reg.h5"]), "--screen", "monitor-27in-4k", "--no-compare",
                         "--cross-validate", "0", "-o", str(box / "raxel.h5")]) == 0
        f["raxel.h5"] = box / "raxel.h5"
        shutil.rmtree(box / "raxel-report")
        f["rig_raxel.toml"] = _raxel_rig(load_rig(f["simcell/rig.toml"]), box / "rig_raxel.toml")
        f["robot.csv"] = _write(box / "robot.csv", "index,x,y,z,qw,qx,qy,qz\n0,0,0,500,1,0,0,0\n1,10,0,500,1,0,0,0\n")

    for name in ["cam.json", "reg.h5", "poses.json", "target.toml", "rig.toml", "rig_small.toml", "kp.json",
                 "points.json", "sequence.json", "screen.toml", "image.png", "robot.csv", "raxel.h5", "rig_raxel.toml",
                 "simcell/truth.json"]:
        for kind, path in _corrupt(f[name]).items():
            f[f"{name}:{kind}"] = path
    f["wrong.json"] = f["target.toml"].with_name("target_as.json")
    shutil.copy(f["target.toml"], f["wrong.json"])
    f["wrong.toml"] = _write(box / "kp_as.toml", f["kp.json"].read_text())
    f["wrong.h5"] = _write(box / "cam_as.h5", f["cam.json"].read_bytes())
    f["wrong.png"] = _write(box / "cam_as.png", f["cam.json"].read_bytes())
    f["emptydir"] = box / "emptydir"
    f["emptydir"].mkdir()
    f["missing"] = box / "does_not_exist"
    return box, f


def _raxel_rig(rig, path: Path) -> Path:
    """Save ``rig`` with every model replaced by a raxel model of its exact rays (``CAMERA.h5`` beside it)."""
    from rigs import RaxelCamera, Rig, RigCamera, save_rig
    from rigs.raxel_camera import lines_from_rays

    cams = {}
    for n, c in rig.cameras.items():
        w, h = c.model.image_size
        o, d = c.model.pixel_to_ray(c.model.pixel_grid())
        model = RaxelCamera(lines_from_rays(o, d).reshape(h, w, 4), np.ones((h, w), bool))
        model.save(path.with_name(f"{path.stem}.{n}.h5"))
        cams[n] = RigCamera(n, model, c.rig_from_camera, path.with_name(f"{path.stem}.{n}.h5"))
    save_rig(Rig(cams), path)
    return path


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): ((st_ := p.stat()).st_size, st_.st_mtime_ns) for p in sorted(root.rglob("*"))}


# ----------------------------------------------------------------------------------------------
# value strategies

NUMBERS = ["nan", "inf", "-inf", "-1", "0", "1e308", "-1e308", "1e-300", "0.5", "1", "2", "3", "12", "40",
           "100", "600", "abc", "", "1,2", "9999999999999999999999"]
SIZES = ["64x48", "32x24", "64x", "x48", "640x360x3", "0x0", "-5x4", "axb", "1e9x1e9", "100000x100000", "", "64X48"]
LISTS = ["1,4", "1,4,16", "0", "-1,4", "nan,1", "1,,4", "", "a,b", "1e308", "0,30,60,90", "1,2,3"]
VECTORS = ["0,0,1", "1,0,0", "0,0,0", "nan,0,1", "1,2", "a,b,c", "inf,0,0", "0,0,-1"]


def pick(data, valid, bad, label):
    """One value: usually from ``valid`` (the first is what shrinking tends to), one time in four from
    ``bad`` (lists of values)."""
    faulty = data.draw(st.integers(0, 3), label=f"{label} faulty") == 3
    return data.draw(st.sampled_from(list(bad if faulty and bad else valid)), label=label)


def number(valid):
    return list(valid), NUMBERS


def _resolve(f, name):
    return str(f[name]) if name in f else name


def _variants(f, base):
    return [k for k in f if k.startswith(base + ":")]


def _opts(data, f, spec):
    """Options from ``spec``: (option, (valid values, bad values)); each present one time in two,
    written ``--option=value`` so that negative values reach the command."""
    argv = []
    for option, (valid, bad) in spec:
        if not valid:  # only bad values: given one time in four
            if data.draw(st.integers(0, 3), label=f"{option} given") == 3:
                argv.append(f"{option}={data.draw(st.sampled_from(bad), label=option)}")
        elif data.draw(st.booleans(), label=f"{option} given"):
            argv.append(f"{option}={pick(data, valid, bad, option)}")
    return argv


WRONG = ("missing", "emptydir", "wrong.json", "wrong.toml", "wrong.h5")


def _input(data, f, *bases, label="input", extra=WRONG):
    """A valid input of the world (one of ``bases``), or one time in four a corrupted or wrong one."""
    bad = [v for b in bases for v in _variants(f, b)] + list(extra)
    return _resolve(f, pick(data, bases, bad, label))


def build(command, data, f, out_dir: Path):
    """(argv, output path or None) of one example of ``command``."""
    o = str(out_dir / "out")
    P = lambda valid, bad, label: pick(data, valid, bad, label)  # noqa: E731
    R = lambda name: _resolve(f, name)  # noqa: E731
    cap = lambda label, valid=("cap",): R(P(valid, ["emptydir", "missing", "screencap", "frames"], label))  # noqa: E731
    if command == "calib generic":
        argv = ["calib", "generic", _input(data, f, "reg.h5", extra=WRONG + ("cam.json",))]
        argv += P([["--screen", "monitor-27in-4k"], ["--pitch-mm", "0.1554"]],
                  [[], ["--screen", R("screen.toml")], ["--screen", "nope"], ["--screen", "64x36"],
                   ["--screen", "monitor-27in-4k", "--pitch-mm=0.2"]], "screen")
        argv += _opts(data, f, [("--stage-positions-mm", ([], LISTS)), ("--stage-axis", ([], VECTORS)),
                                ("--knot-spacing-px", number(["8"])), ("--outlier-sigma", number(["5"]))])
        argv += P([[], ["--central"], ["--smooth"]], [["--central", "--smooth"], ["--knot-spacing-px=4"]], "variant")
        argv += P([["--no-compare"]], [[]], "compare")
        argv += P([["--plots", str(out_dir / "plots")]], [["--plots", R("cam.json")], ["--plots", R("cam.json") + "/x"]], "plots")
        return argv + ["-o", o + ".h5"], Path(o + ".h5")
    if command == "calib extrinsic":
        scene = P([("rig_unposed.toml", "poses.json", "cap"), ("simcell/rig.toml", "simcell/poses.json", "simcell"),
                   ("rig_raxel.toml", "simcell/poses.json", "simcell")],
                  [("simcell/rig.toml", "poses.json", "simcell"), ("rig_unposed.toml", "simcell/poses.json", "cap")], "scene")
        argv = ["calib", "extrinsic", "--rig", _input(data, f, scene[0], label="rig", extra=WRONG + ("rig_small.toml",)),
                "--target", _input(data, f, "target.toml", label="target"),
                "--robot-poses", _input(data, f, scene[1], label="poses", extra=WRONG + ("robot.csv", "simcell/truth.json")),
                cap("capdir", (scene[2],))]
        argv += P([[]], [["--ee-from-target", R("poses.json")], ["--ee-from-target", R("missing")],
                         ["--ee-from-target", R("cam.json")]], "ee")
        argv += P([[], ["--estimate-mount"], ["--icp-only"], ["--skip-empty"]], [["--icp-only", "--estimate-mount"]], "flags")
        argv += _opts(data, f, [("--loss", (["huber", "cauchy", "linear"], ["x", ""]))])
        argv += P([[], ["--plots", str(out_dir / "plots")]], [["--plots", R("cam.json")]], "plots")
        return argv + ["-o", o + ".toml"], Path(o + ".toml")
    if command in ("calib pinhole", "calib rig"):
        board = P([R("target.toml"), "aruco:4x3:40mm:10mm:DICT_6X6_250"],
                  ["chessboard:9x6:30mm", "charuco:5x7:40mm:20mm:DICT_6X6_250", "chessboard:0x6:30mm", "chessboard:9x6:-30mm",
                   "chessboard:9x6:nanmm", "aruco:4x3:40mm:50mm:DICT_6X6_250", "nonsense", R("target.toml:nan"),
                   R("target.toml:zero"), R("missing"), R("cam.json")], "board")
        opts = _opts(data, f, [("--model", (["pinhole", "opencv4", "opencv8"], ["opencv14", "x"])),
                               ("--outlier-factor", number(["3"])), ("--max-view-rms", number(["2"])),
                               ("--min-views", number(["3"])),
                               ("--initial", ([], [R("cam0.json"), R("cam.json")] + [R(v) for v in _variants(f, "cam.json")] + [R("missing")]))])
        opts += P([[], ["--zero-tangent"], ["--fix-aspect", "--fix-principal-point"], ["--keep-outliers"]], [], "flags")
        opts += P([["--no-plots"], ["--plots", str(out_dir / "plots")]], [["--plots", R("cam.json")]], "plots")
        if command == "calib pinhole":
            images = P([[str(f["cap"] / "cam0" / "*.png")]],
                       [[str(f["cap"] / "cam0")], [R("image.png:empty"), R("image.png")], [R("wrong.png")],
                        [str(f["missing"] / "*.png")], [R("image.png:truncated"), str(f["cap"] / "cam0" / "*.png")]], "images")
            return ["calib", "pinhole", "--board", board, *opts, *images, "-o", o + ".json"], Path(o + ".json")
        cams = P([[f"cam0={f['cap'] / 'cam0' / '*.png'}", f"cam1={f['cap'] / 'cam1' / '*.png'}"]],
                 [[f"cam0={f['cap'] / 'cam0' / '*.png'}"], ["cam0"], ["=x"], [f"cam0={f['cap'] / 'cam0' / '*.png'}"] * 2,
                  [f"cam0={f['missing']}/*.png", f"cam1={f['cap'] / 'cam1' / '*.png'}"]], "cameras")
        argv = ["calib", "rig", "--board", board, *opts, *[a for c in cams for a in ("--camera", c)]]
        argv += P([[], ["--method", "stereo"], ["--method", "bundle"]],
                  [["--method", "multiview"], ["--fix-intrinsics"], ["--intrinsics", f"cam0={f['cam.json']}"],
                   ["--intrinsics", f"cam0={f['cam.json']}", "--intrinsics", f"cam1={f['cam.json:nan']}"]], "method")
        return argv + ["-o", o + ".toml"], Path(o + ".toml")
    if command == "calib datasheet":
        argv = ["calib", "datasheet"]
        argv += P([["--sensor", "rpi-hq"], ["--resolution", "64x48", "--pitch-um", "50"]],
                  [["--sensor", "nope"], [], ["--sensor", "rpi-hq", "--resolution", "64x48"]], "sensor")
        argv += _opts(data, f, [("--focal-mm", number(["6"])), ("--resolution", (["640x480"], SIZES)),
                                ("--pitch-um", number(["1.55"])), ("--binning", number(["2"])), ("--crop", (["32x24"], SIZES))])
        ext = P([".json", ".yml", ".cameramodel"], [".txt", ""], "ext")
        return argv + ["-o", o + ext], Path(o + ext)
    if command == "convert":
        src = _input(data, f, "cam.json", "raxel.h5", extra=WRONG + ("rig.toml", "reg.h5"))
        ext = P([".json", ".yml", ".xml", ".cameramodel"], [".h5", ".txt", ""], "ext")
        argv = ["convert", src, o + ext]
        argv += _opts(data, f, [("--model", (["opencv4", "opencv5", "opencv8", "opencv12"], ["pinhole", "x"])),
                                ("--depth-mm", (["300", "300,600"], NUMBERS))])
        argv += P([[], ["--error-map", str(out_dir / "err.png")]], [["--fit-centre"], ["--error-map", R("cam.json") + "/e.png"]], "flags")
        return argv, Path(o + ext)
    if command == "decode":
        argv = ["decode", cap("capture", ("screencap", "simfree")), "--sequence", _input(data, f, "sequence.json", label="sequence")]
        argv += _opts(data, f, [("--method", (["probabilistic", "hierarchical"], ["x"])),
                                ("--fuse", (["auto", "all", "finest"], ["x"])),
                                ("--min-posterior", number(["0.99"])), ("--max-phase-sigma", number(["0.3"])),
                                ("--saturation", number(["250"])), ("--noise", number(["1"])), ("--threads", number(["1", "2"]))])
        argv += P([[], ["--plots", str(out_dir / "plots")]], [["--plots", R("cam.json")]], "plots")
        return argv + ["-o", o + ".h5"], Path(o + ".h5")
    if command == "patterns generate":
        argv = ["patterns", "generate", "--screen", P(["64x36", "32x24"], SIZES + ["monitor-27in-fhd", "nope", R("screen.toml")], "screen")]
        argv += _opts(data, f, [("--periods", (["1,4", "1,4,16"], LISTS)), ("--shifts", number(["3", "4"])),
                                ("--axes", (["x,y", "x", "y"], ["y,x", "z", "x,x", ""])),
                                ("--gamma", number(["2.2", "1"])), ("--bit-depth", (["8", "16"], ["12", "x"]))])
        argv += P([[], ["--white-black"]], [], "wb")
        # --plan: a report, nothing written (with or without -o)
        argv += P([[], ["--plan"]], [], "plan")
        argv += _opts(data, f, [("--blur-radius-px", number(["0", "3"])), ("--camera-px-per-screen-px", number(["1", "2"]))])
        return argv + ["-o", o], Path(o)
    if command == "simulate":
        argv = ["simulate", "--frames", cap("frames", ("frames",)),
                "--screen", P([R("screen.toml")], [R(v) for v in _variants(f, "screen.toml")] + ["monitor-27in-4k", "nope", "64x36"], "screen"),
                "--rig", _input(data, f, "rig.toml", label="rig", extra=WRONG + ("rig_small.toml",)), "--camera", "cam0"]
        argv += P([[]], [["--camera", "nope"], ["--camera", "cam1"], ["--camera", "cam0"]], "camera")
        argv += _opts(data, f, [("--poses", (["2", "free:2", "stage:1", "free"], NUMBERS + ["free:0", "tilted", "free:x", "stage:"])),
                                ("--max-tilt", number(["30"])), ("--near", number(["220"])), ("--far", number(["420"])),
                                ("--bit-depth", number(["8", "12", "16"])), ("--blur", number(["0.5"])),
                                ("--seed", number(["0"]))])
        argv += ["--scale=" + P(["0.02", "0.03"], NUMBERS, "scale")]
        argv += P([[], ["--no-noise"]], [], "noise")
        return argv + ["-o", o], Path(o)
    if command in ("simulate target", "simulate validation"):
        argv = ["simulate", command.split()[1],
                "--rig", _input(data, f, "rig.toml", "rig_raxel.toml", label="rig", extra=WRONG + ("rig_small.toml", "rig_unposed.toml")),
                "--target", P([R("target.toml"), "aruco:3x2:40mm:10mm:DICT_4X4_50"],
                              [R(v) for v in _variants(f, "target.toml")] + ["chessboard:9x6:30mm", "nonsense", R("cam.json")], "target"),
                "--scale=" + P(["0.125", "0.25"], NUMBERS, "scale"), "--supersample=" + P(["1"], ["0", "5", "-1", "x"], "supersample")]
        count = "--robot-poses" if command == "simulate target" else "--shots"
        argv += [f"{count}=" + P(["3"], NUMBERS, "count")]
        argv += _opts(data, f, [("--max-tilt", number(["20"])), ("--dpi", number(["50", "100"])),
                                ("--bit-depth", number(["8", "12"])), ("--blur", number(["0.5"])), ("--seed", number(["0"]))]
                      + ([("--robot-noise-mm", number(["0", "1"])), ("--robot-noise-deg", number(["0", "0.2"]))]
                         if command == "simulate target" else []))
        argv += P([[], ["--no-noise"]], [], "noise")
        return argv + ["-o", o], Path(o)
    if command == "target render":
        argv = ["target", "render", _input(data, f, "target.toml", label="target")]
        argv += _opts(data, f, [("--dpi", number(["50", "97", "150"])), ("--margin", number(["10", "0"]))])
        ext = P([".png"], [".jpg", "", ".tif"], "ext")
        return argv + ["-o", o + ext], Path(o + ext)
    if command == "triangulate":
        argv = ["triangulate", "--rig", _input(data, f, "rig.toml", label="rig", extra=WRONG + ("rig_small.toml", "rig_unposed.toml")),
                _input(data, f, "kp.json", label="keypoints")]
        argv += _opts(data, f, [("--max-rmse", number(["1"])), ("--pixel-sigma", number(["0.3"]))])
        return argv + ["-o", o + ".json"], Path(o + ".json")
    if command == "validate aruco":
        rig, capdir = P([("rig.toml", "cap"), ("simval/rig.toml", "simval"), ("rig_raxel.toml", "simval")],
                        [("rig.toml", "simval"), ("simval/rig.toml", "cap")], "scene")
        argv = ["validate", "aruco", "--rig", _input(data, f, rig, label="rig", extra=WRONG + ("rig_small.toml", "rig_unposed.toml")),
                "--target", _input(data, f, "target.toml", label="target"), cap("capdir", (capdir,))]
        argv += _opts(data, f, [("--refine", (["edges", "subpix", "contour", "none"], ["x"])), ("--max-rmse", number(["1"]))])
        return argv + ["-o", o], Path(o)
    if command == "info":
        valid = ["cam.json", "rig.toml", "rig_small.toml", "reg.h5", "target.toml", "kp.json", "points.json", "sequence.json",
                 "raxel.h5", "rig_raxel.toml", "simcell/truth.json", "simcell/poses.json", "simfree", "simval"]
        bad = [k for k in f if k not in valid and k not in ("cap", "frames", "screencap", "simcell")]
        return ["info", R(P(valid, bad, "file"))], None
    if command == "show":   # a server that serves until stopped: every example has a bad input or option
        if data.draw(st.booleans(), label="bad frames"):
            frames = P(["emptydir", "missing", "cap", "screencap", "image.png", "wrong.json"],
                       _variants(f, "sequence.json"), "frames")
            return ["show", R(frames)] + _opts(data, f, [("--port", (["0"], ["-1", "70000", "abc"]))]), None
        bad = P([["--port=-1"], ["--port=65536"], ["--port=abc"], ["--present-delay-s=0.5"]],
                [["--headless", "--present-delay-s=nan"], ["--headless", "--present-delay-s=-1"],
                 ["--headless", "--present-delay-s=1e308"]], "bad option")
        return ["show", R("frames")] + bad, None
    if command.startswith("capture ") or command == "camera-agent":
        return _capture_case(command, data, f, o, P, R, cap)
    if command == "show-geometry":
        argv = ["show-geometry", _input(data, f, "rig.toml", label="rig", extra=WRONG + ("rig_small.toml", "rig_unposed.toml"))]
        argv += P([[], ["--points", R("points.json")], ["--target", R("target.toml"), "--robot-poses", R("poses.json")]],
                  [["--points", _input(data, f, "points.json", label="points")],
                   ["--target", _input(data, f, "target.toml", label="target"),
                    "--robot-poses", _input(data, f, "poses.json", label="poses", extra=WRONG + ("robot.csv",))],
                   ["--target", R("target.toml")]], "extras")
        argv += _opts(data, f, [("--frustum-mm", number(["80"]))])
        ext = P([".png"], ["", ".jpg"], "ext")
        return argv + ["-o", o + ext], Path(o + ext)
    if command == "example":  # the fast examples only (wire-insertion renders three images: tests/test_examples_*)
        argv = ["example"] + P([["harness-grasp"], ["live-line"], ["--list"]], [["nope"], [], ["wire-insertion", "--list"]], "name")
        argv += _opts(data, f, [("--seed", number(["0", "1"])),
                                ("--trials", (["1", "2"], ["0", "-1", "nan", "abc", "", "1e308", "10001", "9999999999999999999999"]))])
        return argv + ["-o", o], Path(o)
    raise AssertionError(command)


COMMANDS = ["calib generic", "calib extrinsic", "calib pinhole", "calib rig", "calib datasheet", "convert", "decode",
            "patterns generate", "simulate", "simulate target", "simulate validation", "target render", "triangulate",
            "validate aruco", "info", "show-geometry", "example", "show", "capture patterns", "capture latency", "capture status", "capture target", "camera-agent"]

#: a loopback port nothing listens on (the discard port): the player / agent there refuses at once
NO_PLAYER = "http://127.0.0.1:9/"


def _capture_case(command, data, f, o, P, R, cap):
    """Cases of the capture commands. No player or camera hardware runs here: a good camera with the
    unreachable player, or a bad camera, spec or option - each example ends in a one-line exit 2.
    camera-agent serves until stopped: every example has a bad backend or port."""
    sim = "sim:cam0?scale=0.02"
    cams = P([["--camera", f"cam0={sim}"], ["--camera", f"cam0={sim}", "--camera", "cam1=sim:cam1?scale=0.02"]],
             [[], ["--camera", "cam0"], ["--camera", "=sim:cam0"], ["--camera", "cam0=usb:0"],
              ["--camera", f"cam0={sim}", "--camera", f"cam0={sim}"], ["--camera", "cam0=sim:cam7"],
              ["--camera", "cam0=sim:cam0?scale=3"], ["--camera", "cam0=sim:cam0?bogus=1"],
              ["--camera", "cam0=opencv:missing.avi"], ["--camera", "cam0=remote:" + NO_PLAYER],
              ["--camera", "cam0=remote:pi1:8766"], ["--camera", "cam0=picamera2:0?format=raw"]], "cameras")
    expo = _opts(data, f, [("--exposure-us", number(["20000"])), ("--gain", number(["1"]))])
    if command == "capture patterns":
        argv = ["capture", "patterns", "--sequence", _input(data, f, "sequence.json", label="sequence"),
                "--player", P([NO_PLAYER], ["", "nope", "http://[::1"], "player"), "--pose",
                P(["pose_00"], ["", "../up", "a b"], "pose")] + cams + expo
        argv += P([["--settle-ms", "50"]], [[], ["--settle-ms=-1"], ["--settle-ms=nan"], ["--latency", R("wrong.json")],
                                            ["--latency", R("sequence.json")]], "settle")
        return argv + ["-o", o], Path(o)
    if command == "capture latency":
        argv = ["capture", "latency", "--player", P([NO_PLAYER], ["nope"], "player")] + cams + expo
        argv += _opts(data, f, [("--trials", (["2"], ["0", "-1", "abc"])), ("--max-latency-ms", number(["100"]))])
        return argv + ["-o", o], Path(o)
    if command == "capture status":
        argv = ["capture", "status", cap("capdir", ("cap", "frames"))]
        argv += _opts(data, f, [("--scale", number(["0.25"])), ("--pitch-mm", number(["0.5"])),
                                ("--screen", (["monitor-27in-4k"], ["nope", "64x36"])),
                                ("--sequence", ([R("sequence.json")], [R("wrong.json"), "missing"]))])
        return argv + ["-o", o + ".png"], Path(o + ".png")
    if command == "capture target":
        argv = ["capture", "target"] + cams + expo
        argv += P([["--robot", R("wrong.json") + ":move"], ["--robot", "no_such_module:move"], ["--robot", "json:nothing"]],
                  [["--robot", "nocolon"], ["--robot-poses", R("wrong.json")], ["--robot-poses", "missing.json"],
                   ["--robot", "json:dumps", "--count=0"]], "robot")
        argv += _opts(data, f, [("--target", ([], ["aruco:0x0:1mm:1mm:DICT_4X4_50", "nope", R("wrong.toml")])),
                                ("--rig", ([], [R("wrong.toml"), "missing.toml"])),
                                ("--ee-from-target", ([], [R("wrong.json"), "missing.json"]))])
        return argv + ["-o", o], Path(o)
    bad = P([["--backend", "usb:0"], ["--backend", "remote:" + NO_PLAYER], ["--backend", "sim:cam7"],
             ["--backend", "sim:cam0?scale=0"], ["--backend", "opencv:missing.avi"], ["--port=-1"], ["--port=70000"]],
            [["--port=abc"], ["--backend", ""], ["--backend", "picamera2:x"]], "bad option")
    return ["camera-agent", "--host", "127.0.0.1"] + bad, None


def test_every_command_is_fuzzed():
    """The fuzzed list is the command line's: a new command must be added here."""
    parser, _ = cli.build_parser()
    names = set()
    for action in parser._subparsers._group_actions:
        for name, sub in action.choices.items():
            inner = [a for a in sub._actions if a.__class__.__name__ == "_SubParsersAction"]
            names |= {f"{name} {m}" for a in inner for m in a.choices} if inner else {name}
            if inner and not all(a.required for a in inner):  # a command of its own with optional scenes (simulate)
                names.add(name)
    assert names - {"demo"} == set(COMMANDS)


# ----------------------------------------------------------------------------------------------
# the property


_counter = itertools.count()
FOUND: dict[tuple[str, str, str], list[str]] = {}  # unknown tracebacks (RAXEL_FUZZ_COLLECT=1 collects instead of failing)


def _known(command, exc) -> bool:
    text = f"{type(exc).__name__}: {exc}"
    return any(command == c and type(exc).__name__ == e and re.search(m, text) for c, e, m, _ in KNOWN)


def run_example(command, data, world, tmp_root: Path):
    box, f = world
    work = tmp_root / "work" / f"ex{next(_counter):05d}"
    cwd = tmp_root / "cwd"
    for d in (work, cwd):
        d.mkdir(parents=True, exist_ok=True)
    argv, output = build(command, data, f, work)
    before = _snapshot(box)
    old_cwd = os.getcwd()
    out, err = io.StringIO(), io.StringIO()
    exc = None
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = cli.main(argv)
            except SystemExit as e:  # argparse
                code = e.code
            except Exception as e:  # noqa: BLE001 - an uncaught exception is what this test looks for
                exc, code = e, None
    finally:
        os.chdir(old_cwd)
    line = "raxel " + " ".join(argv)
    if os.environ.get("RAXEL_FUZZ_LOG"):
        with open(os.environ["RAXEL_FUZZ_LOG"], "a") as log:
            tail = (err.getvalue().strip().splitlines() or [""])[-1][:160]
            log.write(f"{code}\t{type(exc).__name__ if exc else ''}\t{line}\t{tail}\n")
    if exc is not None:
        if _known(command, exc):
            return
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        if os.environ.get("RAXEL_FUZZ_COLLECT"):
            FOUND.setdefault((command, type(exc).__name__, last[:200]), []).append(line)
            return
        raise AssertionError(f"traceback from\n  {line}\n{''.join(traceback.format_exception(exc))}")
    assert code in (0, 2), f"exit {code} from\n  {line}\n{err.getvalue()[-2000:]}"
    assert _snapshot(box) == before, f"inputs changed by\n  {line}"
    assert not any(cwd.iterdir()), f"files written into the working directory by\n  {line}: {list(cwd.iterdir())}"
    assert {p.name for p in tmp_root.iterdir()} <= {"work", "cwd", "sandbox"}, f"files beside the output by\n  {line}"
    parts = [str(p) for p in work.rglob("*") if ".part" in p.name]
    assert not parts, f"temporary files left by\n  {line}: {parts}"
    if code != 0 and output is not None:
        assert not output.exists(), f"failed (exit {code}) but left {output}:\n  {line}\n{err.getvalue()[-1000:]}"


@pytest.fixture(scope="module")
def tmp_root(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


#: examples per command in `make test` (the costly ones fewer: each success compiles and solves)
FAST_EXAMPLES = {"calib generic": 2, "calib extrinsic": 4, "simulate target": 4, "simulate validation": 4}
N_FAST = int(os.environ.get("RAXEL_FUZZ_EXAMPLES", "6"))
N_SLOW = int(os.environ.get("RAXEL_FUZZ_EXAMPLES_SLOW", "80"))


def _fuzz(command, world, tmp_root, n, derandomize):
    @settings(max_examples=n, deadline=None, derandomize=derandomize, database=None,
              suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def property_(data):
        run_example(command, data, world, tmp_root)

    property_()


@pytest.mark.parametrize("command", COMMANDS)
def test_fuzz(command, world, tmp_root):
    _fuzz(command, world, tmp_root, min(N_FAST, FAST_EXAMPLES.get(command, N_FAST)), derandomize=True)


@pytest.mark.slow
@pytest.mark.parametrize("command", COMMANDS)
def test_fuzz_slow(command, world, tmp_root):
    _fuzz(command, world, tmp_root, N_SLOW, derandomize=False)


def test_report_collected(world):
    """With RAXEL_FUZZ_COLLECT=1 the run collects unknown tracebacks instead of failing; print them."""
    for (command, name, last), lines in sorted(FOUND.items()):
        print(f"\n[{command}] {last}\n  e.g. {lines[0]}  ({len(lines)} cases)")


def _run_case(case, world, tmp_path) -> int:
    """Run one listed case; ``@NAME`` is a file of the world and ``OUT`` the output stem."""
    box, f = world
    argv = [str(f[a[1:]]) if a.startswith("@") else a.replace("OUT", str(tmp_path / "out")) for a in case]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        try:
            return cli.main(argv)
        except SystemExit as e:
            return e.code


@pytest.mark.parametrize("case", REGRESSIONS, ids=[" ".join(c[:2]) + f"-{i}" for i, c in enumerate(REGRESSIONS)])
def test_fixed_case(case, world, tmp_path):
    """Each traceback the fuzzer found and that was fixed: now one line and exit 2, nothing written."""
    assert _run_case(case, world, tmp_path) == 2
    assert not list(tmp_path.glob("out*"))


if KNOWN:  # (an empty parameter list would only show up as a skip)
    @pytest.mark.parametrize("case", [pytest.param(k[3], marks=pytest.mark.xfail(strict=True, reason=f"{k[1]}: {k[2]}"))
                                      for k in KNOWN], ids=[f"{k[0]}-{i}" for i, k in enumerate(KNOWN)])
    def test_known_case(case, world, tmp_path):
        """Each known traceback, re-run: a strict xfail until the owner's fix lands (then move it
        from KNOWN to REGRESSIONS)."""
        assert _run_case(case, world, tmp_path) in (0, 2)
