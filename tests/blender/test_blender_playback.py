"""Frame sources inside Blender: a latent track that is no captured sequence plays through the same frame
handler; the character's schema stamp and its load_post migration; damaged or newer state is reported on
the character, never raised from the handler."""
import numpy as np
import pytest

from _support import image_pixels, mesh_co, run_blender_script
from deep4d_addon.rig import quat
from deep4d_addon.model.decoding import AppearanceDecoder, ShapeDecoder
from deep4d_addon.model.modelfile import ModelFolder





def velocity(obj):
    v = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.attributes["velocity"].data.foreach_get("vector", v)
    return v.reshape(-1, 3)


def performance(model, T=30):
    """A planned performance no capture holds: 10 frames of the walk, a 10-frame blend into the wave, then
    the wave, the root sliding along X and turning a quarter turn."""
    walk, wave = model.latents("walk")[0], model.latents("wave")[0]
    k = np.arange(T)
    w = np.clip((k - 10) / 10.0, 0.0, 1.0)[:, None]
    latents = (1 - w) * walk[np.minimum(k, len(walk) - 1)] + w * wave[np.minimum(k, len(wave) - 1)]
    pos = np.stack([0.05 * k, np.zeros(T), np.zeros(T)], axis=1)
    rot = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.linspace(0.0, np.pi / 2, T))
    return latents.astype(np.float32), pos.astype(np.float32), rot.astype(np.float32)


def test_a_latent_track_that_is_no_captured_sequence_plays_through_the_frame_handler(blender, character,
                                                                                    tiny_model):
    import bpy
    obj, scene = character, bpy.context.scene
    pb = blender.deep4d_addon.playback.frames          # the engine as the add-on sees it
    model = ModelFolder.open(tiny_model)
    latents, pos, rot = performance(model)
    track = pb.LatentTrack(latents, pos, rot, pb.ModelDecoders.open(str(tiny_model)), name="performance")
    blender.sources.attach(obj, track)
    shape, tex = ShapeDecoder(model), AppearanceDecoder(model)

    def decode(z):
        return shape.decode(z).copy()           # decode() gives its reused buffer
    fps = scene.render.fps / scene.render.fps_base
    T = len(latents)
    for f in (1, 2, 3, 15, 30, 45):
        scene.frame_set(f)
        assert obj.deep4d.status == ""
        k = min(f - 1, T - 1)
        np.testing.assert_allclose(mesh_co(obj), decode(latents[k]), atol=1e-5)
        m = np.array(obj.matrix_world)
        np.testing.assert_allclose(m[:3, 3], pos[k], atol=1e-5)
        np.testing.assert_allclose(m[:3, :3], quat.to_matrix(rot[k]), atol=1e-5)
        nxt = min(k + 1, T - 1)
        np.testing.assert_allclose(velocity(obj), (decode(latents[nxt]) - decode(latents[k])) * fps, atol=1e-3)
        want = np.clip(tex.decode(latents[k]), 0, 1)
        assert np.abs(image_pixels(obj.deep4d.texture) - want).max() <= 0.5 / 255 + 1e-6
    # Between frames (motion blur steps) the root is interpolated; the character's Start Frame moves the track.
    scene.frame_set(5, subframe=0.5)
    np.testing.assert_allclose(np.array(obj.matrix_world)[:3, 3], (pos[4] + pos[5]) / 2, atol=1e-5)
    obj.deep4d.frame_start = 11
    scene.frame_set(13)
    np.testing.assert_allclose(mesh_co(obj), shape.decode(latents[2]), atol=1e-5)
    # Detached: the character plays what its settings say again (the decoded walk from its baked latents).
    blender.sources.detach(obj)
    scene.frame_set(13)
    np.testing.assert_allclose(mesh_co(obj), shape.decode(model.latents("walk")[0][2]), atol=1e-5)
    assert obj.deep4d.status == ""


def test_a_track_of_another_mesh_is_refused_when_attached(blender, character, tiny_model):
    pb = blender.deep4d_addon.playback.frames

    class Other(pb.FrameSource):
        name, frames, num_vertices = "other", 3, 12

        def shape(self, key, out):
            out[...] = 0.0
    with pytest.raises(blender.deep4d_addon.core.errors.Deep4DError, match="other: 12 vertices per frame"):
        blender.sources.attach(character, Other())


