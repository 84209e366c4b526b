"""Skeletons and motions as plain arrays (no Blender types).

A :class:`Skeleton` is a joint hierarchy with rest offsets; a :class:`Motion` is per-frame root translation
and per-joint *local* rotations.  Forward kinematics gives world-space joint positions and rotations, the form
a capture stores (``joints.npy`` and ``rotations.npy``).

Conventions: quaternions ``w, x, y, z``; ``world_rot[j] = world_rot[parent] * local_rot[j]``;
``world_pos[j] = world_pos[parent] + rotate(world_rot[parent], offset[j])``; the root's position is the
motion's root translation (the root offset is ignored, as BVH players do when a position channel exists).
Parents always come before their children.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import functools

import numpy as np

from . import quat, quatf
from ..core.errors import Deep4DError


def check_hierarchy(names, parents, count: int, where: str, fields: str, item: str = "joint") -> None:
    """A joint hierarchy's rule: ``count`` joints, as many names and parents, each parent before its child
    (-1 for a root); one line naming ``where`` and the first joint that breaks it."""
    if not (len(names) == len(parents) == count):
        raise Deep4DError(f"{where}: {fields} differ in length")
    for j, p in enumerate(parents):
        if p >= j:
            raise Deep4DError(f"{where}: {item} {names[j]!r} comes before its parent")


@dataclass
class Skeleton:
    names: list[str]
    parents: list[int]            # -1 for the root
    offsets: np.ndarray           # (J, 3) rest offset of each joint from its parent
    end_sites: dict = field(default_factory=dict)  # joint index -> (3,) offset of a BVH End Site

    def __post_init__(self):
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 3)
        check_hierarchy(self.names, self.parents, len(self.offsets), "skeleton", "names, parents and offsets")
        if len(set(self.names)) != len(self.names):
            raise Deep4DError("skeleton: joint names are not unique")

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise Deep4DError(f"skeleton has no joint named {name!r}") from None

    def children(self, j: int) -> list[int]:
        return [c for c, p in enumerate(self.parents) if p == j]

    def rest_positions(self) -> np.ndarray:
        """World positions of the joints in the rest pose, root at its offset."""
        pos = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] if p < 0 else pos[p] + self.offsets[j]
        return pos


@dataclass
class Motion:
    root_positions: np.ndarray    # (T, 3)
    local_rotations: np.ndarray   # (T, J, 4)
    fps: float
    # (T, J, 3) per-frame local offsets replacing ``Skeleton.offsets`` (BVH joints with position channels);
    # None when every non-root joint keeps its rest offset.
    local_translations: np.ndarray | None = None

    def __post_init__(self):
        self.root_positions = np.asarray(self.root_positions, dtype=np.float64)
        self.local_rotations = np.asarray(self.local_rotations, dtype=np.float64)
        if self.local_translations is not None:
            self.local_translations = np.asarray(self.local_translations, dtype=np.float64)
            if self.local_translations.shape != self.local_rotations.shape[:2] + (3,):
                raise Deep4DError(f"motion: local translations have shape {self.local_translations.shape}, "
                                  f"expected {self.local_rotations.shape[:2] + (3,)}")
        if self.root_positions.ndim != 2 or self.root_positions.shape[1] != 3:
            raise Deep4DError(f"motion: root positions have shape {self.root_positions.shape}, expected (T, 3)")
        if self.local_rotations.ndim != 3 or self.local_rotations.shape[2] != 4:
            raise Deep4DError(f"motion: rotations have shape {self.local_rotations.shape}, expected (T, J, 4)")
        if len(self.root_positions) != len(self.local_rotations):
            raise Deep4DError("motion: root positions and rotations differ in frame count")

    @property
    def num_frames(self) -> int:
        return len(self.root_positions)


@functools.lru_cache(maxsize=64)
def depth_levels(parents: tuple) -> tuple:
    """The joints grouped by depth below their root: ((roots), (joints, their parents) per level), parents
    before children (``parents`` as a tuple, -1 for a root)."""
    depth = []
    for j, p in enumerate(parents):
        if p >= j:
            raise Deep4DError(f"joint {j}'s parent {p} does not come before it")
        depth.append(0 if p < 0 else depth[p] + 1)
    levels = []
    for d in range(1, max(depth, default=0) + 1):
        js = np.array([j for j in range(len(parents)) if depth[j] == d])
        levels.append((js, np.array([parents[j] for j in js])))
    return np.array([j for j in range(len(parents)) if depth[j] == 0]), tuple(levels)


def forward_kinematics(skeleton: Skeleton, motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions (T, J, 3) and world rotations (T, J, 4) for every frame.

    One numpy product per depth level of the hierarchy, not per joint (the same arithmetic: a live mocap
    drive runs this for a handful of frames at every scene frame, where per-call overhead is the cost)."""
    T = motion.num_frames
    J = skeleton.num_joints
    if motion.local_rotations.shape[1] != J:
        raise Deep4DError(f"motion has {motion.local_rotations.shape[1]} joints, skeleton has {J}")
    pos = np.zeros((T, J, 3))
    rot = np.zeros((T, J, 4))
    roots, levels = depth_levels(tuple(int(p) for p in skeleton.parents))
    local = motion.local_rotations
    rot[:, roots] = local[:, roots]
    pos[:, roots] = motion.root_positions[:, None, :]
    offsets = np.asarray(skeleton.offsets, dtype=np.float64)
    for js, ps in levels:
        rp = rot[:, ps]
        rot[:, js] = quat.multiply(rp, local[:, js])
        off = offsets[js] if motion.local_translations is None else motion.local_translations[:, js]
        pos[:, js] = pos[:, ps] + quat.rotate(rp, off)
    return pos, quat.normalize(rot)


