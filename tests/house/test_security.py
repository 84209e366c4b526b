"""Security rules over the whole code base, read from the source (issue 9, "also in scope"):

* child processes get an argument list: no ``shell=True``, no ``os.system``/``os.popen``, no command built
  into one string;
* every ``torch.load`` passes ``weights_only=True`` and every ``np.load`` ``allow_pickle=False`` (a model or
  capture folder from elsewhere never runs code);
* the manifest's permissions match what the add-on does: files only, no network module imported.
"""
import ast
import tomllib

from _support import ROOT

SKIP_DIRS = {".venv", ".git", "wheels", "dist", "out", "build", "__pycache__", ".pytest_cache"}
NETWORK_MODULES = {"socket", "urllib", "http", "requests", "ftplib", "smtplib", "xmlrpc", "asyncio"}
SHIPPED = ("deep4d_addon", "operators", "panels")      # plus the root's own modules


def _python_files():
    for p in sorted(ROOT.rglob("*.py")):
        if not SKIP_DIRS & set(p.relative_to(ROOT).parts):
            yield p


def _calls(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else ""
            yield owner, name, node


def _kw(node, name):
    return next((k.value for k in node.keywords if k.arg == name), None)


def _is_true(value) -> bool:
    return isinstance(value, ast.Constant) and value.value is True


def _is_false(value) -> bool:
    return isinstance(value, ast.Constant) and value.value is False


def _where(path, node):
    return f"{path.relative_to(ROOT)}:{node.lineno}"


def test_child_processes_get_argument_lists_never_a_shell():
    bad = []
    for path in _python_files():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for owner, name, node in _calls(tree):
            if owner == "os" and name in ("system", "popen", "spawnl", "spawnlp", "execl", "execlp"):
                bad.append(f"{_where(path, node)}: os.{name}")
            if owner == "subprocess" or name in ("Popen",):
                if _is_true(_kw(node, "shell")):
                    bad.append(f"{_where(path, node)}: shell=True")
                if node.args and isinstance(node.args[0], (ast.Constant, ast.JoinedStr, ast.BinOp)):
                    bad.append(f"{_where(path, node)}: the command is one string")
    assert not bad, "\n".join(bad)


def test_every_torch_load_is_weights_only_and_every_np_load_refuses_pickles():
    """In everything but the tests (which load only files they wrote themselves)."""
    bad, seen = [], 0
    for path in _python_files():
        if path.relative_to(ROOT).parts[0] == "tests":
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for owner, name, node in _calls(tree):
            if owner == "torch" and name == "load":
                seen += 1
                if not _is_true(_kw(node, "weights_only")):
                    bad.append(f"{_where(path, node)}: torch.load without weights_only=True")
            if owner == "np" and name == "load":
                if not _is_false(_kw(node, "allow_pickle")):
                    bad.append(f"{_where(path, node)}: np.load without allow_pickle=False")
    assert seen, "no torch.load found: the scan is broken"
    assert not bad, "\n".join(bad)


def test_manifest_permissions_match_what_the_add_on_does():
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text(encoding="utf-8"))
    assert set(manifest.get("permissions", {})) == {"files"}
    bad = []
    for path in _python_files():
        rel = path.relative_to(ROOT)
        if not (rel.parts[0] in SHIPPED or len(rel.parts) == 1):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            for n in names:
                if n.split(".")[0] in NETWORK_MODULES:
                    bad.append(f"{rel}:{node.lineno}: imports {n} (the manifest declares no network permission)")
    assert not bad, "\n".join(bad)