def test_the_frame_handler_looks_again_only_when_told_or_once_a_second(blender, character, tiny_model,
                                                                      monkeypatch):
    """Frames nobody changed anything for: the source is not looked at again (no signature: bake layout,
    capture stat, motion requests) and the scene's characters are not listed again; a property update, a
    second gone by, or being told that everything changed (a load, an undo) each look once."""
    import bpy
    obj, scene = character, bpy.context.scene
    handlers, sources, playstate = blender.handlers, blender.sources, blender.playstate
    clock = [100.0]
    monkeypatch.setattr(blender.deep4d_addon.playback.frames, "clock", lambda: clock[0])
    looked = []
    look = sources.ObjectSources.look
    monkeypatch.setattr(sources.ObjectSources, "look", lambda self, o: (looked.append(o.name), look(self, o))[1])
    scene.frame_set(4)                          # the clock went back: looked at once
    assert looked == [obj.name]
    listed = handlers._roster[scene.session_uid]
    shown = []
    for f in range(5, 9):
        scene.frame_set(f)
        shown.append(mesh_co(obj).copy())
    assert looked == [obj.name], "nothing was told: the frames play from the source it has"
    assert handlers._roster[scene.session_uid] is listed, "the characters were not listed again"
    np.testing.assert_allclose(shown[-1], ShapeDecoder(ModelFolder.open(tiny_model)).decode(
        ModelFolder.open(tiny_model).latents("walk")[0][7]), atol=1e-5)
    obj.deep4d.frame_start = 2                  # a property update: looked at (and shown) at once
    assert looked == [obj.name] * 2
    scene.frame_set(9)
    assert looked == [obj.name] * 2
    clock[0] += blender.deep4d_addon.playback.frames.CHECK_EVERY
    scene.frame_set(10)                         # a second later: looked at (files on disk tell nothing)
    assert looked == [obj.name] * 3
    assert handlers._roster[scene.session_uid] is not listed
    listed = handlers._roster[scene.session_uid]
    playstate.mark_all_stale()                  # what load_post, undo and a scene edit tell
    scene.frame_set(11)
    assert looked == [obj.name] * 4 and handlers._roster[scene.session_uid] is not listed
    assert obj.deep4d.status == ""


def test_characters_carry_the_schema_they_were_made_with(blender, tiny_capture, tiny_model):
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    assert obj["deep4d_schema"] == blender.character.SCHEMA_VERSION == 1
    del obj["deep4d_schema"]
    bpy.ops.deep4d.load_model(directory=str(tiny_model))
    assert obj["deep4d_schema"] == 1, "baking stamps the schema too"


def test_a_character_of_a_newer_schema_keeps_its_mesh_and_says_why(blender, character, tiny_model):
    import bpy
    obj, scene = character, bpy.context.scene
    scene.frame_set(4)
    last = mesh_co(obj).copy()
    obj["deep4d_schema"] = 99
    blender.handlers._players.clear()        # as in a fresh session
    scene.frame_set(9)
    assert "saved by a newer Deep4D (character schema 99" in obj.deep4d.status
    np.testing.assert_array_equal(mesh_co(obj), last)
    with pytest.raises(RuntimeError, match="newer Deep4D"):
        bpy.ops.deep4d.load_model(directory=str(tiny_model))
    assert not blender.character.migrate_character(obj), "a newer schema is left as it is"


def test_damaged_baked_latents_are_named_on_the_character_not_raised(blender, character):
    import bpy
    obj, scene = character, bpy.context.scene
    T = len(obj["deep4d_latents"]["walk"]) // obj["deep4d_latent_dim"]
    # A whole new table: assigning into an existing array property writes in place and keeps its length.
    positions = {name: np.array(a) for name, a in obj["deep4d_root_position"].items()}
    obj["deep4d_root_position"] = dict(positions, walk=np.zeros(3 * (T - 1), np.float32))
    obj.deep4d.bake_version += 1
    scene.frame_set(6)
    assert obj.deep4d.status == (f"deep4d_root_position['walk'] holds {3 * (T - 1)} numbers; the character's "
                                 f"sequence has {T} frames of 3, {3 * T} numbers; load the model again")
    del obj["deep4d_latent_dim"]
    scene.frame_set(7)
    assert obj.deep4d.status == "deep4d_latent_dim is missing (the character has deep4d_latents); load the model again"


@pytest.mark.slow
def test_a_character_saved_without_the_schema_stamp_loads_plays_and_is_stamped(tiny_capture, tiny_model,
                                                                               tmp_path):
    """As a .blend saved before the stamp existed: opened in a fresh process, load_post migrates it."""
    blend = tmp_path / "old.blend"
    run_blender_script(f"""
        import bpy, addon_utils
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(tiny_capture)!r})
        bpy.ops.deep4d.load_model(directory={str(tiny_model)!r})
        bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1)
        obj = bpy.context.active_object
        del obj["deep4d_schema"]
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
    """, tmp=tmp_path)
    out = run_blender_script(f"""
        import bpy, addon_utils, numpy as np
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        obj = next(o for o in bpy.context.scene.objects if o.deep4d.is_character)
        assert obj.get("deep4d_schema") == 1, obj.get("deep4d_schema")
        def co():
            a = np.empty(len(obj.data.vertices) * 3, np.float32)
            obj.data.vertices.foreach_get("co", a)
            return a
        scene = bpy.context.scene
        scene.frame_set(1); a = co()
        scene.frame_set(20); b = co()
        assert obj.deep4d.status == "", obj.deep4d.status
        assert np.abs(a - b).max() > 0.01, "the mesh did not change between frames"
        print("PLAYED", obj.deep4d.playback)
    """, tmp=tmp_path)
    assert "brought up to character schema 1" in out
    assert "PLAYED MODEL" in out
