"""Importers: OBJ/PLY folders (written by Blender's own exporter, a real client), capture folders, bad input.

The CLI is the contract (``python -m deep4d_addon import SOURCE_DIR CAPTURE_DIR …``): bad input exits
non-zero with a one-line error, leaves no CAPTURE_DIR and never touches the input files.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from _support import cli, tree_digest
from deep4d_addon.io import pngio, meshio, objio
from deep4d_addon.rig import quat
from deep4d_addon.io.capture import Capture
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.io.importers import import_mesh_folder, import_source, select_landmarks

T = 5


def _grid(n=4):
    """A small UV-mapped quad grid: vertices (Y up, as OBJ files are), triangles, per-corner UVs."""
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    verts = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            a = r * n + c
            faces += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    faces = np.array(faces, dtype=np.int32)
    uv = verts[faces][:, :, :2].astype(np.float32)
    return verts, faces, uv


def write_folder(folder: Path, *, frames=T, tex_size=8, with_textures=True, bvh=None):
    """A mesh folder written with the engine's OBJ writer: frame_0000.obj … plus same-named PNGs."""
    folder.mkdir(parents=True)
    verts, faces, uv = _grid()
    for t in range(frames):
        v = verts + np.array([0.0, 0.0, 0.05 * t]) + 0.01 * np.sin(verts * (t + 1))
        objio.write_obj(folder / f"frame_{t:04d}.obj", v, faces, uv)
        if with_textures:
            tex = np.full((tex_size, tex_size, 3), 20 * t, dtype=np.uint8)
            pngio.write_png(folder / f"frame_{t:04d}.png", tex)
    return verts, faces, uv


# -- round trips through Blender's OBJ exporter --------------------------------------------------------------

def _animated_object(bpy, frames):
    """A UV sphere that moves and deforms (shape key) over ``frames`` frames, like a captured performer."""
    bpy.ops.mesh.primitive_uv_sphere_add(segments=12, ring_count=8, radius=0.5, location=(0, 0, 1))
    obj = bpy.context.active_object
    obj.shape_key_add(name="Basis")
    key = obj.shape_key_add(name="Squash")
    for i, p in enumerate(key.data):
        p.co = p.co * 1.0
        p.co.z *= 0.5
        p.co.x *= 1.3
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, frames
    for f in range(1, frames + 1):
        key.value = (f - 1) / max(1, frames - 1)
        key.keyframe_insert("value", frame=f)
        obj.location = (0.1 * f, 0.0, 1.0)
        obj.keyframe_insert("location", frame=f)
    return obj


def _evaluated_world_vertices(bpy, obj):
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    m = np.array(ev.matrix_world)
    co = np.array([v.co[:] for v in ev.data.vertices])
    return co @ m[:3, :3].T + m[:3, 3]


