"""The pose input a model takes, frame by frame: the root frame (position and heading) of a pose, and the
features the encoder reads (root-relative joint positions, joint velocities over lags), for a whole motion
or for the last frame of a streamed one (the live mocap drive calls that every frame).

numpy only (Blender computes these for the ONNX encoder); model.json keeps the spec as ``input``.
"""
from __future__ import annotations

import numpy as np

from ..rig import quat
from ..core.errors import Deep4DError


_LEFT_HIP = {"leftupleg", "lefthip", "lhip", "hipl", "leftthigh", "lthigh", "thighl", "lupleg", "uplegl",
             "leftfemur", "lfemur"}
_RIGHT_HIP = {"rightupleg", "righthip", "rhip", "hipr", "rightthigh", "rthigh", "thighr", "rupleg", "uplegr",
              "rightfemur", "rfemur"}


def _norm_name(name: str) -> str:
    n = "".join(c for c in name.lower() if c.isalnum())
    for prefix in ("mixamorig", "bip01", "bip001", "def"):
        if n.startswith(prefix) and len(n) > len(prefix):
            n = n[len(prefix):]
    return n


def find_hip_joints(joint_names) -> tuple[int, int] | None:
    """Indices of the left and right thigh joints, found by name (LeftUpLeg, l_hip, thigh_L, ...)."""
    names = [_norm_name(n) for n in joint_names]
    left = next((i for i, n in enumerate(names) if n in _LEFT_HIP), None)
    right = next((i for i, n in enumerate(names) if n in _RIGHT_HIP), None)
    if left is None or right is None or left == right:
        return None
    return left, right


def root_spec_for(capture) -> dict:
    """How the root frame is found for this capture (stored in the manifest's ``input.root``)."""
    if not capture.has_skeleton:
        return {"mode": "centroid"}
    root = next(i for i, p in enumerate(capture.parents) if p < 0)
    hips = find_hip_joints(capture.joint_names)
    if hips is not None:
        return {"mode": "hips", "joint": root, "left": hips[0], "right": hips[1]}
    seq0 = capture.sequences[0].name
    if capture.rotations(seq0) is not None:
        return {"mode": "twist", "joint": root}
    return {"mode": "joint", "joint": root}


def _heading_from_angles(angle: np.ndarray) -> np.ndarray:
    """Angles (T,) with NaN where unknown -> quaternions about Z, NaNs filled from the nearest known frame."""
    a = np.array(angle, dtype=np.float64)
    ok = np.isfinite(a)
    if not ok.any():
        a[:] = 0.0
    elif not ok.all():
        idx = np.arange(len(a))
        known = idx[ok]
        nearest = known[np.clip(np.searchsorted(known, idx), 0, len(known) - 1)]
        prev = known[np.clip(np.searchsorted(known, idx) - 1, 0, len(known) - 1)]
        pick = np.where(np.abs(prev - idx) <= np.abs(nearest - idx), prev, nearest)
        a = a[pick]
    q = np.zeros((len(a), 4))
    q[:, 0] = np.cos(0.5 * a)
    q[:, 3] = np.sin(0.5 * a)
    return q


def root_transforms(spec: dict, joints: np.ndarray, rotations=None) -> tuple[np.ndarray, np.ndarray]:
    """Root position (T, 3) and root rotation (T, 4 w,x,y,z) per frame, float64."""
    joints = np.asarray(joints, dtype=np.float64)
    T = joints.shape[0]
    mode = spec.get("mode")
    if mode == "centroid":
        return joints.mean(axis=1), quat.identity((T,))
    j = int(spec.get("joint", 0))
    pos = joints[:, j].copy()
    if mode == "hips":
        across = joints[:, int(spec["left"])] - joints[:, int(spec["right"])]
        n = np.hypot(across[:, 0], across[:, 1])
        angle = np.where(n > 1e-4 * np.maximum(np.linalg.norm(across, axis=1), 1e-12),
                         np.arctan2(across[:, 1], across[:, 0]), np.nan)
        return pos, _heading_from_angles(angle)
    if mode == "twist":
        if rotations is None:
            raise Deep4DError("pose input: this model takes the root heading from joint rotations, which the "
                              "motion lacks")
        q = np.asarray(rotations, dtype=np.float64)[:, j]
        n = np.hypot(q[:, 0], q[:, 3])
        angle = np.where(n > 1e-6, 2.0 * np.arctan2(q[:, 3], np.where(n > 1e-6, q[:, 0], 1.0)), np.nan)
        return pos, _heading_from_angles(angle)
    if mode == "joint":
        return pos, quat.identity((T,))
    raise Deep4DError(f"pose input: unknown root mode {mode!r}")


