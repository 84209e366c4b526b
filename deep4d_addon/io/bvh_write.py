"""BVH files written from a Blender-space (Z up, metres) skeleton and motion (:func:`write_bvh`): the
conventional Y-up, metres file, so Blender's own importer with its default settings gives the same Z-up pose
back.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..rig import quat
from ..core.fileio import atomic_open
from ..core.errors import Deep4DError
from ..rig.skeleton import Motion, Skeleton


def _to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Inverse of ``quat.from_euler`` for three distinct axes: angles (..., 3) in radians, ``order`` order."""
    i, j, k = ("XYZ".index(a) for a in order)
    sign = 1.0 if (j - i) % 3 == 1 else -1.0            # even permutation of XYZ
    m = quat.to_matrix(q)
    sb = np.clip(sign * m[..., i, k], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    # Gimbal lock: the first and last axes coincide; put the whole turn on the first.
    lock = np.abs(sb) > 1.0 - 1e-10
    if np.any(lock):
        a_lock = np.arctan2(sign * m[..., k, j], m[..., j, j])
        a = np.where(lock, a_lock, a)
        c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def _fmt(v) -> str:
    return " ".join(f"{x:.6f}" for x in v)


def write_bvh(path, skeleton: Skeleton, motion: Motion, *, order: str = "ZXY") -> None:
    """Write a Blender-space (Z up, metres) skeleton and motion as a Y-up, metres BVH file.

    The root gets 6 channels; other joints 3 rotations, plus 3 positions where ``motion.local_translations``
    moves them away from their offset.  ``order`` is the Euler order of every joint's rotation channels.
    End Sites come from ``skeleton.end_sites``; a leaf joint without one gets a short End Site along its
    bone.  The file is written to a temporary file beside ``path`` and then renamed over it.
    """
    path = str(path)
    label = Path(path).name
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise Deep4DError(f"{label}: rotation order must be a permutation of XYZ, got {order!r}")
    J = skeleton.num_joints
    roots = [j for j, p in enumerate(skeleton.parents) if p < 0]
    if roots != [0]:
        raise Deep4DError(f"{label}: a BVH needs exactly one root joint, first in the list; the skeleton has "
                          f"{len(roots)} roots")
    if motion.local_rotations.shape[1] != J:
        raise Deep4DError(f"{label}: motion has {motion.local_rotations.shape[1]} joints, skeleton has {J}")
    if not (np.isfinite(motion.fps) and motion.fps > 0):
        raise Deep4DError(f"{label}: frame rate must be positive, got {motion.fps}")
    names = [re.sub(r"\s+", "_", n.strip()) or f"joint{j}" for j, n in enumerate(skeleton.names)]
    if len(set(names)) != J:
        raise Deep4DError(f"{label}: joint names clash once spaces become '_'")

    # Blender space -> Y up: the inverse of the change of basis in convert_y_up_to_z_up.
    c = quat.Y_UP_TO_Z_UP
    ci = quat.conjugate(c)
    offsets = quat.rotate(ci, skeleton.offsets)
    ends = {j: quat.rotate(ci, np.asarray(o, dtype=np.float64)) for j, o in skeleton.end_sites.items()}
    rots = quat.multiply(quat.multiply(ci, motion.local_rotations), c)
    root = quat.rotate(ci, motion.root_positions)
    trans = None if motion.local_translations is None else quat.rotate(ci, motion.local_translations)
    moving = set()
    if trans is not None:
        moving = {j for j in range(1, J) if np.any(np.abs(trans[:, j] - offsets[j]) > 1e-9)}

    children = [[] for _ in range(J)]
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            children[p].append(j)

    out = ["HIERARCHY"]
    dfs: list[int] = []
    rot_axes = " ".join(f"{a}rotation" for a in order)

    def emit(j: int, depth: int):
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        out.append(ind + "{")
        out.append(f"{ind}\tOFFSET {_fmt(offsets[j])}")
        if j == 0 or j in moving:
            out.append(f"{ind}\tCHANNELS 6 Xposition Yposition Zposition {rot_axes}")
        else:
            out.append(f"{ind}\tCHANNELS 3 {rot_axes}")
        dfs.append(j)
        for k in children[j]:
            emit(k, depth + 1)
        end = ends.get(j)
        if end is None and not children[j]:
            n = np.linalg.norm(offsets[j])
            end = 0.25 * offsets[j] if n > 1e-6 else np.array([0.0, 0.05, 0.0])
        if end is not None:
            out.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {_fmt(end)}", f"{ind}\t}}"])
        out.append(ind + "}")

    emit(0, 0)

    T = motion.num_frames
    cols = []
    for j in dfs:
        if j == 0:
            cols.append(root)
        elif j in moving:
            cols.append(trans[:, j])
        deg = np.degrees(_to_euler(rots[:, j], order))
        if T > 1:
            deg = np.unwrap(deg, period=360.0, axis=0)
        cols.append(deg)
    table = np.concatenate(cols, axis=1) if T else np.zeros((0, 0))
    out += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / motion.fps:.10g}"]
    body = "\n".join(out) + "\n"
    rows = "\n".join(" ".join(f"{x:.6f}" for x in row) for row in table)

    with atomic_open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(body)
        if rows:
            f.write(rows + "\n")
