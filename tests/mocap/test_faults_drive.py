"""Fault corpus, mocap drive (issue 11, "Bad input"): BVH files that do not parse, armatures that cannot drive,
zero-length bones, other frame rates, mocap in centimetres, a landmark model, a BVH lacking an arm.

Each refusal asserts the exact message (the CLI's one ``error:`` line on stderr with exit status 2, an
operator's report as the RuntimeError ``bpy.ops`` raises) naming the file, line, frame, bone or joint, and
that nothing was written: no output file, an earlier output kept under ``--overwrite``, and in Blender the
previous bake (the ``deep4d_mocap_*`` ID properties, ``mocap_version``, ``mocap_armature``,
``mocap_frame_start``, the playback mode), the scene's frame and the frame handler as they were.

What is handled rather than refused:

* another frame rate: the drive is resampled to the capture's rate (the CLI, ``drive``), or to the caller's
  (``drive_motion(fps=)``, a Blender scene's): one code a frame, the source's whole duration;
* units: ``load_bvh`` guesses them from the figure's height (metres, CMU units, inches, centimetres); a
  height it cannot place is scaled to a 1.75 m figure (the documented choice: the retarget scales the root by
  leg length, so the drive does not depend on it); a figure without height is refused;
* a zero-length source bone (a joint on the next one, as a zero OFFSET gives): where one of its joints is
  optional (spine, neck, clavicle, toe) that joint is placed as a missing one; an arm or leg bone is refused
  naming it.  In Blender a bone cannot have zero length (leaving edit mode keeps a bone whose head and tail
  were made equal, about 2e-6 m long), so the case that reaches the drive is two bone heads at one place
  (a zero OFFSET imported by Blender's importer, or a bone shortened to nothing with a connected child);
* a leading T-pose frame (cgspeed CMU): kept unless ``--skip-lead-in``.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from _support import activate, cli, import_bvh, tree_digest
from deep4d_addon.io import bvh, bvh_write, importers
from deep4d_addon.mocap import drive
from deep4d_addon.rig.skeleton import Motion, Skeleton
from deep4d_addon.rig.timing import resample


MOCAP_KEYS = ("deep4d_mocap_latents", "deep4d_mocap_root_position", "deep4d_mocap_root_rotation",
              "deep4d_mocap_distance")
LANDMARK_REFUSAL = ("this model's pose input is landmark vertices of the captured mesh, not a skeleton: mocap "
                    "cannot drive it (import the capture with --skeleton FILE and train again)")


# -- helpers -----------------------------------------------------------------------------------------------
def walk_of(tiny_capture):
    return tiny_capture / "bvh" / "walk.bvh"


def refused(model, mocap, tmp_path, *extra) -> str:
    """Run ``drive`` over an earlier output with ``--overwrite``, expecting a refusal: exit 2, one ``error:``
    line last on stderr, no traceback, the earlier output byte for byte and nothing else in its folder (no
    temporary file left).  Returns the message."""
    out_dir = tmp_path / "outputs"
    out_dir.mkdir(exist_ok=True)
    earlier = out_dir / "earlier.npy"
    np.save(earlier, np.arange(6, dtype=np.float32))
    before = tree_digest(out_dir)
    r = cli("drive", model, mocap, earlier, "--overwrite", *extra)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    last = r.stderr.rstrip("\n").splitlines()[-1]
    assert last.startswith("error: "), r.stderr
    assert tree_digest(out_dir) == before, "a refused drive wrote nothing"
    return last[len("error: "):]


def driven(model, mocap, tmp_path, *extra):
    out = tmp_path / f"{mocap.stem}.npy"
    r = cli("drive", model, mocap, out, "--overwrite", *extra)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout), np.load(out)


def scaled(skel: Skeleton, motion: Motion, k: float):
    """The same figure and motion in other units (offsets, End Sites and root translations times ``k``)."""
    return (Skeleton(skel.names, skel.parents, skel.offsets * k,
                     {j: np.asarray(o) * k for j, o in skel.end_sites.items()}),
            Motion(motion.root_positions * k, motion.local_rotations, motion.fps))


def without(skel: Skeleton, motion: Motion, joint: str):
    """The skeleton and motion without ``joint`` and everything below it."""
    gone = {skel.index(joint)}
    for j, p in enumerate(skel.parents):
        if p in gone:
            gone.add(j)
    keep = [j for j in range(skel.num_joints) if j not in gone]
    new = {j: k for k, j in enumerate(keep)}
    return (Skeleton([skel.names[j] for j in keep], [new.get(skel.parents[j], -1) for j in keep],
                     skel.offsets[keep], {new[j]: o for j, o in skel.end_sites.items() if j in new}),
            Motion(motion.root_positions, motion.local_rotations[:, keep], motion.fps))


def zeroed(skel: Skeleton, *joints):
    off = skel.offsets.copy()
    for j in joints:
        off[skel.index(j)] = 0.0
    return Skeleton(skel.names, skel.parents, off, dict(skel.end_sites))


# -- 1. BVH files that do not parse (CLI) ----------------------------------------------------------------
def _broken(walk_text: str) -> dict:
    """{file name: (bytes, expected message)} built from the tiny capture's walk (22 joints, 69 channels)."""
    lines = walk_text.splitlines()
    m = lines.index("MOTION")                 # 0-based: Frames on line m + 2, frame 0 on line m + 4 (1-based)
    row = lambda f: m + 4 + f                 # noqa: E731  (1-based line of frame f)
    spine = next(i for i, l in enumerate(lines) if "CHANNELS 3" in l) + 1
    cut = "\n".join(lines[:m + 5]) + "\n" + lines[m + 5][:40]          # frame 2 cut after 40 characters
    abc = lines[:]
    abc[row(3) - 1] = " ".join(["abc"] + abc[row(3) - 1].split()[1:])
    short = lines[:]
    short[row(5) - 1] = " ".join(short[row(5) - 1].split()[:-1])
    four = lines[:]
    four[spine - 1] = four[spine - 1].replace("CHANNELS 3", "CHANNELS 4")
    head = "\n".join(lines[:20]) + "\n"
    return {
        "cut_hierarchy.bvh": (head.encode(), "cut_hierarchy.bvh: HIERARCHY ends at line 20 with 5 unclosed '{' "
                              "(the innermost opened by JOINT Neck on line 18)"),
        "cut_motion.bvh": (cut.encode(), f"cut_motion.bvh: the file is truncated: line {m + 2} says 40 frames, "
                           f"MOTION has 3 rows and line {row(2)} (frame 2) has "
                           f"{len(lines[m + 5][:40].split())} of 69 values"),
        "rows_missing.bvh": (("\n".join(lines[:m + 10]) + "\n").encode(),
                             f"rows_missing.bvh: the file is truncated: line {m + 2} says 40 frames, MOTION has 7 "
                             f"rows and the rows end at line {row(6)}"),
        "channel_count.bvh": ("\n".join(four).encode(),
                              f"channel_count.bvh line {spine}: CHANNELS of Spine says 4 but lists 3"),
        "not_a_number.bvh": ("\n".join(abc).encode(),
                             f"not_a_number.bvh frame 3 (line {row(3)}): 'abc' is not a number"),
        "short_row.bvh": ("\n".join(short).encode(),
                          f"short_row.bvh frame 5 (line {row(5)}): 68 values, expected 69"),
        "empty.bvh": (b"", "empty.bvh: the file is empty"),
        "blank.bvh": (b"\n  \r\n\t\n", "blank.bvh: the file is empty"),
        "binary.bvh": (bytes(range(256)) * 8, "binary.bvh line 1: binary data (a NUL byte), not a BVH text file"),
        "fbx.bvh": (b"Kaydara FBX Binary  \x00\x1a\x00\xe8\x1c\x00\x00" + bytes(64),
                    "fbx.bvh line 1: binary data (a NUL byte), not a BVH text file"),
        "nul_in_motion.bvh": (walk_text.replace("MOTION", "MOT\x00ION").encode(),
                              f"nul_in_motion.bvh line {m + 1}: binary data (a NUL byte), not a BVH text file"),
    }


