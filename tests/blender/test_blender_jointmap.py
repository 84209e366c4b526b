"""A character's joint map list in Blender (issue 11): filled from a preset and an armature's bones, edited,
exported to a preset file and imported back, saved in the .blend, and driving the character ('CUSTOM'), as
does the Mixamo preset; a list that leaves required joints unmapped is refused with the bake intact."""
import json

import numpy as np
import pytest

from _support import FakeLayout
from _support import activate, import_bvh
from test_blender_drive import baked
from test_jointmap import STUDIO


CANON = list(STUDIO)


@pytest.fixture
def capture_character(blender, tiny_capture):
    """The tiny capture imported as the active character (no model: the list needs none)."""
    import bpy
    assert bpy.ops.deep4d.import_capture(directory=str(tiny_capture)) == {'FINISHED'}
    return bpy.context.active_object


def rows(obj):
    return [(it.target, it.source) for it in obj.deep4d.joint_map]


def rename_bones(arm, names):
    for old, new in names.items():
        if old in arm.data.bones:
            arm.data.bones[old].name = new


def test_fill_edit_export_import_round_trip_saved_in_the_blend(blender, capture_character, tiny_capture,
                                                                tmp_path):
    import bpy
    obj = capture_character
    arm = import_bvh(tiny_capture / "bvh" / "walk.bvh", "WalkMocap")
    rename_bones(arm, STUDIO)                   # a studio rig: no preset knows its names (but "head" matches Head)
    activate(obj)
    assert bpy.ops.deep4d.fill_joint_map(armature="WalkMocap", preset='AUTO') == {'FINISHED'}
    assert [t for t, _ in rows(obj)] == CANON                    # one row per canonical joint
    assert obj.deep4d.joint_map_armature == "WalkMocap"
    lines = [t for _, t in blender.operators.jointmap_ops.panel_lines(obj)]
    assert any(t.startswith("Required, unmapped: Hips, LeftArm, ") for t in lines), lines
    # Edit: each row picks its bone (the search offers the armature's bones).
    offered = blender.properties._joint_map_bone_search(obj.deep4d.joint_map[0], bpy.context, "thigh")
    assert sorted(offered) == ["thigh_l", "thigh_r"]
    for it in obj.deep4d.joint_map:
        it.source = STUDIO[it.target]
    obj.deep4d.joint_map["Spine1"].source = ""                 # optional: left unmapped
    lines = [t for _, t in blender.operators.jointmap_ops.panel_lines(obj)]
    assert not any(t.startswith("Required") for t in lines)
    assert "Spine1 unmapped: interpolated between Spine and Spine2" in lines
    # Export; a second export refuses to replace the file unless asked.
    path = tmp_path / "studio.json"
    assert bpy.ops.deep4d.export_joint_map(filepath=str(path)) == {'FINISHED'}
    data = json.loads(path.read_text())
    want = {c: n for c, n in STUDIO.items() if c != "Spine1"}
    assert data["format"] == "deep4d-joint-map" and data["version"] == 1 and data["joints"] == want
    assert data["source"] == "bones of armature WalkMocap"
    path.write_text("precious")
    with pytest.raises(RuntimeError, match=r"studio.json: exists and is not a joint map preset written by Deep4D"):
        bpy.ops.deep4d.export_joint_map(filepath=str(path))
    assert path.read_text() == "precious"
    assert bpy.ops.deep4d.export_joint_map(filepath=str(path), overwrite=True) == {'FINISHED'}
    assert json.loads(path.read_text())["joints"] == want
    # Import into another list: the same rows.
    blender.operators.jointmap_ops.set_map(obj, {})
    assert all(s == "" for _, s in rows(obj))
    assert bpy.ops.deep4d.import_joint_map(filepath=str(path)) == {'FINISHED'}
    assert dict(rows(obj)) == {c: want.get(c, "") for c in CANON}
    # A bad file is refused naming it and its field; the list is kept.
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "deep4d-joint-map", "version": 1, "joints": {"Tail": "x"}}))
    with pytest.raises(RuntimeError, match=r"bad.json: field 'joints.Tail'"):
        bpy.ops.deep4d.import_joint_map(filepath=str(bad))
    assert dict(rows(obj)) == {c: want.get(c, "") for c in CANON}
    # Saved in the .blend.
    blend = tmp_path / "map.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    import addon_utils
    addon_utils.enable("deep4d", default_set=True)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    obj = next(o for o in bpy.data.objects if o.deep4d.is_character)
    assert dict(rows(obj)) == {c: want.get(c, "") for c in CANON}
    assert obj.deep4d.joint_map_armature == "WalkMocap" and obj.deep4d.joint_map_name


