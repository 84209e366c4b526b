"""``python -m deep4d_addon eval MODEL_DIR CAPTURE --json``: how well a trained model reproduces a capture.

numpy + onnxruntime only (what users get: the ONNX encoder and decoder, not torch).

Every frame of every sequence is encoded from its captured pose by ``shape_encoder.onnx`` (``"latents":
"encoded"``; for the model's own capture these equal the baked ``latents.npz`` mu, reported as
``latent_check``), decoded by ``shape_decoder.onnx`` and placed in the world with the frame's root transform,
then compared with the captured vertices.  Frames are grouped by the model's split (``train``, ``val``);
sequences the model never saw (appended to the capture later) are reported under ``test``.

Which capture (``capture_match``): the capture given is compared with the one recorded in model.json.  Another
character is refused with the reason (other vertices, triangles, skeleton or landmarks, see
``ModelFolder.check_capture``; for a model whose pose input has joint velocities, another frame rate).  The
same character with other frames is evaluated, every frame of it, and said so: a sequence is grouped by the
model's split only when it holds exactly the frames the model was trained on (the capture's checksum is
the model's, or the sequence's own digest is, ``model.json: capture.sequences[i].digest``); any other
sequence (new, longer or shorter, other motion, or unverifiable: a model without digests on a changed
capture) is evaluated in full under ``test``.  Never is a subset of a sequence evaluated silently::

    "capture_match": {"same_capture": bool, "trained_on": path recorded in model.json,
                      "sequences": {"<name>": {"frames": n, "trained_frames": m or null,
                                               "evaluated_as": "split" | "test", "reason": why "test"}},
                      "missing": [sequences the model was trained on that the capture lacks],
                      "warnings": [one sentence per difference; empty when the capture is the model's own]}

Numbers: every array read from the capture is checked first (finite, within ``finite.CEILING``; see
:mod:`deep4d_addon.finite`), and so is what the model makes of it (its encoder's latents, its decoders'
vertices and textures): a model whose own numbers are not finite is refused, naming the part and the frame.
No figure in the report is ever NaN or infinite (one that would be is a Deep4DError).

Figures (metres; see :mod:`deep4d_addon.metrics`): ``mesh_rmse``, ``mesh_std`` (spread of the per-vertex
Euclidean errors) and ``mesh_hausdorff`` (symmetric Hausdorff distance between the decoded and captured
vertex sets, computed per frame and averaged over the frames).

Groups: ``train``, ``val`` (early stopping and model choice looked at these) and ``test`` (nothing was tuned
on them: the model's test split, ``model.json: split.<seq>.test``, and every frame of a sequence the model
was not trained on); ``protocol`` repeats how the model's split was made.  Each group's figures carry
``frame_rmse`` (the spread of the per-frame RMSE: std, p10, p50, p90, max, and a bootstrap 95 % interval of
``mesh_rmse``).  ``split_report``: for the test (and validation) frames the nearest training frame by pose
and its mesh distance, ``near_duplicates`` counting the test frames within 1 mm, with a warning sentence
(a replayed loop makes a random or block split leak).

Baselines, fitted on the model's training frames of all sequences and evaluated on the same frames:

* ``lbs``: linear blend skinning fitted by least squares (:func:`deep4d_addon.lbs.fit_lbs`, free weights
  and rest positions per bone) from the world joint rotations and positions; only for captures with
  rotations;
* ``ridge``: ridge regression from the model's own pose input (the same features as the encoder) to the
  root-frame vertices, the regularisation chosen by 5-fold cross-validation on the training frames; the
  linear baseline for landmark captures;
* ``ridge_joints``: ridge regression from the root-relative joint positions alone (no velocities), the
  penalty by 5-fold cross-validation on the training frames;
* ``nearest``: the root-frame mesh of the training frame whose root-frame joint positions are nearest;
* ``mean``: the mean root-frame shape of the training frames, placed with each frame's root transform.

Output keys: ``sequences.<name>.<split>.{mesh_rmse, mesh_std, mesh_hausdorff, frames}``,
``overall.<split>.…``, ``baselines.<lbs|ridge|ridge_joints|nearest|mean>.<split>.…`` and
``baselines.<…>.sequences.<name>.<split>.…``; a baseline that cannot run has ``{"skipped": reason}``.

Textures (a model with an appearance part, a capture with textures; ``--no-textures`` skips them): each
frame's texture is decoded at the full size by ``appearance_decoder.onnx`` from the same encoded latent,
rounded to 8 bits as Blender stores it (:func:`deep4d_addon.decoding.to_rgb8`) and compared with the
captured texture, frame by frame (nothing is held in memory but one frame): ``tex_mse``, ``tex_psnr`` and
``tex_ssim`` join the mesh figures under ``sequences.<name>.<split>`` and ``overall.<split>`` (definitions in
:mod:`deep4d_addon.metrics`: MSE of RGB values in [0, 1]; PSNR = 10 log10(1 / MSE) over the group's frames;
SSIM with the standard 11x11 Gaussian window, sigma 1.5, on each of R, G, B and averaged over the channels,
then over the frames).  Baseline ``baselines.mean_texture``: the mean of the model's training frames'
textures (rounded to 8 bits) shown for every frame, with the same keys.
"""
from __future__ import annotations

