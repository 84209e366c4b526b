"""Motion graphs inside Blender: the graph stored on the character, the motion requests (operators and their
errors), the planned performance played by the frame handler, and the farm path (a saved .blend reopened,
rendered headless, the same pixels in two fresh processes)."""
import numpy as np
import pytest

from _support import FakeLayout, cli, events, render_blend_in_fresh_process, run_blender_script


WAVE_AT = 10            # the scene frame of the request in the transition tests (the character starts at 1)


def mesh_co(obj):
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.attributes["position"].data.foreach_get("vector", co)
    return co.reshape(-1, 3)


def requests_of(obj):
    return [(r.frame, r.motion) for r in obj.deep4d.motion_requests]


@pytest.fixture(scope="session")
def tiny_graph(tiny_model, tmp_path_factory):
    """The tiny model's motion graph built once by the CLI: (its JSON file, the result event)."""
    out = tmp_path_factory.mktemp("tiny_graph") / "graph.json"
    r = cli("graph", tiny_model, out, "--json-progress")
    assert r.returncode == 0, r.stderr
    result = [e for e in events(r.stdout) if e.get("event") == "result"]
    assert out.is_file() and result, r.stdout[-2000:]
    return out, result[-1]


def store_graph(blender, obj, path):
    """What the build operator stores, from a graph file built once for the session."""
    g = blender.deep4d_addon.motiongraph.graph.read_graph(str(path))
    obj["deep4d_graph"] = g.to_dict()
    obj.deep4d.graph_version += 1
    obj.deep4d.playback = 'GRAPH'
    return g


# -- the requests list -----------------------------------------------------------------------------------
def test_motion_requests_are_listed_sorted_and_bad_ones_refused_with_the_list_intact(blender, tiny_capture,
                                                                                    capsys):
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    ops = bpy.ops.deep4d
    # Without a graph yet, a request may name any of the character's sequences.
    assert ops.add_motion_request(frame=30, motion="wave") == {'FINISHED'}
    assert ops.add_motion_request(frame=12, motion="walk") == {'FINISHED'}
    assert ops.add_motion_request(frame=50, motion="walk") == {'FINISHED'}
    want = [(12, "walk"), (30, "wave"), (50, "walk")]
    assert requests_of(obj) == want, "kept sorted by frame"
    with pytest.raises(RuntimeError, match=r"'run' is not one of .*sequences: walk, wave"):
        ops.add_motion_request(frame=40, motion="run")
    with pytest.raises(RuntimeError, match=r"already has a request at frame 30 \(wave\); remove it first"):
        ops.add_motion_request(frame=30, motion="walk")
    with pytest.raises(RuntimeError, match="frame 0 is before the character's Start Frame 1"):
        ops.add_motion_request(frame=0, motion="walk")
    assert requests_of(obj) == want, "a refused request leaves the list as it was"

    capsys.readouterr()
    assert ops.list_motion_requests() == {'FINISHED'}
    printed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("frame ")]
    assert printed == ["frame 12: walk", "frame 30: wave", "frame 50: walk"]

    with pytest.raises(RuntimeError, match=r"no motion request at frame 31 \(requests at: 12, 30, 50\)"):
        ops.remove_motion_request(frame=31)
    with pytest.raises(RuntimeError, match=r"no motion request 7 \(it has 3\)"):
        ops.remove_motion_request(index=7)
    assert requests_of(obj) == want
    assert ops.remove_motion_request(frame=30) == {'FINISHED'}
    assert requests_of(obj) == [(12, "walk"), (50, "walk")]
    assert ops.remove_motion_request(index=0) == {'FINISHED'}
    assert requests_of(obj) == [(50, "walk")]
    assert ops.clear_motion_requests() == {'FINISHED'}
    assert requests_of(obj) == []
    # Live control needs the graph: said, nothing added.
    with pytest.raises(RuntimeError, match="has no motion graph yet: build it first"):
        ops.request_motion_now(motion="wave")
    assert requests_of(obj) == []


def test_playing_the_graph_without_one_says_so_and_keeps_the_mesh(blender, tiny_capture):
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    scene = bpy.context.scene
    scene.frame_set(3)
    last = mesh_co(obj).copy()
    obj.deep4d.playback = 'GRAPH'
    scene.frame_set(8)
    assert obj.deep4d.status == "model folder not found: (none)"
    np.testing.assert_array_equal(mesh_co(obj), last)