def test_bvh_files_that_do_not_parse_are_refused_naming_file_and_line(tiny_capture, tiny_model, tmp_path):
    text = walk_of(tiny_capture).read_text()
    for name, (data, says) in _broken(text).items():
        (tmp_path / name).write_bytes(data)
        assert refused(tiny_model, tmp_path / name, tmp_path) == says, name


def test_a_utf16_bvh_reads_as_its_utf8_self(tiny_capture, tiny_model, tmp_path):
    """A Windows tool's UTF-16 file (with its byte-order mark) is not binary: it drives like the original."""
    walk = walk_of(tiny_capture)
    (tmp_path / "walk16.bvh").write_bytes(walk.read_text().encode("utf-16"))
    _, want = driven(tiny_model, walk, tmp_path)
    _, got = driven(tiny_model, tmp_path / "walk16.bvh", tmp_path)
    np.testing.assert_array_equal(got, want)


def test_a_clip_of_one_frame_or_none_is_refused(tiny_capture, tiny_model, tmp_path):
    skel, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    for n, name in ((1, "one.bvh"), (0, "none.bvh")):
        bvh_write.write_bvh(tmp_path / name, skel, Motion(motion.root_positions[:n], motion.local_rotations[:n],
                                                   motion.fps))
        assert refused(tiny_model, tmp_path / name, tmp_path) == \
            f"{name}: needs at least 2 frames of motion, has {n}"


