"""Fit Skeleton in Blender: a mesh-only character gets a fitted skeleton capture beside it (issue 25).

Background mode, so the operators block until the child ``rig`` is done (the UI path is the same job with a
progress bar).
"""
import json
import os
from pathlib import Path

import numpy as np
import pytest

from deep4d_addon.io import objio
from deep4d_addon.io.capture import Capture
from test_skeleton_fit import _landmark_copy

pytestmark = pytest.mark.slow        # each test runs the fit in a child process


def _files(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


def _characters(bpy):
    return {o.name: o for o in bpy.data.objects if o.deep4d.is_character}


def test_fit_skeleton_brings_the_fitted_capture_in_beside_the_mesh_only_character(blender, tiny_capture, tmp_path):
    import bpy
    src = _landmark_copy(tiny_capture, tmp_path / "meshes_only")
    before = _files(src)
    seen = set(_characters(bpy))
    assert bpy.ops.deep4d.import_capture(directory=str(src)) == {'FINISHED'}
    (mesh_only,) = [o for n, o in _characters(bpy).items() if n not in seen]
    assert blender.character.pose_input(mesh_only)["mocap"] is False
    bpy.context.view_layer.objects.active = mesh_only

    assert bpy.ops.deep4d.fit_skeleton() == {'FINISHED'}

    out = Path(str(src) + "_rigged")
    fitted = Capture.open(out)
    assert fitted.summary()["pose_input"]["mocap"] is True
    assert (out / "skinning.npz").is_file()
    chars = {n: o for n, o in _characters(bpy).items() if n not in seen}
    assert len(chars) == 2 and mesh_only.name in chars
    (new,) = [o for o in chars.values() if o is not mesh_only]
    assert blender.character.pose_input(new)["mocap"] is True
    assert blender.character.resolve_path(new.deep4d.capture_dir, new) == os.path.normpath(str(out))
    assert _files(src) == before                    # the mesh-only capture is never changed


def test_a_refused_fit_is_one_line_and_leaves_no_capture(blender, tmp_path):
    import bpy
    from test_skeleton_fit import _mesh_only
    rng = np.random.default_rng(0)
    src = _mesh_only(tmp_path / "short", rng.normal(size=(4, 30, 3)).astype(np.float32))   # 4 frames: too short
    seen = set(_characters(bpy))
    bpy.ops.deep4d.import_capture(directory=str(src))
    bpy.context.view_layer.objects.active = next(o for n, o in _characters(bpy).items() if n not in seen)
    try:
        bpy.ops.deep4d.fit_skeleton()
        raised = None
    except RuntimeError as e:
        raised = str(e)
    assert raised is not None and "frames" in raised and "\n" not in raised.strip().split("Error: ", 1)[-1]
    assert not Path(str(src) + "_rigged").exists()
    assert len(set(_characters(bpy)) - seen) == 1


def test_import_mesh_folder_with_fit_skeleton_ticked_fits_in_the_same_step(blender, tiny_capture, tmp_path):
    import bpy
    cap = Capture.open(tiny_capture)
    name = cap.sequences[0].name
    verts = cap.vertices(name)
    folder = tmp_path / "objs"
    folder.mkdir()
    for k in range(len(verts)):
        objio.write_obj(folder / f"frame_{k:04d}.obj", verts[k], cap.faces)
    before = _files(folder)
    seen = set(_characters(bpy))
    assert bpy.ops.deep4d.import_mesh_folder(directory=str(folder), up_axis='Z', fit_skeleton=True) == {'FINISHED'}
    capture_dir = Path(str(folder) + "_capture")
    rigged = Path(str(capture_dir) + "_rigged")
    assert json.loads((capture_dir / "capture.json").read_text())["landmarks"]
    assert Capture.open(rigged).summary()["pose_input"]["mocap"] is True
    kinds = sorted(blender.character.pose_input(o)["mocap"] for n, o in _characters(bpy).items() if n not in seen)
    assert kinds == [False, True]
    assert _files(folder) == before


def test_an_armature_posed_on_the_character_is_the_template(blender, tiny_capture, tmp_path):
    import bpy
    cap = Capture.open(tiny_capture)
    seq = cap.sequences[0].name
    true = np.asarray(cap.joints(seq)[0], dtype=np.float64)
    src = _landmark_copy(tiny_capture, tmp_path / "meshes_only")
    seen = set(_characters(bpy))
    bpy.ops.deep4d.import_capture(directory=str(src))
    (obj,) = [o for n, o in _characters(bpy).items() if n not in seen]
    obj.deep4d.sequence, obj.deep4d.frame_start = seq, 1
    bpy.context.scene.frame_set(1)                  # the character shows captured frame 0
    # An armature of the capture's own joint names, its bones' heads on the true joints of that frame.
    data = bpy.data.armatures.new("Posed")
    arm = bpy.data.objects.new("Posed", data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode='EDIT')
    bones = []
    for j, name in enumerate(cap.joint_names):
        b = data.edit_bones.new(name)
        b.head = true[j].tolist()
        children = [c for c, p in enumerate(cap.parents) if p == j]
        b.tail = (true[children[0]] if children else true[j] + [0.0, 0.0, 0.05]).tolist()
        if np.linalg.norm(np.asarray(b.tail) - np.asarray(b.head)) < 1e-4:
            b.tail = (true[j] + [0.0, 0.0, 0.05]).tolist()
        if cap.parents[j] >= 0:
            b.parent = bones[cap.parents[j]]
        bones.append(b)
    bpy.ops.object.mode_set(mode='OBJECT')
    bpy.context.view_layer.objects.active = obj

    assert bpy.ops.deep4d.fit_skeleton(armature=arm.name, out_dir=str(tmp_path / "from_armature")) == {'FINISHED'}

    fitted = Capture.open(tmp_path / "from_armature")
    names = fitted.joint_names                      # the armature's bones, parents before children
    assert sorted(names) == sorted(cap.joint_names)
    parent_of = {n: (names[p] if p >= 0 else None) for n, p in zip(names, fitted.parents)}
    assert parent_of == {n: (cap.joint_names[p] if p >= 0 else None) for n, p in zip(cap.joint_names, cap.parents)}
    assert fitted.meta["skeleton_fit"]["template"].startswith("json:")
    got = np.asarray(fitted.joints(seq)[0], dtype=np.float64)[[names.index(n) for n in cap.joint_names]]
    # Placed where the armature stood, then moved by the motion as every user template is (on this body in
    # loose clothes by a few cm; the humanoid template is not refined, see docs/results.md); the root stays.
    err = np.linalg.norm(got - true, axis=1)
    assert err[0] < 0.005 and err.mean() < 0.1
    assert not list(Path(tempfile_dir()).glob("deep4d_template_*"))   # its scratch folder is gone


def tempfile_dir():
    import tempfile
    return tempfile.gettempdir()