def test_hotkeys_request_the_graphs_motions_and_go_with_the_add_on(blender):
    import addon_utils
    import bpy
    kc = bpy.context.window_manager.keyconfigs.addon
    if kc is None:
        pytest.skip("no add-on key configuration here")

    def ours():
        km = kc.keymaps.get("3D View")
        return [] if km is None else [k for k in km.keymap_items if k.idname == "deep4d.request_motion_now"]
    items = ours()
    assert sorted((k.type, k.ctrl, k.alt, k.properties.slot) for k in items) == sorted(
        (key, True, True, i) for i, key in enumerate(
            ("ONE", "TWO", "THREE", "FOUR", "FIVE", "SIX", "SEVEN", "EIGHT", "NINE"), start=1))
    addon_utils.disable("deep4d", default_set=True)
    assert ours() == []
    addon_utils.enable("deep4d", default_set=True)
    assert len(ours()) == 9


def test_the_panel_draws_the_motion_graph_box(blender, tiny_capture):
    """The character panel's draw, on a layout that checks every property and operator it is given."""
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    obj.deep4d.model_dir = "/nonexistent/model"
    bpy.ops.deep4d.add_motion_request(frame=5, motion="wave")
    obj["deep4d_graph"] = {"sequences": [{"name": "walk"}, {"name": "wave"}], "model": {"digest": "x"},
                           "stats": {"nodes": 40, "transitions": 6, "strongly_connected": 1}}
    drawn = FakeLayout().draw_panel(bpy.types.DEEP4D_PT_character, bpy.context).drawn
    assert ("label", "40 nodes, 6 transitions, strongly connected", None) in drawn
    assert ("list", "DEEP4D_UL_motion_requests", "motion_requests") in drawn
    assert ("operator", "deep4d.request_motion_now", "2: wave") in drawn
    for name in ("graph_theta", "graph_alpha", "graph_b_min", "graph_b_max"):
        assert ("prop", name) in drawn


# -- building and playing --------------------------------------------------------------------------------
def test_build_motion_graph_in_background_mode_stores_the_graph(blender, character, tiny_model):
    import bpy
    obj = character
    prefs = bpy.context.preferences.addons["deep4d"].preferences
    prefs.training_python = "/nonexistent/python"
    with pytest.raises(RuntimeError, match="could not start /nonexistent/python"):
        bpy.ops.deep4d.build_motion_graph()
    assert "deep4d_graph" not in obj
    prefs.training_python = ""
    assert bpy.ops.deep4d.build_motion_graph() == {'FINISHED'}
    g = blender.deep4d_addon.motiongraph.graph.MotionGraph.from_dict(obj["deep4d_graph"].to_dict())
    assert sorted(g.sequence_names) == ["walk", "wave"]
    assert g.model_digest == blender.sources.model_digest(str(tiny_model))
    assert obj.deep4d.playback == 'GRAPH' and obj.deep4d.graph_version == 1
    assert obj.deep4d.graph_theta == 0.5 and abs(obj.deep4d.graph_b_min - 1 / 3) < 1e-6
    assert g.settings["theta"] == 0.5 and g.settings["b_max_s"] == 2.0
    bpy.context.scene.frame_set(5)
    assert obj.deep4d.status == ""
    # Up to date: skipped (nothing stored again); Force builds it again; a failed build keeps the graph.
    assert bpy.ops.deep4d.build_motion_graph() == {'FINISHED'}
    assert obj.deep4d.graph_version == 1
    assert bpy.ops.deep4d.build_motion_graph(force=True) == {'FINISHED'}
    assert obj.deep4d.graph_version == 2
    before = obj["deep4d_graph"].to_dict()
    prefs.training_python = "/nonexistent/python"
    with pytest.raises(RuntimeError):
        bpy.ops.deep4d.build_motion_graph(force=True)
    prefs.training_python = ""
    assert obj["deep4d_graph"].to_dict() == before