def test_blender_obj_export_sequence_imports_with_textures_and_bvh(blender, tmp_path):
    import bpy
    from deep4d_addon.io import bvh_write
    from deep4d_addon.rig import skeleton
    obj = _animated_object(bpy, T)
    src = tmp_path / "walk_objs"
    src.mkdir()
    expected = []
    for f in range(1, T + 1):
        bpy.context.scene.frame_set(f)
        expected.append(_evaluated_world_vertices(bpy, obj))
        bpy.ops.wm.obj_export(filepath=str(src / f"walk_{f:04d}.obj"), export_selected_objects=False,
                              export_uv=True, export_materials=False, apply_modifiers=True,
                              forward_axis='NEGATIVE_Z', up_axis='Y')
    texdir = tmp_path / "walk_tex"
    texdir.mkdir()
    for t in range(T):
        pngio.write_png(texdir / f"tex_{t:03d}.png", np.full((16, 16, 3), 40 * t, np.uint8))
    # A 2-joint skeleton for the same frames, in the BVH's Y-up metres.
    sk = skeleton.Skeleton(["Hips", "Spine"], [-1, 0], [[0, 0, 0], [0, 0, 0.3]])
    mo = skeleton.Motion(np.array([[0.1 * f, 0, 1] for f in range(1, T + 1)]), quat.identity((T, 2)), 30.0)
    bvh_write.write_bvh(tmp_path / "walk.bvh", sk, mo)
    before = tree_digest(src)

    r = cli("import", src, tmp_path / "cap", "--skeleton", tmp_path / "walk.bvh", "--texture-dir", texdir,
            "--name", "walk")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["frames"] == T and summary["sequence"] == "walk"
    assert any("Y up" in n for n in summary["notes"])
    assert tree_digest(src) == before, "the importer changed its input"

    cap = Capture.open(tmp_path / "cap")
    cap.validate(decode_textures=True)
    verts = cap.vertices("walk")
    assert verts.shape == (T, len(obj.data.vertices), 3)
    # Blender Z-up -> OBJ Y-up -> capture Z-up is the identity, vertex for vertex.
    for t in range(T):
        np.testing.assert_allclose(verts[t], expected[t], atol=1e-4)
    assert not np.allclose(verts[0], verts[-1])
    np.testing.assert_allclose(cap.joints("walk")[:, 0], [[0.1 * f, 0, 1] for f in range(1, T + 1)], atol=1e-5)
    assert cap.rotations("walk") is not None and cap.joint_names == ["Hips", "Spine"]
    assert cap.fps == pytest.approx(30.0)
    np.testing.assert_array_equal(cap.texture("walk", 3), np.full((16, 16, 3), 120, np.uint8))
    # UVs per corner match the exported mesh's UV map (as a set of corner coordinates).
    layer = obj.data.uv_layers.active.data
    blender_uv = np.array([d.uv[:] for d in layer])
    assert cap.uv.reshape(-1, 2).min() >= 0 and cap.uv.reshape(-1, 2).max() <= 1
    assert np.allclose(np.sort(np.unique(cap.uv.reshape(-1, 2).round(4), axis=0), axis=0),
                       np.sort(np.unique(blender_uv.round(4), axis=0), axis=0))

    # The capture-folder importer: copy it, load it as the character, compare with Blender's own frames.
    r = cli("import", tmp_path / "cap", tmp_path / "copy")
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(Capture.open(tmp_path / "copy").vertices("walk"), verts)
    assert bpy.ops.deep4d.import_capture(directory=str(tmp_path / "copy")) == {'FINISHED'}
    char = bpy.context.active_object
    char.deep4d.frame_start = 1
    bpy.context.scene.frame_set(3)
    np.testing.assert_allclose(_evaluated_world_vertices(bpy, char), expected[2], atol=1e-4)

    # The scene-object importer on Blender's own OBJ files: import them back, stack them as shape keys of one
    # object keyed one per frame (a mesh sequence as Alembic/Mesh Cache would give), capture that.
    frames = []
    for f in range(1, T + 1):
        bpy.ops.wm.obj_import(filepath=str(src / f"walk_{f:04d}.obj"), forward_axis='NEGATIVE_Z', up_axis='Y')
        frames.append(bpy.context.selected_objects[0])
    base = frames[0]
    base.shape_key_add(name="Basis")
    for i, o in enumerate(frames[1:], start=2):
        key = base.shape_key_add(name=f"f{i}")
        co = np.empty(len(o.data.vertices) * 3, np.float32)
        o.data.vertices.foreach_get("co", co)
        key.data.foreach_set("co", co)
        for f in range(1, T + 1):
            key.value = 1.0 if f == i else 0.0
            key.keyframe_insert("value", frame=f)
    for o in frames[1:]:
        bpy.data.objects.remove(o)
    bpy.context.view_layer.objects.active = base
    r = bpy.ops.deep4d.import_scene_sequence(capture_dir=str(tmp_path / "from_scene"), sequence_name="walk",
                                             texture_dir=str(texdir), frame_start=1, frame_end=T, load=False)
    assert r == {'FINISHED'}
    sc = Capture.open(tmp_path / "from_scene")
    for t in range(T):
        np.testing.assert_allclose(sc.vertices("walk")[t], expected[t], atol=1e-4)

    # --append a second sequence (a PLY export of the same object, if this Blender has the PLY exporter).
    if hasattr(bpy.ops.wm, "ply_export"):
        src2 = tmp_path / "run_plys"
        src2.mkdir()
        for f in range(1, T + 1):
            bpy.context.scene.frame_set(f)
            bpy.ops.wm.ply_export(filepath=str(src2 / f"run_{f:04d}.ply"), export_selected_objects=False,
                                  export_uv=True, ascii_format=False, forward_axis='NEGATIVE_Z', up_axis='Y',
                                  export_triangulated_mesh=True, export_normals=False, export_colors='NONE')
        r = cli("import", src2, tmp_path / "cap", "--skeleton", tmp_path / "walk.bvh", "--texture-dir", texdir,
                "--append")
        # PLY has per-vertex UVs, so seams may split vertices: then the topology differs and that is the error.
        if r.returncode == 0:
            cap = Capture.open(tmp_path / "cap")
            assert cap.sequence_names == ["walk", "run_plys"]
        else:
            assert "differ" in r.stderr and "Traceback" not in r.stderr
            assert Capture.open(tmp_path / "cap").sequence_names == ["walk"]


