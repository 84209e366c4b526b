"""Fault corpus, issue 23 item 1: ID-property arrays replaced by longer ones must not crash Blender.

Blender 5.0.1 corrupts its heap when an ID-property array is replaced in place by a longer numpy array (the
canary below). Every add-on write goes through ``idprops.store`` (delete, then assign); the source audit
fails on any other subscript assignment in the add-on's Blender-side modules. The cases that could crash
run in fresh processes under a time limit: a second and third drive (40, 120, then 40 frames), a graph
replaced by one with longer arrays, a nested array replaced by a longer one.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from _support import ROOT, cli, run_blender_script

TESTS = Path(__file__).resolve().parent
BLENDER_SIDE = sorted([*ROOT.glob("*.py"), *(ROOT / "operators").glob("*.py"), *(ROOT / "panels").glob("*.py")])
# Subscript assignments onto plain Python containers (dicts and numpy arrays), never an ID property.
PLAIN_CONTAINERS = {"table", "env", "_players", "_digests", "_versions_issued", "_bakes_issued", "offsets", "rel",
                    "_saved_colours",
                    "baked", "local", "owner", "_roster", "_versions", "_attached"}


def _subscript_writes(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else []
        for t in targets:
            for sub in (t.elts if isinstance(t, ast.Tuple) else [t]):
                if isinstance(sub, ast.Subscript):          # X[key] = ... (X.attr = ... is an RNA property)
                    base = sub.value
                    while isinstance(base, (ast.Subscript, ast.Attribute)):
                        base = base.value
                    name = base.id if isinstance(base, ast.Name) else ast.dump(base)
                    if name not in PLAIN_CONTAINERS:
                        yield f"{path.relative_to(ROOT)}:{sub.lineno}: {ast.unparse(sub)} = ..."


def test_every_id_property_write_of_the_addon_goes_through_the_safe_helper():
    found = [w for p in BLENDER_SIDE for w in _subscript_writes(p)]
    assert found == [], "write these with idprops.store(owner, key, value):\n" + "\n".join(found)


def _fresh(code: str, timeout: int = 120):
    """Run ``code`` in a fresh Python with bpy (nothing of the add-on), under a time limit."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout)


BARE = """
import numpy as np, bpy, gc
o = bpy.data.objects.new("c", None)
o["x"] = np.zeros(11280, np.float32)
o["x"] = np.ones(20000, np.float32)
o["g"] = {"warp": np.zeros(11280, np.float32)}
o["g"]["warp"] = np.ones(20000, np.float32)
gc.collect()
bpy.data.objects.remove(o)
print("SURVIVED", flush=True)
"""


@pytest.mark.xfail(reason="canary of Blender 5.0.1's bug (heap corruption when an ID-property array is replaced "
                          "by a longer numpy array); an XPASS means Blender fixed it and idprops.store's delete "
                          "is no longer needed", strict=False)
def test_canary_the_bare_blender_bug_replacing_an_array_by_a_longer_numpy_array():
    r = _fresh(BARE)
    assert r.returncode == 0 and "SURVIVED" in r.stdout, (r.returncode, r.stderr[-500:])


def test_the_helper_replaces_top_level_and_nested_arrays_by_longer_ones_in_a_fresh_process(tmp_path):
    out = run_blender_script("""
        import gc, numpy as np, bpy, addon_utils
        addon_utils.enable("deep4d", default_set=True)
        from deep4d import idprops
        o = bpy.data.objects.new("c", None)
        for n in (11280, 20000, 11280, 40000):
            idprops.store(o, "x", np.full(n, n, np.float32))
            idprops.store(o, "g", {"warp": np.zeros(n // 2, np.int64).tolist(), "a": np.ones(n, np.float32)})
            idprops.store(o["g"], "warp", np.arange(n, dtype=np.float32))
            idprops.store(o["g"], "a", np.arange(n + 7, dtype=np.float32))
            gc.collect()
            print("LEN", len(o["x"]), len(o["g"]["warp"]), len(o["g"]["a"]), float(o["x"][-1]))
        bpy.data.objects.remove(o)
        gc.collect()
        print("DONE")
    """, tmp=tmp_path, timeout=120)
    assert [ln for ln in out.splitlines() if ln.startswith("LEN")] == [
        "LEN 11280 11280 11287 11280.0", "LEN 20000 20000 20007 20000.0", "LEN 11280 11280 11287 11280.0",
        "LEN 40000 40000 40007 40000.0"]
    assert "DONE" in out


