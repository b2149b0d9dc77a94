"""The package layers: imports run one way (nerfkit <- datagen <- nerf <- eval), ``nerf eval``
is dispatched above them (``entrypoints``), and ``--debug`` works on every command."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from _badinput_util import ROOT, run_cli, run_main

# what each package may import, of the project's own packages
ALLOWED = {
    "nerfkit": {"nerfkit"},
    "datagen": {"nerfkit", "datagen"},
    "nerf": {"nerfkit", "datagen", "nerf"},
    "eval": {"nerfkit", "datagen", "nerf", "eval"},
}
OURS = {*ALLOWED, "bench", "entrypoints"}


def _imports(path: Path) -> set[str]:
    """Top-level names of every import in the file, function-level ones included."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_run_one_way(package):
    bad = [
        f"{p.relative_to(ROOT)} imports {name}"
        for p in sorted((ROOT / package).rglob("*.py"))
        for name in sorted(_imports(p) & OURS - ALLOWED[package])
    ]
    assert not bad, bad


def test_the_import_check_sees_function_level_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from eval.cli import main\n    import nerf.render.rays\n")
    assert _imports(f) == {"eval", "nerf"}


def test_nerf_eval_runs_the_eval_command_line(capsys):
    from entrypoints import nerf_main

    assert nerf_main(["eval", "geometry"]) == 2
    assert capsys.readouterr().err.strip() == "error: give exactly one of --mesh MESH, --run RUN or --points CLOUD"


def test_python_m_nerf_eval_says_what_to_run():
    p = run_cli("nerf", "eval", "psnr")
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        "error: nerf eval: python -m nerf does not run eval; use python -m eval (or the nerf console script)"
    ]


@pytest.mark.parametrize(
    "module, argv",
    [
        ("datagen", ["make-scene", "--preset", "nope"]),
        ("eval", ["psnr"]),
        ("nerf", ["render", "--run", "no_such_run", "--out", "x"]),
    ],
)
def test_debug_prints_the_traceback_on_every_command(module, argv, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    plain = run_main(module, *argv)
    debug = run_main(module, *argv, "--debug")
    assert plain.returncode == debug.returncode == 2
    assert len(plain.stderr.strip().splitlines()) == 1 and "Traceback" not in plain.stderr
    assert "Traceback (most recent call last)" in debug.stderr
    assert debug.stderr.strip().splitlines()[-1] == plain.stderr.strip()


EVAL_LIBRARIES = (
    "__init__",
    "views",
    "metrics",
    "depthmaps",
    "mesh",
    "marching_cubes",
    "flood_fill",
    "mesh_cleanup",
    "tsdf",
    "geometry",
    "geometry_pictures",
    "points",
    "report/__init__",
    "report/page",
    "report/sections",
    "report/pictures",
    "report/scene3d",
    "report/assets",
    "report/run_files",
)


def _raised_text(node: ast.Raise) -> str:
    return " ".join(str(c.value) for c in ast.walk(node) if isinstance(c, ast.Constant) and isinstance(c.value, str))


def _command_code(n: ast.AST) -> str | None:
    if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "print":
        return "print"
    if isinstance(n, ast.ImportFrom) and n.module == "nerfkit.config":
        return "imports nerfkit.config (a config class)"
    if isinstance(n, ast.Raise) and " --" in " " + _raised_text(n):
        return "a flag name in an error"
    return None


@pytest.mark.parametrize("name", EVAL_LIBRARIES)
def test_eval_libraries_hold_no_command_code(name):
    """eval's library modules: no config class, no print, no flag name in an error; the
    commands live in eval/commands/ (and the fields of eval mesh's options, flags of their own,
    in eval/mesh_options.py)."""
    tree = ast.parse((ROOT / "eval" / f"{name}.py").read_text())
    bad = [f"line {n.lineno}: {_command_code(n)}" for n in ast.walk(tree) if _command_code(n)]
    assert not bad, bad


def test_every_eval_module_is_a_library_or_a_command():
    """Each module of eval/ is in EVAL_LIBRARIES (checked above) or is command code: the command
    line, eval/commands/, and eval mesh's options (fields with their flags' help)."""
    root = ROOT / "eval"
    modules = {p.relative_to(root).with_suffix("").as_posix() for p in root.rglob("*.py")}
    commands = {m for m in modules if m.startswith("commands/")} | {"__main__", "cli", "mesh_options"}
    assert modules - commands == set(EVAL_LIBRARIES)
