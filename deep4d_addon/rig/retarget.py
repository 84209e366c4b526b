"""Position-based retargeting of human motion capture onto another skeleton.

Both skeletons are in Blender space (Z up, metres), e.g. from :func:`deep4d_addon.io.bvh.load_bvh`.  Joints are
matched through the canonical human joints below (the synthetic character's; they are also Mixamo's names)
and name maps for the common mocap conventions.  Only joint *positions* of the source are used, so the two
rest poses may differ freely (T-pose, A-pose, a Reallusion rig whose rest pose lies on its back).

How a frame is solved, parents first:

* the target's pelvis follows the source's, scaled by the ratio of the target's leg length to the source's
  (thigh + shin, measured on the rest pose of the target and on the motion of the source), so stride and
  hip height fit the target; the point carried over is the midpoint of the thigh joints, which every rig
  places alike (its "hips" joint it does not);
* the hips and the chest (the joint where the arms branch) take the rotation that carries a frame built on
  the target's rest pose (up: towards the next spine joint; across: right thigh to left thigh, or right arm
  to left arm) onto the same frame built on the source;
* every other mapped joint turns by the shortest arc that takes its bone (towards the next canonical joint)
  from the direction it inherits from its parent onto the source's direction, so no twist is invented;
* leaves (Head, hands, toes), joints without a usable source direction and target joints outside the
  canonical set keep an identity local rotation: they follow their parent.

A canonical joint the source lacks (one spine joint where the canonical skeleton has three, no clavicle)
is placed on the straight line between its nearest mapped ancestor and its nearest mapped descendant, at the
fraction the target's rest bone lengths give.  A missing toe falls back to the End Site of the source foot.
Target bone lengths never change; only directions are matched.
"""
from __future__ import annotations

import numpy as np

from . import quat, quatf
from ..core.errors import Deep4DError
from .jointmap import (
    BONES, CANONICAL_JOINTS, CANONICAL_PARENTS, ESSENTIAL_JOINTS, JOINT_MAPS, _NEXT, _PARENT_NAMES, detect,
)
from .skeleton import FrameKinematics, Motion, Skeleton, forward_kinematics

__all__ = ["CANONICAL_JOINTS", "CANONICAL_PARENTS", "ESSENTIAL_JOINTS", "JOINT_MAPS", "BONES", "MIN_BONE_LENGTH",
           "Retargeter", "detect_joint_map", "drop_zero_bones", "leg_length", "retarget_motion"]

def _normal(name: str) -> str:
    """Case-folded name without a namespace prefix (``mixamorig7:LeftArm`` -> ``leftarm``)."""
    return name.replace("|", ":").rsplit(":", 1)[-1].strip().lower()


def _lookup(skeleton: Skeleton) -> dict[str, str]:
    out: dict[str, str] = {}
    for n in skeleton.names:
        out.setdefault(_normal(n), n)
    return out


def detect_joint_map(skeleton: Skeleton, *, source_name: str = "skeleton") -> dict[str, str]:
    """Canonical joint -> joint name of ``skeleton``, from the naming convention that fits best.

    A convention scores the joints it finds minus those it misses.  Raises :class:`Deep4DError` naming
    ``source_name`` and the essential joints (:data:`ESSENTIAL_JOINTS`) that cannot be found.
    """
    best_key, best = detect(skeleton.names)
    missing = [c for c in ESSENTIAL_JOINTS if c not in best]
    if missing:
        raise Deep4DError(f"{source_name}: cannot retarget, no joint found for {', '.join(missing)} "
                          f"(closest naming: {best_key}; its joints include "
                          f"{', '.join(skeleton.names[:6])}{' ...' if skeleton.num_joints > 6 else ''})")
    return best


