"""Fault corpus, issue 23 items 11 and 12 (JSON): every JSON file Deep4D reads has a size limit of its kind,
refused from the file's size before a byte is read, and JSON nested deeper than Deep4D's files ever are is one
line, not a RecursionError traceback.

Before: ``read_json`` read any size (a 200 MB graph JSON peaked at 2.25 GB) and JSON nested 100k deep raised
RecursionError in the graph reader, ``--map`` files, capture.json and Blender's ``import_joint_map``.  Limits
(``fileio.JSON_LIMITS``): capture.json 16 MiB, model.json 64 MiB, motion graph 64 MiB, joint map preset
1 MiB, anything else 16 MiB; nesting: 64 levels (``fileio.JSON_MAX_DEPTH``).
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys

import pytest

from _support import ROOT, cli, tree_digest
from deep4d_addon.core import fileio

DEEP = 100_000
GRAPH_WHAT = "motion graph JSON file"


def deep_json(prefix: dict) -> bytes:
    """An object with ``prefix``'s fields and one more, ``"x"``, nested DEEP lists deep."""
    head = json.dumps(prefix)[:-1]
    return (head + ', "x": ' + "[" * DEEP + "]" * DEEP + "}").encode()


def sparse(path, size):
    """A file of ``size`` bytes that takes no disk (a hole): never read when refused from its size."""
    with open(path, "wb") as f:
        f.truncate(size)


def too_large(path, size, what, mib):
    return f"{path}: {size:,} bytes, larger than a {what} may be ({mib} MiB); not read"


def too_deep(path, what):
    return f"{path}: JSON nested deeper than 64 levels; not a {what}"


def one_line(r, message, status=2):
    """Exit ``status``, one ``error:`` line last on stderr and nothing before it but progress lines."""
    assert r.returncode == status, (r.returncode, r.stderr)
    *before, last = r.stderr.splitlines()
    assert last == f"error: {message}" and all(re.fullmatch(r"\w+ \d+/\d+", x) for x in before), r.stderr


