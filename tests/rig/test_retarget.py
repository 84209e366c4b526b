"""Position-based retargeting (deep4d_addon.rig.retarget)."""
from functools import lru_cache

import numpy as np
import pytest

from deep4d_addon.io import bvh
from deep4d_addon.rig import quat
from deep4d_addon.rig import retarget as rt
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.rig.skeleton import Motion, Skeleton, forward_kinematics

REAL_FILES = [
    "cmu_mb_fairmotion/01_01.bvh", "xia_cmu_skeleton/neutral_01_000.bvh", "xia_cmu_skeleton/angry_13_000.bvh",
    "cmu_3dsmax_bvh11/131_03.bvh", "cmu_daz_acrnn/salsa_10.bvh", "cmu_daz_acrnn/martial_07.bvh",
    "mixamo_ganimator/Walk-In-Circle.bvh", "mixamo_ganimator/Baseball-Milling-Idle.bvh",
    "cmu_iclone_cc3/002_03.bvh",
]
WALKS = ["xia_cmu_skeleton/neutral_01_000.bvh", "mixamo_ganimator/Walk-In-Circle.bvh"]
EDGES = [(rt.CANONICAL_JOINTS[p], c) for c, p in zip(rt.CANONICAL_JOINTS, rt.CANONICAL_PARENTS) if p >= 0]


def _target(arm_drop_deg=0.0, legs=1.0):
    """Canonical skeleton, Z up, facing -Y, ~1.79 m to the crown; arms straight out (T-pose) unless dropped."""
    off = {"Hips": (0, 0, 1.0 * legs), "Spine": (0, 0.01, 0.10), "Spine1": (0, 0, 0.12), "Spine2": (0, -0.01, 0.13),
           "Neck": (0, 0, 0.16), "Head": (0, -0.01, 0.10),
           "LeftShoulder": (0.04, 0, 0.12), "LeftArm": (0.14, 0, 0), "LeftForeArm": (0.28, 0, 0),
           "LeftHand": (0.25, 0, 0),
           "LeftUpLeg": (0.10, 0, -0.06), "LeftLeg": (0, 0, -0.45 * legs), "LeftFoot": (0, 0.01, -0.42 * legs),
           "LeftToeBase": (0, -0.14, -0.06)}
    a = np.radians(arm_drop_deg)
    for n in ("LeftForeArm", "LeftHand"):
        x = off[n][0]
        off[n] = (x * np.cos(a), 0.0, -x * np.sin(a))
    for k, v in list(off.items()):
        if k.startswith("Left"):
            off["Right" + k[4:]] = (-v[0], v[1], v[2])
    head = rt.CANONICAL_JOINTS.index("Head")
    return Skeleton(list(rt.CANONICAL_JOINTS), list(rt.CANONICAL_PARENTS),
                    [off[n] for n in rt.CANONICAL_JOINTS], {head: np.array([0, 0, 0.18])})


def _motion(rng, J, T=50, still=()):
    """Smooth random motion: every joint turns up to ~60 degrees, the root wanders."""
    axes = rng.normal(size=(J, 3))
    phase = rng.uniform(0, 2 * np.pi, size=J)
    t = np.linspace(0, 2 * np.pi, T)[:, None]
    angle = np.radians(60) * np.sin(t + phase)
    rot = quat.from_axis_angle(np.broadcast_to(axes, (T, J, 3)), angle)
    rot[:, list(still)] = quat.IDENTITY
    root = np.stack([np.linspace(0, 2, T), 0.3 * np.sin(t[:, 0]), 1.0 + 0.05 * np.cos(2 * t[:, 0])], axis=-1)
    return Motion(root, rot, 30.0)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(_unit(a) * _unit(b), axis=-1), -1.0, 1.0)))


def test_canonical_tables():
    assert len(rt.CANONICAL_JOINTS) == 22 and len(rt.CANONICAL_PARENTS) == 22
    parent = {c: (rt.CANONICAL_JOINTS[p] if p >= 0 else None) for c, p in zip(rt.CANONICAL_JOINTS, rt.CANONICAL_PARENTS)}
    assert parent["Hips"] is None and parent["LeftShoulder"] == "Spine2" and parent["RightUpLeg"] == "Hips"
    assert parent["RightForeArm"] == "RightArm" and parent["LeftToeBase"] == "LeftFoot"
    Skeleton(list(rt.CANONICAL_JOINTS), list(rt.CANONICAL_PARENTS), np.zeros((22, 3)))   # valid ordering