def _resolve_map(skeleton: Skeleton, joint_map: dict, source_name: str) -> dict[str, str]:
    """Check a caller's canonical -> joint name map against the skeleton (exact names, else as matched)."""
    names = _lookup(skeleton)
    out, unknown = {}, []
    for c, n in joint_map.items():
        if c not in _PARENT_NAMES:
            raise Deep4DError(f"joint map: {c!r} is not a canonical joint ({', '.join(CANONICAL_JOINTS)})")
        if n in skeleton.names:
            out[c] = n
        elif _normal(n) in names:
            out[c] = names[_normal(n)]
        else:
            unknown.append(f"{c} -> {n}")
    if unknown:
        raise Deep4DError(f"{source_name}: the joint map names joints it does not have: {', '.join(unknown)}")
    missing = [c for c in ESSENTIAL_JOINTS if c not in out]
    if missing:
        raise Deep4DError(f"{source_name}: the joint map lacks {', '.join(missing)}")
    return out


MIN_BONE_LENGTH = 1e-4          # metres: source joints closer than this in the rest pose give no bone direction


def drop_zero_bones(skeleton: Skeleton, joint_map: dict[str, str], source_name: str) -> dict[str, str]:
    """``joint_map`` without the joints that sit on the next mapped joint down their chain in the rest pose
    (a zero-length bone: e.g. a toe joint with a zero OFFSET, or two canonical joints mapped to one joint).

    Such a bone has no direction.  Where one of its two joints is optional (a spine joint, the neck, a
    clavicle, a toe) it is dropped from the map and placed as a joint the source lacks (between its mapped
    neighbours, or on the foot's End Site); where both are required (:data:`ESSENTIAL_JOINTS`: an arm or
    leg bone) the source is refused naming the bone and its two joints."""
    rest = skeleton.rest_positions()
    out = dict(joint_map)
    while True:
        short = None
        for c in CANONICAL_JOINTS:
            d = _next_in(c, out) if c in out else None
            if d is not None and np.linalg.norm(rest[skeleton.index(out[d])] - rest[skeleton.index(out[c])]) \
                    < MIN_BONE_LENGTH:
                short = (c, d)
                break
        if short is None:
            return out
        c, d = short
        drop = d if d not in ESSENTIAL_JOINTS else c if c not in ESSENTIAL_JOINTS else None
        if drop is None:
            same = f"joint {out[c]!r}" if out[c] == out[d] else f"joints {out[c]!r} and {out[d]!r}"
            raise Deep4DError(f"{source_name}: zero-length bone {c} -> {d} ({same} at the same place in the rest "
                              "pose): it has no direction to retarget; lengthen it (a non-zero OFFSET) or map "
                              "other joints")
        del out[drop]


def leg_length(positions: dict[str, np.ndarray]) -> float:
    """Mean over both sides of thigh + shin length, from canonical joint positions ((3,) or (T, 3))."""
    total = []
    for side in ("Left", "Right"):
        up, knee, ankle = (np.asarray(positions[side + n]) for n in ("UpLeg", "Leg", "Foot"))
        total.append(np.linalg.norm(knee - up, axis=-1) + np.linalg.norm(ankle - knee, axis=-1))
    return float(np.median(np.mean(total, axis=0)))


def _next_in(c: str, present) -> str | None:
    """The first canonical joint below ``c`` along bone directions that is in ``present``."""
    k = _NEXT.get(c)
    while k is not None and k not in present:
        k = _NEXT.get(k)
    return k


def _frame(primary: np.ndarray, across: np.ndarray):
    """Orthonormal frames (..., 3, 3), columns: primary, ``across`` made orthogonal to it, their cross."""
    e1 = primary / np.maximum(np.linalg.norm(primary, axis=-1, keepdims=True), 1e-12)
    a = across - np.sum(across * e1, axis=-1, keepdims=True) * e1
    n = np.linalg.norm(a, axis=-1)
    e2 = a / np.maximum(n, 1e-12)[..., None]
    return np.stack([e1, e2, quat._cross(e1, e2)], axis=-1), n


def _lca(skeleton: Skeleton, a: int, b: int) -> int:
    up = set()
    while a >= 0:
        up.add(a)
        a = skeleton.parents[a]
    while b >= 0 and b not in up:
        b = skeleton.parents[b]
    return b


