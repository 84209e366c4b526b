"""``python -m deep4d_addon eval MODEL_DIR CAPTURE --json``: how well a trained model reproduces a capture.

numpy + onnxruntime only (what users get: the ONNX encoder and decoder, not torch); scipy, where installed,
only speeds the Hausdorff distance up (:class:`deep4d_addon.geometry.spatial.PointIndex`).

Every frame of every sequence is encoded from its captured pose through the model's encoder
(``ShapeEncoder.encode_motion``: the code and the root transform; ``"latents": "encoded"``; for the model's
own capture these equal the baked ``latents.npz`` codes, reported as ``latent_check``), decoded by
``shape_decoder.onnx`` and placed in the world with the frame's root transform, then compared with the
captured vertices.  Frames are grouped by the model's split (``train``, ``val``, ``test``); sequences the model
was not trained on are reported under ``novel``.

Which capture (``capture_match``): the capture given is compared with the one recorded in model.json.  Another
character is refused with the reason (other vertices, triangles, skeleton or landmarks, see
``ModelFolder.check_capture``; for a model whose pose input has joint velocities, another frame rate).  The
same character with other frames (another take, a capture made with ``synth --bvh``, sequences appended) is
evaluated, every frame of it, and said so: a sequence is grouped by the model's split only when it holds
exactly the frames the model was trained on (the capture's checksum is the model's, or the sequence's own
digest is, ``model.json: capture.sequences[i].digest``); any other sequence (new, longer or shorter, other
motion, or unverifiable: a model without digests on a changed capture) is evaluated in full under ``novel``.
Never is a subset of a sequence evaluated silently::

    "capture_match": {"same_capture": bool, "trained_on": path recorded in model.json,
                      "sequences": {"<name>": {"frames": n, "trained_frames": m or null,
                                               "evaluated_as": "split" | "novel", "reason": why "novel"}},
                      "missing": [sequences the model was trained on that the capture lacks],
                      "warnings": [one sentence per difference; empty when the capture is the model's own]}

Numbers: every array read from the capture is checked first (finite, within ``finite.CEILING``; see
:mod:`deep4d_addon.core.finite`), and so is what the model makes of it (its encoder's codes, its decoders'
vertices and textures): a model whose own numbers are not finite is refused, naming the part and the frame.
No figure in the report is ever NaN or infinite (one that would be is a Deep4DError).

Figures (metres; see :mod:`deep4d_addon.evaluation.metrics`): ``mesh_rmse``, ``mesh_std`` (spread of the per-vertex
Euclidean errors) and ``mesh_hausdorff`` (symmetric Hausdorff distance between the decoded and captured
vertex sets, computed per frame and averaged over the frames).

Groups: ``train``, ``val`` (early stopping and model choice looked at these), ``test`` (the model's test
split, ``model.json: split.<seq>.test``: nothing was tuned on them) and ``novel`` (every frame of a sequence
the model was not trained on: motion it never saw); ``protocol`` repeats how the model's split was made.
Each group's figures carry ``frame_rmse`` (the spread of the per-frame RMSE: std, p10, p50, p90, max, and a
bootstrap 95 % interval of ``mesh_rmse``).  ``split_report``: for the test (and validation) frames the
nearest training frame by pose and its mesh distance, ``near_duplicates`` counting the test frames within
1 mm, with a warning sentence (a replayed loop makes a random or block split leak), and the model's
``duplicate_groups`` (the near-duplicate groups its split kept in one set; model.json's, where it has them).

The model's training frames (``training_set``), which the baselines are fitted on and the pose distance is
measured to, are the frames of ``split.<seq>.train`` of every sequence the model was trained on, read from
the capture evaluated where it holds that sequence as trained, else from the training capture (model.json
``capture.path``, accepted when its checksum is the model's, or the digests of the sequences needed are).
Where neither holds them (the training capture moved or changed), the baselines and the pose distance are
``{"skipped": reason}``::

    "training_set": {"frames": N, "sequences": {"<name>": {"frames": n, "read_from": capture path}}}

Body parts (``parts``): where capture.json names parts of the mesh (``"parts"``, or ``"source": {"parts"}`` as
:mod:`deep4d_addon.synth` writes: ``{part: [first vertex, end vertex]}``), the RMSE over each part's vertices
per group, overall and per sequence, for the model and for every baseline, with the part's vertex range and
whether it is cloth (``source.cloth_parts``)::

    "parts": {"<part>": {"vertices": [first, end], "cloth": bool, "<group>": {"frames", "mesh_rmse"},
                         "sequences": {"<name>": {"<group>": {"frames", "mesh_rmse"}}}}}

Distance from the captured space (``pose_distance``): for every evaluated frame, the RMS over joints of the
Euclidean distance between its root-frame joint positions (``poseinput.PoseInput.roots`` and
``to_root_frame``; landmark positions for a landmark capture) and those of the nearest training frame
(:func:`deep4d_addon.model.duplicates.nearest_pose_distance`), metres: 0 for a training frame, small for a
validation frame between training frames, large for a pose the model never saw::

    "pose_distance": {"definition": ..., "units": "m", "training_frames": N,
                      "overall": {"<group>": {"frames", "mean", "median", "max"}},
                      "sequences": {"<name>": {"<group>": {"frames", "mean", "median", "max"},
                                               "frame_index": [t, ...] (every evaluated frame, in order),
                                               "distance": [metres, ...] (one per frame_index),
                                               "nearest": [[training sequence, frame], ...]}}}

Baselines, fitted on the model's training frames (``training_set``) and evaluated on the same frames as the
model, novel ones included:

* ``lbs_classic``: the classic rig (:func:`deep4d_addon.rig.classic_lbs.choose_classic_lbs`: convex weights over
  each vertex's k nearest joints, one rest shape, the weights smoothed over each connected piece of the mesh;
  k and the smoothing by cross-validation over the training motions, leave one sequence out), from the world
  joint rotations and positions, with ``k`` and ``cross_validation``; only for captures with rotations (else
  the same skip as ``lbs``).  The baseline for motion the capture never showed;
* ``lbs``: the *unconstrained* linear blend skinning fit (:func:`deep4d_addon.rig.lbs.fit_lbs`, free weights
  and rest positions per bone on every joint) from the world joint rotations and positions: the best linear
  fit of the training frames, fair on training motion, a straw man on unseen motion; only for captures with
  rotations;
* ``ridge``: ridge regression from the model's own pose input (the same features as the encoder) to the
  root-frame vertices, the regularisation chosen by 5-fold cross-validation on the training frames; the
  linear baseline for landmark captures;
* ``ridge_joints``: ridge regression from the root-relative joint positions alone (no velocities), the
  penalty by 5-fold cross-validation on the training frames;
* ``nearest``: the root-frame mesh of the training frame whose root-frame joint positions are nearest;
* ``mean``: the mean root-frame shape of the training frames, placed with each frame's root transform.

Surface (``stretch``, beside every group's RMSE, the model's and every baseline's): over every edge of every
frame of the group, |log(edge length / that edge's mean length over the model's training frames)|, as
``p99``, ``p99_9``, ``max`` and ``over_2x`` (the share over log 2); ``capture_stretch`` gives the same for the
captured meshes (``overall.<group>`` and ``sequences.<name>.<group>``), so a model's stretch reads against the
real surface's (:mod:`deep4d_addon.evaluation.metrics`, ``STRETCH``).

Output keys: ``sequences.<name>.<group>.{mesh_rmse, mesh_std, mesh_hausdorff, frames, stretch}``,
``overall.<group>.…``, ``parts.<part>.<group>`` and ``parts.<part>.sequences.<name>.<group>``,
``baselines.<lbs_classic|lbs|ridge|ridge_joints|nearest|mean>.<group>.…``,
``baselines.<…>.sequences.<name>.<group>.…``
and ``baselines.<…>.parts.<part>.…`` (as the model's); a baseline that cannot run has
``{"skipped": reason}``.

Textures (a model with an appearance part, a capture with textures; ``--no-textures`` skips them): each
frame's texture is decoded at the full size by ``appearance_decoder.onnx`` from the same encoded code,
rounded to 8 bits as Blender stores it (:func:`deep4d_addon.model.decoding.to_rgb8`) and compared with the
captured texture, frame by frame (nothing is held in memory but one frame): ``tex_mse``, ``tex_psnr`` and
``tex_ssim`` join the mesh figures under ``sequences.<name>.<group>`` and ``overall.<group>`` (definitions in
:mod:`deep4d_addon.evaluation.metrics`: MSE of RGB values in [0, 1]; PSNR = 10 log10(1 / MSE) over the group's frames;
SSIM with the standard 11x11 Gaussian window, sigma 1.5, on each of R, G, B and averaged over the channels,
then over the frames).  Baselines ``baselines.mean_texture``: the mean of the model's training frames'
textures (rounded to 8 bits, read from where ``training_set`` says) shown for every frame, and
``baselines.nearest_texture``: the texture of the training frame whose root-frame joint positions are nearest
(the ``nearest`` baseline's frame), with the same keys.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..rig import classic_lbs
from ..core import finite
from ..geometry import surface
from ..model import duplicates
from . import metrics
from ..model.ridge import RIDGE_BIAS, RidgeCV
from ..io.capture import Capture
from ..model.decoding import ShapeDecoder, ShapeEncoder, to_world
from ..core.errors import Deep4DError
from ..core.fileio import first_nonfinite_field
from ..model.checksums import capture_checksum, sequence_digests
from ..model.modelfile import ModelFolder
from ..model.poseinput import to_root_frame

CHUNK = 64
BASELINES = ("lbs", "lbs_classic", "ridge", "ridge_joints", "nearest", "mean")
POSE_DISTANCE = ("RMS over joints of the Euclidean distance between the frame's root-frame joint positions and "
                 "those of the nearest training frame (m)")


class _Seq(NamedTuple):
    """What eval reads and computes once per sequence."""
    features: np.ndarray        # raw pose features (T, D)
    root_pos: np.ndarray        # (T, 3) float32
    root_rot: np.ndarray        # (T, 4) float32
    rotations: np.ndarray | None    # world joint rotations (T, J, 4)
    joints: np.ndarray          # world joint positions (T, J, 3)
    code: np.ndarray | None     # the model's encoded code (T, C): what its decoders take


class _Collector:
    """ErrorStats per sequence and split, plus the overall figures and those per body part."""

    def __init__(self, hausdorff: bool, parts: dict | None = None, stretch=None):
        self.hausdorff = hausdorff
        self.parts = parts or {}
        self.stretch = stretch
        self.per = {}

    def _stats(self):
        return metrics.ErrorStats(self.hausdorff, self.parts, stretch=self.stretch)

    def add(self, seq: str, split: str, pred, truth) -> None:
        key = (seq, split)
        if key not in self.per:
            self.per[key] = self._stats()
        self.per[key].add(pred, truth)

    def _overall(self) -> dict:
        overall = {}
        for (_, split), st in self.per.items():
            if split not in overall:
                overall[split] = self._stats()
            overall[split].merge(st)
        return overall

    def report(self) -> tuple[dict, dict]:
        seqs = {}
        for (seq, split), st in self.per.items():
            seqs.setdefault(seq, {})[split] = st.result()
        return seqs, {k: v.result() for k, v in self._overall().items()}

    def part_report(self, info: dict) -> dict:
        """``parts.<part>.{<split>, sequences.<name>.<split>}`` (see the module docstring); {} without parts."""
        out = {name: {**info[name], "sequences": {}} for name in self.parts}
        for split, st in self._overall().items():
            for name, fig in st.part_results().items():
                out[name][split] = fig
        for (seq, split), st in self.per.items():
            for name, fig in st.part_results().items():
                out[name]["sequences"].setdefault(seq, {})[split] = fig
        return out


def capture_match(model: ModelFolder, capture: Capture) -> dict:
    """The ``capture_match`` section (see the module docstring); refuses another character, and another frame
    rate for a model with joint velocities in its pose input."""
    _check_joint_names(model, capture)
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
            entry.update(evaluated_as="novel", reason=reason)
            out["warnings"].append(f"sequence {s.name!r}: {reason}; all {s.frames} frames are evaluated as novel "
                                   "motion ('novel')")
        out["sequences"][s.name] = entry
    for name in out["missing"]:
        out["warnings"].append(f"sequence {name!r}, which the model was trained on, is not in this capture")
    return out


def _check_joint_names(model: ModelFolder, capture: Capture) -> None:
    """Another character by its joint names, with the first joint that differs named (``check_capture`` names
    the first four joints only, which may be the same)."""
    names = [str(n) for n in model.manifest["capture"]["joint_names"]]
    have = list(capture.joint_names)
    if len(names) != len(have) or names == have:
        return                                          # another count: check_capture says so
    i = next(i for i, (a, b) in enumerate(zip(names, have)) if a != b)
    more = sum(a != b for a, b in zip(names, have)) - 1
    raise Deep4DError(f"{capture.root}: another character: the capture's joint {i} is {have[i]!r}, the model's is "
                      f"{names[i]!r}" + (f" ({more} more joint name(s) differ)" if more else ""))


def frame_groups(model: ModelFolder, capture: Capture, match: dict | None = None) -> dict:
    """sequence -> {split: frame indices}: the model's split for a sequence of the frames it was trained on,
    every frame under "novel" for any other (``match``: :func:`capture_match`; None: judged by name alone)."""
    groups = {}
    for s in capture.sequences:
        sp = model.split.get(s.name)
        if match is not None and match["sequences"][s.name]["evaluated_as"] == "novel":
            sp = None
        if sp is None:
            groups[s.name] = {"novel": np.arange(s.frames)}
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


def capture_parts(capture: Capture) -> tuple[dict, dict, str | None]:
    """The body parts capture.json names: ({part: (first, end)}, {part: {"vertices", "cloth"}}, problem).

    Read from ``"parts"`` or, as the synthetic captures store them, ``"source": {"parts", "cloth_parts"}``;
    ``problem`` is a sentence (and the parts empty) where the entry is not a map of vertex ranges within the
    mesh; ({}, {}, None) where the capture names none."""
    meta = capture.meta
    source = meta.get("source") if isinstance(meta.get("source"), dict) else {}
    raw = meta["parts"] if "parts" in meta else source.get("parts")
    if raw is None:
        return {}, {}, None
    V = capture.num_vertices
    where = f"{capture.root / 'capture.json'}: 'parts'"
    if not isinstance(raw, dict) or not raw:
        return {}, {}, f"{where} is not a map of part names to [first vertex, end vertex]"
    cloth = meta.get("cloth_parts", source.get("cloth_parts"))
    cloth = set(cloth) if isinstance(cloth, list) and all(isinstance(c, str) for c in cloth) else None
    ranges, info = {}, {}
    for name, r in raw.items():
        ok = (isinstance(r, list) and len(r) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in r)
              and 0 <= r[0] < r[1] <= V)
        if not ok:
            return {}, {}, (f"{where}: part {str(name)[:40]!r} is {str(r)[:40]}, not [first vertex, end vertex] "
                            f"within the {V:,} vertices")
        ranges[name] = (r[0], r[1])
        info[name] = {"vertices": [r[0], r[1]]}
        if cloth is not None:
            info[name]["cloth"] = name in cloth
    return ranges, info, None


def _sequence_inputs(capture: Capture, name: str, pose) -> _Seq:
    """A sequence's joints, rotations, root transforms and raw pose features (no code yet)."""
    joints = np.asarray(capture.joints(name))
    rots = capture.rotations(name)
    rots = None if rots is None else np.asarray(rots)
    pos, rot = pose.roots(joints, rots)
    feats = pose.features(joints, rots, roots=(pos, rot))
    return _Seq(feats, pos.astype(np.float32), rot.astype(np.float32), rots, joints, None)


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
    parts, part_info, part_problem = capture_parts(capture)
    V = capture.num_vertices

    per_seq = {}
    latent_diff = 0.0
    for s in capture.sequences:
        inputs = _sequence_inputs(capture, s.name, pose)
        finite.check_features(inputs.features, capture, s.name, pose.fps)
        code, pos, rot = encoder.encode_motion(inputs.joints, inputs.rotations)
        _check_output(code, encoder.path, s.name)
        if match["sequences"][s.name]["evaluated_as"] == "split":
            baked, _, _ = model.latents(s.name)
            if baked.shape == code.shape:
                latent_diff = max(latent_diff, float(np.abs(baked - code).max()))
        per_seq[s.name] = inputs._replace(code=code, root_pos=pos, root_rot=rot)
    train_set = _training_set(model, capture, match, per_seq, pose)
    stretch = _stretch_reference(capture, train_set)
    ours = _Collector(hausdorff, parts, stretch)
    truth_stretch = _Collector(False, None, stretch)
    total = capture.total_frames
    done = 0
    for s in capture.sequences:
        code, pos, rot = per_seq[s.name].code, per_seq[s.name].root_pos, per_seq[s.name].root_rot
        verts = capture.vertices(s.name)
        world = np.empty((CHUNK, V, 3), dtype=np.float32)
        for split, idx in groups[s.name].items():
            for c in range(0, len(idx), CHUNK):
                sel = idx[c:c + CHUNK]
                local = decoder.decode(code[sel])
                _check_output(local, decoder.path, s.name, sel)
                out = world[:len(sel)]
                to_world(local, pos[sel], rot[sel], out)
                truth = np.asarray(verts[sel])
                ours.add(s.name, split, out, truth)
                if stretch is not None:
                    truth_stretch.add(s.name, split, truth, truth)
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
                                          "sets per frame, mean over frames",
                        "parts": "mesh_rmse over the vertices of each body part capture.json names",
                        "pose_distance": POSE_DISTANCE, "stretch": surface.STRETCH},
        "sequences": seqs, "overall": overall, "capture_match": match,
    }
    if stretch is None:
        result["capture_stretch"] = {"skipped": train_set if isinstance(train_set, str) else
                                     "the capture has no triangles"}
    else:
        t_seqs, t_overall = truth_stretch.report()
        result["capture_stretch"] = {
            "overall": {g: f["stretch"] for g, f in t_overall.items()},
            "sequences": {n: {g: f["stretch"] for g, f in e.items()} for n, e in t_seqs.items()}}
    if part_problem:
        result["parts"] = {"skipped": part_problem}
    elif parts:
        result["parts"] = ours.part_report(part_info)
    result["protocol"] = model.manifest.get("protocol") or {"kind": "random", "test_fraction": 0.0,
                                                            "note": "trained before issue 12: no test frames"}
    result["training_set"] = train_set.summary() if isinstance(train_set, _TrainingSet) else {"skipped": train_set}
    result["split_report"] = _split_report(capture, groups, per_seq, pose, train_set)
    dup_groups = (model.manifest.get("split_report") or {}).get("duplicate_groups")
    if isinstance(dup_groups, dict):     # the near-duplicate groups the split kept whole (protocol.make_split)
        result["split_report"]["duplicate_groups"] = dup_groups
    result["pose_distance"] = _pose_distance(capture, groups, per_seq, pose, train_set)
    if baselines:
        result["baselines"] = _baselines(capture, groups, per_seq, hausdorff, (parts, part_info), pose, progress,
                                         train_set, stretch)
    if textures and model.has_appearance and capture.has_textures:
        _texture_figures(result, model, capture, groups, per_seq, baselines, progress, train_set)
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
    lags and root mode, whether mocap can drive it; :func:`deep4d_addon.io.describe.model_input`)."""
    from ..io.describe import model_input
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
                     baselines: bool, progress, train_set=None) -> None:
    """Adds tex_mse / tex_psnr / tex_ssim to ``result`` (and ``baselines.mean_texture``), streamed."""
    from ..model.decoding import AppearanceDecoder, to_rgb8
    S = model.texture_size
    if tuple(capture.texture_size) != (S, S):
        raise Deep4DError(f"{capture.root}: textures are {capture.texture_size[0]}x{capture.texture_size[1]}, "
                          f"the model's appearance part was trained on {S}x{S}")
    decoder = AppearanceDecoder(model)
    mean_rgb8 = None
    mean_skipped = None
    if baselines:
        sources = train_set.sources if isinstance(train_set, _TrainingSet) else []
        if not isinstance(train_set, _TrainingSet):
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
                _check_output(decoded[None], model.file("appearance_decoder"), s.name, [t])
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


class _TrainingSet:
    """The model's training frames (see the module docstring), read once: ``sources`` [(capture, sequence,
    frame indices)], normalised features ``X`` (N, D), root-frame meshes ``Y`` (N, 3V), root-frame joint
    positions ``P`` (N, J, 3), world joints (N, J, 3) and rotations (N, J, 4) or None, and per row its
    sequence and frame (``names``, ``frames``)."""

    def __init__(self, sources, pose, capture, per_seq):
        self.sources = sources
        X, Y, P, Jw, R, names, frames = [], [], [], [], [], [], []
        J3 = 3 * pose.num_joints
        for cap, name, idx in sources:
            seq = per_seq[name] if cap is capture else _sequence_inputs(cap, name, pose)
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


def _training_set(model, capture, match, per_seq, pose):
    """The model's training frames as a :class:`_TrainingSet`, or the reason (a sentence) they cannot be read."""
    train = [(name, np.asarray(sp.get("train", []), dtype=np.int64)) for name, sp in model.split.items()]
    train = [(name, idx) for name, idx in train if len(idx)]
    if not train:
        return "the model's split has no training frames"
    here = {n for n, e in match["sequences"].items() if e["evaluated_as"] == "split"}
    need = [n for n, _ in train if n not in here]
    other = _training_capture(model, capture, need) if need else None
    if isinstance(other, str):
        return other
    return _TrainingSet([(capture if n in here else other, n, idx) for n, idx in train], pose, capture, per_seq)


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


