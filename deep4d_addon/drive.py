"""Drive a trained character with BVH mocap (issue 11, the engine's part): the mocap's motion retargeted onto
the capture's own skeleton, encoded with the Pose2Shape encoder, one code a frame.

* The capture's skeleton: joint names and parents from ``model.json``; its rest offsets from the training
  capture's joints and world rotations (``offset_j = R_parent^-1 (p_j - p_parent)``, the median over the
  training frames), so the retarget keeps the capture's own bone lengths.  A model whose capture has no
  joint rotations (landmarks, or joints alone) cannot be driven: it says so.
* The mocap: read with :func:`deep4d_addon.bvh.load_bvh` (Y up to Z up, units to metres, guessed from the
  figure's height unless ``scale`` is given), retargeted with :func:`deep4d_addon.retarget.retarget_motion`
  (joint maps by name for the common conventions, pelvis scaled by leg length), resampled to the capture's
  frame rate, optionally kept in place (the root's ground-plane motion removed).
* The codes: :meth:`deep4d_addon.decoding.ShapeEncoder.encode_motion` with the distance of every frame's
  pose from the nearest training pose, so a caller can see how far the mocap is from anything captured.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import quat
from .errors import Deep4DError
from .skeleton import Motion, Skeleton, forward_kinematics


def capture_skeleton(model) -> Skeleton:
    """The rest skeleton of the capture a model was trained on (module docstring)."""
    from .capture import Capture
    c = model.manifest["capture"]
    names, parents = list(c["joint_names"]), c.get("parents")
    if parents is None:
        raise Deep4DError(f"{model.path}: model.json does not record the skeleton's parents (a model trained "
                          "before they were kept); train it again to drive it with mocap")
    pose = model.pose_input
    if pose.code_kind == "linear" or c.get("landmarks"):
        raise Deep4DError(f"{model.path}: this model's pose input is landmark vertices of the captured mesh, not a "
                          "skeleton: mocap cannot drive it (import the capture with --skeleton FILE and train again)")
    path = c.get("path")
    if not path or not (Path(path) / "capture.json").is_file():
        raise Deep4DError(f"{model.path}: the training capture ({path or 'not recorded'}) is not there; its "
                          "skeleton's bone lengths are needed to retarget mocap onto the character")
    cap = Capture.open(path)
    model.check_capture(cap)
    offsets = []
    for s in cap.sequences:
        rot = cap.rotations(s.name)
        if rot is None:
            raise Deep4DError(f"{cap.root}: sequence {s.name!r} has no joint rotations; mocap drives captures "
                              "whose skeleton has them (a BVH skeleton at import)")
        joints = np.asarray(cap.joints(s.name), dtype=np.float64)
        rot = np.asarray(rot, dtype=np.float64)
        off = np.zeros(joints.shape)
        for j, p in enumerate(parents):
            off[:, j] = joints[:, j] if p < 0 else quat.rotate(quat.conjugate(rot[:, p]), joints[:, j] - joints[:, p])
        offsets.append(off)
    offsets = np.median(np.concatenate(offsets), axis=0)
    offsets[[j for j, p in enumerate(parents) if p < 0]] = 0.0
    return Skeleton(names, [int(p) for p in parents], offsets)


def preset_map(skeleton: Skeleton, preset: str, source_name: str) -> dict | None:
    """Canonical joint -> the mocap's joint name: "auto" (detected by the retarget, None), a preset name of
    :data:`deep4d_addon.jointmap.PRESETS` ("mixamo", or a convention of :data:`deep4d_addon.retarget.
    JOINT_MAPS`) or a preset file (``*.json``); see :func:`deep4d_addon.jointmap.resolve`.  A map leaving
    required joints unmapped is refused, naming them."""
    from . import jointmap
    if preset == "auto":
        return None
    return jointmap.resolve(skeleton.names, preset, source_name=source_name)


def drive(model, bvh_path, *, joint_map="auto", scale="auto", in_place: bool = False, progress=None) -> dict:
    """Codes of a BVH clip for a model folder (a path or a ModelFolder): see :func:`drive_motion`."""
    from .bvh import load_bvh
    name = Path(bvh_path).name
    if progress is not None:
        progress("retarget", 0, 1)
    src_skel, src_motion, _ = load_bvh(bvh_path, scale=scale)
    return drive_motion(model, src_skel, src_motion, joint_map=joint_map, in_place=in_place, name=name,
                        progress=progress)


def drive_motion(model, src_skel: Skeleton, src_motion: Motion, *, joint_map="auto", in_place: bool = False,
                 name: str = "mocap", progress=None) -> dict:
    """Codes of any source motion (Blender space: Z up, metres; e.g. a BVH, or an armature's action sampled
    into a Skeleton and a Motion): {"codes" (T, C), "root_position", "root_rotation", "distance" (T,) m or
    None, "joints" (T, J, 3), "rotations" (T, J, 4), "fps", "frames"}."""
    from .decoding import ShapeEncoder
    from .modelfile import ModelFolder
    from .retarget import retarget_motion
    from .synth.mocap import resample
    if not hasattr(model, "file"):
        model = ModelFolder.open(model)
    target = capture_skeleton(model)
    if src_motion.num_frames < 2:
        raise Deep4DError(f"{name}: needs at least 2 frames of motion, has {src_motion.num_frames}")
    if isinstance(joint_map, str):
        joint_map = preset_map(src_skel, joint_map, name)
    m = retarget_motion(target, src_skel, src_motion, joint_map, source_name=name)
    fps = float(model.manifest["capture"].get("fps") or 30.0)
    m = resample(m, fps)
    if in_place:
        root = m.root_positions.copy()
        root[:, :2] = root[:1, :2]
        m = Motion(root, m.local_rotations, fps)
    joints, rotations = forward_kinematics(target, m)
    if not (np.isfinite(joints).all() and np.isfinite(rotations).all()):
        raise Deep4DError(f"{name}: the retargeted motion holds NaN or infinite values")
    if progress is not None:
        progress("encode", 0, 1)
    codes, pos, rot, dist = ShapeEncoder(model).encode_motion(joints, rotations, distance=True)
    return {"codes": codes, "root_position": pos, "root_rotation": rot, "distance": dist, "joints": joints,
            "rotations": rotations, "fps": fps, "frames": int(len(codes))}
