"""The shape part (Pose2Shape): its data, its start, its step and validation, and its model folder.

The loop (``loop.py``) runs it; :func:`train_shape` wires the two together.  Under torchrun each rank holds
the whole training set and trains its DistributedSampler share with DistributedDataParallel.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..core import finite
from ..evaluation import metrics
from ..model import duplicates
from ..model import shapebase
from ..model import checksums, poseinput
from ..model import modelfile as mf
from ..model.protocol import TEST_FRACTION, VAL_FRACTION, make_split
from ..io.capture import Capture
from ..core.errors import Deep4DError
from . import checkpoint
from .config import (CHECKPOINT_FORMAT, LATENT_DIM, LEARNING_RATE, import_torch, set_threads, shape_settings,
                     shape_threads, use_cuda)
from . import lock
from .loop import Loop, Part, Ranks
from .modelfolder import check_model_dir, check_model_writable, write_shape_folder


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


def fit_pca(Y: np.ndarray, k: int):
    """Mean (3V,) and the top-k principal directions (k, 3V) with their standard deviations (k,)."""
    Y = np.asarray(Y, dtype=np.float64)
    mean = Y.mean(axis=0)
    Yc = Y - mean
    N, M = Yc.shape
    k = max(1, min(k, N - 1 if N > 1 else 1, M))
    if N <= M:
        evals, evecs = np.linalg.eigh(Yc @ Yc.T)
        order = np.argsort(evals)[::-1][:k]
        evals = np.maximum(evals[order], 1e-30)
        comps = (Yc.T @ evecs[:, order]) / np.sqrt(evals)
        comps = comps.T
    else:
        evals, evecs = np.linalg.eigh(Yc.T @ Yc)
        order = np.argsort(evals)[::-1][:k]
        evals = np.maximum(evals[order], 1e-30)
        comps = evecs[:, order].T
    # Re-orthonormalise (the Gram route loses a little precision on small components).
    q, r = np.linalg.qr(comps.T)
    comps = (q * np.sign(np.diag(r))).T
    sigma = np.sqrt(np.maximum(((Yc @ comps.T) ** 2).mean(axis=0), 1e-20))
    total_var = float((Yc ** 2).sum() / N)      # per frame, summed over coordinates
    return mean, comps, sigma, total_var


def linear_init(torch, model, X: np.ndarray, C: np.ndarray, sigma: np.ndarray) -> dict:
    """Start the network at the ridge regression from the pose features to the PCA coefficients.

    The ridge matrix (D x K, penalty by cross-validation) is factored through the latent code by SVD: the
    encoder's linear skip gets the left factor, the decoder's linear skip the right one, the output bias the
    intercept; the non-linear branches start near zero.  Training then only has to learn what is not linear
    in the pose, and starts from a model as good as the best linear one.
    """
    from ..model.ridge import RIDGE_BIAS, RidgeCV
    r = RidgeCV().fit(X, C * sigma)          # in metres, so cross-validation weighs as the loss does
    Wm, b = r.W[:-1], r.W[-1] * RIDGE_BIAS / sigma
    L = model.latent_dim
    # Factor in metres (so a rank cut drops what matters least for the vertex error), then back to sigma units.
    U, S, Vt = np.linalg.svd(Wm, full_matrices=False)
    k = min(L, len(S))
    A = U[:, :k] * np.sqrt(S[:k])                          # (D, k): x -> latent
    Bm = (Vt[:k].T * np.sqrt(S[:k])) / sigma[:, None]      # (K, k): latent -> coefficients
    with torch.no_grad():
        model.enc_skip.weight.zero_()
        model.enc_skip.weight[:k] = torch.as_tensor(A.T, dtype=torch.float32)
        model.skip.weight.zero_()
        model.skip.weight[:, :k] = torch.as_tensor(Bm, dtype=torch.float32)
        model.out.bias.copy_(torch.as_tensor(b, dtype=torch.float32))
        model.out.weight.mul_(0.01)
        model.head.weight[:L].mul_(0.01)
        model.head.bias[:L].zero_()
    return {"ridge_lambda": r.lam, "rank": int(k)}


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


def _new_model(torch, cfg: dict, variant: str, pose: poseinput.PoseInput, Xtr: np.ndarray, Ytr: np.ndarray, V: int,
               seed: int, corrective: dict | None = None):
    """A fresh Pose2Shape: normalisation and PCA from the training frames, then (deep4d+) the ridge start.
    ``corrective``: {"base", "pca"} fitted by :meth:`ShapePart._fit_base` (``Ytr`` is then the residual)."""
    from .networks.pose2shape import Pose2Shape
    config = {"variant": variant, "in_dim": pose.dim, "latent_dim": LATENT_DIM, "num_vertices": V,
              "enc_hidden": list(cfg["enc_hidden"]), "dec_hidden": list(cfg["dec_hidden"]),
              "decoder": cfg["decoder"], "skip": bool(cfg["skip"]), "enc_skip": bool(cfg.get("enc_skip")),
              "pca_k": int(cfg["pca_k"])}
    if corrective is not None:
        base = corrective["base"]
        config.update({"corrective": True, "base": base.kind, "base_joints": pose.num_joints,
                       "gate_frames": int(len(Xtr)), "gate_dims": 3 * pose.num_joints})
        if pose.dim > 3 * pose.num_joints:          # velocity features: the second gate measures them
            config["vgate_dims"] = int(pose.dim - 3 * pose.num_joints)
            if float(cfg.get("velocity_dropout") or 0.0) > 0.0:
                config["vgate_on"] = "input"
        if getattr(base, "support", None) is not None:
            config["base_skin_joints"] = int(base.support.shape[1])
        if base.kind == "linear":
            config["base_lambda"] = float(base.ridge_lambda)
    torch.manual_seed(seed)
    if corrective is not None:
        pmean, comps, sigma, total_var = corrective["pca"]
        config["pca_k"] = int(len(sigma))
    elif config["decoder"] == "pca":
        pmean, comps, sigma, total_var = fit_pca(Ytr, int(cfg["pca_k"]))
        config["pca_k"] = int(len(sigma))
    else:
        pmean = Ytr.astype(np.float64).mean(axis=0)
        total_var = float(((Ytr - pmean) ** 2).sum() / len(Ytr))
    config["shape_variance"] = total_var / V           # mean squared deviation per vertex, m^2
    model = Pose2Shape(config)
    with torch.no_grad():
        model.in_mean.copy_(torch.as_tensor(pose.mean))
        model.in_std.copy_(torch.as_tensor(pose.std))
        model.out_mean.copy_(torch.as_tensor(pmean, dtype=torch.float32))
        if model.pca:
            if corrective is not None and corrective["base"].kind == "lbs":
                # as the exported decoder stores it: unit components in float16, times their sigma
                basis = comps.astype(np.float16).astype(np.float64) * sigma[:, None]
            else:
                basis = comps * sigma[:, None]
            model.basis.copy_(torch.as_tensor(basis.astype(np.float32)))
        else:
            model.out_scale.fill_(math.sqrt(total_var / (3 * V)))
        if corrective is not None:
            _set_base(torch, model, corrective["base"], Xtr[:, :3 * pose.num_joints])
            if config.get("vgate_dims"):
                inv = 1.0 / np.maximum(np.asarray(pose.std, np.float64)[3 * pose.num_joints:], 1e-6)
                model.vgate_inv_std.copy_(torch.as_tensor(inv, dtype=torch.float32))
                table = (Xtr[:, 3 * pose.num_joints:] * inv).astype(np.float16)      # as the encoder stores it
                model.vgate_table.copy_(torch.as_tensor(table.astype(np.float32)))
    if cfg.get("linear_init") and model.pca and model.skip is not None and model.enc_skip is not None:
        config["linear_init"] = linear_init(torch, model, pose.normalise(Xtr),
                                            ((Ytr.astype(np.float64) - pmean) @ comps.T) / sigma, sigma)
    return model, config


# A gate that keeps the whole corrective everywhere (no fall-off).
OPEN_GATE = {"scale": 1.0, "width": None}


def _chosen(tried: list) -> dict:
    """A gate's choice among ``tried`` [(validation RMSE, params)]: the lowest RMSE, and among those within
    0.2 % of it the one that falls back to the base soonest (``shapebase.conservative_rank``)."""
    best = min(e for e, _ in tried)
    return min((c for e, c in tried if e <= best * 1.002 + 1e-9), key=shapebase.conservative_rank)


def _set_gate(torch, buffer, params: dict) -> None:
    """A gate's buffer (scale, start, 1 / width; 0: no fall-off) from its params."""
    width = params.get("width")
    with torch.no_grad():
        buffer.copy_(torch.tensor([float(params["scale"]), float(params.get("start", 0.0)),
                                   0.0 if width is None else 1.0 / float(width)]))