# -- 2/6. What cannot be driven: a landmark model (CLI) ------------------------------------------------
@pytest.fixture(scope="module")
def landmark_model(tmp_path_factory):
    """A capture imported without a skeleton (5 landmark vertices as pose input) and a model trained on it."""
    from test_landmark_input import _grid_folder
    tmp = tmp_path_factory.mktemp("landmark_model")
    cap, model = tmp / "cap", tmp / "model"
    importers.import_mesh_folder(_grid_folder(tmp / "wave", frames=10), cap, landmarks=5)
    r = cli("train", cap, model, "--preset", "tiny", "--epochs", "2", "--parts", "shape", "--threads", "1")
    assert r.returncode == 0, r.stderr
    return cap, model


def test_a_landmark_model_is_refused_by_the_cli(landmark_model, tiny_capture, tmp_path):
    _, model = landmark_model
    assert refused(model, walk_of(tiny_capture), tmp_path) == f"{model}: {LANDMARK_REFUSAL}"


# -- 3. Zero-length bones (engine and CLI) ------------------------------------------------------------
def test_a_zero_length_arm_bone_is_refused_naming_it(tiny_capture, tiny_model, tmp_path):
    skel, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    bvh_write.write_bvh(tmp_path / "zero_hand.bvh", zeroed(skel, "LeftHand"), motion)
    assert refused(tiny_model, tmp_path / "zero_hand.bvh", tmp_path) == (
        "zero_hand.bvh: zero-length bone LeftForeArm -> LeftHand (joints 'LeftForeArm' and 'LeftHand' at the "
        "same place in the rest pose): it has no direction to retarget; lengthen it (a non-zero OFFSET) or map "
        "other joints")
    # A map naming one joint for two canonical joints is the same bone of no length.
    from deep4d_addon.rig import jointmap
    jm = tmp_path / "doubled.json"
    jointmap.write_preset(jm, dict({c: c for c in skel.names}, LeftHand="LeftForeArm"))
    msg = refused(tiny_model, walk_of(tiny_capture), tmp_path, "--map", jm)
    assert msg == ("walk.bvh: zero-length bone LeftForeArm -> LeftHand (joint 'LeftForeArm' at the same place "
                   "in the rest pose): it has no direction to retarget; lengthen it (a non-zero OFFSET) or map "
                   "other joints"), msg


def test_zero_length_optional_bones_are_placed_like_missing_joints(tiny_capture, tiny_model, tmp_path):
    """A toe or a spine joint on its neighbour: driven, as if the source lacked that joint (finite codes,
    every frame, the root where it was)."""
    skel, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    want = drive.drive_motion(tiny_model, skel, motion)
    assert want["dropped_joints"] == []
    for joints, dropped in ((("LeftToeBase",), ["LeftToeBase"]), (("Spine1",), ["Spine1"]), (("Head",), ["Neck"])):
        got = drive.drive_motion(tiny_model, zeroed(skel, *joints), motion, name="zeroed")
        assert got["frames"] == want["frames"] and np.isfinite(got["codes"]).all(), joints
        assert got["dropped_joints"] == dropped, (joints, got["dropped_joints"])     # said, not silent
        np.testing.assert_allclose(got["root_position"], want["root_position"], atol=0.05, err_msg=str(joints))


# -- 4. Other frame rates ---------------------------------------------------------------------------------
def test_the_same_motion_at_60_and_30_fps_drives_alike(tiny_capture, tiny_model, tmp_path):
    skel, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    bvh_write.write_bvh(tmp_path / "walk60.bvh", skel, resample(motion, 60.0))
    res30, codes30 = driven(tiny_model, walk_of(tiny_capture), tmp_path)
    res60, codes60 = driven(tiny_model, tmp_path / "walk60.bvh", tmp_path)
    assert res60["fps"] == res30["fps"] == 30.0 and res60["frames"] == res30["frames"] == 40
    np.testing.assert_allclose(codes60, codes30, atol=1e-4)           # 1.4e-6 measured
    # 24 fps does not divide: the capture-rate drive covers the file's duration, joints within 2 cm.
    bvh_write.write_bvh(tmp_path / "walk24.bvh", skel, resample(motion, 24.0))
    d24 = drive.drive(tiny_model, tmp_path / "walk24.bvh")
    d30 = drive.drive(tiny_model, walk_of(tiny_capture))
    assert d24["frames"] == int(np.floor(31 / 24 * 30 + 1e-6)) + 1 == 39
    assert np.abs(d24["joints"] - d30["joints"][:39]).max() < 0.02


