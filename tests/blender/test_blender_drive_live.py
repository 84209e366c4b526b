"""The live mocap drive inside Blender (issue 11 item 1): the handler evaluates the armature through the
depsgraph each frame (``frame_change_post``), retargets and encodes its pose and shows the decoded mesh; the
same frames as the bake once the frames before are known; pose edits show at once; Stay Near Captured pulls
the latent; renders (a fresh process, as on a farm) show the live frames."""
import numpy as np
import pytest

from _support import FakeLayout, activate, image_pixels, import_bvh, mesh_co, run_blender_script



@pytest.fixture
def wave(character, tiny_capture):
    arm = import_bvh(tiny_capture / "bvh" / "wave.bvh", "WaveMocap")
    activate(character)
    return arm


def play(scene, frames):
    """Scene frames in order, each one's (root translation, local mesh) as the character shows it."""
    out = []
    for f in frames:
        scene.frame_set(f)
        obj = next(o for o in scene.objects if o.deep4d.is_character)
        assert obj.deep4d.status == "", obj.deep4d.status
        out.append((np.array(obj.matrix_world)[:3, 3].copy(), mesh_co(obj).copy()))
    return out


def test_live_frames_are_the_bakes_once_the_frames_before_are_known(blender, wave, character):
    import bpy
    obj, scene, s = character, bpy.context.scene, character.deep4d
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap", preset='CANONICAL') == {'FINISHED'}
    assert not s.mocap_live
    frames = list(range(1, 41))
    baked = play(scene, frames)
    bake_before = np.array(obj["deep4d_mocap_latents"])
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap", preset='CANONICAL', live=True) == {'FINISHED'}
    assert s.mocap_live and s.playback == 'MOCAP' and s.mocap_preset == 'CANONICAL'
    np.testing.assert_array_equal(np.array(obj["deep4d_mocap_latents"]), bake_before)   # the bake is kept
    live = play(scene, frames)
    player = blender.handlers.existing_player(obj)
    assert player.source.history == player.source.drive.lag > 0     # played forward: the whole window known
    for k in range(1, len(frames)):            # frame 1 has no frames before it live (the bake looks ahead)
        np.testing.assert_allclose(live[k][0], baked[k][0], atol=1e-4)
        np.testing.assert_allclose(live[k][1], baked[k][1], atol=2e-3)
    # The frame's distance from the captured poses is what the panel shows.
    assert player.source.distance is not None and player.source.distance >= 0
    # The texture is the appearance decoder's for the code shown (decoded on the worker as the code was set).
    src = player.source
    want = src.decoders.appearance.decode(src.latents[0], lod=max(src.lods))
    got = image_pixels(obj.deep4d.texture)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, np.clip(want, 0, 1), atol=0.51 / 255)      # an 8-bit Image
    # The panel shows it live, with this frame's distance.
    labels = FakeLayout().draw_panel(bpy.types.DEEP4D_PT_character, bpy.context).labels()
    assert any(t.startswith("Live: the armature is evaluated each frame") for t in labels), labels
    assert any(t.startswith("This frame: ") and "from the nearest captured pose" in t for t in labels), labels
    # Live off: the bake plays again.
    s.mocap_live = False
    again = play(scene, [20])
    np.testing.assert_allclose(again[0][1], baked[19][1], atol=1e-6)


def test_a_pose_edit_shows_at_once_and_a_jump_does_not_invent_motion(blender, wave, character):
    import bpy
    obj, scene = character, bpy.context.scene
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap", live=True) == {'FINISHED'}
    scene.frame_set(15)
    player = blender.handlers.existing_player(obj)
    assert player.source.history == 0               # nothing known before a jump: no velocity invented
    before = mesh_co(obj).copy()
    arm = bpy.data.objects["WaveMocap"]
    bone = next(b for b in arm.pose.bones if b.name.endswith("LeftArm"))
    bone.rotation_mode = 'XYZ'
    bone.rotation_euler = (bone.rotation_euler[0] + 1.2, bone.rotation_euler[1], bone.rotation_euler[2])
    bpy.context.view_layer.update()                 # what a pose edit in the viewport does
    after = mesh_co(obj)
    assert np.abs(after - before).max() > 0.05, "the character follows the edited pose"
    assert obj.deep4d.status == ""


def test_stay_near_captured_pulls_the_latent(blender, wave, character):
    import bpy
    obj, scene, s = character, bpy.context.scene, character.deep4d
    for live in (False, True):
        assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap", live=live) == {'FINISHED'}
        s.mocap_learnt_space = 0.0
        scene.frame_set(25)
        free = mesh_co(obj).copy()
        s.mocap_learnt_space = 1.0
        scene.frame_set(25)
        pulled = mesh_co(obj).copy()
        assert obj.deep4d.status == ""
        assert np.abs(pulled - free).max() > 1e-4, live
        s.mocap_learnt_space = 0.0
        scene.frame_set(25)
        np.testing.assert_allclose(mesh_co(obj), free, atol=1e-6)