def test_scene_object_sequence_imports(blender, tmp_path):
    import bpy
    obj = _animated_object(bpy, T)
    texdir = tmp_path / "seq_tex"
    texdir.mkdir()
    for t in range(T):
        pngio.write_png(texdir / f"{t:04d}.png", np.full((8, 8, 3), 30 * t, np.uint8))
    expected = []
    for f in range(1, T + 1):
        bpy.context.scene.frame_set(f)
        expected.append(_evaluated_world_vertices(bpy, obj))
    out = tmp_path / "cap"
    r = bpy.ops.deep4d.import_scene_sequence(capture_dir=str(out), sequence_name="squash", texture_dir=str(texdir),
                                             frame_start=1, frame_end=T, load=True)
    assert r == {'FINISHED'}
    cap = Capture.open(out)
    assert cap.sequence_names == ["squash"] and cap.meta["landmarks"]
    for t in range(T):
        np.testing.assert_allclose(cap.vertices("squash")[t], expected[t], atol=1e-5)
    assert bpy.context.active_object.deep4d.is_character
    # The same object again with a frame range longer than the textures: refused, capture unchanged.
    bpy.context.view_layer.objects.active = obj
    before = tree_digest(out)
    with pytest.raises(RuntimeError, match="texture images for"):
        bpy.ops.deep4d.import_scene_sequence(capture_dir=str(out), sequence_name="more", texture_dir=str(texdir),
                                             frame_start=1, frame_end=T + 3, append=True)
    assert tree_digest(out) == before


# -- engine behaviour ----------------------------------------------------------------------------------------

def test_textures_matched_by_name_and_landmarks_without_skeleton(tmp_path):
    write_folder(tmp_path / "src")
    s = import_mesh_folder(tmp_path / "src", tmp_path / "cap", landmarks=6)
    cap = Capture.open(tmp_path / "cap")
    assert s["joints"] == 6 and cap.joint_names[0].startswith("landmark_") and not cap.has_skeleton
    lm = cap.meta["landmarks"]
    np.testing.assert_allclose(cap.joints("src")[2], cap.vertices("src")[2][lm])
    np.testing.assert_array_equal(cap.texture("src", 4), np.full((8, 8, 3), 80, np.uint8))