def test_drive_motion_at_the_callers_rate_has_a_code_for_every_source_frame(tiny_capture, tiny_model):
    """``fps=`` the source's rate (what a Blender scene needs): the source's frame count, first and last frame
    on the source's own; at the capture's rate the codes of the plain drive."""
    skel, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    plain = drive.drive_motion(tiny_model, skel, motion)
    same = drive.drive_motion(tiny_model, skel, motion, fps=motion.fps)
    assert same["frames"] == 40 and same["codes"].dtype == plain["codes"].dtype
    np.testing.assert_allclose(same["codes"], plain["codes"], atol=1e-6)
    for fps in (24.0, 60.0, 25.0):
        m = resample(motion, fps)
        d = drive.drive_motion(tiny_model, skel, m, fps=fps, learnt_space=0.5)
        assert d["frames"] == m.num_frames and d["fps"] == fps, fps
        assert d["codes"].shape[0] == d["root_position"].shape[0] == d["root_rotation"].shape[0] == \
            d["distance"].shape[0] == d["nearest"].shape[0] == m.num_frames
        t_last = (m.num_frames - 1) / fps                       # the last frame is the source's last
        k = t_last * 30.0
        i = int(np.floor(k))
        w = k - i
        want = (1 - w) * plain["root_position"][i] + w * plain["root_position"][min(i + 1, 39)]
        np.testing.assert_allclose(d["root_position"][-1], want, atol=5e-3, err_msg=str(fps))
        np.testing.assert_allclose(np.linalg.norm(d["root_rotation"], axis=1), 1.0, atol=1e-6)
    with pytest.raises(drive.Deep4DError, match=r"mocap: output frame rate must be positive, got 0"):
        drive.drive_motion(tiny_model, skel, motion, fps=0)


# -- 5. Units ---------------------------------------------------------------------------------------------
def test_mocap_in_centimetres_drives_like_metres(tiny_capture, tiny_model, tmp_path):
    skel, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    bvh_write.write_bvh(tmp_path / "walk_cm.bvh", *scaled(skel, motion, 100.0))
    res_m, want = driven(tiny_model, walk_of(tiny_capture), tmp_path)
    res_cm, got = driven(tiny_model, tmp_path / "walk_cm.bvh", tmp_path)
    assert (res_m["scale"], res_cm["scale"]) == (1.0, 0.01)
    np.testing.assert_allclose(got, want, atol=1e-5)
    res_given, given = driven(tiny_model, tmp_path / "walk_cm.bvh", tmp_path, "--scale", "0.01")
    assert res_given["scale"] == 0.01
    np.testing.assert_allclose(given, want, atol=1e-5)


def test_a_height_that_fits_no_unit_is_a_175_m_figure_and_none_is_refused(tiny_capture, tiny_model, tmp_path):
    """5.1 units tall (between metres and CMU units): scaled to 1.75 m, the documented choice; the drive is the
    metre file's (the root follows leg length).  A figure of no height cannot be given units: refused."""
    skel, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    bvh_write.write_bvh(tmp_path / "walk_x3.bvh", *scaled(skel, motion, 3.0))
    height = bvh.figure_height(*bvh.read_bvh(tmp_path / "walk_x3.bvh")[:2])
    assert 2.1 < height < 15
    _, want = driven(tiny_model, walk_of(tiny_capture), tmp_path)
    res, got = driven(tiny_model, tmp_path / "walk_x3.bvh", tmp_path)
    assert res["scale"] == pytest.approx(1.75 / height)
    np.testing.assert_allclose(got, want, atol=1e-5)
    # Every joint on the root: write_bvh gives the leaves 5 cm End Sites, so the figure has a height, and what
    # is refused is the first bone of no length.
    flat = Skeleton(skel.names, skel.parents, np.zeros_like(skel.offsets), {})
    bvh_write.write_bvh(tmp_path / "point.bvh", flat, Motion(np.zeros_like(motion.root_positions),
                                                       motion.local_rotations, motion.fps))
    assert refused(tiny_model, tmp_path / "point.bvh", tmp_path) == (
        "point.bvh: zero-length bone Hips -> Head (joints 'Hips' and 'Head' at the same place in the rest pose): "
        "it has no direction to retarget; lengthen it (a non-zero OFFSET) or map other joints")
    # No height at all: no units to guess.
    (tmp_path / "dot.bvh").write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition "
                                      "Zposition Zrotation Xrotation Yrotation\n End Site\n {\n  OFFSET 0 0 0\n"
                                      " }\n}\nMOTION\nFrames: 2\nFrame Time: 0.0333333\n0 0 0 0 0 0\n"
                                      "0 0 0 0 0 0\n")
    assert refused(tiny_model, tmp_path / "dot.bvh", tmp_path) == \
        "dot.bvh: cannot infer units: the figure has height 0.0"