def test_live_refusals_leave_the_drive_as_it_was(blender, wave, character):
    import bpy
    s = character.deep4d
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap") == {'FINISHED'}
    version = s.mocap_version
    with pytest.raises(RuntimeError, match="no frame offset"):
        bpy.ops.deep4d.drive_from_armature(armature="WaveMocap", live=True, frame_offset=3)
    assert s.mocap_version == version and not s.mocap_live
    # The armature deleted under a live drive: the status says so, nothing raises.
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap", live=True) == {'FINISHED'}
    bpy.data.objects.remove(bpy.data.objects["WaveMocap"])
    bpy.context.scene.frame_set(9)
    assert "'WaveMocap' is not in this file" in s.status, s.status


def test_a_headless_render_shows_the_live_frames(blender, wave, character, tmp_path):
    """``blender -b file.blend -a`` in a fresh process: every rendered frame's mesh is the live frame's."""
    import bpy
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap", live=True) == {'FINISHED'}
    blend = tmp_path / "live.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    out = run_blender_script(f"""
        import bpy, addon_utils, numpy as np
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        scene = bpy.context.scene
        obj = next(o for o in scene.objects if o.deep4d.is_character)
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
        scene.collection.objects.link(cam)
        cam.location = (0, -6, 1)
        cam.rotation_euler = (1.5708, 0, 0)
        scene.camera = cam
        seen = {{}}
        def rendered(scene, *args):            # the mesh Deep4D wrote for the frame just rendered
            co = np.empty(len(obj.data.vertices) * 3, np.float32)
            obj.data.attributes["position"].data.foreach_get("vector", co)
            seen[scene.frame_current] = co.reshape(-1, 3)[:50, 2]
        bpy.app.handlers.render_post.append(rendered)
        scene.render.engine = 'CYCLES'
        scene.cycles.samples = 1
        scene.render.resolution_x = scene.render.resolution_y = 16
        scene.frame_start, scene.frame_end = 5, 7
        scene.render.filepath = {str(tmp_path / "r_")!r}
        bpy.ops.render.render(animation=True)
        for f, v in sorted(seen.items()):
            print("FRAME", f, " ".join(f"{{x:.5f}}" for x in v))
        print("STATUS", repr(obj.deep4d.status))
    """, tmp=tmp_path)
    assert "STATUS ''" in out, out[-3000:]
    rendered = {int(l.split()[1]): np.array([float(x) for x in l.split()[2:]]) for l in out.splitlines()
                if l.startswith("FRAME ")}
    assert sorted(rendered) == [5, 6, 7], out[-2000:]
    scene = bpy.context.scene
    scene.frame_set(2)                              # away, then the same frames in the same order as the render
    want = {}
    for f in (5, 6, 7):
        scene.frame_set(f)
        want[f] = mesh_co(character)[:50, 2].copy()
    assert np.abs(rendered[6] - rendered[5]).max() > 1e-4, "the frames differ: the render is not frozen"
    for f in (5, 6, 7):
        np.testing.assert_allclose(rendered[f], want[f], atol=2e-3)


def test_a_bake_is_not_played_through_another_model(blender, wave, character, tiny_shape_cli):
    """The bake records its model: pointed at another model (same code size), the character says so instead
    of decoding the old codes through it."""
    import bpy
    s = character.deep4d
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap") == {'FINISHED'}
    assert len(s.mocap_model_digest) > 8
    own = s.model_dir
    s.model_dir = str(tiny_shape_cli[0])
    bpy.context.scene.frame_set(12)
    assert "encoded with another model" in s.status, s.status
    s.model_dir = own
    bpy.context.scene.frame_set(13)
    assert s.status == ""


def test_live_in_place_keeps_the_bakes_spot(blender, wave, character):
    """In place, the live root stands where the in-place bake's does (the spot found when the drive was set
    up, not by stepping the scene from inside a frame change)."""
    import bpy
    obj, scene, s = character, bpy.context.scene, character.deep4d
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap", in_place=True) == {'FINISHED'}
    baked = play(scene, [1, 12, 30])
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap", in_place=True, live=True) == {'FINISHED'}
    assert s.mocap_in_place and tuple(s.mocap_origin) != (0.0, 0.0)
    blender.handlers.player_for(obj).sources.drop_source()
    scene.frame_set(20)                      # the source is built here, inside the frame change
    assert s.status == "", s.status
    live = play(scene, [1, 12, 30])
    for (b, _), (l, _) in zip(baked, live):
        np.testing.assert_allclose(l[:2], b[:2], atol=1e-4)
