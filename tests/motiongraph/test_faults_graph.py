"""Fault corpus, issue 23 items 3, 8 and 12 (graph fields): a tampered motion graph is refused wherever a graph
is read, with one line naming the field, never planned.

Before: a negative alpha, or negative costs on a cycle, made ``Planner.path`` push onto its heap forever
(``animate`` hung, SIGTERM only printed "stopping at the next step"; a .blend saved with such a
``deep4d_graph`` hung inside ``open_mainfile``); a negative cost or an out-of-range ``model.quaternions``
changed the performance with exit 0; a text or list ``settings.alpha`` / ``b_min`` / ``model.quaternions``
was a traceback.  Each case runs ``animate`` in a fresh process under a time limit, and the graph file, the
model folder and the output folder stay byte-identical.
"""
from __future__ import annotations

import copy
import json
import math

import pytest

from _support import cli, run_blender_script, status_after_open, tree_digest
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.motiongraph import graph as mg



@pytest.fixture(scope="module")
def graph_file(tiny_graph):
    return tiny_graph


def _negative_costs(d):
    d["transitions"]["cost"] = [-1.0 for _ in d["transitions"]["cost"]]


def _quats(d, q):
    d["model"]["quaternions"] = q


def _code_dim(d):
    return d["model"]["code_dim"]


CASES = [
    # (id, change, the message after "<graph file>: ")
    ("alpha negative", lambda d: d["settings"].update(alpha=-0.5),
     "settings.alpha must be a positive finite number, got -0.5"),
    ("alpha zero", lambda d: d["settings"].update(alpha=0), "settings.alpha must be a positive finite number, got 0"),
    ("alpha text", lambda d: d["settings"].update(alpha="0.5"),
     "settings.alpha must be a positive finite number, got '0.5'"),
    ("alpha list", lambda d: d["settings"].update(alpha=[0, 3]),
     "settings.alpha must be a positive finite number, got [0, 3]"),
    ("alpha bool", lambda d: d["settings"].update(alpha=True),
     "settings.alpha must be a positive finite number, got True"),
    ("theta above 1", lambda d: d["settings"].update(theta=1.5),
     "settings.theta must be a number from 0 to 1, got 1.5"),
    ("theta negative", lambda d: d["settings"].update(theta=-0.1),
     "settings.theta must be a number from 0 to 1, got -0.1"),
    ("b_min text", lambda d: d["settings"].update(b_min="2"),
     "settings.b_min must be a whole number of at least 1, got '2'"),
    ("b_min list", lambda d: d["settings"].update(b_min=[0, 3]),
     "settings.b_min must be a whole number of at least 1, got [0, 3]"),
    ("b_min fraction", lambda d: d["settings"].update(b_min=2.5),
     "settings.b_min must be a whole number of at least 1, got 2.5"),
    ("negative costs on every cycle", _negative_costs, "transition 0: its cost is -1.0, expected a finite number of "
                                                       "at least 0"),
    ("negative dissimilarity", lambda d: d["transitions"]["dissimilarity"].__setitem__(2, -0.25),
     "transition 2: its dissimilarity is -0.25, expected a finite number of at least 0"),
    ("source frame 1e20", lambda d: d["transitions"]["source_frame"].__setitem__(0, 1e20),
     "transition 0: its source frame is 1e+20, out of range (-2,147,483,647 to 2,147,483,647)"),   # was -9223372036854775808
    ("target frame -1e20", lambda d: d["transitions"]["target_frame"].__setitem__(1, -1e20),
     "transition 1: its target frame is -1e+20, out of range (-2,147,483,647 to 2,147,483,647)"),
    ("quaternions text", lambda d: _quats(d, "x"), None),
    ("quaternions not a multiple of 4", lambda d: _quats(d, [0, 3]), None),
    ("quaternions past the code", lambda d: _quats(d, [_code_dim(d) - 4, 8]), None),
    ("quaternions negative", lambda d: _quats(d, [-4, 4]), None),
    ("quaternions fraction", lambda d: _quats(d, [0.5, 4]), None),
]


