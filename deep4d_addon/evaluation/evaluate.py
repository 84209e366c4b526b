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
rounded to 8 bits as Blender stores it (:func:`deep4d_addon.io.textures.to_rgb8`) and compared with the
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

import time

import numpy as np

from ..core import finite
from ..geometry import surface
from ..io.capture import Capture
from ..model.decoding import ShapeDecoder, ShapeEncoder, to_world
from ..core.errors import Deep4DError
from ..core.fileio import first_nonfinite_field
from ..model.modelfile import MODEL_JSON, ModelFolder
from .baselines import baseline_figures
from .matching import capture_match, capture_parts, frame_groups
from .sequences import CHUNK, Collector, check_output, sequence_inputs
from .textures import texture_figures
from .trainingset import POSE_DISTANCE, TrainingSet, pose_distance, split_report, stretch_reference, training_set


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
        raise Deep4DError(f"{model.path / MODEL_JSON}: field 'input.std' holds "
                          f"{float(pose.std[np.argmin(pose.std > 0)]):g}; every value must be positive")
    groups = frame_groups(model, capture, match)
    parts, part_info, part_problem = capture_parts(capture)
    V = capture.num_vertices

    per_seq = {}
    latent_diff = 0.0
    for s in capture.sequences:
        inputs = sequence_inputs(capture, s.name, pose)
        finite.check_features(inputs.features, capture, s.name, pose.fps)
        code, pos, rot = encoder.encode_motion(inputs.joints, inputs.rotations)
        check_output(code, encoder.path, s.name)
        if match["sequences"][s.name]["evaluated_as"] == "split":
            baked, _, _ = model.latents(s.name)
            if baked.shape == code.shape:
                latent_diff = max(latent_diff, float(np.abs(baked - code).max()))
        per_seq[s.name] = inputs._replace(code=code, root_pos=pos, root_rot=rot)
    train_set = training_set(model, capture, match, per_seq, pose)
    stretch = stretch_reference(capture, train_set)
    ours = Collector(hausdorff, parts, stretch)
    truth_stretch = Collector(False, None, stretch)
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
                check_output(local, decoder.path, s.name, sel)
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
    result["training_set"] = train_set.summary() if isinstance(train_set, TrainingSet) else {"skipped": train_set}
    result["split_report"] = split_report(capture, groups, per_seq, pose, train_set)
    dup_groups = (model.manifest.get("split_report") or {}).get("duplicate_groups")
    if isinstance(dup_groups, dict):     # the near-duplicate groups the split kept whole (protocol.make_split)
        result["split_report"]["duplicate_groups"] = dup_groups
    result["pose_distance"] = pose_distance(capture, groups, per_seq, pose, train_set)
    if baselines:
        result["baselines"] = baseline_figures(capture, groups, per_seq, hausdorff, (parts, part_info), pose,
                                               progress, train_set, stretch)
    if textures and model.has_appearance and capture.has_textures:
        texture_figures(result, model, capture, groups, per_seq, baselines, progress, train_set)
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