def _continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs along axis 0 so consecutive frames stay in the same hemisphere."""
    if len(q) < 2:
        return q
    d = np.sum(q[1:] * q[:-1], axis=-1)
    s = np.cumprod(np.where(d < 0.0, -1.0, 1.0), axis=0)
    out = q.copy()
    out[1:] *= s[..., None]
    return out


class Retargeter:
    """:func:`retarget_motion` with what depends on the two skeletons alone worked out once (the joint maps,
    how each missing canonical joint is placed, the pelvis and chest frames, the target's leg length), for a
    caller that retargets many short motions: the live mocap drive, one frame at each scene frame."""

    def __init__(self, target_skeleton: Skeleton, source_skeleton: Skeleton, joint_map: dict | None = None, *,
                 source_name: str = "source skeleton"):
        self.target, self.source = target_skeleton, source_skeleton
        smap = (detect_joint_map(source_skeleton, source_name=source_name) if joint_map is None
                else _resolve_map(source_skeleton, joint_map, source_name))
        kept = drop_zero_bones(source_skeleton, smap, source_name)
        # Canonical joints left out for a zero-length bone: placed as if the source lacked them.
        self.dropped = [c for c in CANONICAL_JOINTS if c in smap and c not in kept]
        smap = kept
        tmap = detect_joint_map(target_skeleton, source_name="target skeleton")
        self.t_index = t_index = {c: target_skeleton.index(n) for c, n in tmap.items()}
        self.t_canon = {j: c for c, j in t_index.items()}
        self.rest = rest = target_skeleton.rest_positions()
        self.R = R = {c: rest[j] for c, j in t_index.items()}
        self.s_index = s_index = {c: source_skeleton.index(n) for c, n in smap.items()}

        # How each canonical joint the source lacks is placed: ("between", a, d, f) on the line from its
        # nearest mapped ancestor a to its nearest mapped descendant d, or ("end", parent) at the End Site.
        self.placed = []
        present = set(s_index)
        for c in CANONICAL_JOINTS:
            if c in present:
                continue
            above = [c]
            a = _PARENT_NAMES[c]
            while a not in present:                # Hips is always mapped, so this stops
                above.append(a)
                a = _PARENT_NAMES[a]
            below = []
            d = _NEXT.get(c)
            while d is not None and d not in s_index:
                below.append(d)
                d = _NEXT.get(d)
            if d is not None:
                chain = [a] + above[::-1] + below + [d]
                if all(x in R for x in chain):
                    seg = [np.linalg.norm(R[y] - R[x]) for x, y in zip(chain[:-1], chain[1:])]
                else:
                    seg = [1.0] * (len(chain) - 1)
                cum = np.concatenate([[0.0], np.cumsum(seg)])
                f = cum[chain.index(c)] / cum[-1] if cum[-1] > 0 else 0.5
                self.placed.append((c, "between", a, d, f))
                present.add(c)
                continue
            par = _PARENT_NAMES[c]
            end = source_skeleton.end_sites.get(s_index[par]) if par in s_index and _NEXT.get(par) == c else None
            if end is not None and np.linalg.norm(end) > 1e-9:
                self.placed.append((c, "end", par, np.asarray(end, dtype=np.float64), None))
                present.add(c)
        self.present = present

        # Frames for the pelvis and the chest: the joints where the legs and the arms branch.
        self.frames = {}
        for joint_pair in (("LeftUpLeg", "RightUpLeg"), ("LeftArm", "RightArm")):
            lca = _lca(target_skeleton, t_index[joint_pair[0]], t_index[joint_pair[1]])
            c = self.t_canon.get(lca)
            if c is not None and c in present:
                self.frames[c] = joint_pair
        self.target_legs = leg_length(R)
        # Per target joint: its canonical name and the canonical joint its bone points at (both present).
        self.bones = {}
        for j in range(target_skeleton.num_joints):
            c = self.t_canon.get(j)
            k = None if c is None else _next_in(c, R)
            if c is not None and c in present and k is not None and k in present:
                self.bones[j] = (c, k, R[k] - R[c])
        self._rest_dirs = np.zeros((target_skeleton.num_joints, 3))
        for j, (_, _, rest_dir) in self.bones.items():
            self._rest_dirs[j] = rest_dir
        from .skeleton import depth_levels
        roots, levels = depth_levels(tuple(int(p) for p in target_skeleton.parents))
        self._levels = []
        for js, ps in [(roots, None)] + list(levels):
            bones = [(i, self.bones[j][0], self.bones[j][1]) for i, j in enumerate(js) if j in self.bones]
            framed = [(i, c) for i, c, _ in bones if c in self.frames]
            self._levels.append((np.asarray(js), ps, bones, framed))
        hips = t_index["Hips"]
        root = hips
        while target_skeleton.parents[root] >= 0:
            root = target_skeleton.parents[root]
        self.hips = hips
        self.mid_tgt = 0.5 * (R["LeftUpLeg"] + R["RightUpLeg"]) - R["Hips"]
        self.root_offset = rest[hips] - rest[root]

    def __call__(self, source_motion: Motion) -> Motion:
        T = source_motion.num_frames
        Jt = self.target.num_joints
        if T == 0:
            return Motion(np.zeros((0, 3)), np.zeros((0, Jt, 4)), source_motion.fps)
        P, W = forward_kinematics(self.source, source_motion)
        S = {c: P[:, j] for c, j in self.s_index.items()}
        for c, how, a, d, f in self.placed:
            if how == "between":
                S[c] = (1.0 - f) * S[a] + f * S[d]
            else:
                S[c] = P[:, self.s_index[a]] + quat.rotate(W[:, self.s_index[a]], d)
        scale = self.target_legs / max(leg_length(S), 1e-12)
        R = self.R

        # Parents first, one depth level of the target at a time (one product for all its joints).
        world = np.empty((T, Jt, 4))
        local = quat.identity((T, Jt))
        for js, ps, bones, framed in self._levels:
            wp = quat.identity((T, len(js))) if ps is None else world[:, ps]
            wj = wp.copy()
            if bones:
                n = [i for i, _, _ in bones]
                d_src = np.stack([S[k] - S[c] for _, c, k in bones], axis=1)             # (T, n, 3)
                wb = wp[:, n]
                wj[:, n] = quat.multiply(quat.between(quat.rotate(wb, self._rest_dirs[js[n]]), d_src), wb)
                for i, c in framed:
                    left, right = self.frames[c]
                    d = d_src[:, n.index(i)]
                    f_src, n_src = _frame(d, S[left] - S[right])
                    f_tgt, n_tgt = _frame(self._rest_dirs[js[i]], R[left] - R[right])
                    q = quat.from_matrix(f_src @ np.swapaxes(f_tgt, -1, -2))
                    ok = (n_src > 1e-6 * np.linalg.norm(S[left] - S[right], axis=-1)) & (n_tgt > 1e-9)
                    wj[:, i] = np.where(ok[:, None], q, wj[:, i])
            world[:, js] = wj
            local[:, js] = quat.multiply(quat.conjugate(wp), wj)

        # Root: the pelvis follows the source's, scaled.  Rigs put their hips joint at different heights
        # relative to the hip joints proper (DAZ and Reallusion below the thighs, Mixamo above), so the point
        # carried over is the midpoint of the two thigh joints; joints above the target hips keep their offsets.
        mid_src = 0.5 * (S["LeftUpLeg"] + S["RightUpLeg"])
        hips_pos = scale * mid_src - quat.rotate(world[:, self.hips], self.mid_tgt)
        root_positions = hips_pos - self.root_offset
        return Motion(root_positions, _continuous(quat.normalize(local)), source_motion.fps)

    # -- one frame in plain floats ---------------------------------------------------------------------------

    def _frame_plan(self):
        """What :meth:`frame` walks, worked out on its first call: the source bones the map reads, and per
        target joint (parents first) its parent, its bone and, for the pelvis and chest, the target's frame."""
        needed = list(self.s_index.values()) + [self.s_index[a] for _, how, a, _, _ in self.placed if how == "end"]
        src_fk = FrameKinematics(self.source, needed)
        placed = [(c, how, a, d if how == "between" else tuple(float(x) for x in d), f)
                  for c, how, a, d, f in self.placed]
        joints = []
        for j in range(self.target.num_joints):
            p = int(self.target.parents[j])
            bone = self.bones.get(j)
            framed = None
            if bone is not None and bone[0] in self.frames:
                left, right = self.frames[bone[0]]
                f_tgt, n_tgt = quatf.frame(tuple(self._rest_dirs[j].tolist()),
                                           tuple((self.R[left] - self.R[right]).tolist()))
                framed = (left, right, f_tgt, n_tgt > 1e-9)
            joints.append((j, p, None if bone is None else (bone[0], bone[1], tuple(self._rest_dirs[j].tolist())),
                           framed))
        plan = (src_fk, placed, joints, tuple(self.mid_tgt.tolist()), tuple(self.root_offset.tolist()))
        self._plan = plan
        return plan

    def frame(self, root_position, local_rotations):
        """One source pose (root (3,), local rotations (J, 4), normalised) retargeted: (root position (3,),
        local rotations (Jt, 4) normalised), the same numbers as calling this object on a one-frame motion
        (within ~1e-15), computed joint by joint in plain floats: ~10x faster for one frame."""
        src_fk, placed, joints, mid_tgt, root_offset = getattr(self, "_plan", None) or self._frame_plan()
        P, W = src_fk(root_position, local_rotations)
        S = {c: P[j] for c, j in self.s_index.items()}
        for c, how, a, d, f in placed:
            if how == "between":
                S[c] = quatf.add(quatf.scale(1.0 - f, S[a]), quatf.scale(f, S[d]))
            else:
                j = self.s_index[a]
                S[c] = quatf.add(P[j], quatf.rotate(W[j], d))
        legs = 0.0
        for side in ("Left", "Right"):
            up, knee, ankle = S[side + "UpLeg"], S[side + "Leg"], S[side + "Foot"]
            legs += quatf.norm(quatf.sub(knee, up)) + quatf.norm(quatf.sub(ankle, knee))
        scale = self.target_legs / max(legs / 2.0, 1e-12)
        world = [None] * len(joints)
        local = [None] * len(joints)
        for j, p, bone, framed in joints:
            wp = quatf.IDENTITY if p < 0 else world[p]
            wj = wp
            if bone is not None:
                c, k, rest_dir = bone
                d_src = quatf.sub(S[k], S[c])
                wj = quatf.mul(quatf.between(quatf.rotate(wp, rest_dir), d_src), wp)
                if framed is not None:
                    left, right, f_tgt, tgt_ok = framed
                    across = quatf.sub(S[left], S[right])
                    f_src, n_src = quatf.frame(d_src, across)
                    if tgt_ok and n_src > 1e-6 * quatf.norm(across):
                        wj = quatf.from_matrix(quatf.columns_product(f_src, f_tgt))
            world[j] = wj
            local[j] = quatf.normalize(quatf.mul(quatf.conj(wp), wj))
        mid_src = quatf.scale(0.5, quatf.add(S["LeftUpLeg"], S["RightUpLeg"]))
        hips_pos = quatf.sub(quatf.scale(scale, mid_src), quatf.rotate(world[self.hips], mid_tgt))
        return np.array(quatf.sub(hips_pos, root_offset)), np.array(local)


def retarget_motion(target_skeleton: Skeleton, source_skeleton: Skeleton, source_motion: Motion,
                    joint_map: dict | None = None, *, source_name: str = "source skeleton") -> Motion:
    """Drive ``target_skeleton`` with ``source_motion``; a Motion with the source's frames and fps.

    ``joint_map`` is canonical joint -> source joint name, detected with :func:`detect_joint_map` when None;
    the target's own joints are found the same way (its names are normally the canonical ones).
    """
    return Retargeter(target_skeleton, source_skeleton, joint_map, source_name=source_name)(source_motion)
