"""The engine (deep4d_addon/) must run without Blender: in the training subprocess and on farms."""
import ast

from _support import ROOT, cli

FORBIDDEN = {"bpy", "mathutils", "bmesh", "gpu", "bpy_extras", "bl_math"}


def _imported_modules(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module.split(".")[0]
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                "import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant):
            yield node.lineno, str(node.args[0].value).split(".")[0]


def test_no_blender_imports_anywhere_in_the_engine():
    files = sorted((ROOT / "deep4d_addon").rglob("*.py"))
    assert len(files) >= 5
    offenders = []
    for f in files:
        for line, mod in _imported_modules(ast.parse(f.read_text(encoding="utf-8"), str(f))):
            if mod in FORBIDDEN:
                offenders.append(f"{f.relative_to(ROOT)}:{line} imports {mod}")
    assert not offenders, "\n".join(offenders)


def test_the_checker_catches_a_lazy_import():
    tree = ast.parse("def f():\n    import bpy\n    from mathutils import Vector\n")
    assert {m for _, m in _imported_modules(tree)} == {"bpy", "mathutils"}


def test_cli_runs_in_a_plain_python_without_bpy(tmp_path):
    # A fresh interpreter where importing bpy would fail loudly.
    blocker = tmp_path / "bpy.py"
    blocker.write_text("raise ImportError('the engine imported bpy')\n")
    env = {"PYTHONPATH": f"{tmp_path}:{ROOT}", "PATH": "/usr/bin:/bin"}
    r = cli("--version", env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "deep4d" in r.stdout