# -- 7. A BVH lacking an arm ------------------------------------------------------------------------------
def test_a_bvh_without_the_left_arm_names_the_joints_it_lacks(tiny_capture, tiny_model, tmp_path):
    skel, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    bvh_write.write_bvh(tmp_path / "one_arm.bvh", *without(skel, motion, "LeftArm"))
    msg = refused(tiny_model, tmp_path / "one_arm.bvh", tmp_path)
    assert msg == ("one_arm.bvh: cannot retarget, no joint found for LeftArm, LeftForeArm, LeftHand (closest "
                   "naming: canonical; its joints include Hips, Spine, Spine1, Spine2, Neck, Head ...)"), msg
    msg = refused(tiny_model, tmp_path / "one_arm.bvh", tmp_path, "--map", "canonical")
    assert "one_arm.bvh" in msg and "LeftArm" in msg and "LeftForeArm" in msg and "LeftHand" in msg, msg
    assert "RightArm" not in msg, msg


# -- the cgspeed lead-in ----------------------------------------------------------------------------------
def test_skip_lead_in_drops_a_leading_t_pose_frame(tiny_capture, tiny_model, tmp_path):
    skel, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    rest = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (1, skel.num_joints, 1))
    bvh_write.write_bvh(tmp_path / "tpose_walk.bvh", skel,
                  Motion(np.concatenate([motion.root_positions[:1], motion.root_positions]),
                         np.concatenate([rest, motion.local_rotations]), motion.fps))
    _, want = driven(tiny_model, walk_of(tiny_capture), tmp_path)
    res, kept = driven(tiny_model, tmp_path / "tpose_walk.bvh", tmp_path)
    assert res["frames"] == 41 and res["skipped_frames"] == 0, "off by default: a code for every frame"
    res, got = driven(tiny_model, tmp_path / "tpose_walk.bvh", tmp_path, "--skip-lead-in")
    assert res["frames"] == 40 and res["skipped_frames"] == 1
    np.testing.assert_allclose(got, want, atol=1e-5)
    res, same = driven(tiny_model, walk_of(tiny_capture), tmp_path, "--skip-lead-in")
    assert res["skipped_frames"] == 0, "a take without a lead-in keeps its first frame"
    np.testing.assert_array_equal(same, want)


def test_real_cmu_files_start_with_a_t_pose_that_skip_lead_in_drops(shared_data, tiny_model, tmp_path):
    clip = shared_data / "bvh" / "cmu_mb_fairmotion" / "01_01.bvh"
    res, _ = driven(tiny_model, clip, tmp_path, "--skip-lead-in")
    assert res["skipped_frames"] >= 1


# -- Blender: the operator --------------------------------------------------------------------------------

def scene_state(blender, obj) -> dict:
    """What a refused drive must leave as it was."""
    import bpy
    s = obj.deep4d
    return {"bake": {k: np.array(obj[k]).tolist() for k in MOCAP_KEYS if k in obj},
            "mocap": (s.mocap_version, s.mocap_armature, s.mocap_frame_start, s.playback, s.mocap_dropped),
            "frame": bpy.context.scene.frame_current,
            "handler": blender.handlers.on_frame_change_pre in bpy.app.handlers.frame_change_pre,
            "objects": sorted(o.name for o in bpy.data.objects)}


def drive_refused(blender, obj, says: str, **kw):
    import bpy
    activate(obj)
    before = scene_state(blender, obj)
    with pytest.raises(RuntimeError) as e:
        bpy.ops.deep4d.drive_from_armature(**kw)
    assert str(e.value).strip() == f"Error: {says}", str(e.value)
    assert scene_state(blender, obj) == before


@pytest.fixture
def baked(blender, character, tiny_capture):
    """The character driven once from the imported walk (the bake a refusal must keep), playing the model, at
    scene frame 7."""
    import bpy
    import_bvh(walk_of(tiny_capture), "WalkMocap", update_scene_fps=False)
    activate(character)
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap") == {'FINISHED'}
    character.deep4d.playback = 'MODEL'
    bpy.context.scene.frame_set(7)
    return character