def _set_base(torch, model, base, gate_table: np.ndarray) -> None:
    """A corrective model's buffers: its base and the training poses its gate measures distance to."""
    def put(name, value, dtype=torch.float32):
        getattr(model, name).copy_(torch.as_tensor(np.asarray(value), dtype=dtype))
    put("gate_table", gate_table)
    if base.kind == "lbs":
        put("base_coefficients", base.coefficients)
        put("base_constant", base.constant)
        put("base_frame", base.frame, torch.long)
        if base.support is not None:
            put("base_support", base.support, torch.long)
    else:
        put("base_W", base.W)
        put("base_b", base.b)


def _residual(base, data) -> np.ndarray:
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


class ShapePart(Part):
    """Pose2Shape for the loop: loss = mean squared vertex error / the capture's shape variance + omega * KL,
    validated by the vertex RMSE (metres) of the validation frames."""
    name = "shape"
    min_improvement = 1e-5
    history_keys = ("epoch", "loss", "recon", "kl", "val_rmse")

    def __init__(self, torch, capture: Capture, model_dir: Path, ckpt, *, variant, preset, cfg, seed, cuda,
                 dev, ranks: Ranks, t_start: float, split_spec: dict | None = None):
        self.split_spec = dict(split_spec or {})
        self.torch, self.capture, self.model_dir, self.ranks, self.t_start = torch, capture, model_dir, ranks, t_start
        self.variant, self.preset, self.cfg, self.seed, self.cuda, self.dev = variant, preset, cfg, seed, cuda, dev
        self.ckpt_path = model_dir / mf.CHECKPOINT
        self.checksum = checksums.capture_checksum(capture)
        self.epochs, self.patience = int(cfg["epochs"]), int(cfg["patience"])
        self.checkpoint_every = int(cfg["checkpoint_every"])
        self._data(ckpt)
        self._model(ckpt)
        self._targets()
        self._optimiser()
        self.epoch_times = []

    # -- set-up ----------------------------------------------------------------------------------------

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
        self.base = self.pca = self.input_choice = self.gate_choice = None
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
            data.targets = _residual(self.base, data)
            k = max(1, int(round(int(cfg["pca_k"]) * float(cfg.get("pca_scale", 1.0)))))
            self.pca = fit_pca(data.targets[tr], k)
        else:
            self.pca = fit_pca(data.vertices[tr], int(cfg["pca_k"]))
            mean, comps = self.pca[:2]
            self.base = shapebase.fit_linear_base(data.codes[tr], mean, comps,
                                                  (data.vertices[tr].astype(np.float64) - mean) @ comps.T)
            data.targets = _residual(self.base, data)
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

    def _model(self, ckpt) -> None:
        """A new model or the checkpoint's; under torchrun rank 0's buffers and weights on every rank."""
        torch = self.torch
        if ckpt is None:
            corrective = None if self.base is None else {"base": self.base, "pca": self.pca}
            self.model, self.config = _new_model(torch, self.cfg, self.variant, self.pose, self.Xtr_np,
                                                 self.data.targets[self.data.train_idx], self.V, self.seed,
                                                 corrective)
        else:
            from .networks.pose2shape import Pose2Shape, corrective_base
            self.config = dict(ckpt["config"])
            self.model = Pose2Shape(self.config)
            self.model.load_state_dict(ckpt["model"])
            if self.model.corrective:
                self.base = corrective_base(self.model)
                self.data.targets = _residual(self.base, self.data)
                self.input_choice, self.gate_choice = ckpt.get("input_choice"), None
        self.shape_var = float(self.config["shape_variance"])
        # Broadcast what rank 0 computed so every rank trains on identical buffers (on the device: nccl needs it).
        self.model.to(self.dev)
        self.ranks.init(torch, self.dev, "nccl" if self.cuda else "gloo")
        if self.ranks.distributed:
            import torch.distributed as dist
            for b in self.model.buffers():
                dist.broadcast(b, 0)
            for p in self.model.parameters():
                dist.broadcast(p.data, 0)

    def _target_of(self, idx):
        """(outputs the network should give, squared error outside them) for frames ``idx``: PCA coefficients in
        sigma units plus the per-frame remainder outside the basis, or the normalised coordinates."""
        Yc = self.data.targets[idx].astype(np.float64) - self.out_mean
        if self.model.pca:
            C = (Yc @ self.B.T) / self.sig2
            rest = np.maximum((Yc ** 2).sum(axis=1) - ((C ** 2) * self.sig2).sum(axis=1), 0.0)
            return C.astype(np.float32), rest
        return (Yc / self.out_s).astype(np.float32), np.zeros(len(idx))

    def _targets(self) -> None:
        torch, data, dev, model = self.torch, self.data, self.dev, self.model
        with torch.no_grad():
            self.out_mean = model.out_mean.double().cpu().numpy()
            if model.pca:
                self.B = model.basis.double().cpu().numpy()              # (K, 3V) = sigma_k * u_k
                self.sig2 = weight_np = (self.B ** 2).sum(axis=1)        # loss weight per output (m^2 per unit)
            else:
                self.out_s = float(model.out_scale)
                weight_np = np.full(3 * self.V, self.out_s * self.out_s)
        Ttr_np, self.rest_tr = self._target_of(data.train_idx)
        Tva_np, self.rest_va = self._target_of(data.val_idx) if len(data.val_idx) else (None, None)
        self.Xtr = torch.as_tensor(self.Xtr_np, device=dev)
        self.Ttr = torch.as_tensor(Ttr_np, device=dev)
        self.Xva = torch.as_tensor(data.features[data.val_idx], device=dev) if Tva_np is not None else None
        self.Tva = torch.as_tensor(Tva_np, device=dev) if Tva_np is not None else None
        self.weight = torch.as_tensor(weight_np, dtype=torch.float32, device=dev)

    def _optimiser(self) -> None:
        torch, cfg, model = self.torch, self.cfg, self.model

        class Step(torch.nn.Module):
            def __init__(self, m):
                super().__init__()
                self.m = m

            def forward(self, x, velocity_scale=None):
                mu, logvar, z = self.m(x, sample=True, velocity_scale=velocity_scale)
                return self.m.outputs(z), mu, logvar

        self.step_module = Step(model)
        if self.ranks.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP
            self.step_module = DDP(self.step_module, device_ids=[self.dev.index] if self.cuda else None)
        try:
            self.opt = torch.optim.Adam(model.parameters(), lr=LEARNING_RATE, fused=True)
        except (RuntimeError, TypeError, ValueError):      # no fused kernel for this device / build
            self.opt = torch.optim.Adam(model.parameters(), lr=LEARNING_RATE)
        self.sched = None
        if cfg.get("lr_schedule") == "plateau":
            self.sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
                self.opt, mode="min", factor=0.5, patience=max(3, int(cfg["patience"]) // 3), min_lr=1e-5)
        self.omega = float(cfg["kl_weight"])
        # The gradient's norm is clipped to this before each step (0: not clipped; see config.VARIANT_SETTINGS).
        self.grad_clip = float(cfg.get("grad_clip") or 0.0)
        self.batch = int(cfg["batch"])
        # Velocity dropout: this fraction of each batch is trained with its velocity inputs at the training
        # mean, so the network also gives a pose-only prediction, which the velocity gate falls back to.
        self.vdrop = float(cfg.get("velocity_dropout") or 0.0) if model.vgate_input else 0.0
        self.passes = max(1, math.ceil(int(cfg.get("min_epoch_samples", 0)) / max(1, len(self.Xtr))))
        self.best_state = checkpoint.state_to_cpu(model.state_dict())
        self.gen = torch.Generator()
        self.gen.manual_seed(self.seed + 1)
        self.sampler = None
        if self.ranks.distributed:
            from torch.utils.data import DistributedSampler
            self.sampler = DistributedSampler(range(len(self.Xtr)), num_replicas=self.ranks.world,
                                              rank=self.ranks.rank, shuffle=True, seed=self.seed)

    # -- what the loop calls -----------------------------------------------------------------------------

    def notices(self) -> list:
        rep = self.split_report
        which = "test" if rep["test"]["frames"] else "val"
        msg = duplicates.duplicate_warning(rep[which], "test" if which == "test" else "validation")
        return [{"kind": "near_duplicates", "message": msg}] if msg else []

    def start_record(self, start_epoch: int) -> dict:
        n_val = 0 if self.Xva is None else len(self.Xva)
        return {"capture": str(self.capture.root), "model_dir": str(self.model_dir), "variant": self.variant,
                "preset": self.preset, "device": str(self.dev), "world_size": self.ranks.world,
                "epochs": self.epochs, "start_epoch": start_epoch,
                "frames": {"train": int(len(self.Xtr)), "val": int(n_val), "test": int(len(self.data.test_idx))}, "vertices": self.V,
                "joints": self.capture.num_joints,
                "pca_components": self.config["pca_k"] if self.model.pca else None, "deep4d": __version__,
                "torch": self.torch.__version__}

    def _order(self, e: int):
        torch = self.torch
        if self.sampler is not None:
            self.sampler.set_epoch(e)
            order = torch.as_tensor(list(iter(self.sampler)), dtype=torch.long)
        else:
            order = torch.randperm(len(self.Xtr), generator=self.gen)
        if self.passes > 1:      # small captures: an epoch is several passes, so it is worth a validation
            order = torch.cat([order] + [order[torch.randperm(len(order), generator=self.gen)]
                                         for _ in range(self.passes - 1)])
        return order

    def run_epoch(self, e: int, stop) -> dict | None:
        from .networks.pose2shape import kl_divergence
        torch, V = self.torch, self.V
        order = self._order(e)
        sums = torch.zeros(3, dtype=torch.float64, device=self.dev)
        n_seen = 0
        for s0 in range(0, len(order), self.batch):
            idx = order[s0:s0 + self.batch].to(self.dev)
            vs = None
            if self.vdrop:
                vs = (torch.rand(len(idx), generator=self.gen) >= self.vdrop).to(self.Xtr.dtype).to(self.dev)
            out, mu, logvar = self.step_module(self.Xtr[idx], vs)
            recon = (((out - self.Ttr[idx]) ** 2) * self.weight).sum(dim=1).mean() / (V * self.shape_var)
            kl = kl_divergence(mu, logvar)
            loss = recon + self.omega * kl
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if self.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
            self.opt.step()
            with torch.no_grad():
                sums += len(idx) * torch.stack([loss.detach(), recon.detach(), kl.detach()]).double()
            n_seen += len(idx)
            if stop():
                return None
        means = sums.cpu().numpy() / max(n_seen, 1)
        return {"loss": float(means[0]), "recon": float(means[1]), "kl": float(means[2])}

    def rmse(self, X, T, rest, mu=None) -> float:
        """Vertex RMSE (metres) of the frames ``X`` (or latents ``mu``) with targets ``T`` and remainders
        ``rest``.  A corrective model's latents go through its gate, as the exported encoder's do."""
        model = self.model
        model.eval()
        with self.torch.no_grad():
            if mu is None:
                mu = model.encode_gated(X)
            err = (((model.outputs(mu) - T) ** 2) * self.weight).sum(dim=1).double().cpu().numpy()
        model.train()
        return float(math.sqrt((err + rest).mean() / self.V))

    def choose_gate(self, Xva, Tva) -> None:
        """A corrective model's gate, chosen on the validation frames among ``shapebase.gate_candidates``:
        the lowest RMSE, and among those within 0.2% of it the one that falls back to the base soonest."""
        torch, model = self.torch, self.model
        if hasattr(model, "vgate_params"):      # chosen afresh after the pose gate (a resumed model had one)
            _set_gate(torch, model.vgate_params, OPEN_GATE)
        J = self.capture.num_joints
        table = model.gate_table.double().cpu().numpy().reshape(-1, J, 3)
        loo = shapebase.leave_one_out_distance(table)
        if Xva is None:
            start = max(float(loo.max()), 1e-4)
            params, tried = {"scale": 1.0, "start": start, "width": start}, []
        else:
            model.eval()
            with torch.no_grad():
                mu_raw = model.encode(Xva)[0]
                dist = model.distance(Xva).double().cpu().numpy()
            candidates, held_out = self._gate_candidates(table, loo)
            tried = self._try_gates(lambda g: mu_raw * g[:, None], dist, candidates, Tva)
            if not math.isfinite(min(e for e, _ in tried)):
                raise Deep4DError(f"{self.model_dir}: the validation error is not a finite number; please report "
                                  "this")
            params = _chosen(tried)
        _set_gate(torch, model.gate_params, params)
        self.gate_choice = {**params, "chosen_on": "validation" if tried else "none (no validation frames)",
                            **({"held_out_motion": held_out} if tried and held_out else {}),
                            "training_pose_spacing_m": {"median": float(np.median(loo)) if len(loo) else None,
                                                        "max": float(loo.max()) if len(loo) else None},
                            "tried": [{"val_rmse": e, **c} for e, c in tried]}
        if hasattr(model, "vgate_params"):
            self.gate_choice["velocity"] = self._choose_velocity_gate(Xva, Tva)

    def _gate_candidates(self, table, loo) -> tuple[list, dict | None]:
        """The pose gate's candidates: for a skinned base fitted on several motions those shut by the distance
        of a held-out motion (``shapebase.held_out_motion_candidates``), else ``shapebase.gate_candidates``."""
        data = self.data
        motions = np.searchsorted(np.cumsum([T for _, T in data.sequences]), data.train_idx, side="right")
        if self.base is None or self.base.kind != "lbs" or len(np.unique(motions)) < 2 \
                or self.cfg.get("gate_held_out_motion") is False:
            return shapebase.gate_candidates(loo), None
        cross = shapebase.held_out_motion_distance(table, motions)
        q = float(self.cfg.get("gate_held_out_quantile", shapebase.HELD_OUT_QUANTILE))
        cands, cap = shapebase.held_out_motion_candidates(loo, cross, q)
        return cands, {"shut_by_m": cap, "rule": f"the gate falls to 1.2 % by the {q:g} quantile of the training "
                                                "frames' distances to the other motions' frames",
                       "held_out_distance_m": {"quantile": q, "at_quantile": cap, "median": float(np.median(cross))}}

    def _try_gates(self, latents, distance: np.ndarray, candidates: list, Tva) -> list:
        """[(validation RMSE, candidate)]: the validation frames' latents ``latents(g)`` for each candidate's
        gate ``g`` (N,) at ``distance``."""
        tried = []
        for c in candidates:
            g = self.torch.as_tensor(shapebase.gate(distance, c), dtype=Tva.dtype, device=Tva.device)
            with self.torch.no_grad():
                mu = latents(g)
            tried.append((self.rmse(None, Tva, self.rest_va, mu=mu), c))
        return tried

    def _choose_velocity_gate(self, Xva, Tva) -> dict:
        """The second gate (on the velocity features' distance), chosen on the validation frames with the pose
        gate as chosen, by the same rule; without validation frames, none.  Where it acts on the input (a
        model trained with velocity dropout) each candidate encodes the frames anew, and shutting it outright
        (scale 0: the pose-only prediction everywhere) is a candidate too."""
        torch, model = self.torch, self.model
        vt = model.vgate_table.double().cpu().numpy()
        loo = shapebase.leave_one_out_distance(vt.reshape(len(vt), -1, 3))
        tried = []
        params = OPEN_GATE
        if Xva is not None:
            model.eval()
            with torch.no_grad():
                g_pose = model.gate(Xva)[:, None]           # the second gate is still open (inv_width 0)
                vdist = model.velocity_distance(Xva).double().cpu().numpy()
                mu_raw = None if model.vgate_input else model.encode(Xva)[0]
            candidates = shapebase.velocity_gate_candidates(loo)
            if model.vgate_input:       # the gate scales the velocity inputs: each candidate encodes anew
                candidates.append({"scale": 0.0, "width": None})
                tried = self._try_gates(lambda g: model.encode(Xva, g)[0] * g_pose, vdist, candidates, Tva)
            else:
                tried = self._try_gates(lambda g: mu_raw * (g_pose * g[:, None]), vdist, candidates, Tva)
            if math.isfinite(min(e for e, _ in tried)):
                params = _chosen(tried)
        _set_gate(torch, model.vgate_params, params)
        return {**params, "chosen_on": "validation" if tried else "none (no validation frames)",
                "measures": "RMS over the (joint, lag) velocity 3-vectors, each feature over its training spread, "
                            "to the nearest training frame's",
                "acts_on": "input" if model.vgate_input else "latent",
                "falls_back_to": ("the pose-only prediction (velocity features at the training mean)"
                                  if model.vgate_input else "the base"),
                "training_spacing": {"median": float(np.median(loo)) if len(loo) else None,
                                     "p90": float(np.quantile(loo, 0.9)) if len(loo) else None,
                                     "max": float(loo.max()) if len(loo) else None},
                "tried": [{"val_rmse": e, **c} for e, c in tried]}

    def validate(self, e: int, means: dict) -> float:
        if self.Xva is not None:
            return self.rmse(self.Xva, self.Tva, self.rest_va)
        return float(math.sqrt(means["recon"] * self.shape_var))

    def epoch_fields(self, e: int, val: float, means: dict, best_val: float) -> dict:
        return {**means, "val_rmse": val, "best_val_rmse": best_val}

    def eta(self, e: int, seconds: float) -> float:
        self.epoch_times.append(seconds)
        recent = self.epoch_times[-10:]
        return sum(recent) / len(recent) * (self.epochs - (e + 1))

    def header(self) -> dict:
        return {"format": CHECKPOINT_FORMAT, "version": checkpoint.VERSION, "deep4d": __version__,
                "variant": self.variant, "preset": self.preset, "settings": self.cfg, "seed": self.seed,
                "capture_checksum": self.checksum, "split": self.split, "protocol": self.protocol,
                "input": self.pose_spec, "input_choice": self.input_choice,
                "config": self.config}

    # -- the model folder ------------------------------------------------------------------------------------

    def finish(self, loop: Loop, pending: bool, keep_checkpoint: bool = False) -> dict:
        """The best epoch's weights on the CPU, their figures, the model folder (with the training files only
        with ``keep_checkpoint``, see ``write_shape_folder``); returns the result dict."""
        torch, model = self.torch, self.model
        model.load_state_dict(loop.best_state)
        model.to("cpu").eval()
        self.weight = self.weight.cpu()
        Xtr, Ttr = self.Xtr.cpu(), self.Ttr.cpu()
        Xva = self.Xva.cpu() if self.Xva is not None else None
        Tva = self.Tva.cpu() if self.Tva is not None else None
        if model.corrective:
            self.choose_gate(Xva, Tva)
        train_rmse = self.rmse(Xtr, Ttr, self.rest_tr)
        val_rmse = self.rmse(Xva, Tva, self.rest_va) if Xva is not None else None
        test_rmse = None
        if len(self.data.test_idx):        # after training: nothing above looked at these frames
            Tte, rest_te = self._target_of(self.data.test_idx)
            test_rmse = self.rmse(torch.as_tensor(self.data.features[self.data.test_idx]), torch.as_tensor(Tte),
                                  rest_te)
        model.eval()
        with torch.no_grad():
            mu_all = model.encode_gated(torch.as_tensor(self.data.features)).numpy().astype(np.float32)
        final_ckpt = loop.checkpoint()
        manifest = self.manifest(loop, train_rmse, val_rmse, test_rmse)
        files = write_shape_folder(torch, self.model_dir, model, manifest, self.data, mu_all, final_ckpt,
                                   pending=pending, keep_checkpoint=keep_checkpoint)
        return {"model_dir": str(self.model_dir), "val_rmse": val_rmse, "train_rmse": train_rmse,
                "test_rmse": test_rmse, "split": self.protocol, "split_report": self.split_report,
                "best_epoch": loop.best_epoch, "epochs_run": loop.epoch, "stopped": loop.stopped,
                "seconds": round(loop.elapsed(), 2), "variant": self.variant, "preset": self.preset,
                "device": "cuda" if self.cuda else "cpu", "files": files}

    def corrective_section(self) -> dict:
        """model.json ``corrective``: the base, the input chosen on validation and the gate."""
        base = self.base
        info = {"kind": base.kind, "fitted_on": "training frames"}
        if base.kind == "lbs":
            info["frames"] = {"joints": [int(n) for n in np.bincount(base.frame, minlength=base.joints + 1)[:-1]],
                              "root": int((base.frame == base.joints).sum()),
                              "meaning": "vertices whose corrective lives in each joint's frame (the root frame)"}
            rig = base.rig
            if rig is not None or self.cfg.get("base_rig") == "classic":
                info["model"] = ("classic linear blend skinning in the root frame: convex weights over each vertex's "
                                 "nearest joints smoothed over the mesh, one rest shape (the first training frame); k "
                                 "and the smoothing by cross-validation over the training motions")
                if rig is not None:
                    info["rig"] = rig
            else:
                info["model"] = ("free-weight linear blend skinning in the root frame, with a constant per vertex; each "
                                 "vertex's ridge penalty chosen by cross-validation over the training sequences "
                                 "(contiguous blocks for one sequence), shrinking towards its mean position"
                                 + (f"; each vertex on the {base.support.shape[1]} joints contributing most to it"
                                    if base.support is not None else ""))
            if base.penalty is not None:
                grid, counts = np.unique(base.penalty, return_counts=True)
                info["penalty"] = {"relative": [float(g) for g in grid], "vertices": [int(c) for c in counts]}
        else:
            info["model"] = "ridge from root-frame landmark positions to the training meshes' principal components"
            info["ridge_lambda"] = float(base.ridge_lambda)
        return {"base": info, "input_choice": self.input_choice, "gate": self.gate_choice}

    def _base_figures(self) -> dict:
        """``metrics.base``: the skinned base alone (a classic rig: what a practitioner would build) on the
        validation and test frames, and on held-out training motions (its cross-validation), for the panel to
        quote the model against; {} for other bases."""
        base, data = self.base, self.data
        if base is None or base.kind != "lbs" or base.rig is None:
            return {}
        out = {"model": "classic linear blend skinning (the corrective's base)",
               "held_out_motion_rmse": base.rig.get("rmse")}
        for key, idx in (("val_rmse", data.val_idx), ("test_rmse", data.test_idx)):
            if len(idx):          # the residual is the offset from the base, in a rotated frame: same length
                r = data.targets[idx].astype(np.float64)
                out[key] = float(np.sqrt((r * r).sum() / (len(idx) * data.num_vertices)))
        return {"base": out}

    def manifest(self, loop: Loop, train_rmse: float, val_rmse, test_rmse=None) -> dict:
        capture, config, cfg, data = self.capture, self.config, self.cfg, self.data
        digests = checksums.sequence_digests(capture)
        return {
            "format": mf.FORMAT, "version": mf.VERSION, "kind": "pose2shape", "variant": self.variant,
            "deep4d": __version__, "torch": self.torch.__version__, "latent_dim": LATENT_DIM,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "capture": {"path": str(capture.root), "checksum": self.checksum,
                        "topology": checksums.topology_digest(capture.faces), "vertices": self.V,
                        "faces": int(len(capture.faces)), "joints": capture.num_joints,
                        "joint_names": list(capture.joint_names), "parents": list(capture.parents),
                        "landmarks": capture.meta.get("landmarks"), "fps": capture.fps,
                        "sequences": [{"name": n, "frames": int(T), "digest": digests[n]} for n, T in data.sequences]},
            "input": self.pose_spec,
            "network": {k: config[k] for k in ("in_dim", "latent_dim", "enc_hidden", "dec_hidden", "decoder",
                                               "skip", "pca_k", "corrective", "base") if k in config}
            | {"activation": "elu", "code_dim": LATENT_DIM + self.pose.code_dim},
            **({"corrective": self.corrective_section()} if self.model.corrective else {}),
            "training": {"preset": self.preset, "epochs": self.epochs, "epochs_run": loop.epoch,
                         "stopped": loop.stopped, "batch": int(cfg["batch"]), "optimizer": "adam",
                         "lr": LEARNING_RATE, "lr_schedule": cfg.get("lr_schedule"), "kl_weight": self.omega,
                         "grad_clip": self.grad_clip or None,
                         "patience": self.patience, "seed": self.seed, "device": "cuda" if self.cuda else "cpu",
                         "world_size": self.ranks.world, "threads": int(self.torch.get_num_threads()),
                         "seconds": round(loop.seconds, 2)},
            "metrics": {"train_rmse": train_rmse, "val_rmse": val_rmse, "test_rmse": test_rmse,
                        "best_epoch": loop.best_epoch,
                        "units": "m", "latents": "mu of the encoder on the captured poses",
                        **self._base_figures()},
            "split": self.split,
            **({"protocol": self.protocol} if self.protocol else {}),
            "split_report": self.split_report,
            "files": dict(mf.PLAYBACK_FILES),         # + the training files where kept (write_shape_folder)
        }


def train_shape(capture_path, model_dir, *, preset: str = "auto", device: str = "auto", resume: bool = False,
                variant: str | None = None, epochs: int | None = None, seed: int = 0, kl_weight: float | None = None,
                threads: int | None = None, emit=None, settings: dict | None = None, pending: bool = False,
                split: dict | None = None, keep_checkpoint: bool = False) -> dict:
    """Train Pose2Shape on a capture and write MODEL_DIR.  Returns the result dict (see the package docstring;
    {} on a torchrun worker other than rank 0).

    ``settings`` overrides preset/variant settings by key (experiments and tests).  ``pending``: the finished
    shape part goes to MODEL_DIR/.pending-shape (an appearance part follows, see ``train``) instead of
    replacing MODEL_DIR.  ``split``: how to split the frames, ``{"kind", "held_out", "seed" (default: ``seed``),
    "val_fraction", "test_fraction"}`` (see ``protocol.make_split``); a resumed training keeps its own.
    ``keep_checkpoint``: the finished folder keeps checkpoint.pt and shape.pt (else only what playback reads).
    """
    torch = import_torch()
    t_start = time.monotonic()
    ranks = Ranks()
    cuda = use_cuda(torch, device)
    dev = torch.device(f"cuda:{ranks.local_rank}" if cuda else "cpu")
    if cuda:
        torch.cuda.set_device(dev)
    capture = Capture.open(capture_path)
    model_dir = check_model_dir(Path(model_dir).absolute(), [capture.root])
    with lock.held(model_dir, ranks.rank):
        if ranks.rank == 0:
            check_model_dir(model_dir, [capture.root])       # again, under the lock
            check_model_writable(model_dir)
        return _train_shape(torch, capture, model_dir, ranks, cuda, dev, t_start, preset=preset, resume=resume,
                            variant=variant, epochs=epochs, seed=seed, kl_weight=kl_weight, threads=threads,
                            emit=emit, settings=settings, pending=pending, split=split,
                            keep_checkpoint=keep_checkpoint)


def _train_shape(torch, capture, model_dir, ranks, cuda, dev, t_start, *, preset, resume, variant, epochs, seed,
                 kl_weight, threads, emit, settings, pending, split=None, keep_checkpoint=False) -> dict:
    ckpt = None
    if resume:
        ckpt = checkpoint.load(torch, model_dir / mf.CHECKPOINT, CHECKPOINT_FORMAT, what="training checkpoint",
                               capture_root=capture.root, checksum=checksums.capture_checksum(capture),
                               expect={"variant": variant})
        variant, preset, cfg, seed = ckpt["variant"], ckpt["preset"], dict(ckpt["settings"]), int(ckpt["seed"])
    else:
        variant, preset, cfg = shape_settings(capture, variant, preset, kl_weight, settings)
    set_threads(torch, threads, shape_threads(cfg, cuda, ranks.local_world))
    if epochs is not None:
        if epochs < 1:
            raise Deep4DError("--epochs must be at least 1")
        cfg["epochs"] = int(epochs)
    part = ShapePart(torch, capture, model_dir, ckpt, variant=variant, preset=preset, cfg=cfg, seed=seed, cuda=cuda,
                     dev=dev, ranks=ranks, t_start=t_start, split_spec=split)
    loop = Loop(part, emit, ckpt, ranks).run()
    if ranks.rank != 0:
        return {}
    return part.finish(loop, pending, keep_checkpoint)