import math
import time

import numpy as np

from . import finite, metrics
from .capture import Capture
from .decoding import ShapeDecoder, ShapeEncoder, to_world
from .errors import Deep4DError
from .fileio import first_nonfinite_field
from .modelfile import ModelFolder, capture_checksum, sequence_digests, to_root_frame

CHUNK = 64
RIDGE_BIAS = 100.0      # the constant feature standing in for the intercept (its penalty becomes negligible)


class _Collector:
    """ErrorStats per sequence and split, plus the overall figures."""

    def __init__(self, table):
        self.table = table
        self.per = {}

    def add(self, seq: str, split: str, pred, truth) -> None:
        key = (seq, split)
        if key not in self.per:
            self.per[key] = metrics.ErrorStats(self.table)
        self.per[key].add(pred, truth)

    def report(self) -> tuple[dict, dict]:
        seqs, overall = {}, {}
        for (seq, split), st in self.per.items():
            seqs.setdefault(seq, {})[split] = st.result()
            if split not in overall:
                overall[split] = metrics.ErrorStats(self.table)
            overall[split].merge(st)
        return seqs, {k: v.result() for k, v in overall.items()}


def capture_match(model: ModelFolder, capture: Capture) -> dict:
    """The ``capture_match`` section (see the module docstring); refuses another character, and another frame
    rate for a model with joint velocities in its pose input."""
    model.check_capture(capture)
    c, inp = model.manifest["capture"], model.manifest["input"]
    fps = inp.get("fps")
    if inp.get("velocity_lags") and fps is not None and not math.isclose(float(fps), capture.fps, rel_tol=1e-6):
        raise Deep4DError(f"{capture.root}: the capture is {capture.fps:g} fps, the model's pose input (joint "
                          f"velocities) was trained at {float(fps):g} fps")
    same = c.get("checksum") == capture_checksum(capture)
    trained = {t["name"]: t for t in c["sequences"]}
    digests = {} if same else sequence_digests(capture)
    out = {"same_capture": same, "trained_on": c.get("path"), "sequences": {},
           "missing": [n for n in trained if n not in capture.sequence_names], "warnings": []}
    if not same:
        out["warnings"].append(f"the capture is not the one the model was trained on ({c.get('path')}; the "
                               "checksums differ): only sequences holding exactly the frames it was trained on "
                               "are grouped by its split")
    for s in capture.sequences:
        t = trained.get(s.name)
        entry = {"frames": s.frames, "trained_frames": None if t is None else int(t["frames"]),
                 "evaluated_as": "split"}
        reason = None
        if same and s.name in model.split:
            pass
        elif t is None or s.name not in model.split:
            reason = "the model was not trained on a sequence of this name"
        elif int(t["frames"]) != s.frames:
            reason = f"{s.frames} frames; the model was trained on {int(t['frames'])} frames of a sequence of this name"
        elif t.get("digest") is None:
            reason = "the model records no digest of the sequences it was trained on, and the capture changed"
        elif t["digest"] != digests[s.name]:
            reason = "other frames than the sequence of this name the model was trained on"
        if reason is not None:
            entry.update(evaluated_as="test", reason=reason)
            out["warnings"].append(f"sequence {s.name!r}: {reason}; all {s.frames} frames are evaluated as unseen "
                                   "('test')")
        out["sequences"][s.name] = entry
    for name in out["missing"]:
        out["warnings"].append(f"sequence {name!r}, which the model was trained on, is not in this capture")
    return out


