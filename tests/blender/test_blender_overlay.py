"""The Error Overlay and the statistics line inside Blender (issue 26): the decoded sequence's vertices
coloured by their distance from the captured frame in the colour attribute ``deep4d_error``, shown in Solid
(Attribute) and Material Preview (mixed over the base colour) and all of it taken back when turned off;
neutral colours and the panel's reason where a frame has no captured counterpart; the panel's decode times,
cache hits and level of detail after frames were played."""
import numpy as np
import pytest

from _support import FakeLayout, activate, import_bvh
from deep4d_addon.io.capture import Capture
from deep4d_addon.model.decoding import ShapeDecoder, to_world
from deep4d_addon.model.modelfile import ModelFolder
from deep4d_addon.playback import overlay as engine

pytestmark = pytest.mark.slow


def colours(obj):
    attr = obj.data.color_attributes["deep4d_error"]
    c = np.empty(len(obj.data.vertices) * 4, np.float32)
    attr.data.foreach_get("color", c)
    return c.reshape(-1, 4)


def shadings(blender):
    return [sh.color_type for _, sh in blender.overlay.view3d_shadings()]


def panel_labels():
    import bpy
    return FakeLayout().draw_panel(bpy.types.DEEP4D_PT_character, bpy.context).labels()


def base_colour_feed(obj):
    mat = obj.material_slots[0].material
    bsdf = next(n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    return [link.from_node.name for link in bsdf.inputs["Base Color"].links]


def expected_errors(tiny_model, tiny_capture, sequence, k):
    model = ModelFolder.open(tiny_model)
    mu, pos, rot = model.latents(sequence)
    decoded = to_world(ShapeDecoder(model).decode(mu[k]).copy(), pos[k], rot[k])
    captured = np.asarray(Capture.open(tiny_capture).vertices(sequence)[k])
    return np.linalg.norm(decoded.astype(np.float64) - captured, axis=1)


def test_the_overlay_colours_the_decoded_frame_by_its_distance_from_the_capture_and_goes_away_when_off(
        blender, character, tiny_model, tiny_capture):
    import bpy
    obj, scene, mesh = character, bpy.context.scene, character.data
    scene.frame_set(3)
    before = shadings(blender)
    assert 'VERTEX' not in before and 'TEXTURE' in before       # the Texture Paint screen's view
    assert base_colour_feed(obj) == ["Deep4D Texture"]
    obj.deep4d.error_overlay_mm = 10.0
    obj.deep4d.error_overlay = True
    assert shadings(blender) == ['VERTEX'] * len(before)
    attrs = mesh.color_attributes
    attr = attrs["deep4d_error"]
    assert (attr.domain, attr.data_type) == ('POINT', 'FLOAT_COLOR')
    assert attrs.active_color_name == "deep4d_error" and attrs[attrs.render_color_index].name == "deep4d_error"
    assert base_colour_feed(obj) == ["Deep4D Error Mix"]
    for f in (3, 4, 9, 17):
        scene.frame_set(f)
        want = expected_errors(tiny_model, tiny_capture, "walk", f - 1)
        player = blender.handlers.existing_player(obj)
        np.testing.assert_allclose(player.overlay.buffers.errors, want, atol=2e-5)
        level = np.clip(np.rint(want * (engine.LEVELS - 1) / 0.010), 0, engine.LEVELS - 1).astype(int)
        np.testing.assert_allclose(colours(obj), engine.colour_table()[level], atol=1e-6)
        assert obj.deep4d.status == ""
    assert want.max() > 0.0005, "a trained model is not exact: some error shows"
    assert f"Error: mean {want.mean() * 1000:.1f} mm, max {want.max() * 1000:.1f} mm (red: 10 mm)" in panel_labels()
    obj.deep4d.error_overlay_mm = 20.0                          # the scale: the same frame coloured again
    level = np.clip(np.rint(want * (engine.LEVELS - 1) / 0.020), 0, engine.LEVELS - 1).astype(int)
    np.testing.assert_allclose(colours(obj), engine.colour_table()[level], atol=1e-6)
    obj.deep4d.error_overlay = False
    assert shadings(blender) == before
    assert mesh.color_attributes.get("deep4d_error") is None
    assert base_colour_feed(obj) == ["Deep4D Texture"]
    names = [n.name for n in obj.material_slots[0].material.node_tree.nodes]
    assert "Deep4D Error Mix" not in names and "Deep4D Error" not in names
    assert not any("Error:" in line for line in panel_labels())


def test_the_overlay_costs_nothing_while_off(blender, character, monkeypatch):
    import bpy
    calls = []
    apply = blender.overlay.Overlay.apply
    monkeypatch.setattr(blender.overlay.Overlay, "apply", lambda self, *a, **k: (calls.append(1), apply(self, *a, **k)))
    for f in range(2, 8):
        bpy.context.scene.frame_set(f)
    assert calls == []
    character.deep4d.error_overlay = True
    bpy.context.scene.frame_set(8)
    assert calls


def neutral(obj):
    c = colours(obj)
    return bool(np.all(c == np.float32(engine.NEUTRAL)))


def overlay_line(labels):
    return labels[2]        # after the sequences and the pose input lines: the overlay's line


def test_frames_without_a_captured_counterpart_are_neutral_and_the_panel_says_why(
        blender, character, tiny_capture, tiny_graph, capsys):
    import bpy
    obj, scene, s = character, bpy.context.scene, character.deep4d
    s.error_overlay = True
    scene.frame_set(5)
    assert not neutral(obj) and overlay_line(panel_labels()).startswith("Error: mean")
    n = s.sequences["walk"].frames
    scene.frame_set(n)
    assert not neutral(obj)
    scene.frame_set(n + 1)                                      # past the walk: its last frame held
    assert neutral(obj)
    assert overlay_line(panel_labels()) == f"frame {n + 1} is outside the captured sequence (frames 1-{n})"
    scene.frame_set(5)
    assert not neutral(obj)
    s.playback = 'CAPTURE'
    assert neutral(obj) and overlay_line(panel_labels()).startswith("Captured Frames play the capture itself")
    s.playback = 'MODEL'
    s.capture_dir = str(tiny_capture) + "_missing"              # the textures are the model's: it still plays
    scene.frame_set(6)
    assert s.status == "" and neutral(obj)
    assert overlay_line(panel_labels()).startswith("no captured frame to compare with: capture folder not found")
    s.capture_dir = str(tiny_capture)
    scene.frame_set(7)
    assert not neutral(obj)
    import importlib
    g = importlib.import_module(blender.__name__ + ".deep4d_addon.motiongraph.graph").read_graph(str(tiny_graph))
    obj["deep4d_graph"] = g.to_dict()
    s.graph_version += 1
    s.playback = 'GRAPH'
    for f in (8, 9, 10):
        scene.frame_set(f)
    assert s.status == "" and neutral(obj)
    assert overlay_line(panel_labels()) == "a motion graph performance has no captured frames to compare with"
    import_bvh(tiny_capture / "bvh" / "walk.bvh", "WalkMocap")
    activate(obj)
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", preset='CANONICAL') == {'FINISHED'}
    assert s.playback == 'MOCAP'
    for f in (11, 12):
        scene.frame_set(f)
    assert s.status == "" and neutral(obj)
    assert overlay_line(panel_labels()) == "a mocap drive has no captured frames to compare with"
    printed = capsys.readouterr().out
    assert "compare" not in printed, "the reasons are the panel's, not the console's"


def test_the_statistics_line_shows_decode_times_cache_hits_and_the_level_of_detail(blender, character):
    import bpy
    for f in range(1, 20):
        bpy.context.scene.frame_set(f)
    labels = panel_labels()
    decode = next(line for line in labels if line.startswith("Decode:"))
    assert "shape " in decode and "texture " in decode and "(mean of 8 frames)" in decode
    detail = next(line for line in labels if line.startswith("Cache "))
    lod = blender.handlers.existing_player(character).stats.lod
    assert lod == character.deep4d.texture.size[0]              # background mode: the render size, full
    assert f"texture {lod}\u00b2" in detail and f"{len(character.data.vertices):,} vertices" in detail
    hits, lookups = (int(v) for v in detail.split()[1].split("/"))
    assert 0 < hits <= lookups, "textures decoded ahead while playing forward are cache hits"


def test_an_undo_that_brings_the_overlay_back_or_takes_it_away_sets_the_solid_colour_to_match(blender, character):
    """An undo gives back the property (its update is not called) but not the 3D views: the handler's
    undo_post puts the Solid colour in line."""
    before = shadings(blender)
    character.deep4d.error_overlay = True
    character.deep4d.property_unset("error_overlay")       # what an undo of turning it on leaves
    blender.handlers.on_undo_redo()
    assert shadings(blender) == before
    character.deep4d["error_overlay"] = True                # ... and a redo
    blender.handlers.on_undo_redo()
    assert shadings(blender) == ['VERTEX'] * len(before)