def test_armatures_that_cannot_drive_are_refused_and_the_scene_kept(blender, baked, tiny_capture):
    import bpy
    obj = baked
    drive_refused(blender, obj, "no armature given: name an armature object with an action (a BVH imported "
                  "with File > Import > Motion Capture, or an FBX mocap)", armature="")
    # An action of one key: one frame.
    one = import_bvh(walk_of(tiny_capture), "OneKey", update_scene_fps=False)
    one.animation_data.action = None
    activate(one)
    one.pose.bones["Hips"].keyframe_insert("location", frame=5)
    drive_refused(blender, obj, f"armature 'OneKey': its action {one.animation_data.action.name!r} spans one "
                  "frame (5); mocap needs at least 2", armature="OneKey")
    # An action, but no bones.
    empty = bpy.data.objects.new("NoBones", bpy.data.armatures.new("NoBones"))
    bpy.context.scene.collection.objects.link(empty)
    empty.animation_data_create()
    empty.animation_data.action = bpy.data.objects["WalkMocap"].animation_data.action
    drive_refused(blender, obj, "armature 'NoBones' has no bones", armature="NoBones")


def test_a_bone_shortened_to_nothing_is_refused_naming_it(blender, baked, tiny_capture):
    """Blender keeps a bone whose head and tail were made equal (about 2e-6 m long: above the operator's own
    MIN_BONE_LENGTH check); what the drive sees is the child's head on the parent's, refused by the engine
    naming the bone.  The same from a BVH whose hand OFFSET is zero, imported by Blender."""
    import bpy
    obj = baked
    arm = import_bvh(tiny_capture / "bvh" / "walk.bvh", "ShortArm", update_scene_fps=False)
    activate(arm)
    bpy.ops.object.mode_set(mode='EDIT')
    fore, hand = arm.data.edit_bones["LeftForeArm"], arm.data.edit_bones["LeftHand"]
    hand.use_connect = False
    fore.tail = fore.head.copy()
    hand.head = fore.head.copy()
    bpy.ops.object.mode_set(mode='OBJECT')
    assert "LeftForeArm" in arm.data.bones and arm.data.bones["LeftForeArm"].length < 1e-5
    says = ("armature 'ShortArm': zero-length bone LeftForeArm -> LeftHand (joints 'LeftForeArm' and "
            "'LeftHand' at the same place in the rest pose): it has no direction to retarget; lengthen it (a "
            "non-zero OFFSET) or map other joints")
    drive_refused(blender, obj, says, armature="ShortArm")
    skel, motion, _ = bvh.load_bvh(tiny_capture / "bvh" / "walk.bvh")
    from pathlib import Path
    zero = Path(bpy.app.tempdir or "/tmp") / "deep4d_zero_hand.bvh"
    bvh_write.write_bvh(zero, zeroed(skel, "LeftHand"), motion)
    import_bvh(zero, "ZeroHand", update_scene_fps=False)
    drive_refused(blender, obj, says.replace("ShortArm", "ZeroHand"), armature="ZeroHand")


def test_a_toe_on_its_foot_is_placed_as_missing_and_the_panel_says_so(blender, baked, tiny_capture):
    """A BVH whose toe OFFSET is zero, imported by Blender: baked and live drives go ahead, placing the toe
    as if the armature lacked it, and the character records it (mocap_dropped) for the panel; a drive
    from a whole armature clears it."""
    import bpy
    from pathlib import Path
    from _support import FakeLayout
    obj = baked
    assert obj.deep4d.mocap_dropped == ""
    skel, motion, _ = bvh.load_bvh(tiny_capture / "bvh" / "walk.bvh")
    zero = Path(bpy.app.tempdir or "/tmp") / "deep4d_zero_toe.bvh"
    bvh_write.write_bvh(zero, zeroed(skel, "LeftToeBase"), motion)
    import_bvh(zero, "ZeroToe", update_scene_fps=False)
    for live in (False, True):
        activate(obj)
        assert bpy.ops.deep4d.drive_from_armature(armature="ZeroToe", live=live) == {'FINISHED'}
        assert obj.deep4d.mocap_dropped == "LeftToeBase", live
        labels = FakeLayout().draw_panel(bpy.types.DEEP4D_PT_character, bpy.context).labels()
        assert "Placed as if missing (a zero-length bone): LeftToeBase" in labels, labels
    obj.deep4d.mocap_live = False
    assert bpy.ops.deep4d.drive_from_armature(armature="WalkMocap") == {'FINISHED'}
    assert obj.deep4d.mocap_dropped == ""
    labels = FakeLayout().draw_panel(bpy.types.DEEP4D_PT_character, bpy.context).labels()
    assert not any(t.startswith("Placed as if missing") for t in labels), labels


