"""The add-on inside Blender (bpy module, headless): registration, the character, the frame handler."""
import numpy as np
import pytest

from deep4d_addon.io import pngio, objio
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.importers import import_mesh_folder

T = 6


@pytest.fixture
def small_capture(tmp_path):
    """A textured capture of a deforming grid, 6 frames, landmarks as pose input."""
    src = tmp_path / "wave"
    src.mkdir()
    n = 5
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    verts = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    faces = np.array([[r * n + c, r * n + c + 1, (r + 1) * n + c + 1] for r in range(n - 1) for c in range(n - 1)]
                     + [[r * n + c, (r + 1) * n + c + 1, (r + 1) * n + c] for r in range(n - 1) for c in range(n - 1)],
                     dtype=np.int32)
    uv = verts[faces][:, :, :2].astype(np.float32)
    for t in range(T):
        v = verts.copy()
        v[:, 2] = 0.2 * np.sin(3 * v[:, 0] + t)
        objio.write_obj(src / f"f{t:03d}.obj", v, faces, uv)
        tex = np.zeros((8, 8, 3), np.uint8)
        tex[:, :, 0] = 30 * t
        tex[0, :, 1] = 255          # top row green: checks the vertical flip into Blender's image
        pngio.write_png(src / f"f{t:03d}.png", tex)
    import_mesh_folder(src, tmp_path / "cap", landmarks=5)
    return tmp_path / "cap"


def _mesh_co(obj):
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def test_operators_panels_and_preferences_register(blender):
    import bpy
    for op in ("import_capture", "import_mesh_folder", "import_scene_sequence", "synthesize_capture", "cancel_job",
               "train", "load_model", "play_sequence"):
        assert hasattr(bpy.ops.deep4d, op), op
        assert bpy.ops.deep4d.__getattr__(op).idname() == f"DEEP4D_OT_{op}"
    assert hasattr(bpy.types, "DEEP4D_PT_main") and bpy.types.DEEP4D_PT_main.bl_category == "Deep4D"
    assert bpy.types.DEEP4D_PT_main.bl_space_type == 'VIEW_3D'
    prefs = bpy.context.preferences.addons["deep4d"].preferences
    assert hasattr(prefs, "training_python")
    # The running Python has torch here, so it is the default training interpreter.
    import sys
    assert blender.preferences.training_python(bpy.context) == sys.executable
    prefs.training_python = "/opt/python-with-torch/bin/python"
    assert blender.preferences.training_python(bpy.context) == "/opt/python-with-torch/bin/python"


def test_import_capture_builds_the_active_character(blender, small_capture):
    import bpy
    assert bpy.ops.deep4d.import_capture(directory=str(small_capture)) == {'FINISHED'}
    obj = bpy.context.active_object
    s = obj.deep4d
    cap = Capture.open(small_capture)
    assert s.is_character and obj.type == 'MESH'
    assert [q.name for q in s.sequences] == ["wave"] and s.sequences[0].frames == T
    assert len(obj.data.vertices) == cap.num_vertices and len(obj.data.polygons) == len(cap.faces)
    assert obj.data.uv_layers.active is not None
    assert s.texture is not None and tuple(s.texture.size) == (8, 8)
    node = obj.active_material.node_tree.nodes["Deep4D Texture"]
    assert node.image == s.texture
    assert bpy.context.scene.render.use_lock_interface


def test_frame_handler_plays_the_captured_sequence(blender, small_capture):
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(small_capture))
    obj = bpy.context.active_object
    obj.deep4d.frame_start = 10
    cap = Capture.open(small_capture)
    scene = bpy.context.scene
    for k in (0, 3, 5):
        scene.frame_set(10 + k)
        np.testing.assert_allclose(_mesh_co(obj), cap.vertices("wave")[k], atol=1e-6)
        px = np.array(obj.deep4d.texture.pixels[:]).reshape(8, 8, 4)
        assert px[0, 0, 0] == pytest.approx(30 * k / 255, abs=1e-3)
        assert px[7, 0, 1] == pytest.approx(1.0) and px[0, 0, 1] == pytest.approx(0.0)  # top row at the top
    # Cycles motion blur reads a point velocity (metres per second) from the next frame's shape.
    scene.frame_set(10 + 2)
    vel = np.empty(cap.num_vertices * 3, np.float32)
    attr = obj.data.attributes["velocity"]
    assert attr.domain == 'POINT' and attr.data_type == 'FLOAT_VECTOR'
    attr.data.foreach_get("vector", vel)
    fps = scene.render.fps / scene.render.fps_base
    np.testing.assert_allclose(vel.reshape(-1, 3), (cap.vertices("wave")[3] - cap.vertices("wave")[2]) * fps,
                               atol=1e-4)
    scene.frame_set(100)   # past the end: holds the last frame
    np.testing.assert_allclose(_mesh_co(obj), cap.vertices("wave")[T - 1], atol=1e-6)
    assert obj.deep4d.status == ""


