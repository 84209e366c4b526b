"""The model's training frames as eval reads them (:class:`TrainingSet`: from the capture evaluated where it holds
them as trained, else from the training capture), and the figures measured against them alone: the split
report's nearest training frames, the pose distance of every evaluated frame and the stretch reference.

The report's keys are described in :mod:`deep4d_addon.evaluation.evaluate`.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core import finite
from ..core.errors import Deep4DError
from ..geometry import surface
from ..io.capture import Capture
from ..model import duplicates
from ..model.checksums import capture_checksum, sequence_digests
from ..model.poseinput import to_root_frame
from .sequences import sequence_inputs

POSE_DISTANCE = ("RMS over joints of the Euclidean distance between the frame's root-frame joint positions and "
                 "those of the nearest training frame (m)")


class TrainingSet:
    """The model's training frames (see the module docstring), read once: ``sources`` [(capture, sequence,
    frame indices)], normalised features ``X`` (N, D), root-frame meshes ``Y`` (N, 3V), root-frame joint
    positions ``P`` (N, J, 3), world joints (N, J, 3) and rotations (N, J, 4) or None, and per row its
    sequence and frame (``names``, ``frames``)."""

    def __init__(self, sources, pose, capture, per_seq):
        self.sources = sources
        X, Y, P, Jw, R, names, frames = [], [], [], [], [], [], []
        J3 = 3 * pose.num_joints
        for cap, name, idx in sources:
            seq = per_seq[name] if cap is capture else sequence_inputs(cap, name, pose)
            if cap is not capture:
                finite.check_features(seq.features, cap, name, pose.fps)
            f = seq.features[idx]
            X.append(pose.normalise(f))
            P.append(f[:, :J3].reshape(len(idx), -1, 3))
            Y.append(to_root_frame(np.asarray(cap.vertices(name)[idx]), seq.root_pos[idx],
                                   seq.root_rot[idx]).reshape(len(idx), -1))
            Jw.append(seq.joints[idx])
            R.append(None if seq.rotations is None else seq.rotations[idx])
            names += [name] * len(idx)
            frames.append(idx)
        self.X, self.Y, self.P = np.concatenate(X), np.concatenate(Y), np.concatenate(P)
        self.joints = np.concatenate(Jw)
        self.rotations = None if any(r is None for r in R) else np.concatenate(R)
        self.names, self.frames = names, np.concatenate(frames)

    def summary(self) -> dict:
        return {"frames": int(len(self.X)),
                "sequences": {name: {"frames": int(len(idx)), "read_from": str(cap.root)}
                              for cap, name, idx in self.sources}}

    def texture(self, row: int) -> np.ndarray:
        """The 8-bit texture of training row ``row``."""
        for cap, name, idx in self.sources:
            if row < len(idx):
                return cap.texture(name, int(idx[row]))
            row -= len(idx)
        raise IndexError(row)

    def world_vertices(self) -> np.ndarray:
        return np.concatenate([np.asarray(cap.vertices(name)[idx]) for cap, name, idx in self.sources])


def training_set(model, capture, match, per_seq, pose):
    """The model's training frames as a :class:`TrainingSet`, or the reason (a sentence) they cannot be read."""
    train = [(name, np.asarray(sp.get("train", []), dtype=np.int64)) for name, sp in model.split.items()]
    train = [(name, idx) for name, idx in train if len(idx)]
    if not train:
        return "the model's split has no training frames"
    here = {n for n, e in match["sequences"].items() if e["evaluated_as"] == "split"}
    need = [n for n, _ in train if n not in here]
    other = _training_capture(model, capture, need) if need else None
    if isinstance(other, str):
        return other
    return TrainingSet([(capture if n in here else other, n, idx) for n, idx in train], pose, capture, per_seq)


