"""Eval's texture figures: each frame's decoded texture against the captured one (MSE, PSNR, SSIM), streamed
frame by frame, and the texture baselines (the mean training texture, the nearest training pose's texture).

numpy + onnxruntime only.  The report's keys are described in :mod:`deep4d_addon.evaluation.evaluate`.
"""
from __future__ import annotations

import numpy as np

from . import metrics
from ..core.errors import Deep4DError
from ..io.capture import Capture
from ..model import duplicates
from ..model.modelfile import ModelFolder
from .sequences import check_output
from .trainingset import TrainingSet


def texture_figures(result: dict, model: ModelFolder, capture: Capture, groups: dict, per_seq: dict,
                    baselines: bool, progress, train_set=None) -> None:
    """Adds tex_mse / tex_psnr / tex_ssim to ``result`` (and ``baselines.mean_texture``), streamed."""
    from ..io.textures import to_rgb8
    from ..model.decoding import AppearanceDecoder
    S = model.texture_size
    if tuple(capture.texture_size) != (S, S):
        raise Deep4DError(f"{capture.root}: textures are {capture.texture_size[0]}x{capture.texture_size[1]}, "
                          f"the model's appearance part was trained on {S}x{S}")
    decoder = AppearanceDecoder(model)
    mean_rgb8 = None
    mean_skipped = None
    if baselines:
        sources = train_set.sources if isinstance(train_set, TrainingSet) else []
        if not isinstance(train_set, TrainingSet):
            mean_skipped = train_set
        elif not all(cap.has_textures and tuple(cap.texture_size) == (S, S) for cap, _, _ in sources):
            mean_skipped = "the capture holding the model's training frames has no textures of this size"
        total = sum(len(i) for _, _, i in sources)
        if total and mean_skipped is None:
            acc = np.zeros((S, S, 3), dtype=np.float64)
            done = 0
            for cap, name, idx in sources:
                for t in idx:
                    acc += cap.texture(name, int(t))
                    done += 1
                    progress("mean texture", done, total)
            mean_rgb8 = np.clip(np.floor(acc / total + 0.5), 0, 255).astype(np.uint8)
            mean_unit = metrics.to_unit(mean_rgb8)
    ours, base, near = {}, {}, {}
    total = sum(len(i) for g in groups.values() for i in g.values())
    done = 0
    J3 = 3 * model.pose_input.num_joints
    for s in capture.sequences:
        mu = per_seq[s.name].code
        nearest = None
        if mean_rgb8 is not None:       # the training frame of the nearest pose, for every frame of the sequence
            f = per_seq[s.name].features
            _, nearest = duplicates.nearest_pose_distance(f[:, :J3].reshape(len(f), -1, 3), train_set.P)
        for split, idx in groups[s.name].items():
            st = ours.setdefault((s.name, split), metrics.TextureStats())
            bt = base.setdefault((s.name, split), metrics.TextureStats()) if mean_rgb8 is not None else None
            nt = near.setdefault((s.name, split), metrics.TextureStats()) if mean_rgb8 is not None else None
            for t in idx:
                truth = metrics.to_unit(capture.texture(s.name, int(t)))
                stats = metrics.ssim_stats(truth)
                decoded = decoder.decode(mu[int(t)])
                check_output(decoded[None], model.file("appearance_decoder"), s.name, [t])
                st.add(metrics.to_unit(to_rgb8(decoded)), truth, truth_stats=stats)
                if bt is not None:
                    bt.add(mean_unit, truth, truth_stats=stats)
                    nt.add(metrics.to_unit(train_set.texture(int(nearest[int(t)]))), truth, truth_stats=stats)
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
        nt = {"sequences": {}, "input": "the texture of the training frame with the nearest root-frame joint "
                                        "positions (as the nearest baseline's mesh)"}
        fold(near, nt["sequences"], nt)
        result["baselines"]["nearest_texture"] = nt
    elif mean_skipped is not None:
        result.setdefault("baselines", {})["mean_texture"] = {"skipped": mean_skipped}
        result["baselines"]["nearest_texture"] = {"skipped": mean_skipped}
    result["textures"] = {"size": S, "lod": S, "latents": "encoded", "widths": model.appearance.get("widths"),
                          "definitions": {
                              "tex_mse": "mean squared error of RGB in [0, 1] (8-bit value / 255) over frames, "
                                         "texels and channels, at the full texture size; decoded textures "
                                         "rounded to 8 bits first",
                              "tex_psnr": "10 log10(1 / tex_mse) over the group's frames (dB)",
                              "tex_ssim": "SSIM (Wang et al. 2004; 11x11 Gaussian window, sigma 1.5, K1 0.01, "
                                          "K2 0.03, valid positions) per RGB channel, mean over channels then "
                                          "frames"}}
