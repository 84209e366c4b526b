"""BVH reading, writing and unit inference (deep4d_addon.io.bvh, bvh_hierarchy and bvh_write)."""
from functools import lru_cache

import numpy as np
import pytest

from deep4d_addon.io import bvh, bvh_write
from deep4d_addon.rig import quat
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.rig.skeleton import Motion, Skeleton, forward_kinematics

# file -> (joints, frames, fps) as SOURCES.md states them
REAL_FILES = {
    "cmu_mb_fairmotion/01_01.bvh": (31, 2752, 120),
    "xia_cmu_skeleton/neutral_01_000.bvh": (31, 327, 120),
    "xia_cmu_skeleton/angry_13_000.bvh": (31, 140, 120),
    "cmu_3dsmax_bvh11/131_03.bvh": (31, 1102, 120),
    "cmu_daz_acrnn/salsa_10.bvh": (43, 1198, 120),
    "cmu_daz_acrnn/martial_07.bvh": (43, 1473, 120),
    "mixamo_ganimator/Walk-In-Circle.bvh": (65, 753, 60),
    "mixamo_ganimator/Baseball-Milling-Idle.bvh": (65, 1264, 60),
    "cmu_iclone_cc3/002_03.bvh": (101, 86, 60),
}
# Head and feet joints in each naming convention.
def _head_feet(sk):
    names = set(sk.names)
    for trio in (("Head", "LeftFoot", "RightFoot"), ("Head", "LeftAnkle", "RightAnkle"),
                 ("head", "lFoot", "rFoot"), ("mixamorig7:Head", "mixamorig7:LeftFoot", "mixamorig7:RightFoot"),
                 ("CC_Base_Head", "CC_Base_L_Foot", "CC_Base_R_Foot")):
        if names.issuperset(trio):
            return [sk.index(n) for n in trio]
    raise AssertionError("no head/feet names in " + sk.names[0])


@lru_cache(maxsize=None)
def _read(path):
    return bvh.read_bvh(path)


@lru_cache(maxsize=None)
def _load(path):
    return bvh.load_bvh(path)


def _write(tmp_path, text, name="test.bvh", newline="\n"):
    p = tmp_path / name
    p.write_bytes(text.replace("\n", newline).encode())
    return p


SMALL = """HIERARCHY
ROOT Hips
{
\tOFFSET 0.0 90.0 0.0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Left Leg
\t{
\t\tOFFSET 10.0 -40.0 0.0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0.0 -45.0 5.0
\t\t}
\t}
\tJOINT Chest
\t{
\t\tOFFSET 0.0 30.0 0.0
\t\tCHANNELS 6 Xposition Yposition Zposition Yrotation Zrotation Xrotation
\t\tJOINT Head
\t\t{
\t\t\tOFFSET 0 25 0
\t\t\tCHANNELS 3 Zrotation Yrotation Xrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 20 0
\t\t\t}
\t\t}
\t}
}
MOTION
Frames: 3
Frame Time: 0.04
1 90 2 10 20 30 5 -5 15 0 31 1 0 0 90 45 0 0
2 91 3 0 0 0 0 0 0 0 30 0 0 0 0 0 0 0
3 92 4 -90 0 0 0 90 0 1 29 0 0 0 0 0 0 0
"""


def test_small_file_channels_orders_and_end_sites(tmp_path):
    sk, mo, info = bvh.read_bvh(_write(tmp_path, SMALL))
    assert sk.names == ["Hips", "Left_Leg", "Chest", "Head"]          # spaces joined as Blender does
    assert sk.parents == [-1, 0, 0, 2]
    assert info.rotation_orders == ["ZXY", "XYZ", "YZX", "ZYX"]
    assert info.channels[2] == ["Xposition", "Yposition", "Zposition", "Yrotation", "Zrotation", "Xrotation"]
    assert info.columns == [0, 6, 9, 15] and info.num_channels == 18
    assert info.num_frames == 3 and info.frame_time == 0.04 and mo.fps == pytest.approx(25.0)
    np.testing.assert_allclose(sk.end_sites[1], [0, -45, 5])
    np.testing.assert_allclose(sk.end_sites[3], [0, 20, 0])
    assert 0 not in sk.end_sites and 2 not in sk.end_sites
    np.testing.assert_allclose(mo.root_positions, [[1, 90, 2], [2, 91, 3], [3, 92, 4]])
    # Rotations: intrinsic, in each joint's own channel order.
    np.testing.assert_allclose(mo.local_rotations[0, 0], quat.from_euler([10, 20, 30], "ZXY", degrees=True))
    np.testing.assert_allclose(mo.local_rotations[0, 1], quat.from_euler([5, -5, 15], "XYZ", degrees=True))
    np.testing.assert_allclose(mo.local_rotations[0, 2], quat.from_euler([0, 0, 90], "YZX", degrees=True))
    np.testing.assert_allclose(mo.local_rotations[0, 3], quat.from_euler([45, 0, 0], "ZYX", degrees=True))
    # Position channels on a non-root joint: local translations, rest offsets elsewhere.
    assert mo.local_translations is not None and mo.local_translations.shape == (3, 4, 3)
    np.testing.assert_allclose(mo.local_translations[:, 2], [[0, 31, 1], [0, 30, 0], [1, 29, 0]])
    np.testing.assert_allclose(mo.local_translations[:, 1], np.tile([10, -40, 0], (3, 1)))
    np.testing.assert_allclose(mo.local_translations[:, 3], np.tile([0, 25, 0], (3, 1)))
    # Frame 2: root turned -90 about Z, so the chest (1, 29, 0) lands at root + (29, -1, 0).
    pos, _ = forward_kinematics(sk, mo)
    np.testing.assert_allclose(pos[2, 2], [3 + 29, 92 - 1, 4], atol=1e-9)


