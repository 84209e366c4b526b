"""The synthetic performer's skeleton and the joint-angle vocabulary the procedural mocap is written in.

The skeleton uses the 22 canonical joints of :mod:`deep4d_addon.rig.retarget` (names, parents and order), so any
BVH the retargeting understands can drive it.  Blender space: Z up, metres, the performer faces -Y, its left
is +X.  The rest pose (all local rotations identity) is a T-pose: arms along +-X with the palms down, legs
straight down, feet pointing -Y.  A person of about 1.75 m.

Anatomical angles (degrees) become local rotations through :func:`pose`; the sign conventions are worked
out once here so the motion code reads like a gait chart ("hip flexion 25 degrees").
"""
from __future__ import annotations

import numpy as np

from ..rig import quat
from ..rig.retarget import CANONICAL_JOINTS, CANONICAL_PARENTS
from ..rig.skeleton import Motion, Skeleton, forward_kinematics

JOINTS = list(CANONICAL_JOINTS)
PARENTS = list(CANONICAL_PARENTS)
J = {name: i for i, name in enumerate(JOINTS)}

# Rest (T-pose) world positions of the joints, metres.  Only the left side is listed; the right mirrors it.
_REST_LEFT = {
    "Hips": (0.0, 0.0, 0.96),
    "Spine": (0.0, 0.0, 1.06),
    "Spine1": (0.0, 0.0, 1.18),
    "Spine2": (0.0, 0.0, 1.30),
    "Neck": (0.0, 0.0, 1.47),
    "Head": (0.0, -0.005, 1.565),
    "LeftShoulder": (0.035, 0.0, 1.42),
    "LeftArm": (0.185, 0.0, 1.42),
    "LeftForeArm": (0.475, 0.0, 1.42),
    "LeftHand": (0.725, 0.0, 1.42),
    "LeftUpLeg": (0.09, 0.0, 0.91),
    "LeftLeg": (0.09, 0.0, 0.48),
    "LeftFoot": (0.09, 0.0, 0.08),
    "LeftToeBase": (0.09, -0.135, 0.02),
}
# End of each leaf joint's bone (local offset from the joint; rest rotations are identity).
_END_LEFT = {"Head": (0.0, 0.0, 0.185), "LeftHand": (0.185, 0.0, 0.0), "LeftToeBase": (0.0, -0.07, 0.0)}

# Points on the sole (joint, local offset) used to keep the feet on the ground: heel, ball, toe tip.
FOOT_POINTS = {
    "Left": [("LeftFoot", (0.0, 0.06, -0.075)), ("LeftToeBase", (0.0, 0.0, -0.02)),
             ("LeftToeBase", (0.0, -0.065, -0.015))],
}
FOOT_POINTS["Right"] = [(n.replace("Left", "Right"), (-x, y, z)) for n, (x, y, z) in FOOT_POINTS["Left"]]


def _mirror_name(name: str) -> str:
    return name.replace("Left", "Right") if name.startswith("Left") else name


def rest_positions() -> np.ndarray:
    pos = np.zeros((len(JOINTS), 3))
    for name, p in _REST_LEFT.items():
        pos[J[name]] = p
        if name.startswith("Left"):
            pos[J[_mirror_name(name)]] = (-p[0], p[1], p[2])
    return pos


def end_offsets() -> dict[int, np.ndarray]:
    out = {}
    for name, e in _END_LEFT.items():
        out[J[name]] = np.array(e, dtype=np.float64)
        if name.startswith("Left"):
            out[J[_mirror_name(name)]] = np.array((-e[0], e[1], e[2]), dtype=np.float64)
    return out


def make_skeleton() -> Skeleton:
    pos = rest_positions()
    offsets = np.zeros_like(pos)
    for j, p in enumerate(PARENTS):
        offsets[j] = pos[j] if p < 0 else pos[j] - pos[p]
    return Skeleton(list(JOINTS), list(PARENTS), offsets, end_offsets())


# The bone of each joint points at this child (leaves use their end offset).
BONE_CHILD = {
    "Hips": "Spine", "Spine": "Spine1", "Spine1": "Spine2", "Spine2": "Neck", "Neck": "Head",
    "LeftShoulder": "LeftArm", "LeftArm": "LeftForeArm", "LeftForeArm": "LeftHand",
    "LeftUpLeg": "LeftLeg", "LeftLeg": "LeftFoot", "LeftFoot": "LeftToeBase",
}
BONE_CHILD.update({_mirror_name(k): _mirror_name(v) for k, v in list(BONE_CHILD.items()) if k.startswith("Left")})


def bone_ends(world_pos: np.ndarray, world_rot: np.ndarray) -> np.ndarray:
    """(..., J, 3) far end of every joint's bone for posed joints (..., J, 3) / (..., J, 4)."""
    ends = np.array(world_pos, dtype=np.float64, copy=True)
    ends_local = end_offsets()
    for j, name in enumerate(JOINTS):
        if name in BONE_CHILD:
            ends[..., j, :] = world_pos[..., J[BONE_CHILD[name]], :]
        elif j in ends_local:
            ends[..., j, :] = world_pos[..., j, :] + quat.rotate(world_rot[..., j, :], ends_local[j])
    return ends


# -- joint angles -> local rotations ------------------------------------------------------------------

_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


def _r(axis, deg):
    return quat.from_axis_angle(axis, np.radians(np.asarray(deg, dtype=np.float64)))