def test_the_panel_draws_the_list(blender, capture_character, tiny_capture):
    import bpy
    obj = capture_character
    import_bvh(tiny_capture / "bvh" / "walk.bvh", "WalkMocap")
    activate(obj)
    assert bpy.ops.deep4d.fill_joint_map(armature="WalkMocap", preset='CANONICAL') == {'FINISHED'}
    obj.deep4d.joint_map["Head"].source = ""
    layout = FakeLayout()
    blender.panels.main.draw_joint_map(layout, bpy.context, obj)
    assert [d[1] for d in layout.drawn if d[0] == "list"] == ["DEEP4D_UL_joint_map"]
    assert ("label", "Required, unmapped: Head", 'ERROR') in layout.drawn, layout.drawn
    # The list's rows draw too: a required joint without a bone is marked.
    ul = bpy.types.DEEP4D_UL_joint_map
    for it in obj.deep4d.joint_map:
        ul.draw_item(None, bpy.context, FakeLayout(), obj.deep4d, it, 0, obj.deep4d, "joint_map_index")


def test_custom_and_mixamo_drive_like_the_preset_and_a_lacking_list_keeps_the_bake(blender, character,
                                                                                  tiny_capture, tmp_path):
    import bpy
    obj = character
    walk = import_bvh(tiny_capture / "bvh" / "walk.bvh", "WalkMocap")
    activate(obj)
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", preset='CANONICAL') == {'FINISHED'}
    want = baked(obj)
    # CUSTOM: the armature renamed to a studio rig, the list from a preset file.
    rename_bones(walk, STUDIO)
    path = tmp_path / "studio.json"
    path.write_text(json.dumps({"format": "deep4d-joint-map", "version": 1, "name": "studio", "joints": STUDIO}))
    assert bpy.ops.deep4d.import_joint_map(filepath=str(path)) == {'FINISHED'}
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", preset='CUSTOM') == {'FINISHED'}
    got = baked(obj)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], atol=1e-4, err_msg=k)
    # MIXAMO: the canonical names behind a namespace prefix.
    mix = import_bvh(tiny_capture / "bvh" / "walk.bvh", "MixamoMocap")
    rename_bones(mix, {c: "mixamorig:" + c for c in CANON})
    activate(obj)
    assert bpy.ops.deep4d.drive_from_armature(armature="MixamoMocap", preset='MIXAMO') == {'FINISHED'}
    got = baked(obj)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], atol=1e-4, err_msg=k)
    # A list without Head and LeftHand: refused naming both, nothing stored.
    before, version, arm = baked(obj), obj.deep4d.mocap_version, obj.deep4d.mocap_armature
    obj.deep4d.joint_map["Head"].source = ""
    obj.deep4d.joint_map["LeftHand"].source = ""
    with pytest.raises(RuntimeError, match=r"joint map list lacks required joints Head, LeftHand"):
        bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", preset='CUSTOM')
    # A bone the armature does not have: named as well.
    obj.deep4d.joint_map["Head"].source = "head"
    obj.deep4d.joint_map["LeftHand"].source = "no_such_bone"
    with pytest.raises(RuntimeError, match=r"LeftHand -> no_such_bone"):
        bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", preset='CUSTOM')
    # An empty list says how to fill it.
    blender.operators.jointmap_ops.set_map(obj, {})
    obj.deep4d.joint_map.clear()
    with pytest.raises(RuntimeError, match="joint map list is empty"):
        bpy.ops.deep4d.drive_from_armature(armature="WalkMocap", preset='CUSTOM')
    after = baked(obj)
    assert sorted(after) == sorted(before)
    for k in before:
        np.testing.assert_array_equal(after[k], before[k])
    assert obj.deep4d.mocap_version == version and obj.deep4d.mocap_armature == arm == "MixamoMocap"