def to_root_frame(points: np.ndarray, root_position: np.ndarray, root_rotation: np.ndarray) -> np.ndarray:
    """World points (T, N, 3) -> root frame: ``R^T (p - t)`` per frame (float32 out)."""
    R = quat.to_matrix(root_rotation)  # (T, 3, 3)
    out = np.empty(points.shape, dtype=np.float32)
    for start in range(0, points.shape[0], 256):
        sl = slice(start, start + 256)
        d = np.asarray(points[sl], dtype=np.float32) - root_position[sl, None, :].astype(np.float32)
        # (p - t) @ R  ==  (R^T (p - t))^T
        np.matmul(d, R[sl].astype(np.float32), out=out[sl])
    return out


VELOCITY_STARTS = ("one-sided", "repeat")


class PoseInput:
    """The encoder's input, built from joint positions (and rotations where the spec needs the heading).

    Features per frame, in the root frame of that frame (see :mod:`deep4d_addon.model.modelfile`, "Root
    frame"):

    * ``positions``: every joint's position relative to the root, (J*3,), metres;
    * ``velocity_lags`` (deep4d+): for each lag k in the list, ``fps / k * R_t^T (J_t - J_{t-k})``, the world
      displacement of every joint over the last k frames in metres per second, seen from the current root
      frame.  Where the sequence has fewer than k frames of history (``velocity_start``):

      - ``"one-sided"`` (models trained since issue 12): no motion is invented.  Frame t < k takes the
        backward difference over the t frames it has, ``fps / t * (J_t - J_0)``; frame 0 takes the forward
        difference ``fps / m * (J_m - J_0)`` with m = min(k, T - 1) (a one-frame motion: zero).  A motion at
        constant velocity reads that velocity on every frame, the first included.  Frame 0's value needs
        frames after it: a caller that streams poses must hand the motion over from its start.
      - ``"repeat"`` (absent from the spec: model folders trained before): frames before the start repeat
        frame 0, so the first k frames read as slower than they are (frame 0 at rest).  Kept so those
        models see the features they were trained on.

    The raw features go into ``shape_encoder.onnx``, which normalises them itself with ``mean``/``std``
    (stored here as well).
    """

    def __init__(self, spec: dict):
        self.spec = spec
        self.root = spec["root"]
        self.num_joints = int(spec["joints"])
        self.lags = [int(k) for k in spec.get("velocity_lags", [])]
        self.fps = float(spec.get("fps", 30.0))
        self.velocity_start = spec.get("velocity_start", "repeat")
        if self.velocity_start not in VELOCITY_STARTS:
            raise Deep4DError(f"pose input: velocity_start {self.velocity_start!r} unknown (this Deep4D knows "
                              f"{', '.join(VELOCITY_STARTS)}); update the add-on")
        self.mean = None if spec.get("mean") is None else np.asarray(spec["mean"], dtype=np.float32)
        self.std = None if spec.get("std") is None else np.asarray(spec["std"], dtype=np.float32)

    @property
    def dim(self) -> int:
        return self.num_joints * 3 * (1 + len(self.lags))

    def roots(self, joints, rotations=None):
        return root_transforms(self.root, joints, rotations)

    @property
    def code_kind(self) -> str | None:
        """The base of a corrective model ("lbs" or "linear"), None for the other variants."""
        code = self.spec.get("code")
        return None if not code else code.get("kind")

    @property
    def code_dim(self) -> int:
        """Floats of the pose code that follow the latent in the decoder's input (0: none)."""
        from .shapebase import pose_code_dim
        return 0 if self.code_kind is None else pose_code_dim(self.code_kind, self.num_joints)

    def code(self, joints, rotations=None, roots=None) -> np.ndarray:
        """The pose code (T, P) float32 of a corrective model (``deep4d_addon.model.shapebase.pose_code``)."""
        from .shapebase import pose_code
        joints = np.asarray(joints, dtype=np.float64)
        pos, rot = roots if roots is not None else self.roots(joints, rotations)
        return pose_code(self.code_kind, joints, rotations, pos, rot)

    def features(self, joints, rotations=None, roots=None) -> np.ndarray:
        """Raw features (T, D) float32 for a contiguous run of frames of one motion."""
        joints = np.asarray(joints, dtype=np.float64)
        if joints.ndim != 3 or joints.shape[1:] != (self.num_joints, 3):
            raise Deep4DError(f"pose input: joints have shape {joints.shape}, the model takes (T, "
                              f"{self.num_joints}, 3)")
        pos, rot = roots if roots is not None else self.roots(joints, rotations)
        parts = [to_root_frame(joints, pos, rot).reshape(len(joints), -1)]
        R = quat.to_matrix(rot)
        T = len(joints)
        t = np.arange(T)
        for k in self.lags:
            a, b, scale = self._lag_frames(t, T, k)
            d = (joints[b] - joints[a]) * scale[:, None, None]
            parts.append(np.einsum("tnj,tji->tni", d, R).reshape(len(joints), -1).astype(np.float32))
        return np.ascontiguousarray(np.concatenate(parts, axis=1), dtype=np.float32)

    def _lag_frames(self, t, T: int, k):
        """For frames ``t`` of a T-frame motion, lags ``k`` (broadcast against each other): the frames (a, b)
        whose displacement is the velocity feature and its scale (per second), by ``velocity_start`` (class
        docstring)."""
        t, k = np.asarray(t), np.asarray(k)
        a = np.maximum(t - k, 0)
        if self.velocity_start == "repeat":
            return a, np.broadcast_to(t, a.shape), np.broadcast_to(self.fps / k, a.shape)
        b = np.where(t == 0, np.minimum(k, T - 1), t)       # frame 0: forward over the lag available
        lag = (b - a).astype(np.float64)
        return a, b, np.where(lag > 0, self.fps / np.maximum(lag, 1.0), 0.0)

    def last_features(self, joints, rotations=None, roots=None) -> np.ndarray:
        """``features(joints, rotations, roots)[-1:]`` worked out for the last frame alone: a caller that
        streams poses (the live mocap drive) keeps a window of ``max(lags) + 1`` frames and encodes its last."""
        joints = np.asarray(joints, dtype=np.float64)
        if joints.ndim != 3 or joints.shape[1:] != (self.num_joints, 3) or not len(joints):
            raise Deep4DError(f"pose input: joints have shape {joints.shape}, the model takes (T, "
                              f"{self.num_joints}, 3)")
        pos, rot = roots if roots is not None else self.roots(joints, rotations)
        t = len(joints) - 1
        R = quat.to_matrix(np.asarray(rot[t:], dtype=np.float64))[0]
        # As to_root_frame: float32 arithmetic.
        parts = [((joints[t].astype(np.float32) - pos[t].astype(np.float32)) @ R.astype(np.float32)).reshape(-1)]
        if self.lags:
            a, b, scale = self._lag_frames(t, t + 1, self.lags)               # one per lag
            d = (joints[b] - joints[a]) * scale[:, None, None]                 # (lags, J, 3)
            parts.append((d @ R).astype(np.float32).reshape(-1))
        return np.concatenate(parts)[None]

    def normalise(self, features: np.ndarray) -> np.ndarray:
        return (features - self.mean) / self.std