class FrameKinematics:
    """:func:`forward_kinematics` of one frame in plain floats (:mod:`.quatf`), for a caller that solves one
    pose at a time (the live mocap drive), where numpy's per-call cost is most of the work; ``joints``: only
    those joints and their ancestors are solved (the others are None), e.g. the bones a joint map reads.

    ``self(root, local)`` takes the root position (3,) and local rotations (J, 4) (sequences or arrays) and
    gives two lists of J entries: world positions (3-tuples) and world rotations (4-tuples, normalised as
    :func:`forward_kinematics` normalises them)."""

    def __init__(self, skeleton: Skeleton, joints=None):
        self.num_joints = skeleton.num_joints
        self.parents = [int(p) for p in skeleton.parents]
        self.offsets = [tuple(float(x) for x in o) for o in np.asarray(skeleton.offsets, dtype=np.float64)]
        if joints is None:
            self.order = list(range(self.num_joints))
        else:
            keep = set()
            for j in joints:
                j = int(j)
                while j >= 0 and j not in keep:
                    keep.add(j)
                    j = self.parents[j]
            self.order = sorted(keep)            # parents come before children

    def __call__(self, root, local):
        local = local.tolist() if hasattr(local, "tolist") else local
        root = tuple(float(x) for x in root)
        pos = [None] * self.num_joints
        raw = [None] * self.num_joints
        parents, offsets = self.parents, self.offsets
        for j in self.order:
            p = parents[j]
            if p < 0:
                raw[j] = tuple(local[j])
                pos[j] = root
            else:
                rp = raw[p]
                raw[j] = quatf.mul(rp, local[j])
                pos[j] = quatf.add(pos[p], quatf.rotate(rp, offsets[j]))
        return pos, [None if q is None else quatf.normalize(q) for q in raw]


def convert_y_up_to_z_up(skeleton: Skeleton, motion: Motion, scale: float = 1.0) -> tuple[Skeleton, Motion]:
    """The same skeleton and motion expressed Z up (Blender) instead of Y up, lengths times ``scale``.

    Rotations are conjugated by the change of basis so that forward kinematics of the result equals the
    converted forward kinematics of the input.
    """
    c = quat.Y_UP_TO_Z_UP
    offsets = quat.rotate(c, skeleton.offsets) * scale
    ends = {j: quat.rotate(c, np.asarray(o, dtype=np.float64)) * scale for j, o in skeleton.end_sites.items()}
    rots = quat.multiply(quat.multiply(c, motion.local_rotations), quat.conjugate(c))
    root = quat.rotate(c, motion.root_positions) * scale
    trans = None if motion.local_translations is None else quat.rotate(c, motion.local_translations) * scale
    return (Skeleton(list(skeleton.names), list(skeleton.parents), offsets, ends),
            Motion(root, quat.normalize(rots), motion.fps, trans))
