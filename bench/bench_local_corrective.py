"""Does a corrective that reads only the joints near each vertex carry over to motion the capture never had?
(issue 22's lead, probed without training a network).

    .venv/bin/python bench/bench_local_corrective.py MODEL CAPTURE NOVEL [--features pos,rel,posvel]
        [--estimators ridge,knn] [--joints 0,2,3] [--json OUT.json]

MODEL is a trained corrective model (skinned base) of CAPTURE; NOVEL is the same character performing motions
the model never saw (``synth N --preset demo --seed 1 --bvh ...``).  The residual a corrective has to learn is
each frame's root-frame mesh less the model's base (its shape decoder at a zero latent, so exactly the base the
model decodes where its gate is shut).  For each vertex group (the vertices whose nearest joint, at the mean
training pose, is the same) a regressor from pose features to that group's residual is fitted on the model's
training frames, and how much of it to keep is chosen by **leave-one-training-motion-out** (each captured
motion held out in turn; "base" where keeping none is best), so the choice is made on motion the regressor did
not see, never on NOVEL.  Then the base plus the chosen corrective is measured on NOVEL per sequence and per
cloth part (vertex RMSE, mm).

``--joints``: 0 reads every joint (the global corrective); k reads, for a group, the union of its vertices'
k nearest joints.  ``--features``: ``pos`` root-relative joint positions (the encoder's first block), ``posvel``
those and the encoder's velocity features of the same joints, ``rel`` the positions of the group's joints in
the frame of the group's own joint (what an elbow or a knee does, whatever the rest of the body does; with
``--joints 0`` the same as ``pos``).  ``--estimators``: ``ridge`` (penalty grid), ``knn`` (the mean residual
of the 8 nearest training frames in those features) or ``mlp`` (a small network per group, what the corrective
decoder is, restricted to the group's joints); the last two times a kept fraction from a grid.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass

import numpy as np

import _common  # noqa: F401  (puts the repository root on sys.path)
from deep4d_addon.evaluation.matching import capture_parts
from deep4d_addon.io.capture import Capture
from deep4d_addon.model import decoding, modelfile, poseinput
from deep4d_addon.rig import quat

RIDGE_GRID = np.logspace(-3, 4, 15)          # penalties, relative to the (standardised) features' count
KNN_GRID = np.array([0.25, 0.5, 0.75, 1.0])  # fractions of the k-nearest-frames mean kept
KNN_K = 8
MLP_HIDDEN, MLP_STEPS = 64, 400


def _mlp(X, Y):
    """A small network (two ELU layers of ``MLP_HIDDEN``) from the features to the residual, full-batch Adam
    (torch, one thread; the bench's only torch use)."""
    import torch
    torch.set_num_threads(1)
    torch.manual_seed(0)
    my, sy = Y.mean(0), Y.std() + 1e-9
    x = torch.as_tensor(X, dtype=torch.float32)
    y = torch.as_tensor((Y - my) / sy, dtype=torch.float32)
    net = torch.nn.Sequential(torch.nn.Linear(X.shape[1], MLP_HIDDEN), torch.nn.ELU(),
                              torch.nn.Linear(MLP_HIDDEN, MLP_HIDDEN), torch.nn.ELU(),
                              torch.nn.Linear(MLP_HIDDEN, Y.shape[1]))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3, weight_decay=1e-4)
    for _ in range(MLP_STEPS):
        opt.zero_grad()
        loss = ((net(x) - y) ** 2).mean()
        loss.backward()
        opt.step()

    def predict(Q):
        with torch.no_grad():
            return net(torch.as_tensor(Q, dtype=torch.float32)).double().numpy() * sy + my
    return predict


@dataclass
class Frames:
    """One sequence as the probe reads it: the encoder's features (T, D), pose codes (T, 7J), and the residual
    over the model's base (T, V, 3), root frame, metres."""
    features: np.ndarray
    code: np.ndarray
    residual: np.ndarray


