"""The engine's folders follow the pipeline, and imports only run downhill.

Every import counts, also the ones inside functions: a lazy import is still a dependency a reader must
follow.  The floors, lowest first, are :data:`FLOORS`; a module may import its own folder and any folder on a
lower floor, never a higher one, and the modules' import graph has no circle.  Only the ``synth`` command
(``cli.py``) imports the synthetic-data generator.
"""
import ast
from pathlib import Path

from _support import ROOT

ENGINE = "deep4d_addon"

# Lowest first.  Folders on one floor do not import each other.
FLOORS = [
    {"core"},
    {"geometry"},
    {"rig"},
    {"io"},
    {"model"},
    {"evaluation", "playback", "motiongraph", "mocap", "synth"},
    {"training", "export"},
    {"report"},
    {"(top)"},            # cli.py, __main__.py, the package's __init__
]
FLOOR = {name: i for i, names in enumerate(FLOORS) for name in names}


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def engine_imports(root: Path = ROOT) -> dict:
    """module -> {imported engine module: first line}, every import of every engine file (lazy ones too)."""
    files = sorted((root / ENGINE).rglob("*.py"))
    known = {_module_name(f, root): f for f in files}
    graph = {}
    for name, f in known.items():
        package = name if _is_package(f) else name.rpartition(".")[0]
        out = graph.setdefault(name, {})
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"), str(f))):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                for a in node.names:
                    sub = f"{mod}.{a.name}"
                    targets.append(sub if sub in known else mod)
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for t in targets:
                while t and t not in known:
                    t = t.rpartition(".")[0]
                if t and t != name and t != ENGINE:
                    out.setdefault(t, node.lineno)
    return graph


def folder(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in FLOOR else "(top)"


def circles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(graph.get(start, ())))]
        index[start] = low[start] = counter[0]; counter[0] += 1
        stack.append(start); on.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]; counter[0] += 1
                    stack.append(w); on.add(w)
                    work.append((w, iter(graph.get(w, ()))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop(); on.discard(w); comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def uphill(graph: dict) -> list:
    bad = []
    for mod, deps in graph.items():
        for dep, line in deps.items():
            a, b = folder(mod), folder(dep)
            if a != b and FLOOR[b] >= FLOOR[a]:
                bad.append(f"{mod} (floor {FLOOR[a]}, line {line}) imports {dep} (floor {FLOOR[b]})")
    return bad


def test_every_engine_folder_has_a_floor():
    folders = {p.name for p in (ROOT / ENGINE).iterdir() if (p / "__init__.py").is_file()}
    assert folders and folders <= set(FLOOR), sorted(folders - set(FLOOR))


def test_the_engine_has_no_import_circle():
    assert circles(engine_imports()) == []


def test_imports_only_run_downhill():
    assert uphill(engine_imports()) == []


def test_only_the_synth_command_imports_the_generator():
    graph = engine_imports()
    users = sorted(m for m, deps in graph.items() if folder(m) != "synth"
                   and any(folder(d) == "synth" for d in deps))
    assert users == [f"{ENGINE}.cli"]


def test_the_checks_catch_a_circle_and_an_uphill_import(tmp_path):
    eng = tmp_path / ENGINE
    for sub in ("core", "rig"):
        (eng / sub).mkdir(parents=True)
        (eng / sub / "__init__.py").write_text("")
    (eng / "__init__.py").write_text("")
    (eng / "core" / "a.py").write_text("def f():\n    from ..rig import b\n")       # lazy, and uphill
    (eng / "rig" / "b.py").write_text("from ..core.a import f\n")
    graph = engine_imports(tmp_path)
    assert circles(graph) == [[f"{ENGINE}.core.a", f"{ENGINE}.rig.b"]]
    assert uphill(graph) == [f"{ENGINE}.core.a (floor 0, line 2) imports {ENGINE}.rig.b (floor 2)"]


def test_tests_sit_in_folders_named_after_the_engine_s():
    """A test module lives in ``tests/<folder>/``: an engine folder's name, or ``blender`` (the add-on in
    Blender), ``bench`` (the benches' pieces), ``house`` (rules over the whole code base); none at the top."""
    tests = ROOT / "tests"
    engine = {p.name for p in (ROOT / ENGINE).iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    allowed = engine | {"blender", "bench", "house"}
    top = sorted(p.name for p in tests.glob("test_*.py"))
    assert top == [], f"move these into a folder of tests/: {top}"
    stray = sorted(str(p.relative_to(tests)) for p in tests.glob("*/test_*.py") if p.parent.name not in allowed)
    assert stray == [], f"tests/ folders are named after the engine's (or blender, bench, house): {stray}"
    names = [p.name for p in tests.glob("*/test_*.py")]
    assert len(names) == len(set(names)), "test module names must be unique across folders (they import by name)"
