"""File > Export > Deep4D Performance in Blender: whatever the character plays (a captured sequence, a
motion-graph performance, a mocap drive), the export holds the vertices the viewer shows at every frame of the
scene's range, read back by Blender's Alembic importer within 1e-5 m; refusals are one line and the scene's
frame is restored."""
import numpy as np
import pytest

from _support import import_bvh
from test_export import TOL, model, reimported  # noqa: F401  (the module's model fixture, shared)

pytestmark = pytest.mark.slow


@pytest.fixture
def char(blender, tiny_capture, model):  # noqa: F811
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    assert bpy.ops.deep4d.load_model(directory=str(model)) == {'FINISHED'}
    assert bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1) == {'FINISHED'}
    return obj


def shown(obj, frames):
    """The world vertices the viewer shows at each scene frame."""
    import bpy
    out = []
    for f in frames:
        bpy.context.scene.frame_set(f)
        ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        co = np.empty(len(ev.data.vertices) * 3, np.float32)
        ev.data.vertices.foreach_get("co", co)
        m = np.array(ev.matrix_world)
        out.append(co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3])
    return np.array(out, np.float32)


def _export_and_compare(obj, tmp_path, name, frames=(1, 12)):
    import bpy
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = frames
    scene.frame_set(7)
    expected = shown(obj, range(frames[0], frames[1] + 1))
    scene.frame_set(7)
    out = tmp_path / f"{name}.abc"
    assert bpy.ops.deep4d.export_cache(filepath=str(out)) == {'FINISHED'}
    assert scene.frame_current == 7
    co, vel, _ = reimported(out, scene.render.fps / scene.render.fps_base, tmp_path, len(expected),
                            start=frames[0])
    err = float(np.abs(co - expected).max())
    assert err <= TOL, f"{name}: max |delta| {err:.2e} m"
    print(f"operator {name}: max |delta| {err:.2e} m")
    return out


def test_the_operator_exports_the_captured_sequence_as_shown(char, tmp_path):
    out = _export_and_compare(char, tmp_path, "captured")
    assert len(list((tmp_path / "captured_texture").glob("*.png"))) == 12 and b".velocities" in out.read_bytes()


def test_the_operator_exports_a_motion_graph_performance(blender, char, model, tmp_path):  # noqa: F811
    import bpy
    from _support import cli
    graph = tmp_path / "graph.json"
    assert cli("graph", model, graph, timeout=300).returncode == 0
    import importlib
    g = importlib.import_module(f"{blender.__name__}.deep4d_addon.motiongraph.graph").read_graph(str(graph))
    char["deep4d_graph"] = g.to_dict()
    char.deep4d.graph_version += 1
    char.deep4d.playback = 'GRAPH'
    assert bpy.ops.deep4d.add_motion_request(frame=5, motion="wave") == {'FINISHED'}
    _export_and_compare(char, tmp_path, "planned", frames=(1, 15))


def test_the_operator_exports_a_baked_mocap_drive(char, tiny_capture, tmp_path):
    import bpy
    import_bvh(tiny_capture / "bvh" / "wave.bvh", "WaveMocap")
    bpy.context.view_layer.objects.active = char
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap") == {'FINISHED'}
    _export_and_compare(char, tmp_path, "mocap")


def test_the_operator_refuses_an_existing_file_and_a_path_in_the_model_folder(char, model, tmp_path):  # noqa: F811
    import bpy
    out = tmp_path / "mine.abc"
    out.write_bytes(b"mine")
    with pytest.raises(RuntimeError, match="tick Replace Existing"):
        bpy.ops.deep4d.export_cache(filepath=str(out))
    assert out.read_bytes() == b"mine"
    with pytest.raises(RuntimeError, match="may not be written inside"):
        bpy.ops.deep4d.export_cache(filepath=str(model / "x.abc"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.abc"]


def test_the_operator_exports_a_live_mocap_drive(char, tiny_capture, tmp_path):
    import bpy
    import_bvh(tiny_capture / "bvh" / "walk.bvh", "WalkMocap")
    bpy.context.view_layer.objects.active = char
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", live=True) == {'FINISHED'}
    _export_and_compare(char, tmp_path, "live", frames=(1, 8))