def test_shape_only_capture_when_no_textures(tmp_path):
    write_folder(tmp_path / "src", with_textures=False)
    s = import_mesh_folder(tmp_path / "src", tmp_path / "cap")
    cap = Capture.open(tmp_path / "cap")
    assert not cap.has_textures and cap.texture_size == (0, 0)
    assert any("shape-only" in n for n in s["notes"])
    cap.validate()


def test_joints_csv_and_npy(tmp_path):
    write_folder(tmp_path / "src")
    joints = np.random.default_rng(1).normal(size=(T, 3, 3))
    np.save(tmp_path / "j.npy", joints)
    with open(tmp_path / "j.csv", "w") as f:
        f.write(",".join(f"{n}.{a}" for n in ("hip", "knee", "foot") for a in "xyz") + "\n")
        for row in joints.reshape(T, -1):
            f.write(",".join(f"{v:.9f}" for v in row) + "\n")
    import_mesh_folder(tmp_path / "src", tmp_path / "a", skeleton=tmp_path / "j.npy")
    import_mesh_folder(tmp_path / "src", tmp_path / "b", skeleton=tmp_path / "j.csv")
    a, b = Capture.open(tmp_path / "a"), Capture.open(tmp_path / "b")
    np.testing.assert_allclose(a.joints("src"), quat.y_up_to_z_up(joints), atol=1e-6)
    np.testing.assert_allclose(b.joints("src"), a.joints("src"), atol=1e-6)
    assert b.joint_names == ["hip", "knee", "foot"]


def test_capture_folder_import_copies_and_appends(tmp_path):
    write_folder(tmp_path / "walk")
    write_folder(tmp_path / "run")
    import_mesh_folder(tmp_path / "walk", tmp_path / "a", landmarks=4)
    import_mesh_folder(tmp_path / "run", tmp_path / "b", landmarks=4)
    import_source(tmp_path / "a", tmp_path / "c")
    import_source(tmp_path / "b", tmp_path / "c", append=True)
    c = Capture.open(tmp_path / "c")
    assert c.sequence_names == ["walk", "run"]
    np.testing.assert_array_equal(c.vertices("run"), Capture.open(tmp_path / "b").vertices("run"))
    with pytest.raises(Deep4DError, match="does not apply"):
        import_source(tmp_path / "a", tmp_path / "d", skeleton=tmp_path / "x.bvh")


def test_landmarks_are_spread_and_deterministic():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3))
    a, b = select_landmarks(pts, 20), select_landmarks(pts[::-1].copy(), 20)
    assert len(set(a.tolist())) == 20
    np.testing.assert_allclose(np.sort(pts[a], axis=0), np.sort(pts[::-1][b], axis=0))


# -- bad input: each a clear one-line error, no CAPTURE_DIR, input untouched -----------------------------------

def _differing_topology(src):
    v, f, uv = _grid()
    objio.write_obj(src / "frame_0003.obj", v, f[:-2], uv[:-2])


def _differing_uv(src):
    v, f, uv = _grid()
    objio.write_obj(src / "frame_0002.obj", v, f, uv * 0.5)


def _nan_vertex(src):
    text = (src / "frame_0001.obj").read_text().splitlines()
    i = next(k for k, l in enumerate(text) if l.startswith("v "))
    text[i + 6] = "v nan 0 0"
    (src / "frame_0001.obj").write_text("\n".join(text) + "\n")


def _bad_bvh(src):
    (src.parent / "bad.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n")


def _short_bvh(src):
    from deep4d_addon.io import bvh_write
    from deep4d_addon.rig import skeleton
    sk = skeleton.Skeleton(["Hips"], [-1], [[0, 0, 0]])
    bvh_write.write_bvh(src.parent / "bad.bvh", sk, skeleton.Motion(np.zeros((T - 1, 3)), quat.identity((T - 1, 1)), 30))


def _grey_texture(src):
    pngio.write_png(src / "frame_0002.png", np.zeros((8, 8), np.uint8))