def _split_report(capture, groups, per_seq, pose, train_set) -> dict:
    """``split_report``: the held-out groups' nearest training frames (``duplicates.near_duplicates``)."""
    out = {"threshold_m": duplicates.NEAR_DUPLICATE_M,
           "pose_distance": "RMS over joints of the Euclidean distance of root-frame joint positions (m)",
           "mesh_distance": "RMSE of the root-frame vertices of the frame and of that nearest training frame (m)",
           "warnings": []}
    if not isinstance(train_set, _TrainingSet):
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


def _pose_distance(capture, groups, per_seq, pose, train_set) -> dict:
    """``pose_distance`` (see the module docstring)."""
    if not isinstance(train_set, _TrainingSet):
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


def _stretch_reference(capture, train_set):
    """(edges, mean length of each over the model's training frames) for ``stretch``; None without them."""
    if not isinstance(train_set, _TrainingSet) or not len(capture.faces):
        return None
    edges = surface.mesh_edges(capture.faces)
    return edges, surface.reference_from([(cap.vertices(name), idx) for cap, name, idx in train_set.sources], edges)


def _baselines(capture, groups, per_seq, hausdorff, parts, pose, progress, train_set, stretch=None) -> dict:
    if not isinstance(train_set, _TrainingSet):
        return {name: {"skipped": train_set} for name in BASELINES}
    part_ranges, part_info = parts
    Xtr, Ytr, Ptr = train_set.X, train_set.Y, train_set.P
    V = capture.num_vertices
    J3 = 3 * pose.num_joints
    steps = 6
    out = {}

    def run(predict, world: bool) -> dict:
        col = _Collector(hausdorff, part_ranges, stretch)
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
