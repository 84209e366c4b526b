"""Driving a character from an armature inside Blender (issue 11): the tiny capture's own BVH files imported
with Blender's importer, sampled, driven through the engine and baked on the character (playback *Mocap
Drive*), the bad input refused with the bake intact, and the bake played from a saved .blend in a fresh
process."""
import numpy as np
import pytest

from _support import FakeLayout, activate, import_bvh, run_blender_script


MOCAP_KEYS = ("deep4d_mocap_latents", "deep4d_mocap_root_position", "deep4d_mocap_root_rotation",
              "deep4d_mocap_distance")


def mesh_world(obj):
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.attributes["position"].data.foreach_get("vector", co)
    m = np.array(obj.matrix_world)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def baked(obj):
    return {k: np.array(obj[k]) for k in MOCAP_KEYS if k in obj}


@pytest.fixture
def walk(character, tiny_capture):
    arm = import_bvh(tiny_capture / "bvh" / "walk.bvh", "WalkMocap")
    activate(character)
    return arm


def test_the_sampled_armature_is_the_bvh_files_motion(blender, walk, tiny_capture):
    """Forward kinematics of the sampled skeleton and motion gives the file's joints (within 1 mm)."""
    import bpy
    from deep4d_addon.io.bvh import load_bvh
    from deep4d_addon.rig.skeleton import forward_kinematics
    scene = bpy.context.scene
    scene.frame_set(7)
    drive_ops = blender.operators.drive_ops
    skel, motion = drive_ops.sample_armature(walk, scene)
    assert scene.frame_current == 7, "the scene's frame is set back"
    assert blender.handlers.on_frame_change_pre in bpy.app.handlers.frame_change_pre, "the player is back"
    file_skel, file_motion, scale = load_bvh(tiny_capture / "bvh" / "walk.bvh")
    assert scale == 1.0 and motion.num_frames == file_motion.num_frames == 40
    assert abs(motion.fps - file_motion.fps) < 1e-6
    got, _ = forward_kinematics(skel, motion)
    want, _ = forward_kinematics(file_skel, file_motion)
    cols = [skel.names.index(n) for n in file_skel.names]
    assert np.abs(got[:, cols] - want).max() < 1e-5      # 1.6e-7 m measured
    # and the armature's own bone heads, read back at one frame
    scene.frame_set(12)
    heads = np.array([tuple(walk.matrix_world @ walk.pose.bones[n].head) for n in skel.names])
    np.testing.assert_allclose(got[12 - 1], heads, atol=1e-5)


def test_driving_from_the_imported_walk_bakes_the_engines_codes_and_plays_them(blender, walk, character,
                                                                             tiny_capture, tiny_model):
    import bpy
    from deep4d_addon.mocap import drive
    obj, scene = character, bpy.context.scene
    latents_before = np.array(obj["deep4d_latents"]["walk"])
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", preset='CANONICAL') == {'FINISHED'}
    s = obj.deep4d
    assert s.playback == 'MOCAP' and s.mocap_armature == "WalkMocap" and s.mocap_version == 1
    assert s.mocap_frame_start == 1
    want = drive.drive(tiny_model, tiny_capture / "bvh" / "walk.bvh")
    got = baked(obj)
    T, C = want["codes"].shape
    assert got["deep4d_mocap_latents"].shape == (T * C,)
    np.testing.assert_allclose(got["deep4d_mocap_latents"].reshape(T, C), want["codes"], atol=1e-4)    # 1.8e-5
    np.testing.assert_allclose(got["deep4d_mocap_root_position"].reshape(T, 3), want["root_position"], atol=1e-5)
    np.testing.assert_allclose(got["deep4d_mocap_distance"], want["distance"], atol=1e-3)
    # Each frame's surface stretch is baked beside the distance, with the captured frames' own for scale, and the
    # panel reads this frame's.
    np.testing.assert_allclose(np.array(obj["deep4d_mocap_stretch"]), want["stretch"], atol=2e-3)
    captured = np.array(obj["deep4d_mocap_stretch_captured"])
    assert captured.shape == (2,) and 0 < captured[0] <= captured[1]
    scene.frame_set(5)
    now, cap = blender.panels.main.current_stretch(bpy.context, obj)
    assert now == pytest.approx(want["stretch"][4], abs=2e-3) and cap == pytest.approx(tuple(captured))
    np.testing.assert_array_equal(np.array(obj["deep4d_latents"]["walk"]), latents_before)
    # The mesh follows the root: the object sits on the BVH root, the mesh is the decoded code.
    shape = blender.deep4d_addon.model.decoding.ShapeDecoder(blender.deep4d_addon.model.modelfile.ModelFolder.open(
        str(tiny_model)))
    for k in (0, 20, T - 1):
        scene.frame_set(1 + k)
        assert s.status == "", s.status
        np.testing.assert_allclose(np.array(obj.matrix_world)[:3, 3], want["joints"][k, 0], atol=2e-3)
        co = np.empty(len(obj.data.vertices) * 3, np.float32)
        obj.data.attributes["position"].data.foreach_get("vector", co)
        np.testing.assert_allclose(co.reshape(-1, 3), shape.decode(want["codes"][k].astype(np.float32)),
                                   atol=5e-3)
    # Held past the end; an offset moves the first frame.
    scene.frame_set(T + 10)
    np.testing.assert_allclose(np.array(obj.matrix_world)[:3, 3], want["joints"][-1, 0], atol=2e-3)
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", frame_offset=5) == {'FINISHED'}
    assert s.mocap_frame_start == 6 and s.mocap_version == 2
    scene.frame_set(6 + 20)
    np.testing.assert_allclose(np.array(obj.matrix_world)[:3, 3], want["joints"][20, 0], atol=2e-3)
    # In place: the root stays over its first spot.
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", in_place=True) == {'FINISHED'}
    pos = np.array(obj["deep4d_mocap_root_position"]).reshape(-1, 3)
    assert np.abs(pos[:, :2] - pos[0, :2]).max() < 1e-5
    # Another scene rate: the action's keys are scene frames, so one code a scene frame whatever the
    # capture's rate (the engine resamples to 30 fps, the bake back to 24).
    scene.render.fps = 24
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap") == {'FINISHED'}
    assert len(obj["deep4d_mocap_root_position"]) == 40 * 3
    scene.render.fps = 30
    # The panel draws the box.
    drawn = FakeLayout().draw_panel(bpy.types.DEEP4D_PT_character, bpy.context).labels()
    assert "Armature: WalkMocap" in drawn and f"Frames 1-{T} ({T})" in drawn
    assert any(t.startswith("From the captured poses: mean ") for t in drawn), drawn


