"""The import rules of docs/ARCHITECTURE.md, and a CLI whose --help imports no heavy library."""

import ast
import subprocess
import sys

import pytest

from conftest import ROOT

# package -> raxel packages it may import
ALLOWED = {
    "rigs": set(),
    "patterns": set(),
    "calib.pinhole": {"rigs"},
    "calib.intrinsic_generic": {"rigs", "patterns", "calib.pinhole"},
    "calib.extrinsic_icp": {"rigs"},
    "triangulate": {"rigs"},
    "examples": {"triangulate", "rigs"},
}
TOP = {"rigs", "patterns", "calib", "triangulate", "examples", "cli", "raxel_demo"}


def _package_of(path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:2]) if parts[0] == "calib" and len(parts) > 2 else parts[0]


def _raxel_imports(path):
    """(line, imported package) for every absolute import of a raxel package in a file."""
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] in TOP:
                pkg = ".".join(parts[:2]) if parts[0] == "calib" and len(parts) > 1 else parts[0]
                yield node.lineno, pkg


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_import_direction(package):
    folder = ROOT.joinpath(*package.split("."))
    if not folder.is_dir():
        pytest.skip(f"{package} is not in this release")
    bad = []
    for path in sorted(folder.rglob("*.py")):
        for line, pkg in _raxel_imports(path):
            allowed = ALLOWED[package] | ({"rigs"} if path.name == "commands.py" else set())  # commands may read rigs' files
            if pkg != _package_of(path) and pkg not in allowed and not (pkg == "calib" and package.startswith("calib")):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {pkg}")
    assert not bad, "imports against docs/ARCHITECTURE.md:\n" + "\n".join(bad)


def test_nothing_but_cli_imports_examples():
    bad = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0] in ("examples", "tests", ".venv", "bench") or rel.name == "cli.py" or rel.parts[0].startswith("."):
            continue
        bad += [f"{rel}:{line}" for line, pkg in _raxel_imports(path) if pkg == "examples"]
    assert not bad, "only cli imports examples (docs/ARCHITECTURE.md):\n" + "\n".join(bad)


def test_help_imports_no_heavy_library():
    code = ("import sys, cli\n"
            "try:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('cv2', 'scipy', 'h5py', 'matplotlib', 'jax', 'open3d', 'rawpy') if m in sys.modules]\n"
            "print('HEAVY:' + ','.join(heavy))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "HEAVY:", f"--help imported {out.strip().splitlines()[-1]}"
