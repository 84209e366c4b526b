"""The scripts, benches and tools name only what the engine has: every ``from deep4d_addon… import name`` and
every ``alias.attribute`` of an engine module imported ``as alias`` resolves.  A move inside the engine (issue
24's folders) that leaves a script behind fails here, not in the middle of ``make demo`` (step 7 once called
``synth.motion.resample`` after it had moved to ``rig.timing``)."""
import ast
import importlib

import pytest

from _support import ROOT

FOLDERS = ("scripts", "bench", "tools", "blender_child")


def _engine_imports(path):
    """(line, module name, attribute or None, alias) for each name the file takes from the engine."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    aliases = {}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "deep4d_addon" \
                and node.level == 0:
            for a in node.names:
                found.append((node.lineno, node.module, a.name, a.asname or a.name))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "deep4d_addon" and a.asname:
                    aliases[a.asname] = a.name
    return tree, aliases, found


def _files():
    return sorted(p for folder in FOLDERS for p in (ROOT / folder).glob("*.py"))


@pytest.mark.parametrize("path", _files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_engine_name_a_script_uses_exists(path):
    tree, aliases, found = _engine_imports(path)
    missing = []
    for line, module, name, alias in found:
        mod = importlib.import_module(module)
        if hasattr(mod, name):
            value = getattr(mod, name)
        else:
            try:
                value = importlib.import_module(f"{module}.{name}")
            except ImportError:
                missing.append(f"{path.name}:{line}: from {module} import {name}")
                continue
        if isinstance(value, type(importlib)):
            aliases[alias] = value.__name__
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
            mod = importlib.import_module(aliases[node.value.id])
            if not hasattr(mod, node.attr):
                try:
                    importlib.import_module(f"{mod.__name__}.{node.attr}")
                except ImportError:
                    missing.append(f"{path.name}:{node.lineno}: {node.value.id}.{node.attr} "
                                   f"({mod.__name__} has no {node.attr})")
    assert missing == []


def test_the_demo_writes_its_own_mocap_clip(tiny_capture, tmp_path):
    """Step 7's BVH where ../shared/data is absent: written, and read back as a clip of the capture's rate."""
    import sys
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import demo
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    from deep4d_addon.io.bvh import read_bvh
    from deep4d_addon.io.capture import Capture
    cap = Capture.open(tiny_capture)
    path = demo.write_generated_bvh(cap, tmp_path / "mocap" / "slow_walk.bvh")
    _, motion, _ = read_bvh(path)
    assert abs(motion.fps - cap.fps) < 1e-6 and len(motion.root_positions) >= demo.MOCAP_FRAMES // 2