def frame_groups(model: ModelFolder, capture: Capture, match: dict | None = None) -> dict:
    """sequence -> {split: frame indices}: the model's split for a sequence of the frames it was trained on,
    every frame under "test" for any other (``match``: :func:`capture_match`; None: judged by name alone)."""
    groups = {}
    for s in capture.sequences:
        sp = model.split.get(s.name)
        if match is not None and match["sequences"][s.name]["evaluated_as"] == "test":
            sp = None
        if sp is None:
            groups[s.name] = {"test": np.arange(s.frames)}
            continue
        g = {}
        for key in ("train", "val", "test"):
            idx = np.asarray(sp.get(key, []), dtype=np.int64)
            if len(idx) and int(idx.max()) >= s.frames:
                raise Deep4DError(f"{capture.root}: sequence {s.name!r} has {s.frames} frames, the model was "
                                  f"trained on more ({int(idx.max()) + 1})")
            if len(idx):
                g[key] = idx
        groups[s.name] = g
    return groups


class RidgeCV:
    """Ridge regression X -> Y with the penalty chosen by k-fold cross-validation, in closed form.

    Each fold's validation error is computed from the Gram matrices alone, so trying many penalties costs
    a few D x D x M products per fold however many frames there are.
    """

    def __init__(self, folds: int = 5, grid=None, seed: int = 0):
        self.folds = folds
        self.grid = np.logspace(-7, 1, 17) if grid is None else np.asarray(grid)
        self.seed = seed

    def fit(self, X: np.ndarray, Y: np.ndarray) -> "RidgeCV":
        X = self._design(X)
        Y = np.asarray(Y, dtype=np.float64)
        N = len(X)
        folds = min(self.folds, N)
        fold_of = np.random.default_rng(self.seed).permutation(N) % max(folds, 1)
        G = X.T @ X
        H = X.T @ Y
        scale = max(np.trace(G[:-1, :-1]) / max(G.shape[0] - 1, 1), 1e-30)   # the features', not the bias's
        errs = np.zeros(len(self.grid))
        if folds >= 2:
            for f in range(folds):
                m = fold_of == f
                Gf, Hf = X[m].T @ X[m], X[m].T @ Y[m]
                yy = float((Y[m] ** 2).sum())
                evals, Q = np.linalg.eigh(G - Gf)
                Z = Q.T @ (H - Hf)                       # (D, M)
                A = Q.T @ Hf                             # (D, M)
                M_ = Q.T @ Gf @ Q                        # (D, D)
                S = Z @ Z.T                              # (D, D)
                za = (Z * A).sum(axis=1)                 # (D,)
                for i, lam in enumerate(self.grid):
                    d = 1.0 / (np.maximum(evals, 0.0) + lam * scale)
                    errs[i] += yy - 2.0 * float((d * za).sum()) + float((M_ * S * np.outer(d, d)).sum())
            best = int(np.argmin(errs))
        else:
            best = len(self.grid) // 2
        self.lam = float(self.grid[best])
        self.W = np.linalg.solve(G + self.lam * scale * np.eye(G.shape[0]), H)
        return self

    @staticmethod
    def _design(X):
        X = np.asarray(X, dtype=np.float64)
        return np.concatenate([X, np.full((len(X), 1), RIDGE_BIAS)], axis=1)

    def predict(self, X: np.ndarray) -> np.ndarray:
        return (self._design(X) @ self.W).astype(np.float32)


