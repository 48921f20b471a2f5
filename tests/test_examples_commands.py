"""raxel example: --list, a run that writes its overlay and report, and one-line errors."""

import json

import cli


def test_list(capsys):
    assert cli.main(["example", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("wire-insertion", "live-line", "harness-grasp"):
        assert name in out


def test_run_writes_overlay_and_report(tmp_path, capsys):
    out = tmp_path / "hg"
    assert cli.main(["example", "harness-grasp", "-o", str(out), "--trials", "5", "--seed", "2"]) == 0
    printed = capsys.readouterr().out
    assert "grasp position error" in printed and str(out / "overlay.png") in printed
    assert (out / "overlay.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = json.loads((out / "report.json").read_text())
    assert rep["format"] == "raxel.example-report" and rep["trials"] == 5


def test_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["example", "nope"]) == 2
    assert "unknown example 'nope'" in capsys.readouterr().err
    assert cli.main(["example"]) == 2
    assert cli.main(["example", "harness-grasp", "--trials", "0", "-o", str(tmp_path / "x")]) == 2
    assert "--trials must lie in [1, 10000]" in capsys.readouterr().err
    assert cli.main(["example", "live-line", "--seed", "-1", "-o", str(tmp_path / "x")]) == 2
    assert "--seed must be >= 0" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    (tmp_path / "file").write_text("x")
    assert cli.main(["example", "live-line", "-o", str(tmp_path / "file")]) == 2
    assert "exists and is a file" in capsys.readouterr().err
