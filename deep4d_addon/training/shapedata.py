"""The shape part's data: every frame as the network sees it (:class:`Data`: raw pose features, root-frame
vertices, a corrective model's pose codes), the pose input's spec, the split and its report, and for a
corrective model the base fitted on the training frames and the residual the network learns
(:class:`ShapeData`: the shape part's data preparation).
"""
from __future__ import annotations

import math

import numpy as np

from ..core import finite
from ..core.errors import Deep4DError
from ..io.capture import Capture
from ..model import duplicates, poseinput, shapebase
from ..model.protocol import TEST_FRACTION, VAL_FRACTION, make_split
from .shapenet import fit_pca


# Frames kept between a block split's validation/test blocks and the sequence ends: the longest velocity lag of
# any variant (corrective's lags reach 32 frames), the same for every variant so that their block splits, and
# so their figures, are of the same frames.
SPLIT_MARGIN = 32


class Data:
    """Every frame of the capture as the network sees it: raw pose features and root-frame vertices.  Every
    array is checked as it enters (finite, within ``finite.CEILING``; see ``deep4d_addon.core.finite``)."""

    def __init__(self, capture: Capture, pose: poseinput.PoseInput, split: dict | None = None):
        feats, verts, roots_p, roots_r, codes = [], [], [], [], []
        self.sequences = []
        for s in capture.sequences:
            finite.check_sequence(capture, s.name)
            joints = np.asarray(capture.joints(s.name))
            rots = capture.rotations(s.name)
            rots = None if rots is None else np.asarray(rots)
            pos, rot = pose.roots(joints, rots)
            feats.append(pose.features(joints, rots, roots=(pos, rot)))
            finite.check_features(feats[-1], capture, s.name, pose.fps)
            verts.append(poseinput.to_root_frame(capture.vertices(s.name), pos, rot).reshape(s.frames, -1))
            if pose.code_kind:
                codes.append(pose.code(joints, rots, roots=(pos, rot)))
            roots_p.append(pos.astype(np.float32))
            roots_r.append(rot.astype(np.float32))
            self.sequences.append((s.name, s.frames))
        self.features = np.concatenate(feats)
        self.vertices = np.concatenate(verts)             # (N, 3V) float32, root frame
        self.codes = np.concatenate(codes) if codes else None   # (N, P) pose codes (corrective models)
        self.targets = self.vertices      # what the network's outputs decode to (a corrective: the residual)
        self.root_position = roots_p
        self.root_rotation = roots_r
        offsets = np.cumsum([0] + [T for _, T in self.sequences])
        self.offsets = {name: int(o) for (name, _), o in zip(self.sequences, offsets)}
        self.pose_dims = 3 * capture.num_joints        # the root-relative joint positions lead the features
        self.num_vertices = capture.num_vertices
        if split is not None:
            self.set_split(split)

    def poses(self) -> np.ndarray:
        """(N, J, 3) root-frame joint (landmark) positions of every frame, as the split report compares them."""
        return self.features[:, :self.pose_dims].reshape(len(self.features), self.pose_dims // 3, 3)

    def duplicate_groups(self) -> list:
        """Near-duplicate frames (``duplicates.duplicate_groups`` on :meth:`poses`) as ``make_split`` takes them:
        lists of ``[sequence, frame]``."""
        where = [(name, t) for name, T in self.sequences for t in range(T)]
        return [[list(where[i]) for i in g] for g in duplicates.duplicate_groups(self.poses())]

    def set_split(self, split: dict) -> None:
        """The frame indices of ``split`` (per sequence ``train``/``val``/``test``) into the frame arrays."""
        self.train_idx = np.concatenate([self.offsets[n] + np.asarray(split[n]["train"], dtype=np.int64)
                                         for n, _ in self.sequences])
        self.val_idx = np.concatenate([self.offsets[n] + np.asarray(split[n]["val"], dtype=np.int64)
                                       for n, _ in self.sequences])
        # Test frames: never looked at while training (nor by early stopping); figures once it is done.
        self.test_idx = np.concatenate([self.offsets[n] + np.asarray(split[n].get("test", []), dtype=np.int64)
                                        for n, _ in self.sequences])


def split_report(data: Data, protocol: dict | None = None) -> dict:
    """``split_report`` of model.json: for the test and validation frames, the nearest training frame by pose
    (root-frame joint positions) and its mesh (``duplicates.near_duplicates``); ``near_duplicates`` at the top
    counts the test frames (the validation frames when there is no test set).  ``duplicate_groups``: the
    near-duplicate groups the split kept whole (``protocol.duplicate_groups``, see ``protocol.make_split``;
    zeros for a capture without repeats, or a split made before groups existed)."""
    J3 = data.pose_dims
    tr = data.features[data.train_idx, :J3].reshape(len(data.train_idx), J3 // 3, 3)
    vtr = data.vertices[data.train_idx]
    out = {}
    for key, idx in (("test", data.test_idx), ("val", data.val_idx)):
        out[key] = duplicates.near_duplicates(data.features[idx, :J3].reshape(len(idx), J3 // 3, 3), tr,
                                           data.vertices[idx], vtr)
    main = out["test"] if out["test"]["frames"] else out["val"]
    return {"near_duplicates": main["near_duplicates"], "threshold_m": duplicates.NEAR_DUPLICATE_M,
            "pose_distance": "RMS over joints of the Euclidean distance of root-frame joint positions (m)",
            "mesh_distance": "RMSE of the root-frame vertices of the frame and of that nearest training frame (m)",
            "duplicate_groups": dict((protocol or {}).get("duplicate_groups") or
                                     {"groups": 0, "frames": 0, "largest": 0,
                                      "moved": {"train": 0, "val": 0, "test": 0}, "split_across": 0}),
            **out}


def _features_text(lags) -> str:
    return "root-relative joint positions" + (" + joint velocities (m/s, root frame) over lags " + str(list(lags))
                                              if lags else "")


def _has_rotations(capture: Capture) -> bool:
    return capture.has_skeleton and all(capture.rotations(s.name) is not None for s in capture.sequences)


def _pose_spec(capture: Capture, cfg: dict) -> dict:
    lags = list(cfg["velocity_lags"])
    spec = {"root": poseinput.root_spec_for(capture), "joints": capture.num_joints, "velocity_lags": lags,
            "velocity_start": "one-sided", "fps": capture.fps, "features": _features_text(lags)}
    if cfg.get("corrective"):
        kind = shapebase.base_kind(_has_rotations(capture))
        spec["code"] = {"kind": kind, "dim": shapebase.pose_code_dim(kind, capture.num_joints),
                        "layout": ("root-frame joint rotations (w, x, y, z) then positions (m)" if kind == "lbs"
                                   else "root-frame landmark positions (m)")}
    return spec


def residual(base, data) -> np.ndarray:
    """(N, 3V) float32 what the corrective learns: lbs, each vertex's offset from the base in its frame;
    linear, the mesh less the base's component coefficients (the mean stays: it is the PCA's)."""
    V = data.num_vertices
    out = np.empty_like(data.vertices)
    for s in range(0, len(out), 256):
        sl = slice(s, s + 256)
        code = data.codes[sl]
        if base.kind == "lbs":
            y = data.vertices[sl].reshape(-1, V, 3)
            out[sl] = base.to_local(code, y - base.predict(code)).reshape(len(y), -1)
        else:
            out[sl] = data.vertices[sl] - base.coefficients_of(code) @ base.components
    return out


def local_groups(data, k: int) -> dict:
    """The vertex groups of a corrective that reads only the joints near each vertex (``corrective_input:
    "local"``, an experiment): each vertex in the group of its nearest joint at the mean training pose (root
    frame), and each group reading the union of its vertices' ``k`` nearest joints.  {"group": (V,) int,
    "reads": [sorted joints of group 0, 1, ...]} with groups numbered 0..G-1 in joint order."""
    tr = data.train_idx
    J = data.pose_dims // 3
    mv = data.vertices[tr].reshape(len(tr), -1, 3).astype(np.float64).mean(axis=0)
    mp = data.poses()[tr].astype(np.float64).mean(axis=0)
    near = np.argsort(np.linalg.norm(mv[:, None] - mp[None], axis=-1), axis=1)[:, :max(1, min(k, J))]
    joints, group = np.unique(near[:, 0], return_inverse=True)
    return {"group": group.astype(np.int64),
            "reads": [sorted(int(j) for j in np.unique(near[group == g])) for g in range(len(joints))]}


def local_pca(Y: np.ndarray, group: np.ndarray, k: int):
    """:func:`fit_pca` within each vertex group: ``k`` components in all, shared out by the groups' variance
    (at least one each), each zero outside its group (so the set stays orthonormal).  Returns fit_pca's
    (mean, components, sigma, total variance) and (K,) each component's group."""
    Y = np.asarray(Y, dtype=np.float64)
    G = int(group.max()) + 1
    cols = [np.flatnonzero(np.repeat(group == g, 3)) for g in range(G)]
    var = np.array([Y[:, c].var(axis=0).sum() for c in cols])
    share = np.maximum(1, np.floor(var / max(var.sum(), 1e-30) * max(k - G, 0) + 1e-9).astype(int) + 1)
    mean = Y.mean(axis=0)
    comps, sigma, owner = [], [], []
    for g, c in enumerate(cols):
        m, C, s, _ = fit_pca(Y[:, c], int(share[g]))
        full = np.zeros((len(C), Y.shape[1]))
        full[:, c] = C
        comps.append(full)
        sigma.append(s)
        owner += [g] * len(C)
    total_var = float(((Y - mean) ** 2).sum() / len(Y))
    return mean, np.concatenate(comps), np.concatenate(sigma), total_var, np.asarray(owner, dtype=np.int64)


class ShapeData:
    """The shape part's data preparation (a part of :class:`deep4d_addon.training.shape.ShapePart`): from
    ``capture``, ``cfg``, ``seed`` and ``split_spec`` (or a checkpoint's split and input) it sets ``split``,
    ``protocol``, ``pose_spec``, ``pose``, ``data``, ``split_report``, ``V``, ``Xtr_np`` and, for a corrective
    model, ``base``, ``pca`` and ``input_choice``."""

    def _data(self, ckpt) -> None:
        """Split, pose input (normalised by the training frames) and the frames as the network sees them."""
        capture = self.capture
        if ckpt is not None:
            self.split, self.pose_spec = ckpt["split"], ckpt["input"]
            self.protocol = ckpt.get("protocol")
        else:
            self.pose_spec = _pose_spec(capture, self.cfg)
        self.pose = poseinput.PoseInput(self.pose_spec)
        self.data = data = Data(capture, self.pose)
        if ckpt is None:        # the split needs every frame's pose: near-duplicate frames stay in one set
            sp = self.split_spec
            self.split, self.protocol = make_split(
                [(s.name, s.frames) for s in capture.sequences], kind=sp.get("kind", "random"),
                seed=self.seed if sp.get("seed") is None else int(sp["seed"]), held_out=sp.get("held_out", ()),
                val_fraction=VAL_FRACTION if sp.get("val_fraction") is None else float(sp["val_fraction"]),
                test_fraction=TEST_FRACTION if sp.get("test_fraction") is None else float(sp["test_fraction"]),
                margin=SPLIT_MARGIN, groups=data.duplicate_groups())
        data.set_split(self.split)
        self.base = self.pca = self.input_choice = self.gate_choice = self.local = None
        self.split_report = split_report(data, self.protocol)
        if len(data.train_idx) < 2:
            raise Deep4DError(f"{capture.root}: only {len(data.train_idx)} training frame(s); a model needs more "
                              "frames")
        if self.pose.code_kind and ckpt is None:
            self._fit_base()
        self.V = data.num_vertices
        self.Xtr_np = data.features[data.train_idx]
        if ckpt is None:
            std = self.Xtr_np.std(axis=0)
            self.pose_spec["mean"] = [float(v) for v in self.Xtr_np.mean(axis=0)]
            self.pose_spec["std"] = [float(v) for v in np.where(std < 1e-6, 1.0, std)]
            self.pose = poseinput.PoseInput(self.pose_spec)

    def _fit_base(self) -> None:
        """The base on the training frames, the residual the network learns, and the velocity lags chosen on
        the validation frames (a ridge from each candidate input to the residual's components)."""
        data, cfg, J = self.data, self.cfg, self.capture.num_joints
        tr, V = data.train_idx, data.num_vertices
        if self.pose.code_kind == "lbs":
            seq_of = np.searchsorted(np.cumsum([T for _, T in data.sequences]), tr, side="right")
            folds = seq_of if len(np.unique(seq_of)) >= 2 else None     # held-out motions, or blocks of one
            if cfg.get("base_rig") == "classic":
                self.base = shapebase.fit_classic_base(data.codes[tr], data.vertices[tr].reshape(-1, V, 3), J,
                                                       seq_of, joint_frames=cfg.get("corrective_frames") == "joint",
                                                       faces=self.capture.faces)
            else:
                self.base = shapebase.fit_lbs_base(data.codes[tr], data.vertices[tr].reshape(-1, V, 3), J, folds,
                                                   joint_frames=cfg.get("corrective_frames", "joint") == "joint",
                                                   skin_joints=cfg.get("skin_joints"))
            data.targets = residual(self.base, data)
            k = max(1, int(round(int(cfg["pca_k"]) * float(cfg.get("pca_scale", 1.0)))))
            if cfg.get("corrective_input", "all") == "local":
                self.local = local_groups(data, int(cfg.get("corrective_joints", 2)))
                self.pca = local_pca(data.targets[tr], self.local["group"], k)
                self.local["comp_group"] = self.pca[4]
                self.pca = self.pca[:4]
            else:
                self.pca = fit_pca(data.targets[tr], k)
        else:
            self.pca = fit_pca(data.vertices[tr], int(cfg["pca_k"]))
            mean, comps = self.pca[:2]
            self.base = shapebase.fit_linear_base(data.codes[tr], mean, comps,
                                                  (data.vertices[tr].astype(np.float64) - mean) @ comps.T)
            data.targets = residual(self.base, data)
        self._choose_lags()

    def _choose_lags(self) -> None:
        data, cfg, J3 = self.data, self.cfg, 3 * self.capture.num_joints
        lags = [int(k) for k in self.pose_spec["velocity_lags"]]
        choices = [list(c) for c in cfg.get("lag_choices") or [lags] if set(c) <= set(lags)]
        if len(data.val_idx) == 0 or len(choices) < 2:
            return
        from ..model.ridge import RidgeCV
        mean, comps = self.pca[:2]
        Y = {k: data.targets[i].astype(np.float64) - mean for k, i in (("tr", data.train_idx), ("va", data.val_idx))}
        C = {k: y @ comps.T for k, y in Y.items()}
        rest = float(np.maximum((Y["va"] ** 2).sum(axis=1) - (C["va"] ** 2).sum(axis=1), 0.0).mean())
        figures = []
        for c in choices:
            cols = np.concatenate([np.arange(J3)] + [np.arange(J3 * (1 + lags.index(k)), J3 * (2 + lags.index(k)))
                                                     for k in c])
            r = RidgeCV().fit(data.features[data.train_idx][:, cols], C["tr"])
            err = ((r.predict(data.features[data.val_idx][:, cols]) - C["va"]) ** 2).sum(axis=1).mean()
            figures.append((math.sqrt((err + rest) / data.num_vertices), c, cols))
        best = min(figures, key=lambda f: f[0])
        self.input_choice = {"velocity_lags": best[1], "candidates": [f[1] for f in figures],
                             "val_rmse": [f[0] for f in figures],
                             "how": "ridge from each input to the corrective's components, on the validation frames"}
        if best[1] != lags:
            self.pose_spec["velocity_lags"] = best[1]
            self.pose_spec["features"] = _features_text(best[1])
            self.pose = poseinput.PoseInput(self.pose_spec)
            data.features = np.ascontiguousarray(data.features[:, best[2]])
