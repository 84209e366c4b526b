"""The trained-model folder: its manifest, its latent store and the pose input it was trained on.

numpy only (no torch, no onnxruntime, no bpy): Blender reads model folders with this module.

Layout (schema version 1; readers ignore keys they don't know)::

    MODEL_DIR/
      model.json          manifest: {"format": "deep4d-model", "version": 1, "deep4d": "0.1.0", "torch": "2.13.0",
                           "kind": "pose2shape", "variant": "corrective" | "deep4d+" | "paper",
                           "capture": {"path", "checksum" (sha256 of the capture's files), "topology" (sha256 of
                                       the faces), "vertices", "faces", "joints", "joint_names", "parents",
                                       "landmarks", "fps", "sequences": [{"name", "frames", "digest" (sha256
                                       of the sequence's arrays, see sequence_digests)}]},
                           "latent_dim": 128, "input": {pose input spec and normalisation, see PoseInput},
                           "training": {preset, epochs, batch, lr, kl_weight, device, seconds, ...},
                           "metrics": {"train_rmse", "val_rmse", "best_epoch", ...} (metres),
                           "split": {"<sequence>": {"train": [frame indices], "val": [...], "test": [...]}} (sorted,
                                    disjoint; "test" absent in folders trained before issue 12),
                           "protocol": {how the split was made: "kind" (random | block | sequence), "seed",
                                        "val_fraction", "test_fraction", "margin", "held_out", "frames",
                                        "blocks" (block/sequence: [start, stop) per sequence); with
                                        near-duplicate frames also "groups" ([[sequence, frame], ...] each,
                                        kept in one set) and "duplicate_groups" (the summary below); see
                                        make_split},
                           "split_report": {"near_duplicates": test frames whose nearest training pose is
                                            within "threshold_m", ... (see metrics.near_duplicates),
                                            "duplicate_groups": {"groups", "frames", "largest", "moved"
                                            {"train", "val", "test"}, "split_across"} (zeros without repeats)},
                           "network": {..., "code_dim": what shape_decoder.onnx takes per frame},
                           "corrective": {only the corrective variant: "base" {"kind": "lbs" | "linear",
                                          "fitted_on", "frames" (lbs: vertices per joint frame), "penalty"
                                          (lbs: vertices per ridge penalty chosen)},
                                          "input_choice" {"velocity_lags", "candidates", "val_rmse"},
                                          "gate" {"scale", "start", "width" (m; width null: no fall-off),
                                                  "chosen_on", "tried": [...], "velocity" (the second gate,
                                                  with velocity features: the same fields and "acts_on":
                                                  "input" | "latent"; absent "acts_on": "latent")}}; its
                                          "input" has "code":
                                          {"kind", "dim", "layout"} (see deep4d_addon.model.shapebase),
                           "files": {the files the folder holds: "encoder": "shape_encoder.onnx",
                                     "decoder": "shape_decoder.onnx", "latents": "latents.npz"
                                     + with an appearance part: "appearance_decoder": "appearance_decoder.onnx"
                                     + only when trained with ``--keep-checkpoint`` (TRAINING_FILES):
                                     "weights": "shape.pt", "checkpoint": "checkpoint.pt",
                                     "appearance_weights": "appearance.pt"; absent: DEFAULT_FILES},
                           "parts": ["shape"] or ["shape", "appearance"] (absent: ["shape"]),
                           "appearance": {Pose2Appearance, only with that part:
                                          "kind": "pose2appearance", "widths": "basis" | "paper",
                                          "arch": "basis" | "conv", "texture_size": S, "lods": [16, 32, ..., S],
                                          "latent": what the decoder takes (the shape part's mu),
                                          "output": the layout below, "network": {...},
                                          "training": {widths, stages, epochs, batch, lr, seconds, ...},
                                          "metrics": {"train_mse", "val_mse", "train_psnr", "val_psnr", ...},
                                          "textures": {"digest", "frames"}}}
      shape_encoder.onnx  raw pose features (N, D) float32 -> "mu" (N, 128), "logvar" (N, 128)
      shape_decoder.onnx  "latent" (N, C) float32 -> "vertices" (N, V, 3), root-relative (see below); C is the
                          code width: 128 (the latent), or for the ``corrective`` variant 128 + the pose code
                          (``input.code.dim``: what the base needs, see ``deep4d_addon.model.shapebase``)
      latents.npz         per sequence: "<seq>.mu" (T, 128) float32, "<seq>.root_position" (T, 3) float32,
                          "<seq>.root_rotation" (T, 4) float32 (w, x, y, z); corrective models also
                          "<seq>.pose_code" (T, P) float32.  ``ModelFolder.latents`` gives the code the
                          decoder takes ([mu | pose_code]), ``ModelFolder.mu`` the latent alone
      shape.pt            final torch weights (tensors and plain containers only; torch.load(weights_only=True))
      checkpoint.pt       training state for ``train --resume``
                          "<seq>.root_rotation" (T, 4) float32 (w, x, y, z)
      appearance_decoder.onnx   (appearance part) "latent" (N, 128) float32 -> one output per level of detail,
                          "lod_<s>" (N, s, s, 4) float32 for s = 16, 32, ..., texture size: RGBA, rows from the
                          BOTTOM row to the top (Blender's Image.pixels order), RGB = 8-bit sRGB value / 255
                          clipped to [0, 1], alpha 1
    training files, none of which playback reads:
      checkpoint.pt       the shape part's training state for ``train --resume``: there while a training is
                          unfinished (cancelled, interrupted); a finished training removes it unless
                          ``train --keep-checkpoint`` (then ``--resume --epochs N`` trains on from it)
      shape.pt            final torch weights (tensors and plain containers only; torch.load(weights_only=True)),
                          kept with ``--keep-checkpoint`` only
      appearance.pt       the appearance part's torch weights, likewise
      appearance_checkpoint.pt  only while an appearance training is unfinished (``train --resume``); a
                          finished appearance part is not resumed, so it goes even with ``--keep-checkpoint``

What playback, ``eval`` and ``train --parts appearance`` on an existing model read: model.json, the ONNX
files and latents.npz (the appearance part trains on the latents and checks the decoder and latents it
builds on), never a .pt file.  ``--parts appearance`` leaves the shape part's files as it finds them.

An unfinished folder (a first training cancelled or interrupted before it wrote its model) holds
``training.json`` ({"format": "deep4d-training", "version": 1, ...}) instead of model.json, beside
checkpoint.pt: what marks it as a Deep4D folder that ``train --resume`` continues and ``train`` may replace.

Root frame: the decoder outputs vertices in the root frame of the frame; world vertices are
``R(root_rotation) @ v + root_position`` (:func:`deep4d_addon.model.decoding.to_world`).  For a skeleton the root
position is the root joint's and the rotation is the heading (a rotation about Z) of the pelvis, taken from
the vector between the thigh joints where those are found by name, else from the twist about Z of the root
joint's world rotation, else none.  For a landmark capture the root is the landmarks' centroid, with no
rotation.

The ``files`` entries name files inside the model folder only (no absolute path, no ``..``), and no file of
the folder may resolve, links followed, outside it (:func:`fileio.manifest_member`).
"""
from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