def _longer_bvh(src: Path, dst: Path, times: int) -> int:
    """``src`` with its motion played ``times`` times over (the root jumps back at each repeat)."""
    text = src.read_text()
    head, motion = text.split("MOTION", 1)
    lines = motion.strip("\n").splitlines()
    n = int(lines[0].split(":")[1])
    frames = lines[2:2 + n]
    dst.write_text(head + "MOTION\n" + f"Frames: {n * times}\n" + lines[1] + "\n" + "\n".join(frames * times) + "\n")
    return n * times


def test_drives_of_40_then_120_then_40_frames_and_a_longer_graph_in_a_fresh_process(tiny_capture, tiny_model,
                                                                                      tmp_path):
    """Issue 23 item 1: before, the second drive (a longer clip) aborted Blender 3 of 3 times."""
    walk = tiny_capture / "bvh" / "walk.bvh"
    long_bvh = tmp_path / "walk120.bvh"
    assert _longer_bvh(walk, long_bvh, 3) == 120
    graphs = []
    for theta in ("1.0", "0.5"):
        g = tmp_path / f"graph_{theta}.json"
        r = cli("graph", tiny_model, g, "--theta", theta, timeout=300)
        assert r.returncode == 0, r.stderr
        graphs.append(g)
    import json
    sizes = [len(json.loads(g.read_text())["transitions"]["warp"]) for g in graphs]
    small, big = (graphs if sizes[0] < sizes[1] else graphs[::-1])
    assert min(sizes) < max(sizes), sizes
    out = run_blender_script(f"""
        import gc, sys
        sys.path[:0] = [{str(TESTS)!r}, {str(TESTS.parent)!r}]
        import bpy, addon_utils
        from _support import import_bvh, activate
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        from deep4d.operators import graph_ops
        bpy.ops.deep4d.import_capture(directory={str(tiny_capture)!r})
        obj = bpy.context.active_object
        assert bpy.ops.deep4d.load_model(directory={str(tiny_model)!r}) == {{'FINISHED'}}
        import_bvh({str(walk)!r}, "Walk40")
        import_bvh({str(long_bvh)!r}, "Walk120")
        for arm in ("Walk40", "Walk120", "Walk40", "Walk120"):
            activate(obj)
            assert bpy.ops.deep4d.drive_from_armature(armature=arm, preset='CANONICAL') == {{'FINISHED'}}
            gc.collect()
            bpy.context.scene.frame_set(30)
            print("DRIVE", arm, len(obj["deep4d_mocap_root_position"]) // 3, repr(obj.deep4d.status))
        for g in ({str(small)!r}, {str(big)!r}, {str(small)!r}):
            graph_ops.store_graph(obj, g)
            gc.collect()
            print("GRAPH", len(obj["deep4d_graph"]["transitions"]["warp"]))
        bpy.ops.wm.save_as_mainfile(filepath={str(tmp_path / 'after.blend')!r})
        bpy.ops.wm.open_mainfile(filepath={str(tmp_path / 'after.blend')!r})
        print("DONE")
    """, tmp=tmp_path, timeout=300)
    drives = [ln.split(None, 3)[1:] for ln in out.splitlines() if ln.startswith("DRIVE")]
    assert [d[0] for d in drives] == ["Walk40", "Walk120", "Walk40", "Walk120"]
    frames = [int(d[1]) for d in drives]
    assert frames[0] == frames[2] and frames[1] == frames[3] and frames[1] > 2 * frames[0], frames
    assert all(d[2] == "''" for d in drives), drives
    lens = [int(ln.split()[1]) for ln in out.splitlines() if ln.startswith("GRAPH")]
    assert lens == [min(sizes), max(sizes), min(sizes)]
    assert "DONE" in out