def evaluate(model_dir, capture_path, *, hausdorff: bool = True, baselines: bool = True, textures: bool = True,
             progress=None) -> dict:
    t0 = time.monotonic()
    progress = progress or (lambda *a: None)
    model = ModelFolder.open(model_dir)
    capture = Capture.open(capture_path)
    match = capture_match(model, capture)
    finite.check_capture(capture)
    encoder = ShapeEncoder(model)
    decoder = ShapeDecoder(model)
    pose = model.pose_input
    if pose.std is not None and not (pose.std > 0).all():
        raise Deep4DError(f"{model.path / 'model.json'}: field 'input.std' holds "
                          f"{float(pose.std[np.argmin(pose.std > 0)]):g}; every value must be positive")
    groups = frame_groups(model, capture, match)
    V = capture.num_vertices
    table = metrics.neighbour_table(np.asarray(capture.vertices(capture.sequences[0].name)[0])) if hausdorff \
        else None

    ours = _Collector(table)
    per_seq = {}
    latent_diff = 0.0
    total = capture.total_frames
    done = 0
    for s in capture.sequences:
        joints = np.asarray(capture.joints(s.name))
        rots = capture.rotations(s.name)
        rots = None if rots is None else np.asarray(rots)
        pos, rot = pose.roots(joints, rots)
        feats = pose.features(joints, rots, roots=(pos, rot))
        finite.check_features(feats, capture, s.name, pose.fps)
        mu = encoder.encode_features(feats)
        _check_output(mu, encoder.path, s.name)
        if pose.code_dim:        # a corrective model decodes [mu | pose code] (model.latents gives the same)
            mu = np.concatenate([mu, pose.code(joints, rots, roots=(pos, rot))], axis=1)
        if s.name in model.split:
            baked, _, _ = model.latents(s.name)
            if baked.shape == mu.shape:
                latent_diff = max(latent_diff, float(np.abs(baked - mu).max()))
        verts = capture.vertices(s.name)
        per_seq[s.name] = (feats, pos.astype(np.float32), rot.astype(np.float32), rots, joints, mu)
        world = np.empty((CHUNK, V, 3), dtype=np.float32)
        for split, idx in groups[s.name].items():
            for c in range(0, len(idx), CHUNK):
                sel = idx[c:c + CHUNK]
                local = decoder.decode(mu[sel])
                _check_output(local, decoder.path, s.name, sel)
                out = world[:len(sel)]
                to_world(local, pos[sel], rot[sel], out)
                ours.add(s.name, split, out, np.asarray(verts[sel]))
                done += len(sel)
                progress("eval", done, total)
    seqs, overall = ours.report()
    result = {
        "model_dir": str(model.path), "capture": str(capture.root), "variant": model.variant,
        "latents": "encoded", "latent_check": {"max_abs_diff_to_baked_mu": latent_diff},
        "units": "m",
        "definitions": {"mesh_rmse": "sqrt(mean over frames and vertices of squared Euclidean vertex error)",
                        "mesh_std": "standard deviation of the per-vertex Euclidean errors",
                        "mesh_hausdorff": "symmetric Hausdorff distance between decoded and captured vertex "
                                          "sets per frame, mean over frames"},
        "sequences": seqs, "overall": overall, "capture_match": match,
    }
    result["protocol"] = model.manifest.get("protocol") or {"kind": "random", "test_fraction": 0.0,
                                                            "note": "trained before issue 12: no test frames"}
    train_set = _training_set(capture, groups, per_seq, pose)
    result["split_report"] = _split_report(capture, groups, per_seq, pose, train_set)
    if baselines:
        result["baselines"] = _baselines(model, capture, groups, per_seq, table, pose, progress, train_set)
    if textures and model.has_appearance and capture.has_textures:
        _texture_figures(result, model, capture, groups, per_seq, baselines, progress)
    elif textures and model.has_appearance:
        result["textures"] = {"skipped": "the capture has no textures"}
    _add_input_summary(result, model)
    result["seconds"] = round(time.monotonic() - t0, 2)
    bad = first_nonfinite_field(result)
    if bad:
        raise Deep4DError(f"{model.path}: the figure {bad!r} is not a finite number; nothing is reported "
                          "(please report this)")
    return result