def test_a_landmark_model_is_refused_by_the_operator_and_the_bake_kept(blender, landmark_model, tiny_capture):
    import bpy
    cap, model = landmark_model
    assert bpy.ops.deep4d.import_capture(directory=str(cap)) == {'FINISHED'}
    obj = bpy.context.active_object
    assert bpy.ops.deep4d.load_model(directory=str(model)) == {'FINISHED'}
    # A bake from before (what an earlier model left), to be kept.
    for k, n in zip(MOCAP_KEYS, (4 * 8, 4 * 3, 4 * 4, 4)):
        obj[k] = np.linspace(0.0, 1.0, n, dtype=np.float32)
    obj.deep4d.mocap_version, obj.deep4d.mocap_armature, obj.deep4d.mocap_frame_start = 3, "Earlier", 2
    import_bvh(tiny_capture / "bvh" / "walk.bvh", "WalkMocap", update_scene_fps=False)
    drive_refused(blender, obj, f"{model}: {LANDMARK_REFUSAL}", armature="WalkMocap")


def test_a_24_fps_scene_gets_a_code_for_every_frame_of_the_action(blender, character, tiny_capture):
    """The 30 fps walk imported into a 24 fps scene with the importer's frame-rate scaling: its action spans
    frames 1-32; the bake has 32 codes and the root follows the armature's hips to the last frame."""
    import bpy
    scene, obj = bpy.context.scene, character
    scene.render.fps = 24
    try:
        arm = import_bvh(tiny_capture / "bvh" / "walk.bvh", "Walk24", use_fps_scale=True,
                         update_scene_fps=False)
        start, end = blender.operators.drive_ops.action_frames(arm)
        assert (start, end) == (1, 32)
        activate(obj)
        assert bpy.ops.deep4d.drive_from_armature(armature="Walk24") == {'FINISHED'}
        pos = np.array(obj["deep4d_mocap_root_position"]).reshape(-1, 3)
        hips = {}
        for f in (1, 16, end):
            scene.frame_set(f)
            hips[f] = np.array(arm.matrix_world @ arm.pose.bones["Hips"].head)
        np.testing.assert_allclose(pos[0], hips[1], atol=3e-3)
        np.testing.assert_allclose(pos[15], hips[16], atol=3e-3)
        assert len(pos) == end - start + 1, f"{len(pos)} codes for the action's {end - start + 1} frames"
        np.testing.assert_allclose(pos[-1], hips[end], atol=3e-3)
    finally:
        scene.render.fps = 30


# -- issue 23 item 7: the training capture checked against the model, cheaply ---------------------------------
def _own_copy(tiny_capture, tiny_model, tmp_path):
    """A copy of the tiny capture and of the tiny model whose model.json names that copy (same checksum)."""
    import shutil
    cap, model = tmp_path / "capture", tmp_path / "model"
    shutil.copytree(tiny_capture, cap)
    shutil.copytree(tiny_model, model)
    m = json.loads((model / "model.json").read_text())
    m["capture"]["path"] = str(cap)
    (model / "model.json").write_text(json.dumps(m, indent=1))
    return cap, model


def _move_joint(cap, sequence="walk", joint=3, by=0.3, keep_times=False):
    """Joint ``joint`` of every frame of ``sequence`` moved ``by`` metres along x, the file rewritten in place
    (with ``keep_times`` its modification time put back, as a copy tool that keeps times would)."""
    import os
    p = cap / sequence / "joints.npy"
    st = p.stat()
    a = np.load(p)
    a[:, joint, 0] += by
    np.save(p, a)
    if keep_times:
        os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))


def _another_capture(model, cap) -> str:
    return (f"{model}: model trained on another capture than {cap} (the checksum of its files differs: another "
            "capture of the same body, or this one changed since); train it on this capture")


def test_a_training_capture_with_a_moved_joint_is_refused_by_drive(tiny_capture, tiny_model, tmp_path):
    """Before: drive read the moved joint as the rest skeleton and exited 0 with meshes 0.20 m off; now the
    one line Load Model gives."""
    cap, model = _own_copy(tiny_capture, tiny_model, tmp_path)
    driven(model, walk_of(tiny_capture), tmp_path)                 # as trained: drives
    _move_joint(cap)
    before = tree_digest(cap)
    assert refused(model, walk_of(tiny_capture), tmp_path) == _another_capture(model, cap)
    assert tree_digest(cap) == before