def test_retarget_onto_itself_keeps_bone_directions():
    rng = np.random.default_rng(1)
    sk = _target()
    mo = _motion(rng, sk.num_joints)
    out = rt.retarget_motion(sk, sk, mo)
    assert out.num_frames == mo.num_frames and out.fps == mo.fps
    want, _ = forward_kinematics(sk, mo)
    got, _ = forward_kinematics(sk, out)
    for a, b in rt.BONES:
        i, j = sk.index(a), sk.index(b)
        np.testing.assert_allclose(_unit(got[:, j] - got[:, i]), _unit(want[:, j] - want[:, i]), atol=1e-6)
    # The pelvis, legs, spine and head are rigidly reproduced.
    body = [sk.index(n) for n in rt.CANONICAL_JOINTS if "Shoulder" not in n and "Arm" not in n and "Hand" not in n]
    np.testing.assert_allclose(got[:, body], want[:, body], atol=1e-6)


def test_retarget_onto_itself_reproduces_positions_when_clavicles_are_still():
    rng = np.random.default_rng(2)
    sk = _target()
    still = [sk.index("LeftShoulder"), sk.index("RightShoulder")]
    mo = _motion(rng, sk.num_joints, still=still)
    got, _ = forward_kinematics(sk, rt.retarget_motion(sk, sk, mo))
    want, _ = forward_kinematics(sk, mo)
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_rest_pose_of_source_does_not_matter():
    """An A-pose source drives a T-pose target of the same bone lengths to the very same positions."""
    rng = np.random.default_rng(3)
    src, tgt = _target(arm_drop_deg=45.0), _target()
    still = [src.index("LeftShoulder"), src.index("RightShoulder")]
    mo = _motion(rng, src.num_joints, still=still)
    got, _ = forward_kinematics(tgt, rt.retarget_motion(tgt, src, mo))
    want, _ = forward_kinematics(src, mo)
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_scale_follows_leg_length():
    rng = np.random.default_rng(4)
    src, tgt = _target(), _target(legs=1.2)
    mo = _motion(rng, src.num_joints)
    out = rt.retarget_motion(tgt, src, mo)
    leg = lambda sk: sum(np.linalg.norm(sk.offsets[sk.index(n)]) for n in ("LeftLeg", "LeftFoot"))
    ratio = leg(tgt) / leg(src)                                     # thigh + shin
    assert ratio == pytest.approx(1.2, rel=1e-3)
    want, _ = forward_kinematics(src, mo)
    got, _ = forward_kinematics(tgt, out)
    mid = lambda p: 0.5 * (p[:, tgt.index("LeftUpLeg")] + p[:, tgt.index("RightUpLeg")])
    np.testing.assert_allclose(mid(got), ratio * mid(want), rtol=1e-3, atol=1e-6)


@lru_cache(maxsize=None)
def _load(path):
    return bvh.load_bvh(path)


def _source_direction(P, jmap, sk, ends, a, b):
    """Source direction of canonical bone a -> b, through interpolated joints; None if it has none."""
    parent = {c: (rt.CANONICAL_JOINTS[p] if p >= 0 else None) for c, p in zip(rt.CANONICAL_JOINTS, rt.CANONICAL_PARENTS)}
    nxt = dict(rt.BONES)
    while a not in jmap:
        a = parent[a]
    end = b
    while end is not None and end not in jmap:
        end = nxt.get(end)
    if end is not None:
        return P[:, sk.index(jmap[end])] - P[:, sk.index(jmap[a])]
    foot = sk.index(jmap[a])                            # a toe missing: the foot's End Site
    return ends[foot]