def _add_input_summary(result: dict, model: ModelFolder) -> None:
    """``input``: which pose input the model takes (landmarks or skeleton joints, how many, its velocity
    lags and root mode, whether mocap can drive it; :func:`deep4d_addon.describe.model_input`)."""
    from .describe import model_input
    result["input"] = model_input(model.manifest)


def _check_output(values: np.ndarray, path, sequence: str, frames=None) -> None:
    """What a model part gives for a sequence's frames is finite; else its own numbers are not (the inputs
    were checked): a Deep4DError naming the file and the first frame."""
    ok = np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if not ok.all():
        i = int(np.argmin(ok))
        t = int(frames[i]) if frames is not None else i
        raise Deep4DError(f"{path}: gives values that are not finite (sequence {sequence!r}, frame {t}); the "
                          "model's numbers are not finite: train it again")


def _texture_figures(result: dict, model: ModelFolder, capture: Capture, groups: dict, per_seq: dict,
                     baselines: bool, progress) -> None:
    """Adds tex_mse / tex_psnr / tex_ssim to ``result`` (and ``baselines.mean_texture``), streamed."""
    from .decoding import AppearanceDecoder, to_rgb8
    S = model.texture_size
    if tuple(capture.texture_size) != (S, S):
        raise Deep4DError(f"{capture.root}: textures are {capture.texture_size[0]}x{capture.texture_size[1]}, "
                          f"the model's appearance part was trained on {S}x{S}")
    decoder = AppearanceDecoder(model)
    mean_rgb8 = None
    if baselines:
        train_frames = [(n, g["train"]) for n, g in groups.items() if "train" in g]
        total = sum(len(i) for _, i in train_frames)
        if total:
            acc = np.zeros((S, S, 3), dtype=np.float64)
            done = 0
            for name, idx in train_frames:
                for t in idx:
                    acc += capture.texture(name, int(t))
                    done += 1
                    progress("mean texture", done, total)
            mean_rgb8 = np.clip(np.floor(acc / total + 0.5), 0, 255).astype(np.uint8)
            mean_unit = metrics.to_unit(mean_rgb8)
            mean_stats = None
    ours, base = {}, {}
    total = sum(len(i) for g in groups.values() for i in g.values())
    done = 0
    for s in capture.sequences:
        mu = per_seq[s.name][5]
        for split, idx in groups[s.name].items():
            st = ours.setdefault((s.name, split), metrics.TextureStats())
            bt = base.setdefault((s.name, split), metrics.TextureStats()) if mean_rgb8 is not None else None
            for t in idx:
                truth = metrics.to_unit(capture.texture(s.name, int(t)))
                stats = metrics.ssim_stats(truth)
                decoded = decoder.decode(mu[int(t)])
                _check_output(decoded[None], model.file("appearance_decoder"), s.name, [t])
                st.add(metrics.to_unit(to_rgb8(decoded)), truth, truth_stats=stats)
                if bt is not None:
                    bt.add(mean_unit, truth, truth_stats=stats)
                done += 1
                progress("eval textures", done, total)

    def fold(table, seqs_out, overall_out):
        over = {}
        for (name, split), st in table.items():
            seqs_out.setdefault(name, {}).setdefault(split, {}).update(st.result())
            over.setdefault(split, metrics.TextureStats()).merge(st)
        for split, st in over.items():
            overall_out.setdefault(split, {}).update(st.result())

    fold(ours, result["sequences"], result["overall"])
    if mean_rgb8 is not None:
        mt = {"sequences": {}, "input": "the mean of the training frames' textures, rounded to 8 bits"}
        fold(base, mt["sequences"], mt)
        result.setdefault("baselines", {})["mean_texture"] = mt
    result["textures"] = {"size": S, "lod": S, "latents": "encoded", "widths": model.appearance.get("widths"),
                          "definitions": {
                              "tex_mse": "mean squared error of RGB in [0, 1] (8-bit value / 255) over frames, "
                                         "texels and channels, at the full texture size; decoded textures "
                                         "rounded to 8 bits first",
                              "tex_psnr": "10 log10(1 / tex_mse) over the group's frames (dB)",
                              "tex_ssim": "SSIM (Wang et al. 2004; 11x11 Gaussian window, sigma 1.5, K1 0.01, "
                                          "K2 0.03, valid positions) per RGB channel, mean over channels then "
                                          "frames"}}


