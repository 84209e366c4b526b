"""The body's collision capsules: where each lies in a posed frame, which cloth parts collide with which, which
shadow which, and the closest-point and push-out geometry the cloth simulation and the occlusion use.
"""
from __future__ import annotations

import numpy as np

from ..rig import quat
from . import rig

# Collision capsules: (name, joint a, local offset a, joint b or None for the bone end, local offset b,
# radius a, radius b).  Offsets are in the joint's local frame (= world axes in the rest pose); a pair of
# joints stands for their midpoint (offset in the first one's frame).
CAPSULES = [
    ("torso_L", "Hips", (0.05, 0.0, 0.0), "Spine1", (0.05, 0.0, 0.0), 0.105, 0.105),
    ("torso_R", "Hips", (-0.05, 0.0, 0.0), "Spine1", (-0.05, 0.0, 0.0), 0.105, 0.105),
    ("chest_L", "Spine1", (0.055, 0.0, 0.0), "Spine2", (0.06, 0.0, 0.02), 0.105, 0.10),
    ("chest_R", "Spine1", (-0.055, 0.0, 0.0), "Spine2", (-0.06, 0.0, 0.02), 0.105, 0.10),
    ("pelvis", "LeftUpLeg", (0.0, 0.0, 0.02), "RightUpLeg", (0.0, 0.0, 0.02), 0.095, 0.095),
    # between the thighs: keeps the skirt from being caught between the legs
    ("crotch", ("LeftUpLeg", "RightUpLeg"), (0.0, 0.0, -0.09), ("LeftLeg", "RightLeg"), (0.0, 0.0, 0.0), 0.05, 0.05),
]
for _s in ("Left", "Right"):
    CAPSULES += [
        (f"upperarm_{_s}", f"{_s}Arm", (0.0, 0.0, 0.0), f"{_s}ForeArm", (0.0, 0.0, 0.0), 0.048, 0.040),
        (f"forearm_{_s}", f"{_s}ForeArm", (0.0, 0.0, 0.0), f"{_s}Hand", (0.0, 0.0, 0.0), 0.040, 0.028),
        (f"thigh_{_s}", f"{_s}UpLeg", (0.0, 0.0, 0.0), f"{_s}Leg", (0.0, 0.0, 0.0), 0.085, 0.058),
        (f"shin_{_s}", f"{_s}Leg", (0.0, 0.0, 0.0), f"{_s}Foot", (0.0, 0.0, 0.0), 0.056, 0.036),
    ]
CAPSULE_INDEX = {c[0]: i for i, c in enumerate(CAPSULES)}

# Which capsules each cloth part collides with, and how much thicker than the body each is for it.
COLLIDE = {
    "tunic": [("torso_L", 0.0), ("torso_R", 0.0), ("chest_L", 0.0), ("chest_R", 0.0), ("pelvis", 0.0),
              ("thigh_Left", 0.0), ("thigh_Right", 0.0), ("crotch", 0.0)],
    "sleeve_L": [("upperarm_Left", 0.0), ("forearm_Left", 0.0)],
    "sleeve_R": [("upperarm_Right", 0.0), ("forearm_Right", 0.0)],
    "trousers_L": [("thigh_Left", 0.0), ("shin_Left", 0.012)],
    "trousers_R": [("thigh_Right", 0.0), ("shin_Right", 0.012)],
}
# The sleeve head sits inside the shoulder by design: it is kept out of the collisions.
COLLIDE_FROM_V = {"sleeve_L": 0.2, "sleeve_R": 0.2}
# Capsules that shadow (ambient occlusion) each part: the *other* body parts near it.
OCCLUDERS = {
    "tunic": ["upperarm_Left", "upperarm_Right", "forearm_Left", "forearm_Right"],
    "sleeve_L": ["torso_L", "chest_L"], "sleeve_R": ["torso_R", "chest_R"],
    "arm_L": ["torso_L", "chest_L", "thigh_Left"], "arm_R": ["torso_R", "chest_R", "thigh_Right"],
    "hand_L": ["thigh_Left", "torso_L"], "hand_R": ["thigh_Right", "torso_R"],
    "trousers_L": ["thigh_Right", "shin_Right"], "trousers_R": ["thigh_Left", "shin_Left"],
    "calf_L": ["shin_Right"], "calf_R": ["shin_Left"],
    "head": ["chest_L", "chest_R"],
}
COLLISION_MARGIN = 0.008


def capsules(world_pos: np.ndarray, world_rot: np.ndarray):
    """Capsule end points (C, 2, 3) and radii (C, 2) for one posed frame."""
    ends = rig.bone_ends(world_pos[None], world_rot[None])[0]
    pts = np.zeros((len(CAPSULES), 2, 3))
    rad = np.zeros((len(CAPSULES), 2))
    def at(j, off):
        names = (j,) if isinstance(j, str) else j
        ids = [rig.J[n] for n in names]
        return np.mean(world_pos[ids], axis=0) + quat.rotate(world_rot[ids[0]], np.array(off))

    for i, (_n, ja, oa, jb, ob, ra, rb) in enumerate(CAPSULES):
        pts[i, 0] = at(ja, oa)
        pts[i, 1] = ends[rig.J[ja]] if jb is None else at(jb, ob)
        rad[i] = (ra, rb)
    return pts, rad


def closest(x, a, b):
    """Closest points on segment(s) a-b (one segment, or one per point) to points x, and their parameter."""
    ab = b - a
    t = np.clip(np.sum((x - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    return a + t[..., None] * ab, t


def push_out(q, c, r, target, a, b):
    """Points ``q`` inside a capsule (closest axis points ``c``, radii ``r``) moved onto its surface:
    towards their target's side of the axis when the target is clear of the capsule, else radially."""
    d = q - c
    dl = np.linalg.norm(d, axis=1)
    dd = d / np.maximum(dl, 1e-9)[:, None]
    ct, _ = closest(target, a, b)
    dt = target - ct
    dtl = np.linalg.norm(dt, axis=1)
    clear = dtl > r
    if np.any(clear):
        dd[clear] = dt[clear] / dtl[clear][:, None]
    return c + dd * r[:, None]