def test_the_wave_raises_the_hands_above_the_walks(blender, walk, character, tiny_capture):
    import bpy
    from deep4d_addon.io.capture import Capture
    from deep4d_addon.evaluation.matching import capture_parts
    ranges, _, _ = capture_parts(Capture.open(tiny_capture))
    hands = np.concatenate([np.arange(*r) for k, r in ranges.items() if "hand" in k.lower()])
    obj, scene = character, bpy.context.scene

    def lift():
        out = []
        for f in range(1, 41, 3):
            scene.frame_set(f)
            assert obj.deep4d.status == "", obj.deep4d.status
            co = mesh_world(obj)
            out.append(co[hands, 2].max() - co[:, 2].min())
        return max(out)
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap") == {'FINISHED'}
    walk_lift = lift()
    import_bvh(tiny_capture / "bvh" / "wave.bvh", "WaveMocap")
    activate(obj)
    assert bpy.ops.deep4d.drive_from_armature(armature="WaveMocap") == {'FINISHED'}
    assert lift() > walk_lift + 0.2


def test_bad_armatures_are_refused_and_the_bake_is_kept(blender, walk, character):
    import bpy
    obj = character
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap") == {'FINISHED'}
    before, version = baked(obj), obj.deep4d.mocap_version
    obj.deep4d.playback = 'MODEL'

    def still_there():
        after = baked(obj)
        assert sorted(after) == sorted(before)
        for k in before:
            np.testing.assert_array_equal(after[k], before[k])
        assert obj.deep4d.mocap_version == version and obj.deep4d.playback == 'MODEL'
        assert obj.deep4d.mocap_armature == "WalkMocap"
    with pytest.raises(RuntimeError, match=r"no object named 'Nobody' \(armatures here: WalkMocap\)"):
        bpy.ops.deep4d.drive_from_armature(armature="Nobody")
    still_there()
    with pytest.raises(RuntimeError, match=rf"'{obj.name}' is a mesh object, not an armature"):
        bpy.ops.deep4d.drive_from_armature(armature=obj.name)
    still_there()
    # An armature without an action.
    still = bpy.data.objects.new("Still", bpy.data.armatures.new("Still"))
    bpy.context.scene.collection.objects.link(still)
    with pytest.raises(RuntimeError, match="armature 'Still' has no action"):
        bpy.ops.deep4d.drive_from_armature(armature="Still")
    still_there()
    # Bones whose names map to nothing: the engine names the joints it could not find.
    activate(still)
    bpy.ops.object.mode_set(mode='EDIT')
    a = still.data.edit_bones.new("Foo")
    a.head, a.tail = (0, 0, 1), (0, 0, 1.2)
    b = still.data.edit_bones.new("Bar")
    b.head, b.tail, b.parent = (0, 0, 1.2), (0, 0, 1.4), a
    bpy.ops.object.mode_set(mode='OBJECT')
    still.animation_data_create()
    still.animation_data.action = walk.animation_data.action
    activate(obj)
    with pytest.raises(RuntimeError, match=r"armature 'Still'.*(no joint found for|lacks|none of its joints)"):
        bpy.ops.deep4d.drive_from_armature(armature="Still")
    still_there()
    with pytest.raises(RuntimeError, match=r"armature 'Still'.*(lacks|none of its joints has a cmu_motionbuilder)"):
        bpy.ops.deep4d.drive_from_armature(armature="Still", preset='CMU')
    still_there()


@pytest.mark.slow
def test_the_bake_plays_from_a_saved_blend_in_a_fresh_process(blender, walk, character, tiny_model, tmp_path):
    import bpy
    obj = character
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", frame_offset=2) == {'FINISHED'}
    pos = np.array(obj["deep4d_mocap_root_position"]).reshape(-1, 3)
    blend = tmp_path / "mocap.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    out = run_blender_script(f"""
        import bpy, addon_utils, numpy as np
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        obj = next(o for o in bpy.context.scene.objects if o.deep4d.is_character)
        bpy.data.objects.remove(bpy.data.objects["WalkMocap"])      # the bake plays without the armature
        scene = bpy.context.scene
        scene.frame_set(3 + 20)
        print("STATUS", repr(obj.deep4d.status))
        print("PLAYBACK", obj.deep4d.playback, obj.deep4d.mocap_armature, obj.deep4d.mocap_frame_start)
        print("ROOT", " ".join(f"{{v:.6f}}" for v in obj.matrix_world.translation))
    """, tmp=tmp_path)
    assert "STATUS ''" in out, out[-2000:]
    assert "PLAYBACK MOCAP WalkMocap 3" in out
    root = np.array([float(v) for v in out.split("ROOT ")[1].split()[:3]])
    np.testing.assert_allclose(root, pos[20], atol=1e-5)