@pytest.mark.parametrize("newline", ["\r\n", "\r", "mixed"])
def test_line_endings(tmp_path, newline):
    if newline == "mixed":
        lines = SMALL.split("\n")
        text = "".join(l + ("\r\n" if i % 2 else "\n") for i, l in enumerate(lines))
        p = tmp_path / "mixed.bvh"
        p.write_bytes(text.encode())
    else:
        p = _write(tmp_path, SMALL, newline=newline)
    ref = bvh.read_bvh(_write(tmp_path, SMALL, name="ref.bvh"))
    sk, mo, info = bvh.read_bvh(p)
    assert sk.names == ref[0].names and info.num_frames == 3
    np.testing.assert_allclose(mo.local_rotations, ref[1].local_rotations)


def test_root_without_position_channels_stays_at_offset(tmp_path):
    text = ("HIERARCHY\nROOT A\n{\n OFFSET 1 2 3\n CHANNELS 3 Yrotation Xrotation Zrotation\n"
            " JOINT B\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n"
            "  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.5\n"
            "90 0 0 0 0 0\n0 0 0 0 0 0\n\n")
    sk, mo, info = bvh.read_bvh(_write(tmp_path, text))
    np.testing.assert_allclose(mo.root_positions, [[1, 2, 3], [1, 2, 3]])
    assert mo.local_translations is None and info.rotation_orders == ["YXZ", "ZXY"]
    pos, _ = forward_kinematics(sk, mo)
    np.testing.assert_allclose(pos[:, 1], [[1, 3, 3], [1, 3, 3]], atol=1e-12)   # 90 about Y keeps +Y


