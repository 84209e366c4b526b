"""Real mocap of two skeleton conventions imported with Blender's own BVH importer (the CMU database as
converted for MotionBuilder, 120 fps, in CMU units of 1/0.45 inch; a Mixamo clip, 60 fps, centimetres) drives the tiny character
in Blender: the bake follows the engine's drive of the same file (whatever the file's units and rate), the
root travels and the mesh keeps the character's own size.  Skipped without ``../shared/data``."""
import numpy as np
import pytest

from _support import activate, import_bvh



@pytest.mark.parametrize("convention, name", [("cmu_mb_fairmotion", "01_01.bvh"),
                                              ("mixamo_ganimator", "Walk-In-Circle.bvh")])
def test_real_mocap_imported_in_blender_drives_the_character(blender, shared_data, character, tiny_capture,
                                                             tiny_model, convention, name):
    import bpy
    from deep4d_addon.mocap import drive
    from deep4d_addon.io.capture import Capture
    path = shared_data / "bvh" / convention / name
    arm = import_bvh(path, "RealMocap")
    activate(character)
    scene, s = bpy.context.scene, character.deep4d
    fps = scene.render.fps / scene.render.fps_base
    assert bpy.ops.deep4d.drive_from_armature(armature="RealMocap", preset='AUTO') == {'FINISHED'}
    assert s.playback == 'MOCAP' and s.status == ""
    baked = np.array(character["deep4d_mocap_root_position"]).reshape(-1, 3)
    want = drive.drive(tiny_model, path)               # the engine reads the file itself (units guessed)
    step = fps / want["fps"]                           # scene frames per capture frame (4 for 120 fps, 2 for 60)
    k = np.arange(0, len(want["root_position"]), 7)
    k = k[np.round(k * step).astype(int) < len(baked)]
    np.testing.assert_allclose(baked[np.round(k * step).astype(int)], want["root_position"][k], atol=0.02)
    travelled = np.linalg.norm(np.diff(baked[:, :2], axis=0), axis=1).sum()
    assert travelled > 0.5
    # The mesh is the character's size, whatever the mocap's; it stands on the root.
    cap_height = np.median(np.ptp(np.asarray(Capture.open(tiny_capture).vertices("walk"))[:, :, 2], axis=1))
    start = s.mocap_frame_start
    heights = []
    for f in (start, start + len(baked) // 3, start + 2 * len(baked) // 3):
        scene.frame_set(f)
        assert s.status == "", s.status
        co = np.empty(len(character.data.vertices) * 3, np.float32)
        character.data.attributes["position"].data.foreach_get("vector", co)
        world = co.reshape(-1, 3) @ np.array(character.matrix_world)[:3, :3].T + np.array(
            character.matrix_world)[:3, 3]
        heights.append(np.ptp(world[:, 2]))
        assert np.linalg.norm(world.mean(axis=0)[:2] - baked[f - start, :2]) < 0.3
    assert abs(np.median(heights) - cap_height) < 0.15 * cap_height
    bpy.data.objects.remove(arm)