def load(model_dir, capture_path) -> tuple[Capture, dict]:
    """{sequence: Frames} of ``capture_path`` through ``model_dir``'s pose input and base."""
    model = modelfile.ModelFolder.open(model_dir)
    pose = poseinput.PoseInput(model.manifest["input"])
    decoder = decoding.ShapeDecoder(model)
    L = int(model.manifest["latent_dim"])
    cap = Capture.open(capture_path)
    out = {}
    for s in cap.sequences:
        j = np.asarray(cap.joints(s.name))
        r = np.asarray(cap.rotations(s.name))
        roots = pose.roots(j, r)
        f = pose.features(j, r, roots=roots)
        code = pose.code(j, r, roots=roots)
        base = decoder.decode(np.concatenate([np.zeros((len(f), L), np.float32), code.astype(np.float32)], 1))
        v = poseinput.to_root_frame(cap.vertices(s.name), *roots)
        out[s.name] = Frames(f.astype(np.float64), code.astype(np.float64), (v - base).astype(np.float64))
    return cap, out


def vertex_groups(mean_vertices: np.ndarray, mean_joints: np.ndarray, k: int) -> tuple[np.ndarray, dict]:
    """(V,) each vertex's group (its nearest joint) and {group: sorted joints it reads}: the union of its
    vertices' ``k`` nearest joints (every joint for k = 0)."""
    near = np.argsort(np.linalg.norm(mean_vertices[:, None] - mean_joints[None], axis=-1), axis=1)
    group = near[:, 0]
    J = len(mean_joints)
    reads = {int(g): (np.arange(J) if k == 0 else np.unique(near[group == g, :k]))
             for g in np.unique(group)}
    return group, reads


def features(kind: str, fr: Frames, joints: np.ndarray, anchor: int, J: int) -> np.ndarray:
    """(T, F) the ``kind`` features of ``joints`` (module docstring); ``anchor``: the group's own joint."""
    T = len(fr.features)
    p = fr.features[:, :3 * J].reshape(T, J, 3)
    if kind == "pos":
        return p[:, joints].reshape(T, -1)
    if kind == "posvel":
        blocks = fr.features.reshape(T, -1, J, 3)                     # (T, 1 + lags, J, 3)
        return blocks[:, :, joints].reshape(T, -1)
    if kind == "rel":
        q = fr.code[:, 4 * anchor:4 * anchor + 4]
        R = quat.to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True))
        return np.einsum("tki,tjk->tji", R, p[:, joints] - p[:, anchor:anchor + 1]).reshape(T, -1)
    raise SystemExit(f"bench_local_corrective: unknown features {kind!r} (pos, posvel, rel)")


def _ridge(X, Y, lam):
    mx, my = X.mean(0), Y.mean(0)
    Xc = X - mx
    W = np.linalg.solve(Xc.T @ Xc + lam * len(X) * np.eye(X.shape[1]), Xc.T @ (Y - my))
    return lambda Q: (Q - mx) @ W + my


def _knn(X, Y):
    xx = (X * X).sum(1)

    def predict(Q):
        d2 = (Q * Q).sum(1)[:, None] - 2.0 * Q @ X.T + xx[None]
        return Y[np.argsort(d2, axis=1)[:, :KNN_K]].mean(1)
    return predict


def fit(estimator: str, X: dict, Y: dict):
    """Choose by leave-one-motion-out over the motions of ``X``/``Y`` ({motion: (T, F)}, {motion: (T, n)}) and
    fit on all of them: (choice, predictor), (None, None) where the base alone is best."""
    grid = RIDGE_GRID if estimator == "ridge" else KNN_GRID
    learn = {"knn": _knn, "mlp": _mlp}.get(estimator)
    err = np.zeros(len(grid) + 1)                          # the last: the base alone (no corrective)
    for held in X:
        Xt = np.concatenate([X[m] for m in X if m != held])
        Yt = np.concatenate([Y[m] for m in X if m != held])
        err[-1] += (Y[held] ** 2).sum()
        if learn is not None:
            P = learn(Xt, Yt)(X[held])
            err[:-1] += [((Y[held] - a * P) ** 2).sum() for a in grid]
        else:
            err[:-1] += [((Y[held] - _ridge(Xt, Yt, lam)(X[held])) ** 2).sum() for lam in grid]
    i = int(np.argmin(err))
    if i == len(grid):
        return None, None
    Xa, Ya = np.concatenate(list(X.values())), np.concatenate(list(Y.values()))
    if learn is not None:
        base, a = learn(Xa, Ya), grid[i]
        return float(a), lambda Q: a * base(Q)
    return float(grid[i]), _ridge(Xa, Ya, grid[i])