def test_the_check_hashes_the_capture_once_then_reads_stamps(tiny_capture, tiny_model, tmp_path, monkeypatch):
    """Cheap at paper scale: the first drive hashes the capture's files, later ones (this process or another:
    the stamps are in the user's cache) stat them only; a rewritten file, even with its modification time put
    back (ctime moves), is hashed again and refused."""
    from deep4d_addon.model import checksums, modelfile
    from deep4d_addon.core.errors import Deep4DError
    cap, model = _own_copy(tiny_capture, tiny_model, tmp_path)
    monkeypatch.setenv("DEEP4D_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(checksums, "_VERIFIED", {})
    hashed = []
    real = checksums._hash_file
    monkeypatch.setattr(checksums, "_hash_file", lambda h, p, *a: (hashed.append(p.name), real(h, p, *a)))
    mf = modelfile.ModelFolder.open(model)
    drive.training_capture(mf)
    files = len(hashed)
    assert files >= 2 + 2 * len(mf.sequence_names) and "vertices.npy" in hashed
    hashed.clear()
    drive.training_capture(mf)                                      # this process
    monkeypatch.setattr(checksums, "_VERIFIED", {})
    drive.training_capture(mf)                                      # another process: the cache file
    assert hashed == [], "stamps unchanged: nothing hashed"
    assert (tmp_path / "cache" / checksums.VERIFIED_JSON).is_file()
    _move_joint(cap, keep_times=True)
    with pytest.raises(Deep4DError) as e:
        drive.training_capture(mf)
    assert str(e.value) == _another_capture(model, cap)
    assert len(hashed) == files


# -- issue 23 item 12: Frame Time 1e308 ---------------------------------------------------------------------
@pytest.mark.parametrize("frame_time", ["1e308", "61"])
def test_a_frame_time_past_a_minute_is_one_line(tiny_capture, tiny_model, tmp_path, frame_time):
    """Before: Frame Time 1e308 raised OverflowError in the resampler (a traceback)."""
    lines = walk_of(tiny_capture).read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("Frame Time"))
    lines[at] = f"Frame Time: {frame_time}"
    slow = tmp_path / "slow.bvh"
    slow.write_text("\n".join(lines) + "\n")
    assert refused(tiny_model, slow, tmp_path) == (f"slow.bvh line {at + 1}: Frame Time {frame_time} is too long "
                                                   "(at most 60 s a frame)")


def test_the_resampler_refuses_a_motion_past_its_frame_limit(tiny_capture):
    """Any caller (a Blender scene, code): a motion whose resampled frames overflow or pass the limit."""
    from deep4d_addon.core.errors import Deep4DError
    _, motion, _ = bvh.load_bvh(walk_of(tiny_capture))
    for fps, count in ((1e-308, "infinitely many"), (1e-4, "1.17e+07")):
        with pytest.raises(Deep4DError) as e:
            resample(Motion(motion.root_positions, motion.local_rotations, fps), 30.0, "walk.bvh")
        assert str(e.value) == (f"walk.bvh: 40 frames at {fps:.6g} fps are {count} frames at 30 fps, more than the "
                                "2,000,000 a drive makes")


# -- issue 23 item 13: an OFFSET of 1e308, a scale of 1e-308 ---------------------------------------------------
def test_an_offset_of_1e308_names_the_offset_not_a_zero_length_bone(tiny_capture, tiny_model, tmp_path):
    """Before: the unit guess scaled the figure by 1.75 / 1e308 and every other bone was "zero-length bone
    Hips -> Head"."""
    lines = walk_of(tiny_capture).read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.strip().startswith("OFFSET") and i > 5)
    joint = next(lines[i].split()[-1] for i in range(at, 0, -1) if lines[i].strip().startswith("JOINT"))
    lines[at] = lines[at].split("OFFSET")[0] + "OFFSET 0 1e308 0"
    far = tmp_path / "far.bvh"
    far.write_text("\n".join(lines) + "\n")
    assert refused(tiny_model, far, tmp_path) == (f"far.bvh line {at + 1}: OFFSET of JOINT {joint} is 0 1e+308 0: "
                                                  "more than 1e+06 file units; not a figure's bone")


@pytest.mark.parametrize("scale", ["1e-308", "1e-5", "1000"])
def test_a_scale_that_makes_no_figure_names_the_scale(tiny_capture, tiny_model, tmp_path, scale):
    """Before: ``--scale 1e-308`` was "zero-length bone Hips -> Head"."""
    skel, motion, _ = bvh.read_bvh(walk_of(tiny_capture))
    height = bvh.figure_height(skel, motion)
    got = refused(tiny_model, walk_of(tiny_capture), tmp_path, "--scale", scale)
    assert got == (f"walk.bvh: at scale {float(scale):g} metres a file unit the figure is {height * float(scale):.3g} "
                   "m tall, not from 0.01 to 1000 m; check the scale")