def _training_capture(model, capture, need) -> Capture | str:
    """The model's training capture (model.json ``capture.path``), opened, holding the sequences ``need``
    exactly as trained on (checksum, else their digests); else the reason it cannot serve."""
    c = model.manifest["capture"]
    path = c.get("path")
    what = "the baselines and the pose distance are measured on the model's training frames, which are in it"
    if not path:
        return f"model.json records no path of the training capture; {what}"
    root = Path(path)
    if not root.is_dir():
        return f"the model's training capture {path} is not available (not found: moved or deleted?); {what}"
    names = ", ".join(repr(n) for n in need)
    if os.path.realpath(root) == os.path.realpath(capture.root):
        return (f"the model's training capture {path} is the capture evaluated, whose sequences {names} are no "
                f"longer those the model was trained on; {what}")
    try:
        other = Capture.open(root)
        same = capture_checksum(other) == c.get("checksum")
        digests = {} if same else sequence_digests(other)
    except (Deep4DError, OSError) as e:
        return f"the model's training capture cannot be read ({e}); {what}"
    if not same:
        trained = {t["name"]: t.get("digest") for t in c["sequences"]}
        bad = [n for n in need if trained.get(n) is None or trained[n] != digests.get(n)]
        if bad:
            return (f"the capture at {path} is no longer the one the model was trained on (sequences "
                    f"{', '.join(repr(n) for n in bad)} differ); {what}")
        try:
            model.check_capture(other)
        except Deep4DError as e:
            return f"the model's training capture changed since training ({e}); {what}"
    return other


def split_report(capture, groups, per_seq, pose, train_set) -> dict:
    """``split_report``: the held-out groups' nearest training frames (``duplicates.near_duplicates``)."""
    out = {"threshold_m": duplicates.NEAR_DUPLICATE_M,
           "pose_distance": "RMS over joints of the Euclidean distance of root-frame joint positions (m)",
           "mesh_distance": "RMSE of the root-frame vertices of the frame and of that nearest training frame (m)",
           "warnings": []}
    if not isinstance(train_set, TrainingSet):
        return {**out, "near_duplicates": 0, "skipped": train_set}
    J3 = 3 * pose.num_joints
    for key in ("test", "val"):
        P, Y = [], []
        for s in capture.sequences:
            idx = groups[s.name].get(key)
            if idx is None or not len(idx):
                continue
            seq = per_seq[s.name]
            P.append(seq.features[idx, :J3].reshape(len(idx), -1, 3))
            Y.append(to_root_frame(np.asarray(capture.vertices(s.name)[idx]), seq.root_pos[idx], seq.root_rot[idx]))
        if P:
            out[key] = duplicates.near_duplicates(np.concatenate(P), train_set.P, np.concatenate(Y), train_set.Y)
            msg = duplicates.duplicate_warning(out[key], "test" if key == "test" else "validation")
            if msg:
                out["warnings"].append(msg)
    main = out.get("test") or out.get("val") or {}
    out["near_duplicates"] = int(main.get("near_duplicates", 0))
    return out


def _summary(d: np.ndarray) -> dict:
    return {"frames": int(len(d)), "mean": float(d.mean()), "median": float(np.median(d)), "max": float(d.max())}


def pose_distance(capture, groups, per_seq, pose, train_set) -> dict:
    """``pose_distance`` (see the module docstring)."""
    if not isinstance(train_set, TrainingSet):
        return {"skipped": train_set}
    J3 = 3 * pose.num_joints
    out = {"definition": POSE_DISTANCE, "units": "m", "training_frames": int(len(train_set.P)), "overall": {},
           "sequences": {}}
    pooled = {}
    for s in capture.sequences:
        g = groups[s.name]
        if not g:
            continue
        frames = np.unique(np.concatenate(list(g.values())))
        q = per_seq[s.name].features[frames, :J3].reshape(len(frames), -1, 3)
        dist, near = duplicates.nearest_pose_distance(q, train_set.P)
        entry = {}
        for split, idx in g.items():
            d = dist[np.searchsorted(frames, idx)]
            entry[split] = _summary(d)
            pooled.setdefault(split, []).append(d)
        entry.update(frame_index=[int(t) for t in frames], distance=[float(v) for v in dist],
                     nearest=[[train_set.names[k], int(train_set.frames[k])] for k in near])
        out["sequences"][s.name] = entry
    out["overall"] = {split: _summary(np.concatenate(ds)) for split, ds in pooled.items()}
    return out


def stretch_reference(capture, train_set):
    """(edges, mean length of each over the model's training frames) for ``stretch``; None without them."""
    if not isinstance(train_set, TrainingSet) or not len(capture.faces):
        return None
    edges = surface.mesh_edges(capture.faces)
    return edges, surface.reference_from([(cap.vertices(name), idx) for cap, name, idx in train_set.sources], edges)