@pytest.mark.parametrize("rel", REAL_FILES)
def test_retarget_real_files(shared_data, rel):
    sk, mo, s = _load(str(shared_data / "bvh" / rel))
    tgt = _target()
    jmap = rt.detect_joint_map(sk, source_name=rel)
    out = rt.retarget_motion(tgt, sk, mo, source_name=rel)
    assert out.num_frames == mo.num_frames and out.fps == mo.fps
    assert out.local_rotations.shape == (mo.num_frames, tgt.num_joints, 4)
    P, W = forward_kinematics(sk, mo)
    Q, _ = forward_kinematics(tgt, out)
    assert np.all(np.isfinite(Q))
    ends = {j: quat.rotate(W[:, j], e) for j, e in sk.end_sites.items()}
    checked = 0
    for a, b in rt.BONES:
        d_src = _source_direction(P, jmap, sk, ends, a, b)
        if d_src is None:
            continue
        d_tgt = Q[:, tgt.index(b)] - Q[:, tgt.index(a)]
        assert _angle_deg(d_tgt, d_src).max() < 2.0, (a, b)
        checked += 1
    assert checked == len(rt.BONES)
    # Shortest arcs: a limb joint's local rotation never turns about its own rest bone (no invented twist).
    rest = tgt.rest_positions()
    for a, b in rt.BONES:
        if a in ("Hips", "Spine2"):                     # these take a full frame instead
            continue
        axis = out.local_rotations[:, tgt.index(a), 1:]
        bone = _unit(rest[tgt.index(b)] - rest[tgt.index(a)])
        assert np.abs(axis @ bone).max() < 1e-9, a
    for a, b in EDGES:
        length = np.linalg.norm(Q[:, tgt.index(b)] - Q[:, tgt.index(a)], axis=-1)
        np.testing.assert_allclose(length, np.linalg.norm(rest[tgt.index(b)] - rest[tgt.index(a)]), rtol=1e-9)