import numpy as np

from ..core import checks
from ..rig import quat
from ..core.errors import Deep4DError
from ..core.fileio import inside_folder, manifest_member, read_json

FORMAT = "deep4d-model"
VERSION = 1
MODEL_JSON = "model.json"
ENCODER_ONNX = "shape_encoder.onnx"
DECODER_ONNX = "shape_decoder.onnx"
LATENTS = "latents.npz"
WEIGHTS = "shape.pt"
CHECKPOINT = "checkpoint.pt"
PLAYBACK_FILES = {"encoder": ENCODER_ONNX, "decoder": DECODER_ONNX, "latents": LATENTS}
# The shape part's training files: written only with ``train --keep-checkpoint`` (and while unfinished).
TRAINING_FILES = {"weights": WEIGHTS, "checkpoint": CHECKPOINT}
# What a manifest without ``files`` (folders from before it) holds.
DEFAULT_FILES = {**PLAYBACK_FILES, **TRAINING_FILES}
APPEARANCE_ONNX = "appearance_decoder.onnx"
APPEARANCE_WEIGHTS = "appearance.pt"
APPEARANCE_CHECKPOINT = "appearance_checkpoint.pt"
APPEARANCE_SPACE = "appearance_space.npz"
APPEARANCE_FILES = {"appearance_decoder": APPEARANCE_ONNX, "appearance_weights": APPEARANCE_WEIGHTS,
                    "appearance_space": APPEARANCE_SPACE}
# An unfinished model folder (a first training cancelled or interrupted before its model was written) holds
# this manifest instead of model.json: it marks the folder as Deep4D's, so ``train --resume`` may continue in it
# and a later training may replace it.  A finished training replaces the whole folder, manifest included.
TRAINING_JSON = "training.json"
TRAINING_FORMAT = "deep4d-training"


# -- capture identity ----------------------------------------------------------------------------------

def _hash_file(h, path: Path, chunk: int = 1 << 22) -> None:
    h.update(path.name.encode())
    h.update(str(path.stat().st_size).encode())
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)