def measured(code: str, *args):
    """Python ``code`` in a fresh process under a time limit; (exit status, stdout, its peak RSS in MiB from
    /proc/self/status VmHWM, read in the child)."""
    wrap = (code + "\nimport re\nkb = int(re.search(r'VmHWM:\\s*(\\d+)', open('/proc/self/status').read()).group(1))"
            "\nprint('PEAK_MB', kb / 1024)\n")
    r = subprocess.run([sys.executable, "-c", wrap, *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    lines = r.stdout.strip().splitlines()
    assert lines and lines[-1].startswith("PEAK_MB"), r.stderr
    return r.returncode, "\n".join(lines[:-1]), float(lines[-1].split()[1])


# -- item 11: size limits -------------------------------------------------------------------------------------
def test_a_200_mb_graph_is_refused_from_its_size_in_bounded_memory(tmp_path):
    """Before: read whole (a valid one of 200 MB peaked at 2.25 GB); now refused at the interpreter's own
    footprint, whatever the file holds."""
    g = tmp_path / "big.json"
    sparse(g, 200 * 1000 * 1000)
    rc, out, peak = measured("import sys\nfrom deep4d_addon.motiongraph import graph\nfrom deep4d_addon.core.errors "
                             "import Deep4DError\ntry:\n    graph.read_graph(sys.argv[1])\nexcept Deep4DError as e:\n"
                             "    print(e)\n", g)
    assert rc == 0 and out == too_large(g, 200_000_000, GRAPH_WHAT, 64)
    assert peak < 120, f"peak {peak:.0f} MiB"


def test_animate_refuses_a_graph_past_its_limit(tiny_model, tmp_path):
    g = tmp_path / "big.json"
    sparse(g, 64 * fileio.MiB + 1)
    (tmp_path / "out").mkdir()
    before = tree_digest(tmp_path), tree_digest(tiny_model)
    r = cli("animate", tiny_model, g, tmp_path / "out" / "t.npy", "--frames", "10", timeout=120)
    one_line(r, too_large(g, 64 * fileio.MiB + 1, GRAPH_WHAT, 64))
    assert (tree_digest(tmp_path), tree_digest(tiny_model)) == before


def test_a_capture_manifest_past_its_limit_is_refused(tiny_capture, tmp_path):
    cap = tmp_path / "cap"
    shutil.copytree(tiny_capture, cap)
    meta = cap / "capture.json"
    sparse(meta, 16 * fileio.MiB + 1)
    before = tree_digest(cap)
    r = cli("inspect", cap, timeout=60)
    one_line(r, too_large(meta, 16 * fileio.MiB + 1, "Deep4D capture manifest", 16))
    assert tree_digest(cap) == before


def test_a_model_manifest_past_its_limit_is_refused(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    sparse(model / "model.json", 64 * fileio.MiB + 1)
    r = cli("inspect", model, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.splitlines()[-1] == "error: " + too_large(model / "model.json", 64 * fileio.MiB + 1,
                                                               "Deep4D model manifest", 64)


def test_a_joint_map_file_past_its_limit_is_refused_by_drive(tiny_capture, tiny_model, tmp_path):
    m = tmp_path / "map.json"
    sparse(m, fileio.MiB + 1)
    (tmp_path / "out").mkdir()
    r = cli("drive", tiny_model, tiny_capture / "bvh" / "walk.bvh", tmp_path / "out" / "w.npy", "--map", m,
            timeout=120)
    one_line(r, too_large(m, fileio.MiB + 1, "joint map preset", 1))
    assert os.listdir(tmp_path / "out") == []


def test_a_file_at_its_limit_is_read(tmp_path):
    p = tmp_path / "map.json"
    text = json.dumps({"format": "deep4d-joint-map"})
    p.write_text(text + " " * (fileio.MiB - len(text)))
    assert fileio.read_json(p, kind="joint map") == {"format": "deep4d-joint-map"}


# -- item 12: JSON nested 100k deep ----------------------------------------------------------------------------
def test_a_graph_nested_100k_deep_is_one_line(tiny_model, tmp_path):
    g = tmp_path / "deep.json"
    g.write_bytes(deep_json({"format": "deep4d-motion-graph"}))
    (tmp_path / "out").mkdir()
    before = tree_digest(tmp_path)
    r = cli("animate", tiny_model, g, tmp_path / "out" / "t.npy", "--frames", "10", timeout=120)
    one_line(r, too_deep(g, GRAPH_WHAT))
    assert tree_digest(tmp_path) == before


def test_a_joint_map_nested_100k_deep_is_one_line(tiny_capture, tiny_model, tmp_path):
    m = tmp_path / "map.json"
    m.write_bytes(deep_json({"format": "deep4d-joint-map", "version": 1}))
    (tmp_path / "out").mkdir()
    r = cli("drive", tiny_model, tiny_capture / "bvh" / "walk.bvh", tmp_path / "out" / "w.npy", "--map", m,
            timeout=120)
    one_line(r, too_deep(m, "joint map preset"))
    assert os.listdir(tmp_path / "out") == []


def test_a_capture_manifest_nested_100k_deep_is_one_line(tiny_capture, tmp_path):
    cap = tmp_path / "cap"
    shutil.copytree(tiny_capture, cap)
    meta = cap / "capture.json"
    meta.write_bytes(deep_json(json.loads(meta.read_text())))
    before = tree_digest(cap)
    r = cli("inspect", cap, timeout=60)
    one_line(r, too_deep(meta, "Deep4D capture manifest"))
    assert tree_digest(cap) == before


@pytest.mark.parametrize("depth", [65, 999, 5000])
def test_nesting_past_64_levels_is_refused_at_any_depth(tmp_path, depth):
    """Past 64 levels and below Python's recursion limit the parser succeeds; the walk after it must not
    recurse (the finite-number check did)."""
    p = tmp_path / "x.json"
    p.write_text('{"x": ' + "[" * (depth - 1) + "]" * (depth - 1) + "}")
    with pytest.raises(fileio.Deep4DError) as e:
        fileio.read_json(p, what="joint map preset")
    assert str(e.value) == too_deep(p, "joint map preset")


def test_64_levels_are_read(tmp_path):
    p = tmp_path / "x.json"
    p.write_text('{"x": ' + "[" * 63 + "1.5" + "]" * 63 + "}")
    assert fileio.read_json(p)["x"]


def test_blenders_import_joint_map_nested_100k_deep_is_one_line_and_the_list_kept(blender, character, tmp_path):
    import bpy
    obj = character
    blender.operators.jointmap_ops.set_map(obj, {"Hips": "pelvis"})
    rows = lambda: [(it.target, it.source) for it in obj.deep4d.joint_map]    # noqa: E731
    before = rows()
    m = tmp_path / "deep.json"
    m.write_bytes(deep_json({"format": "deep4d-joint-map", "version": 1}))
    with pytest.raises(RuntimeError) as e:
        bpy.ops.deep4d.import_joint_map(filepath=str(m))
    assert str(e.value).strip().splitlines() == [f"Error: {too_deep(m, 'joint map preset')}"]
    assert rows() == before
