"""The shape network's start: the PCA of the training meshes, the ridge start of its linear skips, and a fresh
Pose2Shape with its normalisation and, for a corrective model, its base and gate buffers.
"""
from __future__ import annotations

import math

import numpy as np

from ..model import poseinput
from .config import LATENT_DIM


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


def new_model(torch, cfg: dict, variant: str, pose: poseinput.PoseInput, Xtr: np.ndarray, Ytr: np.ndarray, V: int,
              seed: int, corrective: dict | None = None):
    """A fresh Pose2Shape: normalisation and PCA from the training frames, then (deep4d+) the ridge start.
    ``corrective``: {"base", "pca"} fitted by :meth:`ShapeData._fit_base` (``Ytr`` is then the residual)."""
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
        if corrective.get("local"):
            config["local"] = _local_config(corrective["local"], cfg, pose)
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
                # as the exporter writes it: unit components in float16, times their sigma (the compaction
                # then stores them int8, model/onnx_compact.py; training does not see that rounding)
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
        init = local_linear_init if config.get("local") else linear_init
        config["linear_init"] = init(torch, model, pose.normalise(Xtr),
                                     ((Ytr.astype(np.float64) - pmean) @ comps.T) / sigma, sigma)
    if config.get("local"):
        model.apply_masks()
    return model, config


def _local_config(local: dict, cfg: dict, pose) -> dict:
    """config ``local`` of a local corrective (shapedata.local_groups): which group every unit of every layer
    belongs to, shared out by the groups' numbers of PCA components."""
    from .networks.localmask import allocate
    comp = [int(g) for g in local["comp_group"]]
    weights = np.bincount(comp, minlength=len(local["reads"]))
    return {"joints": pose.num_joints, "blocks": int(pose.dim // (3 * pose.num_joints)),
            "reads": [list(r) for r in local["reads"]], "comp_group": comp,
            "latent_group": allocate(LATENT_DIM, weights),
            "enc_group": [allocate(int(h), weights) for h in cfg["enc_hidden"]],
            "dec_group": [allocate(int(h), weights) for h in cfg["dec_hidden"]]}


def local_linear_init(torch, model, X: np.ndarray, C: np.ndarray, sigma: np.ndarray) -> dict:
    """:func:`linear_init` for a local corrective: per vertex group, the ridge from the features of the
    group's joints to its components, factored through the group's latent units."""
    from ..model.ridge import RIDGE_BIAS, RidgeCV
    from .networks.localmask import local_masks
    loc = model.config["local"]
    read = local_masks(model.config)["enc_skip.weight"]                  # (L, D)
    lat, comp = np.asarray(loc["latent_group"]), np.asarray(loc["comp_group"])
    A_all = np.zeros((len(lat), X.shape[1]))
    B_all = np.zeros((len(comp), len(lat)))
    b_all = np.zeros(len(comp))
    lams = []
    for g in range(len(loc["reads"])):
        cols, units, ks = np.flatnonzero(read[np.flatnonzero(lat == g)[0]]), np.flatnonzero(lat == g), \
            np.flatnonzero(comp == g)
        r = RidgeCV().fit(X[:, cols], C[:, ks] * sigma[ks])
        lams.append(r.lam)
        U, S, Vt = np.linalg.svd(r.W[:-1], full_matrices=False)
        k = min(len(units), len(S))
        A_all[np.ix_(units[:k], cols)] = (U[:, :k] * np.sqrt(S[:k])).T
        B_all[np.ix_(ks, units[:k])] = (Vt[:k].T * np.sqrt(S[:k])) / sigma[ks, None]
        b_all[ks] = r.W[-1] * RIDGE_BIAS / sigma[ks]
    L = model.latent_dim
    with torch.no_grad():
        model.enc_skip.weight.copy_(torch.as_tensor(A_all, dtype=torch.float32))
        model.skip.weight.copy_(torch.as_tensor(B_all, dtype=torch.float32))
        model.out.bias.copy_(torch.as_tensor(b_all, dtype=torch.float32))
        model.out.weight.mul_(0.01)
        model.head.weight[:L].mul_(0.01)
        model.head.bias[:L].zero_()
    return {"ridge_lambda": float(np.median(lams)), "per_group": True}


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