def _quat_message(d):
    return (f"model.quaternions is {d['model']['quaternions']!r}, expected [start, count]: whole numbers, the "
            f"count a multiple of 4, inside the code's {d['model']['code_dim']} values")


def _tampered(graph_file, change):
    d = json.loads(graph_file.read_text())
    change(d)
    return d


@pytest.mark.parametrize("name, change, message", CASES, ids=[c[0] for c in CASES])
def test_a_tampered_graph_file_is_refused_by_animate_in_time(graph_file, tiny_model, tmp_path, name, change,
                                                             message):
    d = _tampered(graph_file, change)
    bad = tmp_path / "in" / "graph.json"
    bad.parent.mkdir()
    bad.write_text(json.dumps(d))
    (tmp_path / "out").mkdir()
    before = tree_digest(tmp_path), tree_digest(tiny_model)
    r = cli("animate", tiny_model, bad, tmp_path / "out" / "track.npy", "--frames", "200", "--request", "20:wave",
            timeout=60)                         # before: a negative alpha or cost never finished
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert r.stderr.splitlines() == [f"error: {bad}: {message or _quat_message(d)}"], r.stderr
    assert (tree_digest(tmp_path), tree_digest(tiny_model)) == before


@pytest.mark.parametrize("name, change, message", CASES, ids=[c[0] for c in CASES])
def test_a_tampered_graph_is_refused_in_its_id_property_form_too(graph_file, name, change, message):
    d = _tampered(graph_file, change)
    with pytest.raises(Deep4DError) as e:
        mg.MotionGraph.from_dict(copy.deepcopy(d), where="deep4d_graph")
    assert str(e.value) == f"deep4d_graph: {message or _quat_message(d)}"


@pytest.mark.parametrize("key, value, message", [
    ("alpha", math.inf, "settings.alpha must be a positive finite number, got inf"),
    ("alpha", math.nan, "settings.alpha must be a positive finite number, got nan"),
    ("theta", math.nan, "settings.theta must be a number from 0 to 1, got nan"),
])
def test_non_finite_settings_in_the_id_property_form_are_refused(graph_file, key, value, message):
    """JSON files cannot hold them (read_json refuses NaN and Infinity); an ID property can."""
    d = _tampered(graph_file, lambda d: d["settings"].update({key: value}))
    with pytest.raises(Deep4DError) as e:
        mg.MotionGraph.from_dict(d, where="deep4d_graph")
    assert str(e.value) == f"deep4d_graph: {message}"


def test_the_planner_refuses_a_graph_made_in_code_with_a_negative_alpha(graph_file):
    from deep4d_addon.motiongraph import plan
    g = mg.read_graph(graph_file)
    g.settings["alpha"] = -1.0
    with pytest.raises(Deep4DError, match="^the motion graph has a negative or non-finite alpha or transition "
                                          "cost; build the motion graph again$"):
        plan.Planner(g)


def test_a_blend_saved_with_a_negative_alpha_graph_opens_and_plays_in_a_fresh_process(graph_file, tiny_capture,
                                                                                        tiny_model, tmp_path):
    """Before: ``open_mainfile`` of such a .blend never returned (a farm render would hang)."""
    bad = _tampered(graph_file, lambda d: (d["settings"].update(alpha=-0.5), _negative_costs(d)))
    bad_file = tmp_path / "bad.json"
    bad_file.write_text(json.dumps(bad))
    blend = tmp_path / "bad.blend"
    run_blender_script(f"""
        import json, bpy, addon_utils
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(tiny_capture)!r})
        obj = bpy.context.active_object
        assert bpy.ops.deep4d.load_model(directory={str(tiny_model)!r}) == {{'FINISHED'}}
        from deep4d.operators import graph_ops
        graph_ops.store_graph(obj, {str(graph_file)!r})
        from deep4d import idprops
        idprops.store(obj, "deep4d_graph", json.load(open({str(bad_file)!r})))    # tampered after the build
        obj.deep4d.playback = 'GRAPH'
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
    """, tmp=tmp_path, timeout=120)
    out = status_after_open(blend, tmp_path)
    assert "STATUS 'deep4d_graph: transition 0: its cost is -1.0, expected a finite number of at least 0'" in out, \
        out[-2000:]