def _chain(*qs):
    out = qs[0]
    for q in qs[1:]:
        out = quat.multiply(out, q)
    return out


CHANNELS = (
    # whole body
    "heading",                  # about +Z, degrees (the direction the pelvis faces; 0 = -Y)
    "pelvis_tilt",              # anterior tilt (+ = the top of the pelvis forward)
    "pelvis_list",              # + = the left hip drops
    "pelvis_yaw",               # + = the left hip goes back
    "spine_flex", "spine_lat", "spine_twist",    # + = forward, + = lean to the left, + = chest turns left
    "neck_flex", "head_flex", "head_lat", "head_twist",
)
SIDE_CHANNELS = (
    "clav_raise", "clav_fwd",   # shoulder girdle: shrug up, forward
    "arm_abd",                  # upper arm away from the side, 0 = hanging down, 90 = T-pose
    "arm_flex",                 # upper arm swung forward (shoulder flexion)
    "arm_twist",                # external rotation of the upper arm about its long axis
    "elbow",                    # flexion, forearm towards the front
    "wrist_flex", "wrist_dev",
    "hip_flex", "hip_abd", "hip_rot",            # thigh forward, out to the side, toes turned in
    "knee",                     # flexion, shin backwards
    "ankle",                    # dorsiflexion (toes up); negative = plantarflexion
    "toe",                      # toe dorsiflexion
)


def channel_names() -> list[str]:
    return list(CHANNELS) + [f"{s}_{c}" for s in ("L", "R") for c in SIDE_CHANNELS]


def pose(ch: dict, frames: int) -> np.ndarray:
    """Local rotations (T, 22, 4) from anatomical angles in degrees; missing channels are 0 (arms at the
    sides rather than in the T-pose: ``arm_abd`` defaults to 0 meaning hanging down)."""
    def g(name):
        v = ch.get(name, 0.0)
        return np.broadcast_to(np.asarray(v, dtype=np.float64), (frames,)).copy()

    q = quat.identity((frames, len(JOINTS)))
    q[:, J["Hips"]] = _chain(_r(_Z, g("heading") + g("pelvis_yaw")), _r(_Y, g("pelvis_list")),
                             _r(_X, g("pelvis_tilt")))
    # The spine's flexion is shared out over the three spine joints and the neck.
    for name, share in (("Spine", 0.3), ("Spine1", 0.35), ("Spine2", 0.35)):
        q[:, J[name]] = _chain(_r(_Z, share * g("spine_twist")), _r(_Y, share * g("spine_lat")),
                               _r(_X, share * g("spine_flex")))
    q[:, J["Neck"]] = _r(_X, g("neck_flex"))
    q[:, J["Head"]] = _chain(_r(_Z, g("head_twist")), _r(_Y, g("head_lat")), _r(_X, g("head_flex")))
    for side, s in (("L", 1.0), ("R", -1.0)):
        full = "Left" if side == "L" else "Right"

        def gs(c):
            return g(f"{side}_{c}")
        q[:, J[full + "Shoulder"]] = _chain(_r(_Z, -s * gs("clav_fwd")), _r(_Y, -s * gs("clav_raise")))
        # Lowering from the T-pose is a turn about Y; the forward swing is applied on top, about world X.
        q[:, J[full + "Arm"]] = _chain(_r(_X, -gs("arm_flex")), _r(_Y, s * (90.0 - gs("arm_abd"))),
                                       _r(_X, -gs("arm_twist")))
        q[:, J[full + "ForeArm"]] = _r(_Z, -s * gs("elbow"))
        q[:, J[full + "Hand"]] = _chain(_r(_Z, -s * gs("wrist_flex")), _r(_Y, s * gs("wrist_dev")))
        q[:, J[full + "UpLeg"]] = _chain(_r(_X, -gs("hip_flex")), _r(_Y, -s * gs("hip_abd")),
                                         _r(_Z, -s * gs("hip_rot")))
        q[:, J[full + "Leg"]] = _r(_X, gs("knee"))
        q[:, J[full + "Foot"]] = _r(_X, -gs("ankle"))
        q[:, J[full + "ToeBase"]] = _r(_X, -gs("toe"))
    return quat.normalize(q)


def bind_rotations() -> np.ndarray:
    """Local rotations (22, 4) of the pose the mesh is modelled in: an A-pose, arms 32 degrees from the
    body (close to how they hang most of the time), everything else as in the rest pose."""
    ch = {"L_arm_abd": 32.0, "R_arm_abd": 32.0}
    return pose(ch, 1)[0]


def bind_pose(skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions (J, 3) and rotations (J, 4) of the bind pose."""
    rest = skeleton.rest_positions()
    m = Motion(rest[:1].copy(), bind_rotations()[None], 30.0)
    pos, rot = forward_kinematics(skeleton, m)
    return pos[0], rot[0]


def foot_points(world_pos: np.ndarray, world_rot: np.ndarray) -> np.ndarray:
    """(T, 2, 3, 3): for each frame, foot (left, right) and sole point (heel, ball, toe), world position."""
    out = np.zeros(world_pos.shape[:-2] + (2, 3, 3))
    for f, side in enumerate(("Left", "Right")):
        for k, (name, off) in enumerate(FOOT_POINTS[side]):
            j = J[name]
            out[..., f, k, :] = world_pos[..., j, :] + quat.rotate(world_rot[..., j, :], np.array(off))
    return out
