"""Eval's baselines: what simpler models fitted on the model's training frames give on the same frames (the
classic rig, the free LBS fit, two ridge regressions, the nearest training pose's mesh, the mean shape).

The report's keys are described in :mod:`deep4d_addon.evaluation.evaluate`.
"""
from __future__ import annotations

import numpy as np

from ..model import duplicates
from ..model.decoding import to_world
from ..model.ridge import RidgeCV
from ..rig import classic_lbs
from .sequences import CHUNK, Collector
from .trainingset import TrainingSet

BASELINES = ("lbs", "lbs_classic", "ridge", "ridge_joints", "nearest", "mean")


def baseline_figures(capture, groups, per_seq, hausdorff, parts, pose, progress, train_set,
                     stretch=None) -> dict:
    """``baselines`` (see :mod:`deep4d_addon.evaluation.evaluate`): each fitted on ``train_set`` and measured
    on the frames of ``groups``; ``{"skipped": reason}`` each where the training frames cannot be read."""
    if not isinstance(train_set, TrainingSet):
        return {name: {"skipped": train_set} for name in BASELINES}
    part_ranges, part_info = parts
    Xtr, Ytr, Ptr = train_set.X, train_set.Y, train_set.P
    V = capture.num_vertices
    J3 = 3 * pose.num_joints
    steps = 6
    out = {}

    def run(predict, world: bool) -> dict:
        col = Collector(hausdorff, part_ranges, stretch)
        for s in capture.sequences:
            seq = per_seq[s.name]
            verts = capture.vertices(s.name)
            for split, idx in groups[s.name].items():
                for c in range(0, len(idx), CHUNK):
                    sel = idx[c:c + CHUNK]
                    pred = predict(s.name, sel)
                    if not world:
                        pred = to_world(pred.reshape(len(sel), V, 3), seq.root_pos[sel], seq.root_rot[sel])
                    col.add(s.name, split, pred, np.asarray(verts[sel]))
        seqs, overall = col.report()
        res = {**overall, "sequences": seqs}
        if part_ranges:
            res["parts"] = col.part_report(part_info)
        return res

    # Mean shape.
    mean_shape = Ytr.mean(axis=0).astype(np.float32)
    out["mean"] = run(lambda name, sel: np.broadcast_to(mean_shape, (len(sel), mean_shape.size)), False)
    progress("baselines", 1, steps)

    # Ridge regression from the model's pose input.
    ridge = RidgeCV().fit(Xtr, Ytr)
    out["ridge"] = {**run(lambda name, sel: ridge.predict(pose.normalise(per_seq[name].features[sel])), False),
                    "lambda_relative": ridge.lam, "input": "the model's pose features"}
    progress("baselines", 2, steps)

    # Ridge regression from the root-relative joint positions alone (no velocities).
    rj = RidgeCV().fit(Xtr[:, :J3], Ytr)
    out["ridge_joints"] = {**run(lambda name, sel: rj.predict(pose.normalise(per_seq[name].features[sel])[:, :J3]),
                                 False),
                           "lambda_relative": rj.lam, "input": "root-relative joint positions (root frame)",
                           "penalty": "5-fold cross-validation on the training frames"}
    progress("baselines", 3, steps)

    # The nearest training pose's mesh.
    def nearest(name, sel):
        _, idx = duplicates.nearest_pose_distance(per_seq[name].features[sel, :J3].reshape(len(sel), -1, 3), Ptr)
        return Ytr[idx]
    out["nearest"] = {**run(nearest, False),
                      "input": "the mesh of the training frame with the nearest root-frame joint positions"}
    progress("baselines", 4, steps)

    # Linear blend skinning from world joint rotations and positions.
    if any(per_seq[s.name].rotations is None for s in capture.sequences) or train_set.rotations is None:
        out["lbs"] = {"skipped": "the capture has no joint rotations (landmark or position-only skeleton)"}
    else:
        try:
            from ..rig import lbs
        except ImportError as e:
            out["lbs"] = {"skipped": f"deep4d_addon.rig.lbs unavailable ({e})"}
        else:
            world_vertices = train_set.world_vertices()
            fitted = lbs.fit_lbs(train_set.rotations, train_set.joints, world_vertices)
            out["lbs"] = {**run(lambda name, sel: np.asarray(
                fitted.predict(per_seq[name].rotations[sel], per_seq[name].joints[sel]), dtype=np.float32), True),
                "input": "world joint rotations and positions",
                "model": "unconstrained: every vertex reads every joint with free coefficients (the best linear "
                         "fit of the training frames; it extrapolates on motion they do not show)"}
            progress("baselines", 5, steps)
            rig = classic_lbs.choose_classic_lbs(train_set.rotations, train_set.joints, world_vertices,
                                                 train_set.names, faces=capture.faces)
            out["lbs_classic"] = {**run(lambda name, sel: rig.predict(
                per_seq[name].rotations[sel], per_seq[name].joints[sel], dtype=np.float32), True),
                "input": "world joint rotations and positions",
                "model": "classic linear blend skinning: convex weights over each vertex's k nearest joints, "
                         "smoothed over each connected piece of the mesh, one rest shape (the first training "
                         "frame); k and the smoothing by cross-validation over the training motions",
                "k": rig.cv["k"], "rest_frame": [train_set.names[rig.rest_index],
                                                 int(train_set.frames[rig.rest_index])],
                "cross_validation": rig.cv}
    if "lbs_classic" not in out:
        out["lbs_classic"] = out["lbs"]
    progress("baselines", steps, steps)
    return out