BAD = {
    "empty": ("", "the file is empty"),
    "no hierarchy": ("ROOT A\n{\n OFFSET 0 0 0\n}\n", "line 1: expected HIERARCHY"),
    "no brace": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
                 " JOINT LeftLeg\n OFFSET 0 1 0\n}\n}\nMOTION\nFrames: 0\nFrame Time: 0.1\n",
                 "line 7: expected '{' after JOINT LeftLeg"),
    "unclosed": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
                 " JOINT LeftLeg\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n}\n"
                 "MOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0 0 0 0\n", "unclosed '{'"),
    "extra close": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n}\n"
                    "MOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0\n", "line 7: '}' without matching '{'"),
    "no motion": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n",
                  "no MOTION section"),
    "motion keyword lost": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n"
                            "Frames: 1\n", "line 7: unexpected 'Frames:' after the hierarchy"),
    "bad offset": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 x 0\n}\nMOTION\nFrames: 0\nFrame Time: 0.1\n",
                   "line 4: OFFSET: 'x' is not a number"),
    "bad channel": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Wrotation\n}\n"
                    "MOTION\nFrames: 0\nFrame Time: 0.1\n", "line 5: unknown channel 'Wrotation'"),
    "channel count": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Zrotation Xrotation Yrotation\n}\n"
                      "MOTION\nFrames: 0\nFrame Time: 0.1\n", "line 5: CHANNELS of Hips says 6 but lists 3"),
    "frame count": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n"
                    "MOTION\nFrames: 100\nFrame Time: 0.1\n" + "0 0 0\n" * 98,
                    ": the file is truncated: line 8 says 100 frames, MOTION has 98 rows and the rows end at line 107"),
    "row length": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n"
                   "MOTION\nFrames: 3\nFrame Time: 0.1\n0 0 0\n0 0\n0 0 0\n",
                   " frame 1 (line 11): 2 values, expected 3"),
    "not a number": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n"
                     "MOTION\nFrames: 3\nFrame Time: 0.1\n0 0 0\n0 0 0\n0 abc 0\n",
                     " frame 2 (line 12): 'abc' is not a number"),
    "no frames line": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n"
                       "MOTION\nFrame Time: 0.1\n", "line 8: expected 'Frames: N'"),
    "zero frame time": ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n"
                        "MOTION\nFrames: 0\nFrame Time: 0\n", "line 9: Frame Time must be positive"),
    "no offset": ("HIERARCHY\nROOT Hips\n{\n CHANNELS 3 Zrotation Xrotation Yrotation\n}\n"
                  "MOTION\nFrames: 0\nFrame Time: 0.1\n", "line 2: JOINT Hips has no OFFSET"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_names_file_and_place(tmp_path, case):
    text, expected = BAD[case]
    p = _write(tmp_path, text, name="walk.bvh")
    with pytest.raises(Deep4DError) as e:
        bvh.read_bvh(p)
    msg = str(e.value)
    assert msg.startswith("walk.bvh"), msg
    assert expected in msg, msg
    assert "\n" not in msg


def test_missing_file_is_a_deep4d_error(tmp_path):
    with pytest.raises(Deep4DError, match="nothere.bvh"):
        bvh.read_bvh(tmp_path / "nothere.bvh")


# ---------------------------------------------------------------------------------------------------------
# Real files

@pytest.mark.parametrize("rel", sorted(REAL_FILES))
def test_real_files_parse(shared_data, rel):
    joints, frames, fps = REAL_FILES[rel]
    sk, mo, info = _read(str(shared_data / "bvh" / rel))
    assert sk.num_joints == joints
    assert mo.num_frames == frames == info.num_frames
    assert mo.fps == pytest.approx(fps, rel=1e-3)
    assert mo.local_rotations.shape == (frames, joints, 4)
    assert np.all(np.isfinite(mo.local_rotations)) and np.all(np.isfinite(mo.root_positions))
    np.testing.assert_allclose(np.linalg.norm(mo.local_rotations, axis=-1), 1.0, atol=1e-9)
    assert len(sk.end_sites) > 0


def test_real_file_details(shared_data):
    d = shared_data / "bvh"
    sk, mo, info = _read(str(d / "cmu_3dsmax_bvh11/131_03.bvh"))
    assert info.rotation_orders[sk.index("Hips")] == "ZYX"
    assert info.rotation_orders[sk.index("LeftShoulder")] == "ZXY"       # per-joint order differs
    assert len(info.channels[0]) == 6 and all(len(c) == 3 for c in info.channels[1:])
    sk, mo, info = _read(str(d / "cmu_daz_acrnn/martial_07.bvh"))
    assert sk.names[0] == "hip" and info.rotation_orders[1] == "ZXY"
    sk, mo, info = _read(str(d / "mixamo_ganimator/Walk-In-Circle.bvh"))
    assert sk.names[0] == "mixamorig7:Hips" and set(info.rotation_orders) == {"XYZ"}
    sk, mo, info = _read(str(d / "cmu_iclone_cc3/002_03.bvh"))
    assert sk.names[0] == "RL_BoneRoot"
    # Its rest pose is not upright; the first frame is.
    rest = sk.rest_positions()
    assert np.ptp(rest[:, 1]) < 150.0
    assert 150.0 < bvh.figure_height(sk, mo) < 200.0


def test_large_file_loads_whole(shared_data):
    """2,752 frames of 96 channels (its speed against Blender's importer: bench/bench_io.py)."""
    path = shared_data / "bvh" / "cmu_mb_fairmotion" / "01_01.bvh"
    sk, mo, info = bvh.read_bvh(path)
    assert info.num_channels == 96 and mo.num_frames == 2752
    assert np.isfinite(mo.root_positions).all() and mo.root_positions.shape == (2752, 3)


@pytest.mark.parametrize("rel", sorted(REAL_FILES))
def test_load_bvh_gives_standing_figure_z_up(shared_data, rel):
    sk, mo, s = _load(str(shared_data / "bvh" / rel))
    cmu_units = rel.startswith(("cmu_mb", "xia_cmu", "cmu_3dsmax"))
    assert s == pytest.approx(bvh.CMU_UNIT if cmu_units else 0.01)
    # Stature as load_bvh measures it, now in metres along Z.  CMU skeletons stop at the skull (the Xia
    # files' head End Site has zero length), so they measure 1.35-1.5 m; Mixamo's HeadTop End Site makes 2.0.
    assert 1.3 < bvh.figure_height(sk, mo, up=2) < 2.05
    pos, _ = forward_kinematics(sk, mo)
    head, lf, rf = _head_feet(sk)
    first = pos[:5]
    assert np.all(np.ptp(first[..., 2], axis=-1) > 1.2)
    # Upright and Z up: head well above both feet, and nowhere near a body length away from them sideways.
    assert np.all(first[:, head, 2] > np.maximum(first[:, lf, 2], first[:, rf, 2]) + 0.9)
    between = 0.5 * (first[:, lf, :2] + first[:, rf, :2])
    assert np.all(np.linalg.norm(first[:, head, :2] - between, axis=-1) < 0.75)   # a run leans 0.55 m


@pytest.mark.parametrize("rel", ["xia_cmu_skeleton/neutral_01_000.bvh", "mixamo_ganimator/Walk-In-Circle.bvh"])
def test_walk_root_travels_horizontally(shared_data, rel):
    sk, mo, s = _load(str(shared_data / "bvh" / rel))
    root = mo.root_positions
    step = np.linalg.norm(np.diff(root[:, :2], axis=0), axis=1)
    assert step.sum() > 2.0                                   # metres walked
    assert np.ptp(root[:, 2]) < 0.15                          # hips bob, they do not climb
    assert 0.7 < np.median(root[:, 2]) < 1.2


def test_guess_scale_bands():
    assert bvh.guess_scale(1.75) == 1.0
    assert bvh.guess_scale(24.0) == pytest.approx(0.0254 / 0.45)
    assert bvh.guess_scale(68.0) == 0.0254
    assert bvh.guess_scale(170.0) == 0.01
    assert bvh.guess_scale(5.0) == pytest.approx(0.35)
    assert bvh.guess_scale(1750.0) == pytest.approx(0.001)
    with pytest.raises(Deep4DError):
        bvh.guess_scale(0.0)


def test_load_bvh_explicit_scale(tmp_path):
    p = _write(tmp_path, SMALL)
    sk, mo, s = bvh.load_bvh(p, scale=0.5)
    assert s == 0.5
    np.testing.assert_allclose(mo.root_positions[0], [0.5, -1.0, 45.0])      # (1, 90, 2) Y up -> Z up, halved
    sk, mo, s = bvh.load_bvh(p)                                                 # 180 units tall -> cm
    assert s == 0.01
    with pytest.raises(Deep4DError, match="test.bvh"):
        bvh.load_bvh(p, scale="metres")


# ---------------------------------------------------------------------------------------------------------
# Writing

def _random_scene(rng, T=40, translations=False):
    """A Z-up skeleton whose index order is not depth-first, with a lively motion."""
    names = ["root", "spine", "lleg", "head", "lfoot", "rleg", "rfoot"]
    parents = [-1, 0, 0, 1, 2, 0, 5]
    offsets = [[0, 0, 1.0], [0, 0.02, 0.3], [0.1, 0, -0.05], [0, 0, 0.4], [0, 0, -0.9], [-0.1, 0, -0.05],
               [0, 0, -0.9]]
    sk = Skeleton(names, parents, offsets, {3: np.array([0, 0, 0.2])})
    # Large, wrapping but continuous rotations (as mocap is), plus one gimbal-locked frame.
    angles = rng.uniform(-170, 170, size=(1, 7, 3)) + np.cumsum(rng.normal(scale=25.0, size=(T, 7, 3)), axis=0)
    angles[0, 1] = [30, 90, -20]
    rot = quat.from_euler(angles, "XYZ", degrees=True)
    root = np.cumsum(rng.normal(scale=0.05, size=(T, 3)), axis=0) + [0, 0, 1.0]
    trans = None
    if translations:
        trans = np.repeat(sk.offsets[None], T, axis=0)
        trans[:, 1] += rng.normal(scale=0.05, size=(T, 3))
    return sk, Motion(root, rot, 30.0, trans)


@pytest.mark.parametrize("order,translations", [("ZXY", False), ("XYZ", True), ("ZYX", False), ("YZX", True)])
def test_write_read_round_trip(tmp_path, order, translations):
    rng = np.random.default_rng(len(order) + translations)
    sk, mo = _random_scene(rng, translations=translations)
    out = tmp_path / "out.bvh"
    bvh_write.write_bvh(out, sk, mo, order=order)
    assert not (tmp_path / "out.bvh.tmp").exists()
    sk2, mo2, info = bvh.read_bvh(out)
    assert info.rotation_orders == [order] * 7
    assert info.channels[0][:3] == ["Xposition", "Yposition", "Zposition"]
    moved = {sk2.names[j] for j, c in enumerate(info.channels) if j and len(c) == 6}
    assert moved == ({"spine"} if translations else set())
    assert mo2.fps == pytest.approx(30.0)
    zsk, zmo, s = bvh.load_bvh(out, scale=1.0)
    want, _ = forward_kinematics(sk, mo)
    got, _ = forward_kinematics(zsk, zmo)
    order_map = [zsk.index(n) for n in sk.names]
    assert zsk.names != sk.names                      # written depth-first
    np.testing.assert_allclose(got[:, order_map], want, atol=1e-5)
    # The file itself is Y up: the head is above the root along +Y.
    rest = sk2.rest_positions()
    assert rest[sk2.index("head"), 1] > rest[sk2.index("root"), 1] + 0.5
    # End Sites: the given one, and a short one on each leaf that had none.
    np.testing.assert_allclose(sk2.end_sites[sk2.index("head")], [0, 0.2, 0], atol=1e-6)
    foot_end = sk2.end_sites[sk2.index("lfoot")]
    assert 0.0 < np.linalg.norm(foot_end) < 0.9 and foot_end[1] < 0


def test_write_rejects_bad_input(tmp_path):
    sk = Skeleton(["a", "b"], [-1, -1], [[0, 0, 0], [1, 0, 0]])
    mo = Motion(np.zeros((1, 3)), quat.identity((1, 2)), 30.0)
    with pytest.raises(Deep4DError, match="x.bvh.*root"):
        bvh_write.write_bvh(tmp_path / "x.bvh", sk, mo)
    sk = Skeleton(["a", "b"], [-1, 0], [[0, 0, 0], [1, 0, 0]])
    with pytest.raises(Deep4DError, match="rotation order"):
        bvh_write.write_bvh(tmp_path / "x.bvh", sk, mo, order="XXY")
    assert not (tmp_path / "x.bvh").exists()


def test_write_round_trip_real_file(shared_data, tmp_path):
    sk, mo, s = _load(str(shared_data / "bvh" / "cmu_daz_acrnn/salsa_10.bvh"))
    out = tmp_path / "salsa_m.bvh"
    bvh_write.write_bvh(out, sk, mo)
    zsk, zmo, s2 = bvh.load_bvh(out)
    assert s2 == 1.0                                    # written in metres, recognised as such
    want, _ = forward_kinematics(sk, mo)
    got, _ = forward_kinematics(zsk, zmo)
    np.testing.assert_allclose(got[:, [zsk.index(n) for n in sk.names]], want, atol=1e-5)


# ---------------------------------------------------------------------------------------------------------
# Cross-check with Blender's own importer

def _blender_heads(path, names, frames, scale):
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(filepath=str(path), global_scale=scale)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    scene = bpy.context.scene
    out = np.zeros((len(frames), len(names), 3))
    for i, f in enumerate(frames):
        scene.frame_set(f + 1)                         # the importer puts BVH frame 0 on scene frame 1
        for j, n in enumerate(names):
            out[i, j] = tuple(arm.matrix_world @ arm.pose.bones[n].head)
    return out


@pytest.mark.parametrize("rel", ["xia_cmu_skeleton/angry_13_000.bvh", "cmu_3dsmax_bvh11/131_03.bvh",
                                 "cmu_iclone_cc3/002_03.bvh"])
def test_matches_blender_importer(shared_data, rel):
    path = shared_data / "bvh" / rel
    sk, mo, s = _load(str(path))
    frames = [0, 1, 7, mo.num_frames // 2, mo.num_frames - 1]
    heads = _blender_heads(path, sk.names, frames, s)
    pos, _ = forward_kinematics(sk, mo)
    np.testing.assert_allclose(heads, pos[frames], atol=2e-5)


def test_written_file_matches_blender_importer_defaults(tmp_path):
    rng = np.random.default_rng(7)
    sk, mo = _random_scene(rng, T=12, translations=True)
    out = tmp_path / "scene.bvh"
    bvh_write.write_bvh(out, sk, mo)
    frames = [0, 3, 11]
    heads = _blender_heads(out, sk.names, frames, 1.0)
    pos, _ = forward_kinematics(sk, mo)
    np.testing.assert_allclose(heads, pos[frames], atol=2e-5)
