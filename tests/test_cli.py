"""The raxel command line (cli.py), in-process: help, the error policy, the demo."""

import json
import sys
import types

import pytest

import cli
from process_wait import wait_for


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for command in ("simulate", "demo", "info"):
        assert command in out


def test_user_error_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "rig.toml"
    bad.write_text('format = "something.else"\nversion = 1\n')
    assert cli.main(["info", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(bad) in err and "expected 'raxel.rig'" in err
    assert cli.main(["info", str(tmp_path / "missing.json")]) == 2
    assert "no such camera model file" in capsys.readouterr().err


def test_demo_scene_stage(tmp_path, capsys):
    assert cli.main(["demo", "--only", "scene", "-o", str(tmp_path / "demo")]) == 0
    report = json.loads((tmp_path / "demo" / "report.json").read_text())
    for cam in ("cam0", "cam1", "cam2"):
        assert report["stages"]["scene"][cam]["max_reprojection_px"] < 1e-9
    assert (tmp_path / "demo" / "scene" / "cam0_screen_300mm.png").exists()
    assert cli.main(["demo", "--only", "nope", "-o", str(tmp_path / "demo")]) == 2


def test_a_package_adds_a_calib_method(monkeypatch, capsys):
    """Another package's register(cli) adds 'raxel calib METHOD' to the shared group."""
    def register(line):
        s = line.calib.add_parser("example", help="a method from another package")
        s.add_argument("--answer", type=int, required=True)
        s.set_defaults(func=lambda args, cli: print(f"example {args.answer}") or 0)

    monkeypatch.setitem(sys.modules, "fake_generic_commands", types.SimpleNamespace(register=register))
    monkeypatch.setattr(cli, "COMMAND_MODULES", cli.COMMAND_MODULES + ("fake_generic_commands",))
    assert cli.main(["calib", "example", "--answer", "42"]) == 0
    assert capsys.readouterr().out.strip() == "example 42"
    with pytest.raises(SystemExit):
        cli.main(["calib", "--help"])
    out = capsys.readouterr().out
    assert all(m in out for m in ("datasheet", "pinhole", "rig", "generic", "example"))


def test_sigterm_cleans_up_like_ctrl_c_and_exits_143(tmp_path):
    """SIGTERM in the middle of 'raxel simulate' (which renders into OUT/.CAMERA.part/) unwinds like
    Ctrl-C: the temporary folder is removed, nothing is left under the output name, exit 143."""
    import os
    import signal
    import subprocess

    from conftest import ROOT

    frames = tmp_path / "frames"
    assert cli.main(["patterns", "generate", "--screen", "64x36", "--periods", "1,4", "--shifts", "4",
                     "-o", str(frames)]) == 0
    screen = tmp_path / "screen.toml"
    screen.write_text('format = "raxel.screens"\nversion = 1\n\n[screens.tiny]\nresolution = [64, 36]\n'
                      'pitch_mm = 9.3\ngamma = 2.2\nblack = 0.002\n')
    out = tmp_path / "sim"
    env = dict(os.environ, RAXEL_PROGRESS="0")
    proc = subprocess.Popen([sys.executable, "-m", "cli", "simulate", "--frames", str(frames), "--screen", str(screen), "--camera", "cam0",
                             "--scale", "0.25", "--poses", "40", "-o", str(out)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        started = wait_for(lambda: any(p.name.endswith(".part") for p in out.glob(".*")) if out.is_dir() else False, proc)
        assert started, f"simulate ended before its .part folder appeared: {proc.communicate()}"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert "terminated" in err and "Traceback" not in err
    left = [str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if ".part" in p.name]
    assert not left, f"left behind: {left}"
    assert not (out / "cam0").exists()


def test_sigterm_handler_is_restored_after_main(tmp_path):
    import signal

    before = signal.getsignal(signal.SIGTERM)
    assert cli.main(["info", str(tmp_path / "missing.json")]) == 2
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize("options, match", [(["--only", "foo"], "--only: unknown stage 'foo'"),
                                            (["--scale", "nan"], "--scale"), (["--scale", "0"], "--scale"),
                                            (["--scale", "-1"], "--scale")])
def test_demo_checks_every_option_before_creating_anything(tmp_path, capsys, options, match):
    out = tmp_path / "a" / "demo"
    assert cli.main(["demo", *options, "-o", str(out)]) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


@pytest.mark.parametrize("command", [["simulate"], ["demo"], ["calib", "pinhole"], ["patterns", "generate"], ["decode"]])
def test_help_shows_defaults(capsys, command):
    with pytest.raises(SystemExit):
        cli.main([*command, "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "(default: " in out
    if command == ["simulate"]:
        assert "--near NEAR nearest monitor distance, mm (default: 220.0)" in out
        assert "--seed SEED (default: 0)" in out and "--bit-depth BIT_DEPTH (default: 12)" in out
        assert "(default: None)" not in out and "(default: False)" not in out