def capture_checksum(capture) -> str:
    """sha256 over capture.json, topology.npz and every sequence's vertices/joints/rotations files."""
    h = hashlib.sha256()
    root = Path(capture.root)
    for name in ("capture.json", "topology.npz"):
        _hash_file(h, root / name)
    for s in capture.sequences:
        for kind in ("vertices", "joints", "rotations"):
            p = root / s.name / f"{kind}.npy"
            if p.is_file():
                h.update(s.name.encode())
                _hash_file(h, p)
    return h.hexdigest()


def _checksum_files(capture) -> list:
    """The files :func:`capture_checksum` reads, in its order."""
    root = Path(capture.root)
    files = [root / "capture.json", root / "topology.npz"]
    for s in capture.sequences:
        files += [p for kind in ("vertices", "joints", "rotations") if (p := root / s.name / f"{kind}.npy").is_file()]
    return files


def _stamps(files) -> list:
    """Each file's (name, size, mtime_ns, ctime_ns, inode, device): a rewrite, a copy over it or a restored
    modification time (which sets ctime) changes it."""
    out = []
    for p in files:
        st = os.stat(p)
        out.append([os.path.realpath(p), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev])
    return out


_VERIFIED: dict = {}                 # this process: (checksum, capture root) -> stamps hashed as trained
VERIFIED_JSON = "verified_captures.json"
_VERIFIED_KEEP = 64


def _verified_file() -> Path | None:
    from ..core.fileio import cache_dir
    folder = cache_dir()
    return None if folder is None else folder / VERIFIED_JSON


def _recorded_stamps(key: str):
    if key in _VERIFIED:
        return _VERIFIED[key]
    path = _verified_file()
    if path is None or not path.is_file():
        return None
    try:
        from ..core.fileio import read_json
        entry = read_json(path, what="cache of verified captures").get(key)
    except Deep4DError:
        return None
    return entry if isinstance(entry, list) else None


def _record_stamps(key: str, stamps: list) -> None:
    _VERIFIED[key] = stamps
    path = _verified_file()
    if path is None:
        return
    from ..core.fileio import read_json, write_json_atomic
    try:
        data = read_json(path, what="cache of verified captures") if path.is_file() else {}
    except Deep4DError:
        data = {}
    data.pop(key, None)
    data[key] = stamps
    data = dict(list(data.items())[-_VERIFIED_KEEP:])
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, data)
    except (OSError, Deep4DError):
        pass                          # a cache only: the next call hashes again


def check_trained_capture(model, capture) -> None:
    """Raise a Deep4DError when ``capture``'s files are not those ``model`` was trained on (model.json's
    ``capture.checksum``), what Load Model refuses too.  Cheap after the first time: the files are hashed once,
    and their stamps (size, mtime, ctime, inode) recorded in the user's cache (:func:`fileio.cache_dir`);
    while every stamp is the same, nothing is hashed again.  A model recording no checksum (older folders)
    is checked by :meth:`ModelFolder.check_capture` alone."""
    model.check_capture(capture)
    recorded = model.manifest["capture"].get("checksum")
    if not recorded:
        return
    files = _checksum_files(capture)
    key = f"{recorded}:{os.path.realpath(capture.root)}"
    try:
        before = _stamps(files)
    except OSError as e:
        raise Deep4DError(f"{capture.root}: unreadable ({e})") from None
    if _recorded_stamps(key) == before:
        return
    if capture_checksum(capture) != recorded:
        raise Deep4DError(f"{model.path}: model trained on another capture than {capture.root} (the checksum of its "
                          "files differs: another capture of the same body, or this one changed since); train "
                          "it on this capture")
    try:
        if _stamps(files) == before:           # unchanged while hashed
            _record_stamps(key, before)
    except OSError:
        pass


def sequence_digests(capture) -> dict:
    """{sequence: sha256 over its vertices/joints/rotations files}: which sequences of a capture are the ones
    a model was trained on (model.json: ``capture.sequences[i].digest``) when the capture as a whole changed."""
    root = Path(capture.root)
    out = {}
    for s in capture.sequences:
        h = hashlib.sha256()
        for kind in ("vertices", "joints", "rotations"):
            p = root / s.name / f"{kind}.npy"
            if p.is_file():
                _hash_file(h, p)
        out[s.name] = h.hexdigest()
    return out


def topology_digest(faces: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(faces, dtype=np.int32).tobytes()).hexdigest()


# -- the pose input ------------------------------------------------------------------------------------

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

    Features per frame, in the root frame of that frame (see the module docstring):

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


# -- the model folder -------------------------------------------------------------------------------------