def test_a_request_for_wave_plays_the_wave_after_the_planned_transition(blender, character, tiny_model,
                                                                       tiny_graph):
    import bpy
    obj, scene = character, bpy.context.scene
    graph_path, result = tiny_graph
    g = store_graph(blender, obj, graph_path)
    for key in ("nodes", "edges", "build_seconds", "strongly_connected"):
        assert key in result, key
    plan = blender.deep4d_addon.motiongraph.plan
    tracks = blender.sources.read_baked(obj)
    frames = scene.frame_end - obj.deep4d.frame_start + 1
    walk_only = plan.performance(g, tracks, [], frames, start_motion="walk")
    perf = plan.performance(g, tracks, [plan.Request(WAVE_AT - 1, "wave")], frames, start_motion="walk")
    wave = tracks["wave"][0]
    # The first frame from which the performance plays captured wave frames as they are (after the blend).
    is_wave = np.array([bool((np.abs(wave - c).max(axis=1) < 1e-6).any()) for c in perf.codes])
    after = next(k for k in range(WAVE_AT - 1, frames) if is_wave[k:k + 5].all())
    k = after + 2
    assert not np.allclose(perf.codes[k], walk_only.codes[k]), "the request changes the performance"
    shape = blender.deep4d_addon.model.decoding.ShapeDecoder(blender.deep4d_addon.model.modelfile.ModelFolder.open(
        str(tiny_model)))
    j = int(np.argmin(np.abs(wave - perf.codes[k]).max(axis=1)))

    scene.frame_set(1 + k)
    assert obj.deep4d.status == ""
    walk_mesh = mesh_co(obj).copy()
    np.testing.assert_allclose(walk_mesh, shape.decode(walk_only.codes[k]), atol=1e-5)
    assert bpy.ops.deep4d.add_motion_request(frame=WAVE_AT, motion="wave") == {'FINISHED'}
    scene.frame_set(1 + k)
    assert obj.deep4d.status == ""
    np.testing.assert_allclose(mesh_co(obj), shape.decode(wave[j]), atol=1e-5)
    assert np.abs(mesh_co(obj) - walk_mesh).max() > 1e-3, "the mesh is the walk's"
    np.testing.assert_allclose(np.array(obj.matrix_world)[:3, 3], perf.root_position[k], atol=1e-5)
    # Before the request nothing changed; past the end the last frame holds.
    scene.frame_set(WAVE_AT - 1)
    np.testing.assert_allclose(mesh_co(obj), shape.decode(walk_only.codes[WAVE_AT - 2]), atol=1e-5)
    # A request that cannot be played is the Status, and the bake and graph stay.
    obj.deep4d.motion_requests[0].motion = "run"
    scene.frame_set(20)
    assert obj.deep4d.status.startswith("motion request at frame 10 (run): not a motion of the graph")
    obj.deep4d.motion_requests[0].motion = "wave"
    scene.frame_set(1 + k)
    assert obj.deep4d.status == ""
    np.testing.assert_allclose(mesh_co(obj), shape.decode(wave[j]), atol=1e-5)


def test_request_now_adds_a_request_at_the_next_frame_and_keeps_it(blender, character, tiny_graph):
    import bpy
    obj, scene = character, bpy.context.scene
    store_graph(blender, obj, tiny_graph[0])
    scene.frame_set(7)
    assert bpy.ops.deep4d.request_motion_now(motion="wave") == {'FINISHED'}
    assert requests_of(obj) == [(8, "wave")]
    assert bpy.ops.deep4d.request_motion_now(slot=1) == {'FINISHED'}     # pressed again within the frame
    motions = blender.sources.graph_motions(obj)
    assert requests_of(obj) == [(8, motions[0])]
    with pytest.raises(RuntimeError, match=r"the motion graph has 2 motion\(s\), no motion 3"):
        bpy.ops.deep4d.request_motion_now(slot=3)
    with pytest.raises(RuntimeError, match=r"'run' is not one of the motion graph's motions: walk, wave"):
        bpy.ops.deep4d.request_motion_now(motion="run")
    scene.frame_set(30)
    assert obj.deep4d.status == ""


def test_a_speed_needs_a_parametric_blend_and_is_listed(blender, character, tiny_graph, capsys):
    """The tiny capture's walk has no run to blend with: a speed for it is refused naming why; without a
    graph it is kept and listed with its speed."""
    import bpy
    obj = character
    assert bpy.ops.deep4d.add_motion_request(frame=20, motion="walk", speed=1.5) == {'FINISHED'}
    capsys.readouterr()
    bpy.ops.deep4d.list_motion_requests()
    assert "frame 20: walk at 1.5 m/s" in capsys.readouterr().out
    bpy.ops.deep4d.clear_motion_requests()
    store_graph(blender, obj, tiny_graph[0])
    with pytest.raises(RuntimeError, match=r"frame 20: walk at 1.5 m/s: 'walk' has no parametric blend"):
        bpy.ops.deep4d.add_motion_request(frame=20, motion="walk", speed=1.5)
    assert requests_of(obj) == []


def test_a_stale_graph_is_named_on_the_character(blender, character, tiny_graph):
    import bpy
    obj = character
    store_graph(blender, obj, tiny_graph[0])
    d = obj["deep4d_graph"].to_dict()
    d["model"]["digest"] = "0" * 32
    obj["deep4d_graph"] = d                 # a script replacing an ID property tells the handler so
    blender.sources.changed(obj)
    bpy.context.scene.frame_set(4)
    assert obj.deep4d.status.startswith("the motion graph is out of date: the model changed")
    del obj["deep4d_graph"]
    blender.sources.changed(obj)
    bpy.context.scene.frame_set(5)
    assert obj.deep4d.status.startswith(f"{obj.name} has no motion graph (deep4d_graph); build it")
    assert "deep4d_latents" in obj, "nothing baked is lost"


