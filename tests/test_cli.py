"""The raxel command line (cli.py), in-process: help, the error policy, the demo."""

import json
import sys
import types

import pytest

import cli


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