def test_missing_capture_keeps_the_last_mesh_and_says_why(blender, small_capture, tmp_path):
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(small_capture))
    obj = bpy.context.active_object
    scene = bpy.context.scene
    scene.frame_set(obj.deep4d.frame_start + 2)
    last = _mesh_co(obj).copy()
    moved = tmp_path / "moved"
    small_capture.rename(moved)
    blender.handlers._players.clear()
    scene.frame_set(obj.deep4d.frame_start + 4)
    np.testing.assert_array_equal(_mesh_co(obj), last)
    assert "capture folder not found" in obj.deep4d.status
    moved.rename(small_capture)
    scene.frame_set(obj.deep4d.frame_start + 4)
    assert obj.deep4d.status == ""


def test_failed_import_leaves_the_scene_untouched(blender, tmp_path):
    import bpy
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "capture.json").write_text('{"format": "deep4d-capture", "version": 99}')
    counts = (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.images), len(bpy.data.materials))
    with pytest.raises(RuntimeError, match="schema version 99 is newer"):
        bpy.ops.deep4d.import_capture(directory=str(tmp_path / "bad"))
    with pytest.raises(RuntimeError, match="capture folder not found"):
        bpy.ops.deep4d.import_capture(directory=str(tmp_path / "nothing"))
    assert counts == (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.images), len(bpy.data.materials))


def test_mesh_folder_operator_runs_the_cli_and_loads_the_character(blender, small_capture, tmp_path):
    import bpy
    src = tmp_path / "wave"        # the small_capture fixture's source folder
    out = tmp_path / "from_op"
    # Background mode: the job runs to the end in a child process and the character is loaded.
    assert bpy.app.background
    r = bpy.ops.deep4d.import_mesh_folder(directory=str(src), capture_dir=str(out), sequence_name="w2")
    assert r == {'FINISHED'}
    assert Capture.open(out).sequence_names == ["w2"]
    assert bpy.context.active_object.deep4d.sequences[0].name == "w2"
    with pytest.raises(RuntimeError, match="already exists"):
        bpy.ops.deep4d.import_mesh_folder(directory=str(src), capture_dir=str(out), sequence_name="w2",
                                          append=True)


def test_save_makes_the_capture_path_relative_and_reload_replays(blender, small_capture, tmp_path):
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(small_capture))
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    obj = bpy.context.active_object
    assert obj.deep4d.capture_dir.startswith("//")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    import addon_utils
    addon_utils.enable("deep4d", default_set=True)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    obj = next(o for o in bpy.context.scene.objects if o.deep4d.is_character)
    bpy.context.scene.frame_set(obj.deep4d.frame_start + 3)
    np.testing.assert_allclose(_mesh_co(obj), Capture.open(small_capture).vertices("wave")[3], atol=1e-6)


def test_disable_enable_round_trip_is_clean(blender):
    import bpy
    import addon_utils
    addon_utils.disable("deep4d", default_set=True)
    assert not hasattr(bpy.types, "DEEP4D_PT_main")
    assert not hasattr(bpy.types.Object, "deep4d")
    assert not any(getattr(h, "__module__", "").startswith("deep4d") for h in bpy.app.handlers.frame_change_pre)
    addon_utils.enable("deep4d", default_set=True)
    assert hasattr(bpy.types, "DEEP4D_PT_main") and hasattr(bpy.ops.deep4d, "import_capture")
    assert sum(getattr(h, "__module__", "").startswith("deep4d") for h in bpy.app.handlers.frame_change_pre) == 1