@pytest.mark.parametrize("damage, extra, message", [
    (_differing_topology, [], r"frame_0003.obj \(frame 3\): triangles differ"),
    (_differing_uv, [], r"frame_0002.obj \(frame 2\): UV layout differs"),
    (_nan_vertex, [], r"frame_0001.obj.*NaN"),
    (lambda s: (s / "frame_0004.png").unlink(), [], r"frame_0004.obj \(frame 4\): no texture found"),
    (lambda s: (s / "frame_0002.png").write_bytes(b"not a png"), [], r"frame_0002.png"),
    (lambda s: pngio.write_png(s / "frame_0003.png", np.zeros((16, 16, 3), np.uint8)), [],
     r"frame_0003.png \(frame 3\): texture is 16x16, frame 0's is 8x8"),
    (_grey_texture, [], r"frame_0002.png: .*textures must be 8-bit RGB"),
    (_bad_bvh, ["--skeleton", "{parent}/bad.bvh"], r"bad.bvh"),
    (_short_bvh, ["--skeleton", "{parent}/bad.bvh"], r"bad.bvh: 4 skeleton frames, src has 5 mesh frames"),
    (lambda s: [p.unlink() for p in s.iterdir()], [], r"src: no mesh files"),
])
def test_bad_input_is_named_and_leaves_nothing(tmp_path, damage, extra, message):
    src = tmp_path / "src"
    write_folder(src)
    damage(src)
    before = tree_digest(tmp_path)
    r = cli("import", src, tmp_path / "cap", *[e.format(parent=tmp_path) for e in extra])
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    errors = [l for l in r.stderr.splitlines() if l.startswith("error:")]
    assert len(errors) == 1, r.stderr
    err = errors[0]
    import re
    assert re.search(message, err), err
    assert not (tmp_path / "cap").exists()
    assert tree_digest(tmp_path) == before, "input files changed or temporary files left behind"


def test_failed_append_leaves_capture_as_it_was(tmp_path):
    write_folder(tmp_path / "walk")
    import_mesh_folder(tmp_path / "walk", tmp_path / "cap")
    src = tmp_path / "run"
    write_folder(src)
    _differing_topology(src)
    before = tree_digest(tmp_path / "cap")
    r = cli("import", src, tmp_path / "cap", "--append")
    assert r.returncode == 2 and "triangles differ" in r.stderr
    assert tree_digest(tmp_path / "cap") == before


# -- real data ---------------------------------------------------------------------------------------------------

def test_real_crane_capture_imports_with_landmarks(shared_data, tmp_path):
    """Vlasic et al.'s crane: 10,002 vertices, no skeleton, no texture (first 12 frames, for time)."""
    src = tmp_path / "crane"
    src.mkdir()
    for p in sorted((shared_data / "meshseq" / "vlasic_crane").glob("mesh_00*.obj"))[:12]:
        (src / p.name).symlink_to(p)
    s = import_mesh_folder(src, tmp_path / "cap")
    cap = Capture.open(tmp_path / "cap")
    assert cap.num_vertices == 10002 and len(cap.faces) == 20000 and cap.sequences[0].frames == 12
    assert not cap.has_textures and len(cap.joint_names) == 32
    z = np.asarray(cap.vertices("crane")[0])[:, 2]
    assert 1.5 < z.max() - z.min() < 2.1, "Y-up crane should stand about 1.8 m tall along Z"
    assert s["joints"] == 32


# -- appending a second range to a landmark capture ------------------------------------------------------------