class ModelFolder:
    """A trained model folder opened for reading (validated).  Use :meth:`open`."""

    def __init__(self, path: Path, manifest: dict):
        self.path = Path(path)
        self.manifest = manifest
        self.files = {**DEFAULT_FILES, **manifest.get("files", {})}
        self._latents = None
        self._real_path = os.path.realpath(self.path)

    @classmethod
    def open(cls, path) -> "ModelFolder":
        path = Path(path)
        mpath = path / MODEL_JSON
        if not path.is_dir():
            raise Deep4DError(f"{path}: model folder not found")
        if not mpath.is_file():
            hint = " (training was interrupted: run train --resume)" if (path / CHECKPOINT).is_file() else ""
            raise Deep4DError(f"{path}: not a Deep4D model (no {MODEL_JSON}){hint}")
        inside_folder(mpath, path, "model")
        manifest = read_json(mpath, what="Deep4D model manifest", kind="model")
        _check_manifest(manifest, mpath)
        folder = cls(path, manifest)
        for key in folder.files:                 # every entry, used now or not, names a file inside the folder
            folder.file(key)
        for key in ("encoder", "decoder", "latents") + (("appearance_decoder",) if folder.has_appearance else ()):
            p = folder.file(key)
            if not p.is_file():
                raise Deep4DError(f"{p}: missing (the model folder is incomplete; train it again)")
        folder._load_latents()
        return folder

    # -- manifest fields ------------------------------------------------------------------------------
    def file(self, key: str) -> Path:
        """The file of manifest entry ``files.<key>``, refused where it is not inside the model folder."""
        return manifest_member(self.path, self.files[key], manifest=self.path / MODEL_JSON, field=f"files.{key}",
                               kind="model", real_folder=self._real_path)

    @property
    def variant(self) -> str:
        return self.manifest.get("variant", "")

    @property
    def latent_dim(self) -> int:
        return int(self.manifest["latent_dim"])

    @property
    def code_dim(self) -> int:
        """Width of what shape_decoder.onnx takes per frame: the latent, then the pose code (corrective)."""
        return self.latent_dim + self.pose_input.code_dim

    @property
    def num_vertices(self) -> int:
        return int(self.manifest["capture"]["vertices"])

    @property
    def split(self) -> dict:
        return self.manifest["split"]

    @property
    def sequence_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["capture"]["sequences"]]

    @property
    def pose_input(self) -> PoseInput:
        return PoseInput(self.manifest["input"])

    @property
    def metrics(self) -> dict:
        return self.manifest.get("metrics", {})

    @property
    def parts(self) -> list[str]:
        return list(self.manifest.get("parts", ["shape"]))

    @property
    def has_appearance(self) -> bool:
        return "appearance" in self.manifest

    @property
    def appearance(self) -> dict:
        """The manifest's appearance section; Deep4DError naming the folder when the model has none."""
        if not self.has_appearance:
            raise Deep4DError(f"{self.path}: the model has no appearance part (train it with --parts appearance)")
        return self.manifest["appearance"]

    @property
    def texture_size(self) -> int:
        return int(self.appearance["texture_size"])

    @property
    def lods(self) -> list[int]:
        return [int(s) for s in self.appearance["lods"]]

    # -- latents ----------------------------------------------------------------------------------------
    def _load_latents(self) -> None:
        p = self.file("latents")
        try:
            with np.load(p, allow_pickle=False) as z:
                data = {k: np.asarray(z[k]) for k in z.files}
        except (OSError, ValueError, EOFError) as e:
            raise Deep4DError(f"{p}: unreadable ({e})") from None
        L, P = self.latent_dim, self.pose_input.code_dim
        for s in self.manifest["capture"]["sequences"]:
            name, T = s["name"], int(s["frames"])
            for key, shape in ((f"{name}.mu", (T, L)), (f"{name}.root_position", (T, 3)),
                               (f"{name}.root_rotation", (T, 4))) + (((f"{name}.pose_code", (T, P)),) if P else ()):
                if key not in data:
                    raise Deep4DError(f"{p}: array {key!r} missing")
                a = data[key]
                if a.shape != shape or a.dtype != np.float32:
                    raise Deep4DError(f"{p}: {key!r} has shape {a.shape} {a.dtype}, expected {shape} float32")
                if not np.isfinite(a).all():
                    raise Deep4DError(f"{p}: {key!r} holds NaN or infinite values")
        self._latents = data

    def latents(self, sequence: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(code (T, C), root_position (T, 3), root_rotation (T, 4 w,x,y,z)) of a captured sequence: the code
        is what shape_decoder.onnx takes (``code_dim``): mu, followed by the pose code for corrective models."""
        d = self._latents
        mu = self.mu(sequence)
        if self.pose_input.code_dim:
            key = f"{sequence}.code"
            if key not in d:
                d[key] = np.ascontiguousarray(np.concatenate([mu, d[f"{sequence}.pose_code"]], axis=1))
            mu = d[key]
        return mu, d[f"{sequence}.root_position"], d[f"{sequence}.root_rotation"]

    def mu(self, sequence: str) -> np.ndarray:
        """(T, 128) the latent of each frame of a captured sequence (what the appearance decoder takes)."""
        if f"{sequence}.mu" not in self._latents:
            raise Deep4DError(f"{self.file('latents')}: no sequence named {sequence!r} (has "
                              f"{', '.join(self.sequence_names)})")
        return self._latents[f"{sequence}.mu"]

    # -- compatibility ----------------------------------------------------------------------------------
    def check_capture(self, capture) -> None:
        """Raise a Deep4DError naming the difference when ``capture`` is not the character trained on: other
        vertices, triangles, skeleton (joint names, and the hierarchy where model.json records ``parents``) or
        landmarks.  The same character with other frames passes (``eval`` reports those frames as unseen, see
        ``deep4d_addon.evaluation.evaluate.capture_match``)."""
        c = self.manifest["capture"]
        where = f"{capture.root}"
        V = capture.num_vertices
        if V != int(c["vertices"]):
            raise Deep4DError(f"{where}: model trained on {int(c['vertices']):,} vertices, capture has {V:,}")
        if len(capture.faces) != int(c["faces"]) or topology_digest(capture.faces) != c.get("topology"):
            raise Deep4DError(f"{where}: the capture's triangles differ from the model's ({int(c['faces']):,} "
                              f"faces trained on, capture has {len(capture.faces):,} or a different face list)")
        if capture.num_joints != int(c["joints"]) or list(capture.joint_names) != list(c["joint_names"]):
            raise Deep4DError(f"{where}: model trained on {int(c['joints'])} joints "
                              f"({', '.join(c['joint_names'][:4])}, ...), capture has {capture.num_joints} "
                              f"({', '.join(capture.joint_names[:4])}, ...)")
        parents = c.get("parents")
        if parents is not None and [int(p) for p in parents] != list(capture.parents):
            raise Deep4DError(f"{where}: the capture's skeleton differs from the model's (the same joint names, "
                              "another hierarchy of parents)")
        if (c.get("landmarks") or None) != (capture.meta.get("landmarks") or None):
            raise Deep4DError(f"{where}: the capture's landmark vertices differ from the model's")


def _check_manifest(m, path) -> None:
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise Deep4DError(f"{path}: not a Deep4D model (format is "
                          f"{m.get('format') if isinstance(m, dict) else None!r})")
    version = m.get("version")
    if not isinstance(version, int):
        raise Deep4DError(f"{path}: 'version' missing or not an integer")
    if version > VERSION:
        raise Deep4DError(f"{path.name}: model schema version {version} is newer than this Deep4D understands "
                          f"({VERSION}); update the add-on")
    for key in ("latent_dim", "capture", "input", "split"):
        if key not in m:
            raise Deep4DError(f"{path}: field {key!r} missing")
    c = m["capture"]
    for key in ("vertices", "faces", "joints", "joint_names", "sequences"):
        if not isinstance(c, dict) or key not in c:
            raise Deep4DError(f"{path}: field 'capture.{key}' missing")
    if not isinstance(m["latent_dim"], int) or m["latent_dim"] < 1:
        raise Deep4DError(f"{path}: field 'latent_dim' must be a positive integer")
    inp = m["input"]
    if not isinstance(inp, dict) or "root" not in inp or "joints" not in inp:
        raise Deep4DError(f"{path}: field 'input' must describe the pose input (root, joints)")
    if not isinstance(m["split"], dict):
        raise Deep4DError(f"{path}: field 'split' must map sequences to train/val frame lists")
    _check_split(m, path)
    if not isinstance(m.get("files", {}), dict):
        raise Deep4DError(f"{path}: field 'files' must map each part to a file name in the model folder")
    if "appearance" in m:
        a = m["appearance"]
        if not isinstance(a, dict) or not isinstance(a.get("texture_size"), int) or a["texture_size"] < 1:
            raise Deep4DError(f"{path}: field 'appearance.texture_size' must be a positive integer")
        lods = a.get("lods")
        if not isinstance(lods, list) or not lods or not all(isinstance(v, int) and v > 0 for v in lods):
            raise Deep4DError(f"{path}: field 'appearance.lods' must list the levels of detail (sizes)")
        if "appearance_decoder" not in m.get("files", {}):
            raise Deep4DError(f"{path}: field 'files.appearance_decoder' missing")


def _check_split(m, path) -> None:
    """Each sequence's train and val lists hold frame indices inside the sequence (both sides checked)."""
    frames = {s.get("name"): s.get("frames") for s in m["capture"]["sequences"] if isinstance(s, dict)} \
        if isinstance(m["capture"]["sequences"], list) else {}
    for name, sp in m["split"].items():
        if not isinstance(sp, dict):
            raise Deep4DError(f"{path}: field 'split.{name}' must hold 'train' and 'val' frame lists")
        count = frames.get(name)
        count = count if isinstance(count, int) and not isinstance(count, bool) else None
        for key in ("train", "val", "test"):
            idx = sp.get(key, [])
            if not isinstance(idx, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in idx):
                raise Deep4DError(f"{path}: field 'split.{name}.{key}' must list frame indices")
            checks.check_index_range(np.asarray(idx, dtype=object), count, f"{path}",
                                     item=f"field 'split.{name}.{key}' entry", target="frame")


SPLIT_KINDS = ("random", "block", "sequence")
VAL_FRACTION = 0.2       # the validation frames of a seed are the ones trainings before issue 12 used
TEST_FRACTION = 0.15


def parse_split(text) -> tuple[str, list]:
    """``--split`` -> (kind, held-out sequence names): ``random``, ``block``, ``sequence`` or
    ``sequence:NAME,NAME``."""
    text = "random" if text is None else str(text).strip()
    kind, colon, names = text.partition(":")
    if kind not in SPLIT_KINDS or (colon and kind != "sequence"):
        raise Deep4DError(f"--split {text!r}: choose random, block, sequence or sequence:NAME[,NAME...]")
    held = [n.strip() for n in names.split(",") if n.strip()]
    if colon and not held:
        raise Deep4DError(f"--split {text!r}: name the sequences to hold out after 'sequence:'")
    return kind, held


def _count(fraction: float, T: int, small: int) -> int:
    """Frames of a sequence of T frames for a set of ``fraction``; one below 5 frames from ``small`` up."""
    if T >= 5:
        return int(math.floor(fraction * T + 0.5)) if fraction > 0 else 0
    return 1 if fraction > 0 and T >= small else 0


def _blocks(rng, T: int, sizes, margin: int) -> list:
    """Non-overlapping [start, stop) blocks of ``sizes`` (in a seeded order and place) inside
    [margin, T - margin); the margin shrinks where the sequence is too short for it."""
    need = sum(sizes)
    margin = max(0, min(int(margin), (T - need) // 2))
    free = T - 2 * margin - need
    cuts = np.sort(rng.integers(0, free + 1, size=len(sizes)))
    gaps = np.diff(np.concatenate([[0], cuts]))
    order = rng.permutation(len(sizes))
    out, at = [None] * len(sizes), margin
    for g, j in zip(gaps, order):
        at += int(g)
        out[j] = (at, at + int(sizes[j]))
        at += int(sizes[j])
    return out


def make_split(names_frames, *, kind: str = "random", seed: int = 0, val_fraction: float = VAL_FRACTION,
               test_fraction: float = TEST_FRACTION, held_out=(), margin: int = 0,
               groups=()) -> tuple[dict, dict]:
    """(split, protocol): per sequence ``{"train", "val", "test"}`` frame lists (sorted, disjoint, covering
    the sequence), and the description that reproduces it (``make_split(..., **protocol_args(protocol))``).

    * ``random``: per sequence, a seeded permutation; its first ``val_fraction`` are validation (with the
      default 0.2 exactly the frames trainings before issue 12 validated on), the next ``test_fraction`` test.
    * ``block``: per sequence, one contiguous block for validation and another for test, seeded in place and
      order, kept ``margin`` frames (the longest velocity lag) away from both ends of the sequence, so no
      block holds the frames whose velocities lack history; the rest is training.  The honest test for unseen
      motion (neighbouring frames are near-identical, so a random split mostly tests interpolation).
    * ``sequence``: the sequences named in ``held_out`` (default: the last one) are test in full; every other
      sequence gives a validation block as ``block`` does, and no test frames.

    ``groups``: near-duplicate frames (``metrics.duplicate_groups``; a replayed loop's frame and its twins),
    each a list of ``[sequence, frame]``.  A group is never split across sets by ``random`` and ``block``:
    ``random`` walks the permutation assigning each frame's whole group to the set being filled (validation,
    then test, then training; a group that would leave its sequence no training frame trains);
    ``block`` takes each block's frames' twins along: a block keeps its start and is cut to the shortest that
    holds, with its twins, as many frames as it held alone (``protocol.blocks`` are the cut blocks; the sets
    also hold the twins outside them); a group touching a test block is test, else one touching a validation
    block validation.  ``sequence`` is unchanged: whole sequences (``split_across`` counts the groups it
    splits).  Without groups (or with only single frames) every kind gives exactly the split it gave before
    groups existed; with them, ``protocol`` keeps ``groups`` (to reproduce the split) and
    ``duplicate_groups`` (how many, how many frames, ``moved``: frames whose set differs from the split
    without groups, by the set they went to, and ``split_across``).
    """
    if kind not in SPLIT_KINDS:
        raise Deep4DError(f"--split {kind!r}: choose random, block or sequence")
    for name, f in (("--val-fraction", val_fraction), ("--test-fraction", test_fraction)):
        if not (isinstance(f, (int, float)) and math.isfinite(f) and 0 <= f < 1):
            raise Deep4DError(f"{name} {f}: give a number from 0 to below 1")
    if val_fraction + test_fraction >= 0.9:
        raise Deep4DError(f"--val-fraction {val_fraction} + --test-fraction {test_fraction}: leave at least "
                          "10 % of the frames for training")
    names = [n for n, _ in names_frames]
    held = list(held_out)
    if kind == "sequence":
        if not held:
            held = names[-1:]
        missing = [n for n in held if n not in names]
        if missing:
            raise Deep4DError(f"--split sequence:{','.join(held)}: no sequence named {missing[0]!r} in the "
                              f"capture (has {', '.join(names)})")
        if len(set(held)) >= len(names):
            raise Deep4DError(f"--split sequence: the capture has {len(names)} sequence(s); hold out fewer than "
                              "all of them (the rest train the model)")
    elif held:
        raise Deep4DError("held-out sequences need --split sequence")
    groups = _check_groups(groups, names_frames)
    group_of = {m: g for g in groups for m in g}          # (name, frame) -> its group (tuple of members)
    rng = np.random.default_rng(seed)
    plain, blocks, perms = {}, {}, {}
    for name, T in names_frames:
        T = int(T)
        frames = np.arange(T)
        if kind == "random":
            perm = rng.permutation(T)
            n_val = _count(val_fraction, T, 2)
            n_test = min(_count(test_fraction, T, 3), max(T - n_val - 1, 0))
            val, test = perm[:n_val], perm[n_val:n_val + n_test]
            perms[name] = (perm, n_val, n_test)
        elif kind == "sequence" and name in held:
            val, test = frames[:0], frames
        else:
            n_val = _count(val_fraction, T, 2)
            n_test = 0 if kind == "sequence" else min(_count(test_fraction, T, 3), max(T - n_val - 1, 0))
            (v0, v1), (t0, t1) = _blocks(rng, T, [n_val, n_test], margin)
            val, test = frames[v0:v1], frames[t0:t1]
            blocks[name] = {"val": [v0, v1]} | ({"test": [t0, t1]} if n_test else {})
        rest = np.setdiff1d(frames, np.concatenate([val, test]))
        plain[name] = {"train": [int(i) for i in rest], "val": [int(i) for i in np.sort(val)],
                       "test": [int(i) for i in np.sort(test)]}
    split = plain
    if groups and kind == "random":
        split = _random_by_groups(names_frames, perms, group_of)
    elif groups and kind == "block":
        split = _block_by_groups(plain, blocks, group_of)
    counts = {k: int(sum(len(sp[k]) for sp in split.values())) for k in ("train", "val", "test")}
    protocol = {"kind": kind, "seed": int(seed), "val_fraction": float(val_fraction),
                "test_fraction": float(test_fraction), "margin": int(margin), "held_out": held,
                "frames": counts}
    if blocks:
        protocol["blocks"] = blocks         # [start, stop) per sequence
    if groups:
        protocol["groups"] = [[[n, int(t)] for n, t in g] for g in groups]
        protocol["duplicate_groups"] = _group_summary(groups, plain, split)
    return split, protocol


def _check_groups(groups, names_frames) -> list:
    """``groups`` as sorted tuples of (sequence, frame), singletons dropped; a member outside the capture (or
    in two groups) is refused."""
    lengths = {n: int(T) for n, T in names_frames}
    out, seen = [], set()
    for g in groups or ():
        members = []
        for m in g:
            if not (isinstance(m, (list, tuple)) and len(m) == 2):
                raise Deep4DError(f"split groups: {m!r} is not a [sequence, frame] pair")
            n, t = m
            if n not in lengths or isinstance(t, bool) or not isinstance(t, (int, np.integer)) \
                    or not 0 <= int(t) < lengths[n]:
                raise Deep4DError(f"split groups: frame {t!r} of sequence {n!r} is not in the capture")
            if (n, int(t)) in seen:
                raise Deep4DError(f"split groups: frame {int(t)} of sequence {n!r} is in two groups")
            seen.add((n, int(t)))
            members.append((n, int(t)))
        if len(members) > 1:
            out.append(tuple(sorted(members, key=lambda m: (list(lengths).index(m[0]), m[1]))))
    return out


def _random_by_groups(names_frames, perms, group_of) -> dict:
    """The random split with whole groups: per sequence (in order) its permutation is walked and each frame not
    yet placed takes its whole group (frames of other sequences too) into the set being filled."""
    where = {}                                  # (name, frame) -> "val" | "test" | "train"
    for name, T in names_frames:
        perm, n_val, n_test = perms[name]
        have = {"val": 0, "test": 0, "train": 0}
        for (n, _), key in where.items():
            if n == name:
                have[key] += 1
        free = int(T) - sum(have.values())
        for t in perm:
            t = int(t)
            if (name, t) in where:
                continue
            group = group_of.get((name, t), ((name, t),))
            own = sum(1 for n, _ in group if n == name)
            key = "val" if have["val"] < n_val else "test" if have["test"] < n_test else "train"
            if key != "train" and free - own < 1 and have["train"] == 0:
                key = "train"                   # leave the sequence a training frame
            for m in group:
                where[m] = key
                if m[0] == name:
                    have[key] += 1
                    free -= 1
    split = {}
    for name, T in names_frames:
        sets = {"train": [], "val": [], "test": []}
        for t in range(int(T)):
            sets[where[(name, t)]].append(t)
        split[name] = sets
    return split


def _block_by_groups(plain, blocks, group_of) -> dict:
    """The block split with whole groups.  Each block keeps its start and is cut to the shortest that holds, with
    its frames' twins, at least the frames it held alone (a replayed loop's block is then half as long, and the
    set as large as before); a group touching a (cut) test block goes to test, else one touching a validation
    block to validation, else training.  ``blocks`` is updated to the cut blocks."""
    where = {(n, t): "train" for n, sp in plain.items() for key in ("train", "val", "test") for t in sp[key]}
    chosen = {"test": set(), "val": set()}
    for key in ("test", "val"):
        for name, bl in blocks.items():
            if key not in bl:
                continue
            b0, b1 = bl[key]
            members, stop = set(), b0
            while stop < b1 and len(members) < b1 - b0:
                members.update(group_of.get((name, stop), ((name, stop),)))
                stop += 1
            bl[key] = [b0, stop]
            chosen[key].update(members)
    for m in chosen["val"]:
        where[m] = "val"
    for m in chosen["test"]:
        where[m] = "test"            # a validation frame's twin in a test block: test, so the group stays whole
    split = {n: {"train": [], "val": [], "test": []} for n in plain}
    for (n, t), key in sorted(where.items(), key=lambda kv: kv[0][1]):
        split[n][key].append(t)
    return split


def _group_summary(groups, plain, split) -> dict:
    """``protocol.duplicate_groups``: the groups, their frames, the frames moved from the split without
    groups (by the set they went to) and the groups still split across sets."""
    def where(sp):
        return {(n, t): key for n, s in sp.items() for key in ("train", "val", "test") for t in s[key]}
    before, after = where(plain), where(split)
    moved = {"train": 0, "val": 0, "test": 0}
    for m, key in after.items():
        if before[m] != key:
            moved[key] += 1
    return {"groups": len(groups), "frames": int(sum(len(g) for g in groups)),
            "largest": int(max(len(g) for g in groups)), "moved": moved,
            "split_across": int(sum(len({after[m] for m in g}) > 1 for g in groups))}


def protocol_args(protocol: dict) -> dict:
    """The keyword arguments of :func:`make_split` a stored protocol was made with."""
    return {"kind": protocol["kind"], "seed": int(protocol["seed"]), "val_fraction": protocol["val_fraction"],
            "test_fraction": protocol["test_fraction"], "held_out": list(protocol.get("held_out", [])),
            "margin": int(protocol.get("margin", 0)),
            "groups": [[tuple(m) for m in g] for g in protocol.get("groups", [])]}


def sequence_split(names_frames, seed: int = 0, val_fraction: float = VAL_FRACTION) -> dict:
    """Random (seeded) per-sequence split of frame indices into train (~80 %) and validation (~20 %), as
    trainings made it before issue 12 (no test frames): ``make_split`` with ``test_fraction=0``."""
    split, _ = make_split(names_frames, kind="random", seed=seed, val_fraction=val_fraction, test_fraction=0.0)
    return {n: {"train": sp["train"], "val": sp["val"]} for n, sp in split.items()}
