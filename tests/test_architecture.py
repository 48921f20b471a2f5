"""The import rules of docs/ARCHITECTURE.md (package directions, no module import cycles), and a
CLI whose --help imports no heavy library."""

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
    "capture": {"rigs", "patterns"},
}
TOP = {"rigs", "patterns", "calib", "triangulate", "examples", "capture", "cli", "raxel_demo"}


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


def test_nothing_below_imports_capture():
    bad = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0] in ("capture", "tests", ".venv", "bench") or rel.name in ("cli.py", "raxel_demo.py") \
                or rel.parts[0].startswith("."):
            continue
        bad += [f"{rel}:{line}" for line, pkg in _raxel_imports(path) if pkg == "capture"]
    assert not bad, "only cli and raxel_demo import capture (docs/ARCHITECTURE.md):\n" + "\n".join(bad)


def module_names(root) -> dict:
    """{dotted module name: path} of every module of the project under ``root`` (packages by their ``__init__``)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[0] in TOP:
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def import_graph(root) -> dict:
    """{module: {imported project module: line}} of every import statement, at the top or inside a
    function, relative or absolute. ``from P import n`` counts as importing ``P.n`` when that is a
    module, else ``P``; the parent packages Python initialises on the way are not counted (every
    submodule would otherwise be in a cycle with an ``__init__`` that re-exports it)."""
    modules = module_names(root)
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = graph[name] = {}
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            for target in targets:
                while target and target not in modules:  # import a.b.c of a non-module c: a.b
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges.setdefault(target, node.lineno)
    return graph


def import_cycles(graph) -> list[str]:
    """The cycles closed by the back edges of a depth-first search, each as ``a:LINE -> b:LINE -> a``
    (LINE: of the import in that module); every group of modules that import each other has one."""
    cycles, done = [], set()
    for start in sorted(graph):
        if start in done:
            continue
        path, todo = [start], [iter(sorted(graph[start]))]
        while todo:
            nxt = next(todo[-1], None)
            if nxt is None:
                done.add(path.pop())
                todo.pop()
            elif nxt in path:
                loop = path[path.index(nxt):] + [nxt]
                cycles.append(" -> ".join(f"{a}:{graph[a][b]}" for a, b in zip(loop, loop[1:])) + f" -> {nxt}")
            elif nxt not in done:
                path.append(nxt)
                todo.append(iter(sorted(graph[nxt])))
    return cycles


def test_no_import_cycles():
    cycles = import_cycles(import_graph(ROOT))
    assert not cycles, ("module import cycles (module:line of its import); move what both sides need into a "
                        "module both import:\n" + "\n".join(cycles))


def test_cycle_checker_finds_function_level_and_relative_cycles(tmp_path):
    pkg = tmp_path / "rigs"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .a import f\n")
    (pkg / "a.py").write_text("def f():\n    from .b import g\n    return g()\n")
    (pkg / "b.py").write_text("import numpy\nfrom rigs import c\n")
    (pkg / "c.py").write_text("from . import a\n")
    graph = import_graph(tmp_path)
    assert graph["rigs.a"] == {"rigs.b": 2} and graph["rigs.b"] == {"rigs.c": 2}
    assert import_cycles(graph) == ["rigs.a:2 -> rigs.b:2 -> rigs.c:1 -> rigs.a"]
    (pkg / "c.py").write_text("from .a import f as _\n")
    assert import_cycles(import_graph(tmp_path)) == ["rigs.a:2 -> rigs.b:2 -> rigs.c:1 -> rigs.a"]
    (pkg / "c.py").write_text("")
    assert import_cycles(import_graph(tmp_path)) == []


#: heavy and hardware libraries that ``raxel --help`` must not load (capture: cameras, browsers, HTTP clients)
HEAVY = ("cv2", "scipy", "h5py", "matplotlib", "jax", "open3d", "rawpy", "numba",
         "picamera2", "libcamera", "playwright", "requests", "websockets")


def test_help_imports_no_heavy_library():
    code = ("import sys, cli\n"
            "try:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
            f"heavy = [m for m in {HEAVY!r} if m in sys.modules]\n"
            "print('HEAVY:' + ','.join(heavy))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "HEAVY:", f"--help imported {out.strip().splitlines()[-1]}"