def test_scene_object_append_reuses_the_captures_landmarks_and_fps(blender, tmp_path):
    """A second frame range of a scene object appended to a landmark capture made from its first range: the
    capture's landmark vertices and frame rate are kept (the scene's fps changed in between)."""
    import bpy
    obj = _animated_object(bpy, 2 * T)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 24, 1.0
    out = tmp_path / "cap"
    r = bpy.ops.deep4d.import_scene_sequence(capture_dir=str(out), sequence_name="first", frame_start=1,
                                             frame_end=T, load=False)
    assert r == {'FINISHED'}
    first = Capture.open(out)
    lm = first.meta["landmarks"]
    assert first.fps == 24.0
    scene.frame_set(T + 1)
    fresh = select_landmarks(_evaluated_world_vertices(bpy, obj), len(lm))
    assert sorted(fresh.tolist()) != sorted(lm), "the second range would pick other landmarks on its own"
    scene.render.fps = 30
    bpy.context.view_layer.objects.active = obj
    r = bpy.ops.deep4d.import_scene_sequence(capture_dir=str(out), sequence_name="second", frame_start=T + 1,
                                             frame_end=2 * T, append=True, load=False)
    assert r == {'FINISHED'}
    cap = Capture.open(out)
    assert cap.sequence_names == ["first", "second"]
    assert cap.meta["landmarks"] == lm and cap.fps == 24.0
    assert cap.meta["source"] == first.meta["source"]
    for t in range(T):
        scene.frame_set(T + 1 + t)
        v = _evaluated_world_vertices(bpy, obj)
        np.testing.assert_allclose(cap.vertices("second")[t], v, atol=1e-5)
        np.testing.assert_allclose(cap.joints("second")[t], v[lm], atol=1e-5)
    cap.validate()


def test_mesh_folder_append_reuses_the_captures_landmarks_and_fps(tmp_path):
    """``import --append`` without --fps onto a landmark capture imported at 24 fps: 24 fps and the same
    landmark vertices, though the new folder's own first frame would pick others."""
    write_folder(tmp_path / "walk")
    src = tmp_path / "run"
    src.mkdir()
    verts, faces, uv = _grid()
    rng = np.random.default_rng(3)
    for t in range(T):
        v = verts * np.array([2.0, 0.5, 1.0]) + 0.2 * rng.normal(size=verts.shape)
        objio.write_obj(src / f"frame_{t:04d}.obj", v, faces, uv)
        pngio.write_png(src / f"frame_{t:04d}.png", np.full((8, 8, 3), 7 * t, dtype=np.uint8))
    r = cli("import", tmp_path / "walk", tmp_path / "cap", "--fps", "24", "--landmarks", "5")
    assert r.returncode == 0, r.stderr
    lm = Capture.open(tmp_path / "cap").meta["landmarks"]
    own = select_landmarks(quat.y_up_to_z_up(meshio.read_mesh(src / "frame_0000.obj").vertices), 5)
    assert sorted(own.tolist()) != sorted(lm), "the new folder would pick other landmarks on its own"
    r = cli("import", src, tmp_path / "cap", "--append", "--landmarks", "5")
    assert r.returncode == 0, r.stderr
    cap = Capture.open(tmp_path / "cap")
    assert cap.sequence_names == ["walk", "run"] and cap.fps == 24.0 and cap.meta["landmarks"] == lm
    np.testing.assert_allclose(cap.joints("run")[3], cap.vertices("run")[3][lm], atol=1e-6)
    assert json.loads(r.stdout)["fps"] == 24.0
    cap.validate()


def test_scene_object_errors_name_the_object_and_frame(blender, tmp_path):
    """The scene importer's frames go through the same per-frame checks: a topology that changes over the
    range (a Build modifier) is refused as "<object> frame <n>", and nothing is written."""
    import bpy
    obj = _animated_object(bpy, T)
    build = obj.modifiers.new("Build", 'BUILD')
    build.frame_start, build.frame_duration = -20, 30
    out = tmp_path / "cap"
    with pytest.raises(RuntimeError, match=r"Sphere frame 2: triangles differ from Sphere frame 1: \d+ vs \d+ faces"):
        bpy.ops.deep4d.import_scene_sequence(capture_dir=str(out), frame_start=1, frame_end=T, load=False)
    assert not out.exists() and list(tmp_path.iterdir()) == []
    assert bpy.context.scene.frame_current == 1