@pytest.mark.parametrize("rel", WALKS)
def test_retargeted_walk_stays_on_the_ground_and_keeps_stride(shared_data, rel):
    sk, mo, s = _load(str(shared_data / "bvh" / rel))
    tgt = _target()
    out = rt.retarget_motion(tgt, sk, mo)
    Q, _ = forward_kinematics(tgt, out)
    feet = [tgt.index(n) for n in ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase")]
    assert abs(Q[:, feet, 2].min()) < 0.15
    # Source stride scaled by the leg-length ratio, measured here independently.
    P, _ = forward_kinematics(sk, mo)
    src = {c: P[:, sk.index(n)] for c, n in rt.detect_joint_map(sk).items()}
    tgt_rest = dict(zip(tgt.names, tgt.rest_positions()))

    def leg(p):                                        # thigh + shin, both sides averaged
        return np.mean([np.linalg.norm(p[side + "Leg"] - p[side + "UpLeg"], axis=-1)
                        + np.linalg.norm(p[side + "Foot"] - p[side + "Leg"], axis=-1) for side in ("Left", "Right")],
                       axis=0)

    ratio = leg(tgt_rest) / np.median(leg(src))
    assert 0.9 < ratio < 1.2

    def travel(xy):                                    # path length of the half-second moving average
        w = int(mo.fps / 2)
        k = np.ones(w) / w
        smooth = np.stack([np.convolve(xy[:, i], k, "valid") for i in range(2)], axis=-1)
        return np.linalg.norm(np.diff(smooth, axis=0), axis=-1).sum()

    src_travel = travel(src["Hips"][:, :2])
    assert src_travel > 2.0
    assert travel(Q[:, tgt.index("Hips"), :2]) == pytest.approx(ratio * src_travel, rel=0.05)


def test_detected_conventions(shared_data):
    d = shared_data / "bvh"
    expect = {
        "cmu_mb_fairmotion/01_01.bvh": {"LeftShoulder": "LeftShoulder", "LeftArm": "LeftArm", "Spine2": "Spine1",
                                        "Neck": "Neck1"},
        "cmu_3dsmax_bvh11/131_03.bvh": {"LeftShoulder": "LeftCollar", "LeftArm": "LeftShoulder",
                                        "RightHand": "RightWrist", "RightUpLeg": "RightHip"},
        "cmu_daz_acrnn/salsa_10.bvh": {"LeftArm": "lShldr", "RightLeg": "rShin", "Spine2": "chest"},
        "mixamo_ganimator/Walk-In-Circle.bvh": {"Hips": "mixamorig7:Hips", "Spine1": "mixamorig7:Spine1"},
        "cmu_iclone_cc3/002_03.bvh": {"Hips": "CC_Base_Hip", "RightForeArm": "CC_Base_R_Forearm",
                                      "LeftToeBase": "CC_Base_L_ToeBase"},
    }
    for rel, pairs in expect.items():
        sk, _, _ = _load(str(d / rel))
        jmap = rt.detect_joint_map(sk)
        for c, n in pairs.items():
            assert jmap[c] == n, (rel, c)
        assert set(rt.ESSENTIAL_JOINTS) <= set(jmap)
    sk, _, _ = _load(str(d / "cmu_daz_acrnn/salsa_10.bvh"))
    assert "Spine1" not in rt.detect_joint_map(sk) and "LeftToeBase" not in rt.detect_joint_map(sk)


def _horse():
    names = ["Root", "Pelvis", "Spine", "Neck", "Head", "FrontLeftUpper", "FrontLeftLower", "FrontLeftHoof",
             "HindLeftUpper", "HindLeftLower", "HindLeftHoof", "Tail"]
    parents = [-1, 0, 1, 2, 3, 2, 5, 6, 1, 8, 9, 1]
    return Skeleton(names, parents, np.ones((len(names), 3)))


def test_unrecognisable_skeleton_is_refused():
    with pytest.raises(Deep4DError) as e:
        rt.detect_joint_map(_horse(), source_name="horse.bvh")
    msg = str(e.value)
    assert msg.startswith("horse.bvh:")
    for c in ("Hips", "LeftUpLeg", "RightFoot", "LeftArm", "RightHand"):
        assert c in msg
    missing = msg.split("no joint found for ")[1].split(" (")[0].split(", ")
    assert "Head" not in missing and len(missing) == len(rt.ESSENTIAL_JOINTS) - 1       # the horse has a Head
    numbered = Skeleton([f"joint{i}" for i in range(5)], [-1, 0, 1, 2, 3], np.ones((5, 3)))
    with pytest.raises(Deep4DError, match="bones.bvh: cannot retarget, no joint found for Hips, Head, LeftUpLeg"):
        rt.retarget_motion(_target(), numbered, Motion(np.zeros((2, 3)), quat.identity((2, 5)), 30.0),
                           source_name="bones.bvh")


def test_explicit_joint_map_is_checked():
    sk = _target()
    mo = _motion(np.random.default_rng(5), sk.num_joints, T=5)
    good = {c: c.lower() for c in rt.CANONICAL_JOINTS}            # matched ignoring case
    out = rt.retarget_motion(sk, sk, mo, joint_map=good)
    np.testing.assert_allclose(forward_kinematics(sk, out)[0][:, 0], forward_kinematics(sk, mo)[0][:, 0], atol=1e-9)
    with pytest.raises(Deep4DError, match=r"src: the joint map \(custom\) names joints it does not have: Head -> Skull \(its joints include Hips"):
        rt.retarget_motion(sk, sk, mo, joint_map={**good, "Head": "Skull"}, source_name="src")
    partial = {c: c for c in rt.CANONICAL_JOINTS if c not in ("LeftHand", "RightFoot")}
    with pytest.raises(Deep4DError, match="the custom map lacks required joints LeftHand, RightFoot"):
        rt.retarget_motion(sk, sk, mo, joint_map=partial)
    with pytest.raises(Deep4DError, match="'Tail' is not a canonical joint"):
        rt.retarget_motion(sk, sk, mo, joint_map={**good, "Tail": "Hips"})


def test_prefixed_and_extra_joints_in_target():
    """A target with a namespace prefix, an extra root above the hips and extra fingers still works."""
    base = _target()
    names = ["rig:Root"] + ["rig:" + n for n in base.names] + ["rig:LeftFinger"]
    parents = [-1] + [p + 1 for p in base.parents] + [1 + base.index("LeftHand")]
    parents[1] = 0
    offsets = np.concatenate([[[0, 0, 0]], base.offsets, [[0.05, 0, 0]]])
    tgt = Skeleton(names, parents, offsets)
    rng = np.random.default_rng(6)
    mo = _motion(rng, base.num_joints, still=[base.index("LeftShoulder"), base.index("RightShoulder")])
    out = rt.retarget_motion(tgt, base, mo)
    got, _ = forward_kinematics(tgt, out)
    want, _ = forward_kinematics(base, mo)
    np.testing.assert_allclose(got[:, 1:-1], want, atol=1e-6)
    np.testing.assert_allclose(out.local_rotations[:, [0, -1]], quat.identity((mo.num_frames, 2)), atol=1e-12)


def _without(sk, drop, end_sites=()):
    """``sk`` with the joints ``drop`` removed (their children re-hung from the joint above, offsets summed);
    ``end_sites``: joints whose removed only child becomes their End Site (a toe the source lacks)."""
    keep = [j for j, n in enumerate(sk.names) if n not in drop]
    new = {j: i for i, j in enumerate(keep)}
    rest = sk.rest_positions()
    parents, offsets = [], []
    for j in keep:
        p = sk.parents[j]
        while p >= 0 and p not in new:
            p = sk.parents[p]
        parents.append(new[p] if p >= 0 else -1)
        offsets.append(rest[j] - rest[p] if p >= 0 else sk.offsets[j])
    ends = {new[sk.index(n)]: sk.offsets[sk.index(child)] for n, child in end_sites}
    return Skeleton([sk.names[j] for j in keep], parents, offsets, ends)


def _one_frame_each(r, mo):
    out = [r.frame(mo.root_positions[t], quat.normalize(mo.local_rotations[t])) for t in range(mo.num_frames)]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


@pytest.mark.parametrize("case", ["itself", "a-pose, taller", "joints placed between and at an End Site",
                                  "prefixed target"])
def test_one_frame_in_plain_floats_gives_the_motion_paths_numbers(case):
    """Retargeter.frame (the live drive's path, plain floats) against the numpy path over a motion, frame
    by frame: the same numbers within 1e-12 (the sign continuity across frames aside)."""
    rng = np.random.default_rng(11)
    tgt = src = _target()
    if case == "a-pose, taller":
        src, tgt = _target(arm_drop_deg=40.0), _target(legs=1.15)
    elif case == "joints placed between and at an End Site":
        src = _without(_target(), ("Spine1", "LeftShoulder", "LeftToeBase"), [("LeftFoot", "LeftToeBase")])
    elif case == "prefixed target":
        tgt = Skeleton(["rig:" + n for n in src.names], src.parents, src.offsets)
    mo = _motion(rng, src.num_joints, T=40)
    r = rt.Retargeter(tgt, src)
    if case.startswith("joints placed"):
        assert {p[0] for p in r.placed} == {"Spine1", "LeftShoulder", "LeftToeBase"}
        assert {p[1] for p in r.placed} == {"between", "end"}
    want = r(mo)
    root, local = _one_frame_each(r, mo)
    np.testing.assert_allclose(root, want.root_positions, atol=1e-12)
    sign = np.where(np.sum(local * want.local_rotations, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(sign * local, want.local_rotations, atol=1e-12)
    # A motion flipped upside down puts bones opposite to the directions they inherit (the 180-degree arc).
    flip = Motion(mo.root_positions, quat.multiply(quat.from_axis_angle(np.array([1.0, 0, 0]), np.pi),
                                                   mo.local_rotations), mo.fps)
    a, _ = _one_frame_each(r, flip)
    np.testing.assert_allclose(a, r(flip).root_positions, atol=1e-12)


@pytest.mark.parametrize("rel", REAL_FILES)
def test_one_frame_in_plain_floats_on_real_files(shared_data, rel):
    sk, mo, _ = _load(str(shared_data / "bvh" / rel))
    tgt = _target()
    r = rt.Retargeter(tgt, sk, source_name=rel)
    mo = Motion(mo.root_positions[:30], mo.local_rotations[:30], mo.fps)
    want = r(mo)
    root, local = _one_frame_each(r, mo)
    np.testing.assert_allclose(root, want.root_positions, atol=1e-12)
    np.testing.assert_allclose(forward_kinematics(tgt, Motion(root, local, mo.fps))[0],
                               forward_kinematics(tgt, want)[0], atol=1e-12)