def _training_set(capture, groups, per_seq, pose):
    """(train_frames, normalised features, root-frame meshes (N, 3V), root-frame joint positions (N, J, 3)) of
    the model's training frames in this capture; None when it holds none."""
    train_frames = [(s.name, groups[s.name]["train"]) for s in capture.sequences if "train" in groups[s.name]]
    if not train_frames:
        return None
    Xtr, Ytr = [], []
    for name, idx in train_frames:
        feats, pos, rot, _, _, _ = per_seq[name]
        Xtr.append(pose.normalise(feats[idx]))
        Ytr.append(to_root_frame(np.asarray(capture.vertices(name)[idx]), pos[idx], rot[idx]).reshape(len(idx), -1))
    Xtr, Ytr = np.concatenate(Xtr), np.concatenate(Ytr)
    J3 = 3 * pose.num_joints
    return train_frames, Xtr, Ytr, (Xtr[:, :J3] * pose.std[:J3] + pose.mean[:J3]).reshape(len(Xtr), -1, 3)


def _split_report(capture, groups, per_seq, pose, train_set) -> dict:
    """``split_report``: the held-out groups' nearest training frames (``metrics.near_duplicates``)."""
    out = {"threshold_m": metrics.NEAR_DUPLICATE_M,
           "pose_distance": "RMS over joints of the Euclidean distance of root-frame joint positions (m)",
           "mesh_distance": "RMSE of the root-frame vertices of the frame and of that nearest training frame (m)",
           "warnings": []}
    if train_set is None:
        return {**out, "near_duplicates": 0, "skipped": "no training frames in this capture"}
    _, _, Ytr, Ptr = train_set
    J3 = 3 * pose.num_joints
    for key in ("test", "val"):
        P, Y = [], []
        for s in capture.sequences:
            idx = groups[s.name].get(key)
            if idx is None or not len(idx):
                continue
            feats, pos, rot, _, _, _ = per_seq[s.name]
            P.append(feats[idx, :J3].reshape(len(idx), -1, 3))
            Y.append(to_root_frame(np.asarray(capture.vertices(s.name)[idx]), pos[idx], rot[idx]))
        if P:
            out[key] = metrics.near_duplicates(np.concatenate(P), Ptr, np.concatenate(Y), Ytr)
            msg = metrics.duplicate_warning(out[key], "test" if key == "test" else "validation")
            if msg:
                out["warnings"].append(msg)
    main = out.get("test") or out.get("val") or {}
    out["near_duplicates"] = int(main.get("near_duplicates", 0))
    return out


