"""The trained-model folder: its manifest, its latent store and the pose input it was trained on.

numpy only (no torch, no onnxruntime, no bpy): Blender reads model folders with this module.

Layout (schema version 1; readers ignore keys they don't know)::

    MODEL_DIR/
      model.json          manifest: {"format": "deep4d-model", "version": 1, "deep4d": "0.1.0", "torch": "2.13.0",
                           "kind": "pose2shape", "variant": "corrective" | "deep4d+" | "paper",
                           "capture": {"path", "checksum" (sha256 of the capture's files), "topology" (sha256 of
                                       the faces), "vertices", "faces", "joints", "joint_names", "parents",
                                       "landmarks", "fps", "sequences": [{"name", "frames", "digest" (sha256
                                       of the sequence's arrays, see checksums.sequence_digests)}]},
                           "latent_dim": 128, "input": {pose input spec and normalisation, see poseinput.PoseInput},
                           "training": {preset, epochs, batch, lr, kl_weight, device, seconds, ...},
                           "metrics": {"train_rmse", "val_rmse", "best_epoch", ...} (metres),
                           "split": {"<sequence>": {"train": [frame indices], "val": [...], "test": [...]}} (sorted,
                                    disjoint; "test" absent in folders trained before issue 12),
                           "protocol": {how the split was made: "kind" (random | block | sequence), "seed",
                                        "val_fraction", "test_fraction", "margin", "held_out", "frames",
                                        "blocks" (block/sequence: [start, stop) per sequence); with
                                        near-duplicate frames also "groups" ([[sequence, frame], ...] each,
                                        kept in one set) and "duplicate_groups" (the summary below); see
                                        protocol.make_split},
                           "split_report": {"near_duplicates": test frames whose nearest training pose is
                                            within "threshold_m", ... (see duplicates.near_duplicates),
                                            "duplicate_groups": {"groups", "frames", "largest", "moved"
                                            {"train", "val", "test"}, "split_across"} (zeros without repeats)},
                           "network": {..., "code_dim": what shape_decoder.onnx takes per frame},
                           "corrective": {only the corrective variant: "base" {"kind": "lbs" | "linear",
                                          "fitted_on", "frames" (lbs: vertices per joint frame), "penalty"
                                          (lbs: vertices per ridge penalty chosen)},
                                          "input_choice" {"velocity_lags", "candidates", "val_rmse"},
                                          "gate" {"scale", "start", "width" (m; width null: no fall-off),
                                                  "chosen_on", "tried": [...], "velocity" (the second gate,
                                                  with velocity features: the same fields and "acts_on":
                                                  "input" | "latent"; absent "acts_on": "latent")}}; its
                                          "input" has "code":
                                          {"kind", "dim", "layout"} (see deep4d_addon.model.shapebase),
                           "files": {the files the folder holds: "encoder": "shape_encoder.onnx",
                                     "decoder": "shape_decoder.onnx", "latents": "latents.npz"
                                     + with an appearance part: "appearance_decoder": "appearance_decoder.onnx"
                                     + only when trained with ``--keep-checkpoint`` (TRAINING_FILES):
                                     "weights": "shape.pt", "checkpoint": "checkpoint.pt",
                                     "appearance_weights": "appearance.pt"; absent: DEFAULT_FILES},
                           "parts": ["shape"] or ["shape", "appearance"] (absent: ["shape"]),
                           "appearance": {Pose2Appearance, only with that part:
                                          "kind": "pose2appearance", "widths": "basis" | "paper",
                                          "arch": "basis" | "conv", "texture_size": S, "lods": [16, 32, ..., S],
                                          "latent": what the decoder takes (the shape part's mu),
                                          "output": the layout below, "network": {...},
                                          "training": {widths, stages, epochs, batch, lr, seconds, ...},
                                          "metrics": {"train_mse", "val_mse", "train_psnr", "val_psnr", ...},
                                          "textures": {"digest", "frames"}}}
      shape_encoder.onnx  raw pose features (N, D) float32 -> "mu" (N, 128), "logvar" (N, 128)
      shape_decoder.onnx  "latent" (N, C) float32 -> "vertices" (N, V, 3), root-relative (see below); C is the
                          code width: 128 (the latent), or for the ``corrective`` variant 128 + the pose code
                          (``input.code.dim``: what the base needs, see ``deep4d_addon.model.shapebase``)
      latents.npz         per sequence: "<seq>.mu" (T, 128) float32, "<seq>.root_position" (T, 3) float32,
                          "<seq>.root_rotation" (T, 4) float32 (w, x, y, z); corrective models also
                          "<seq>.pose_code" (T, P) float32.  ``ModelFolder.latents`` gives the code the
                          decoder takes ([mu | pose_code]), ``ModelFolder.mu`` the latent alone
      shape.pt            final torch weights (tensors and plain containers only; torch.load(weights_only=True))
      checkpoint.pt       training state for ``train --resume``
                          "<seq>.root_rotation" (T, 4) float32 (w, x, y, z)
      appearance_decoder.onnx   (appearance part) "latent" (N, 128) float32 -> one output per level of detail,
                          "lod_<s>" (N, s, s, 4) float32 for s = 16, 32, ..., texture size: RGBA, rows from the
                          BOTTOM row to the top (Blender's Image.pixels order), RGB = 8-bit sRGB value / 255
                          clipped to [0, 1], alpha 1
    training files, none of which playback reads:
      checkpoint.pt       the shape part's training state for ``train --resume``: there while a training is
                          unfinished (cancelled, interrupted); a finished training removes it unless
                          ``train --keep-checkpoint`` (then ``--resume --epochs N`` trains on from it)
      shape.pt            final torch weights (tensors and plain containers only; torch.load(weights_only=True)),
                          kept with ``--keep-checkpoint`` only
      appearance.pt       the appearance part's torch weights, likewise
      appearance_checkpoint.pt  only while an appearance training is unfinished (``train --resume``); a
                          finished appearance part is not resumed, so it goes even with ``--keep-checkpoint``

What playback, ``eval`` and ``train --parts appearance`` on an existing model read: model.json, the ONNX
files and latents.npz (the appearance part trains on the latents and checks the decoder and latents it
builds on), never a .pt file.  ``--parts appearance`` leaves the shape part's files as it finds them.

An unfinished folder (a first training cancelled or interrupted before it wrote its model) holds
``training.json`` ({"format": "deep4d-training", "version": 1, ...}) instead of model.json, beside
checkpoint.pt: what marks it as a Deep4D folder that ``train --resume`` continues and ``train`` may replace.

Root frame: the decoder outputs vertices in the root frame of the frame; world vertices are
``R(root_rotation) @ v + root_position`` (:func:`deep4d_addon.model.decoding.to_world`).  For a skeleton the root
position is the root joint's and the rotation is the heading (a rotation about Z) of the pelvis, taken from
the vector between the thigh joints where those are found by name, else from the twist about Z of the root
joint's world rotation, else none.  For a landmark capture the root is the landmarks' centroid, with no
rotation.

The ``files`` entries name files inside the model folder only (no absolute path, no ``..``), and no file of
the folder may resolve, links followed, outside it (:func:`fileio.manifest_member`).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core import checks
from ..core.errors import Deep4DError
from ..core.fileio import inside_folder, manifest_member, read_json
from .checksums import topology_digest
from .poseinput import PoseInput

FORMAT = "deep4d-model"
VERSION = 1
MODEL_JSON = "model.json"
ENCODER_ONNX = "shape_encoder.onnx"
DECODER_ONNX = "shape_decoder.onnx"
LATENTS = "latents.npz"
WEIGHTS = "shape.pt"
CHECKPOINT = "checkpoint.pt"
PLAYBACK_FILES = {"encoder": ENCODER_ONNX, "decoder": DECODER_ONNX, "latents": LATENTS}
# The shape part's training files: written only with ``train --keep-checkpoint`` (and while unfinished).
TRAINING_FILES = {"weights": WEIGHTS, "checkpoint": CHECKPOINT}
# What a manifest without ``files`` (folders from before it) holds.
DEFAULT_FILES = {**PLAYBACK_FILES, **TRAINING_FILES}
APPEARANCE_ONNX = "appearance_decoder.onnx"
APPEARANCE_WEIGHTS = "appearance.pt"
APPEARANCE_CHECKPOINT = "appearance_checkpoint.pt"
APPEARANCE_SPACE = "appearance_space.npz"
APPEARANCE_FILES = {"appearance_decoder": APPEARANCE_ONNX, "appearance_weights": APPEARANCE_WEIGHTS,
                    "appearance_space": APPEARANCE_SPACE}
# An unfinished model folder (a first training cancelled or interrupted before its model was written) holds
# this manifest instead of model.json: it marks the folder as Deep4D's, so ``train --resume`` may continue in it
# and a later training may replace it.  A finished training replaces the whole folder, manifest included.
TRAINING_JSON = "training.json"
TRAINING_FORMAT = "deep4d-training"


class ModelFolder:
    """A trained model folder opened for reading (validated).  Use :meth:`open`."""

    def __init__(self, path: Path, manifest: dict):
        self.path = Path(path)
        self.manifest = manifest
        self.files = {**DEFAULT_FILES, **manifest.get("files", {})}
        self._latents = None
        self._real_path = os.path.realpath(self.path)

    @classmethod
    def open(cls, path) -> "ModelFolder":
        path = Path(path)
        mpath = path / MODEL_JSON
        if not path.is_dir():
            raise Deep4DError(f"{path}: model folder not found")
        if not mpath.is_file():
            hint = " (training was interrupted: run train --resume)" if (path / CHECKPOINT).is_file() else ""
            raise Deep4DError(f"{path}: not a Deep4D model (no {MODEL_JSON}){hint}")
        inside_folder(mpath, path, "model")
        manifest = read_json(mpath, what="Deep4D model manifest", kind="model")
        _check_manifest(manifest, mpath)
        folder = cls(path, manifest)
        for key in folder.files:                 # every entry, used now or not, names a file inside the folder
            folder.file(key)
        for key in ("encoder", "decoder", "latents") + (("appearance_decoder",) if folder.has_appearance else ()):
            p = folder.file(key)
            if not p.is_file():
                raise Deep4DError(f"{p}: missing (the model folder is incomplete; train it again)")
        folder._load_latents()
        return folder

    # -- manifest fields ------------------------------------------------------------------------------
    def file(self, key: str) -> Path:
        """The file of manifest entry ``files.<key>``, refused where it is not inside the model folder."""
        return manifest_member(self.path, self.files[key], manifest=self.path / MODEL_JSON, field=f"files.{key}",
                               kind="model", real_folder=self._real_path)

    @property
    def variant(self) -> str:
        return self.manifest.get("variant", "")

    @property
    def latent_dim(self) -> int:
        return int(self.manifest["latent_dim"])

    @property
    def code_dim(self) -> int:
        """Width of what shape_decoder.onnx takes per frame: the latent, then the pose code (corrective)."""
        return self.latent_dim + self.pose_input.code_dim

    @property
    def num_vertices(self) -> int:
        return int(self.manifest["capture"]["vertices"])

    @property
    def split(self) -> dict:
        return self.manifest["split"]

    @property
    def sequence_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["capture"]["sequences"]]

    @property
    def pose_input(self) -> PoseInput:
        return PoseInput(self.manifest["input"])

    @property
    def metrics(self) -> dict:
        return self.manifest.get("metrics", {})

    @property
    def parts(self) -> list[str]:
        return list(self.manifest.get("parts", ["shape"]))

    @property
    def has_appearance(self) -> bool:
        return "appearance" in self.manifest

    @property
    def appearance(self) -> dict:
        """The manifest's appearance section; Deep4DError naming the folder when the model has none."""
        if not self.has_appearance:
            raise Deep4DError(f"{self.path}: the model has no appearance part (train it with --parts appearance)")
        return self.manifest["appearance"]

    @property
    def texture_size(self) -> int:
        return int(self.appearance["texture_size"])

    @property
    def lods(self) -> list[int]:
        return [int(s) for s in self.appearance["lods"]]

    # -- latents ----------------------------------------------------------------------------------------
    def _load_latents(self) -> None:
        p = self.file("latents")
        try:
            with np.load(p, allow_pickle=False) as z:
                data = {k: np.asarray(z[k]) for k in z.files}
        except (OSError, ValueError, EOFError) as e:
            raise Deep4DError(f"{p}: unreadable ({e})") from None
        L, P = self.latent_dim, self.pose_input.code_dim
        for s in self.manifest["capture"]["sequences"]:
            name, T = s["name"], int(s["frames"])
            for key, shape in ((f"{name}.mu", (T, L)), (f"{name}.root_position", (T, 3)),
                               (f"{name}.root_rotation", (T, 4))) + (((f"{name}.pose_code", (T, P)),) if P else ()):
                if key not in data:
                    raise Deep4DError(f"{p}: array {key!r} missing")
                a = data[key]
                if a.shape != shape or a.dtype != np.float32:
                    raise Deep4DError(f"{p}: {key!r} has shape {a.shape} {a.dtype}, expected {shape} float32")
                if not np.isfinite(a).all():
                    raise Deep4DError(f"{p}: {key!r} holds NaN or infinite values")
        self._latents = data

    def latents(self, sequence: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(code (T, C), root_position (T, 3), root_rotation (T, 4 w,x,y,z)) of a captured sequence: the code
        is what shape_decoder.onnx takes (``code_dim``): mu, followed by the pose code for corrective models."""
        d = self._latents
        mu = self.mu(sequence)
        if self.pose_input.code_dim:
            key = f"{sequence}.code"
            if key not in d:
                d[key] = np.ascontiguousarray(np.concatenate([mu, d[f"{sequence}.pose_code"]], axis=1))
            mu = d[key]
        return mu, d[f"{sequence}.root_position"], d[f"{sequence}.root_rotation"]

    def mu(self, sequence: str) -> np.ndarray:
        """(T, 128) the latent of each frame of a captured sequence (what the appearance decoder takes)."""
        if f"{sequence}.mu" not in self._latents:
            raise Deep4DError(f"{self.file('latents')}: no sequence named {sequence!r} (has "
                              f"{', '.join(self.sequence_names)})")
        return self._latents[f"{sequence}.mu"]

    # -- compatibility ----------------------------------------------------------------------------------
    def check_capture(self, capture) -> None:
        """Raise a Deep4DError naming the difference when ``capture`` is not the character trained on: other
        vertices, triangles, skeleton (joint names, and the hierarchy where model.json records ``parents``) or
        landmarks.  The same character with other frames passes (``eval`` reports those frames as unseen, see
        ``deep4d_addon.evaluation.matching.capture_match``)."""
        c = self.manifest["capture"]
        where = f"{capture.root}"
        V = capture.num_vertices
        if V != int(c["vertices"]):
            raise Deep4DError(f"{where}: model trained on {int(c['vertices']):,} vertices, capture has {V:,}")
        if len(capture.faces) != int(c["faces"]) or topology_digest(capture.faces) != c.get("topology"):
            raise Deep4DError(f"{where}: the capture's triangles differ from the model's ({int(c['faces']):,} "
                              f"faces trained on, capture has {len(capture.faces):,} or a different face list)")
        if capture.num_joints != int(c["joints"]) or list(capture.joint_names) != list(c["joint_names"]):
            raise Deep4DError(f"{where}: model trained on {int(c['joints'])} joints "
                              f"({', '.join(c['joint_names'][:4])}, ...), capture has {capture.num_joints} "
                              f"({', '.join(capture.joint_names[:4])}, ...)")
        parents = c.get("parents")
        if parents is not None and [int(p) for p in parents] != list(capture.parents):
            raise Deep4DError(f"{where}: the capture's skeleton differs from the model's (the same joint names, "
                              "another hierarchy of parents)")
        if (c.get("landmarks") or None) != (capture.meta.get("landmarks") or None):
            raise Deep4DError(f"{where}: the capture's landmark vertices differ from the model's")


def _check_manifest(m, path) -> None:
    checks.check_format(m, path, format=FORMAT, version=VERSION, what="model", newer_where=path.name)
    for key in ("latent_dim", "capture", "input", "split"):
        if key not in m:
            raise Deep4DError(f"{path}: field {key!r} missing")
    c = m["capture"]
    for key in ("vertices", "faces", "joints", "joint_names", "sequences"):
        if not isinstance(c, dict) or key not in c:
            raise Deep4DError(f"{path}: field 'capture.{key}' missing")
    if not isinstance(m["latent_dim"], int) or m["latent_dim"] < 1:
        raise Deep4DError(f"{path}: field 'latent_dim' must be a positive integer")
    inp = m["input"]
    if not isinstance(inp, dict) or "root" not in inp or "joints" not in inp:
        raise Deep4DError(f"{path}: field 'input' must describe the pose input (root, joints)")
    if not isinstance(m["split"], dict):
        raise Deep4DError(f"{path}: field 'split' must map sequences to train/val frame lists")
    _check_split(m, path)
    if not isinstance(m.get("files", {}), dict):
        raise Deep4DError(f"{path}: field 'files' must map each part to a file name in the model folder")
    if "appearance" in m:
        a = m["appearance"]
        if not isinstance(a, dict) or not isinstance(a.get("texture_size"), int) or a["texture_size"] < 1:
            raise Deep4DError(f"{path}: field 'appearance.texture_size' must be a positive integer")
        lods = a.get("lods")
        if not isinstance(lods, list) or not lods or not all(isinstance(v, int) and v > 0 for v in lods):
            raise Deep4DError(f"{path}: field 'appearance.lods' must list the levels of detail (sizes)")
        if "appearance_decoder" not in m.get("files", {}):
            raise Deep4DError(f"{path}: field 'files.appearance_decoder' missing")


def _check_split(m, path) -> None:
    """Each sequence's train and val lists hold frame indices inside the sequence (both sides checked)."""
    frames = {s.get("name"): s.get("frames") for s in m["capture"]["sequences"] if isinstance(s, dict)} \
        if isinstance(m["capture"]["sequences"], list) else {}
    for name, sp in m["split"].items():
        if not isinstance(sp, dict):
            raise Deep4DError(f"{path}: field 'split.{name}' must hold 'train' and 'val' frame lists")
        count = frames.get(name)
        count = count if isinstance(count, int) and not isinstance(count, bool) else None
        for key in ("train", "val", "test"):
            idx = sp.get(key, [])
            if not isinstance(idx, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in idx):
                raise Deep4DError(f"{path}: field 'split.{name}.{key}' must list frame indices")
            checks.check_index_range(np.asarray(idx, dtype=object), count, f"{path}",
                                     item=f"field 'split.{name}.{key}' entry", target="frame")


def model_summary(model_dir) -> dict:
    """What ``python -m deep4d_addon inspect MODEL_DIR`` prints: the model folder (opened and checked as
    playback opens it) in brief, with its ``input``."""
    from ..io.describe import model_input
    model = ModelFolder.open(model_dir)
    m = model.manifest
    trained_on = m["capture"]
    out = {"path": str(model.path), "format": FORMAT, "version": int(m.get("version", 1)),
           "kind": m.get("kind", "pose2shape"), "variant": model.variant, "parts": model.parts,
           "latent_dim": model.latent_dim, "vertices": model.num_vertices,
           "faces": int(trained_on.get("faces", 0)), "trained_on": trained_on.get("path"),
           "sequences": [{"name": q.get("name"), "frames": q.get("frames")} for q in trained_on["sequences"]],
           "split": (m.get("protocol") or {}).get("kind", "random"),
           "metrics": {k: v for k, v in model.metrics.items() if k.endswith("_rmse") or k == "best_epoch"},
           "input": model_input(m)}
    if model.has_appearance:
        out["texture_size"] = model.texture_size
    return out