# -- the farm path -----------------------------------------------------------------------------------------
def _save_shot(tiny_capture, tiny_model, tiny_graph, blend, tmp_path):
    """A .blend with the character playing a graph performance (walk, then wave from frame WAVE_AT), a camera
    and Cycles at 32 x 32 with 1 sample."""
    run_blender_script(f"""
        import bpy, addon_utils
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(tiny_capture)!r})
        bpy.ops.deep4d.load_model(directory={str(tiny_model)!r})
        bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1)
        obj = bpy.context.active_object
        from deep4d.deep4d_addon.motiongraph import graph
        obj["deep4d_graph"] = graph.read_graph({str(tiny_graph)!r}).to_dict()
        obj.deep4d.graph_version += 1
        obj.deep4d.playback = 'GRAPH'
        bpy.ops.deep4d.add_motion_request(frame={WAVE_AT}, motion="wave")
        bpy.ops.deep4d.add_motion_request(frame=50, motion="walk")
        scene = bpy.context.scene
        scene.frame_start, scene.frame_end = 1, 60
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
        scene.collection.objects.link(cam); scene.camera = cam
        cam.location = (0.0, -4.0, 0.9); cam.rotation_euler = (1.5708, 0, 0)
        scene.render.engine = 'CYCLES'; scene.cycles.samples = 1; scene.cycles.use_denoising = False
        scene.cycles.device = 'CPU'
        scene.render.resolution_x = scene.render.resolution_y = 32
        world = bpy.data.worlds.new("W"); scene.world = world
        scene.render.image_settings.file_format = 'PNG'
        scene.frame_set(20)
        assert obj.deep4d.status == "", obj.deep4d.status
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
    """, tmp=tmp_path)


@pytest.mark.slow
def test_graph_and_requests_survive_a_saved_blend_and_play_in_a_fresh_process(tiny_capture, tiny_model,
                                                                             tiny_graph, tmp_path):
    blend = tmp_path / "shot.blend"
    _save_shot(tiny_capture, tiny_model, tiny_graph[0], blend, tmp_path)
    out = run_blender_script(f"""
        import bpy, addon_utils, numpy as np
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        obj = next(o for o in bpy.context.scene.objects if o.deep4d.is_character)
        from deep4d.deep4d_addon.motiongraph import graph
        g = graph.MotionGraph.from_dict(obj["deep4d_graph"].to_dict())
        want = graph.read_graph({str(tiny_graph[0])!r})
        assert g.to_dict() == want.to_dict(), "the stored graph changed"
        print("REQUESTS", [(r.frame, r.motion) for r in obj.deep4d.motion_requests])
        print("PLAYBACK", obj.deep4d.playback)
        def co():
            a = np.empty(len(obj.data.vertices) * 3, np.float32)
            obj.data.attributes["position"].data.foreach_get("vector", a)
            return a
        scene = bpy.context.scene
        scene.frame_set(5); a = co()
        scene.frame_set(30); b = co()
        assert obj.deep4d.status == "", obj.deep4d.status
        assert np.abs(a - b).max() > 0.01, "the mesh did not change between frames"
        bpy.ops.deep4d.list_motion_requests()
    """, tmp=tmp_path)
    assert f"REQUESTS [({WAVE_AT}, 'wave'), (50, 'walk')]" in out
    assert "PLAYBACK GRAPH" in out
    assert f"frame {WAVE_AT}: wave\nframe 50: walk" in out


@pytest.mark.slow
def test_headless_renders_across_a_transition_are_the_same_in_two_fresh_processes(tiny_capture, tiny_model,
                                                                                  tiny_graph, tmp_path):
    from deep4d_addon.io import pngio
    blend = tmp_path / "shot.blend"
    _save_shot(tiny_capture, tiny_model, tiny_graph[0], blend, tmp_path)
    frames = (WAVE_AT - 2, 40)          # before the request, and in the wave (after its transition)
    images = []
    for run in ("a", "b"):
        render_blend_in_fresh_process(blend, tmp=tmp_path, check=f"""
            scene = bpy.context.scene
            scene.frame_start, scene.frame_end = {frames[0]}, {frames[1]}
            scene.frame_step = {frames[1] - frames[0]}
            scene.render.filepath = {str(tmp_path / run)!r} + "/f_"
        """)
        images.append([pngio.read_png(tmp_path / run / f"f_{f:04d}.png") for f in frames])
    (a0, a1), (b0, b1) = images
    assert a0.shape[:2] == (32, 32)
    assert np.abs(a0.astype(int) - a1.astype(int)).mean() > 0.5, "the walk and the wave look the same"
    np.testing.assert_array_equal(a1, b1)
    np.testing.assert_array_equal(a0, b0)