def _baselines(model, capture, groups, per_seq, table, pose, progress, train_set=None) -> dict:
    train_set = train_set if train_set is not None else _training_set(capture, groups, per_seq, pose)
    out = {}
    if train_set is None:
        skipped = {"skipped": "the model's split has no training frames in this capture"}
        return {"lbs": skipped, "ridge": skipped, "mean": skipped, "ridge_joints": skipped, "nearest": skipped}
    train_frames, Xtr, Ytr, Ptr = train_set
    V = capture.num_vertices
    J3 = 3 * pose.num_joints
    steps = 5

    def run(predict_local_or_world, world: bool) -> dict:
        col = _Collector(table)
        for s in capture.sequences:
            feats, pos, rot, rots, joints, _ = per_seq[s.name]
            verts = capture.vertices(s.name)
            for split, idx in groups[s.name].items():
                for c in range(0, len(idx), CHUNK):
                    sel = idx[c:c + CHUNK]
                    pred = predict_local_or_world(s.name, sel)
                    if not world:
                        pred = to_world(pred.reshape(len(sel), V, 3), pos[sel], rot[sel])
                    col.add(s.name, split, pred, np.asarray(verts[sel]))
        seqs, overall = col.report()
        return {**overall, "sequences": seqs}

    # Mean shape.
    mean_shape = Ytr.mean(axis=0).astype(np.float32)
    out["mean"] = run(lambda name, sel: np.broadcast_to(mean_shape, (len(sel), mean_shape.size)), False)
    progress("baselines", 1, steps)

    # Ridge regression from the model's pose input.
    ridge = RidgeCV().fit(Xtr, Ytr)
    out["ridge"] = {**run(lambda name, sel: ridge.predict(pose.normalise(per_seq[name][0][sel])), False),
                    "lambda_relative": ridge.lam, "input": "the model's pose features"}
    progress("baselines", 2, steps)

    # Ridge regression from the root-relative joint positions alone (no velocities).
    rj = RidgeCV().fit(Xtr[:, :J3], Ytr)
    out["ridge_joints"] = {**run(lambda name, sel: rj.predict(pose.normalise(per_seq[name][0][sel])[:, :J3]),
                                 False),
                           "lambda_relative": rj.lam, "input": "root-relative joint positions (root frame)",
                           "penalty": "5-fold cross-validation on the training frames"}
    progress("baselines", 3, steps)

    # The nearest training pose's mesh.
    def nearest(name, sel):
        idx, _ = metrics.nearest_poses(per_seq[name][0][sel, :J3].reshape(len(sel), -1, 3), Ptr)
        return Ytr[idx]
    out["nearest"] = {**run(nearest, False),
                      "input": "the mesh of the training frame with the nearest root-frame joint positions"}
    del Ytr
    progress("baselines", 4, steps)

    # Linear blend skinning from world joint rotations and positions.
    if any(per_seq[s.name][3] is None for s in capture.sequences):
        out["lbs"] = {"skipped": "the capture has no joint rotations (landmark or position-only skeleton)"}
    else:
        try:
            from . import lbs
        except ImportError as e:
            out["lbs"] = {"skipped": f"deep4d_addon.lbs unavailable ({e})"}
        else:
            rot_tr = np.concatenate([per_seq[n][3][idx] for n, idx in train_frames])
            pos_tr = np.concatenate([per_seq[n][4][idx] for n, idx in train_frames])
            v_tr = np.concatenate([np.asarray(capture.vertices(n)[idx]) for n, idx in train_frames])
            fitted = lbs.fit_lbs(rot_tr, pos_tr, v_tr)
            del v_tr
            out["lbs"] = {**run(lambda name, sel: np.asarray(
                fitted.predict(per_seq[name][3][sel], per_seq[name][4][sel]), dtype=np.float32), True),
                "input": "world joint rotations and positions"}
    progress("baselines", steps, steps)
    return out