def probe(train: dict, novel: dict, J: int, kind: str, estimator: str, groups) -> tuple[dict, dict]:
    """({novel sequence: (T, V, 3) residual left}, {group: choice}) for one features / estimator / grouping
    (:func:`vertex_groups`)."""
    group, reads = groups
    left = {s: f.residual.copy() for s, f in novel.items()}
    choices = {}
    for g, joints in reads.items():
        verts = np.flatnonzero(group == g)
        Xtr = {m: features(kind, f, joints, g, J) for m, f in train.items()}
        sd = np.concatenate(list(Xtr.values())).std(0) + 1e-6
        choice, predict = fit(estimator, {m: x / sd for m, x in Xtr.items()},
                              {m: f.residual[:, verts].reshape(len(f.residual), -1) for m, f in train.items()})
        choices[g] = "base" if choice is None else choice
        if predict is not None:
            for s, f in novel.items():
                left[s][:, verts] -= predict(features(kind, f, joints, g, J) / sd).reshape(len(f.residual), -1, 3)
    return left, choices


def rmse_mm(r: np.ndarray) -> float:
    return float(np.sqrt((r ** 2).sum(-1).mean()) * 1000.0)


def row(left: dict, parts: dict) -> dict:
    """{sequence: {"all": mm, part: mm}}."""
    return {s: {"all": rmse_mm(r), **{p: rmse_mm(r[:, a:b]) for p, (a, b) in parts.items()}} for s, r in left.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("capture")
    ap.add_argument("novel")
    ap.add_argument("--features", default="pos,rel,posvel")
    ap.add_argument("--estimators", default="ridge,knn")
    ap.add_argument("--joints", default="0,2,3")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    cap, frames = load(a.model, a.capture)
    _, novel = load(a.model, a.novel)
    split = modelfile.ModelFolder.open(a.model).manifest["split"]
    train = {s: Frames(f.features[split[s]["train"]], f.code[split[s]["train"]], f.residual[split[s]["train"]])
             for s, f in frames.items()}
    J = cap.num_joints
    ranges, info, _ = capture_parts(cap)
    parts = {p: r for p, r in ranges.items() if info[p].get("cloth")}
    ks = [int(k) for k in a.joints.split(",")]
    groups = dict(zip(ks, mean_pose_groups(a.model, cap, split, ks)))
    results = {"base": {"left": row({s: f.residual for s, f in novel.items()}, parts)}}
    _print("base", results["base"]["left"], parts)
    for kind in a.features.split(","):
        for est in a.estimators.split(","):
            for k in ks:
                left, choices = probe(train, novel, J, kind, est, groups[k])
                name = f"{kind} {est} {'all' if k == 0 else 'k%d' % k}"
                results[name] = {"left": row(left, parts), "choices": {str(g): c for g, c in choices.items()}}
                _print(name, results[name]["left"], parts)
                opened = sum(c != "base" for c in choices.values())
                print(f"    groups with a corrective kept: {opened} of {len(choices)}")
                sys.stdout.flush()
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


def mean_pose_groups(model_dir, cap, split, ks) -> list:
    """:func:`vertex_groups` at the mean training mesh and joints (root frame, every training frame alike),
    for each k of ``ks``."""
    pose = poseinput.PoseInput(modelfile.ModelFolder.open(model_dir).manifest["input"])
    vs, ps = [], []
    for s in cap.sequences:
        idx = np.asarray(split[s.name]["train"])
        j = np.asarray(cap.joints(s.name))
        roots = pose.roots(j, np.asarray(cap.rotations(s.name)))
        vs.append(poseinput.to_root_frame(cap.vertices(s.name), *roots)[idx])
        ps.append(poseinput.to_root_frame(j, *roots)[idx])
    mv, mp = np.concatenate(vs).mean(0), np.concatenate(ps).mean(0)
    return [vertex_groups(mv, mp, k) for k in ks]


def _print(name: str, left: dict, parts: dict) -> None:
    print(f"{name:18s} " + "  ".join(f"{s[:14]:>14s} {v['all']:5.1f} [" + " ".join(f"{v[p]:5.1f}" for p in parts)
                                      + "]" for s, v in left.items()))


if __name__ == "__main__":
    raise SystemExit(main())
