"""The model folder training writes: built beside MODEL_DIR under a hidden name, checked, then swapped into
place (``fileio.replace_folder``: the previous model stays until the new one is complete).  With both parts
the new shape part waits in ``MODEL_DIR/.pending-shape`` while the appearance part trains on its latents.

MODEL_DIR is recognised by its manifest only (``model.json``, or ``training.json`` while a first training is
unfinished; :func:`check_model_dir`), and it must be writable before training starts
(:func:`check_model_writable`).  A write that fails while the folder is built (disk full, read-only, ...) is
one Deep4DError naming MODEL_DIR and the reason; the previous model (if any) stays as it was.
"""
from __future__ import annotations

import contextlib
import hashlib
import shutil
from pathlib import Path

import numpy as np

from ..model import checksums
from ..model import modelfile as mf
from ..io.capture import Capture
from ..core.errors import Deep4DError
from ..core.fileio import (
    WriteError, _reason, build_dir_beside, check_output_folder, check_writable, read_json, remove_tree,
    replace_folder, write_json_atomic,
)
from .checkpoint import mark_training, state_to_cpu, write_torch
from .config import PENDING_SHAPE
from .export import encoded_latents, export_appearance, export_shape

MODEL_KINDS = frozenset({mf.FORMAT, mf.TRAINING_FORMAT})


def check_model_dir(model_dir: Path, inputs=()) -> Path:
    """MODEL_DIR may be missing, empty, a Deep4D model folder (``model.json``) or an unfinished one
    (``training.json``), recognised by that manifest only; never anything else (it gets replaced), and never
    overlapping ``inputs`` (the capture).  The rule of ``fileio.check_output_folder``; returns the real path."""
    return check_output_folder(model_dir, inputs, overwrite=True, kinds=MODEL_KINDS)


def check_model_writable(model_dir: Path) -> None:
    """Before training: MODEL_DIR, where checkpoints go, takes files (its parent does: the training lock is
    there).  A read-only or full place fails now, not after the first epochs."""
    if model_dir.is_dir():
        try:
            check_writable(model_dir)
        except WriteError as e:
            raise WriteError(f"{model_dir}: cannot write here ({e.reason}); choose a model folder in a place you "
                             "can write to", model_dir, e.reason) from None


@contextlib.contextmanager
def _writing(model_dir: Path):
    """Every failed write while the model folder is built or swapped in: one Deep4DError naming MODEL_DIR."""
    try:
        yield
    except (WriteError, OSError) as e:
        reason = e.reason if isinstance(e, WriteError) else _reason(e)
        raise Deep4DError(f"{model_dir}: cannot write the model folder ({reason}); the previous model, if any, "
                          "is unchanged") from None


def _save_torch(torch, obj, path: Path) -> None:
    with open(path, "wb") as f:
        write_torch(torch, obj, f)


def _files(folder: Path) -> dict:
    return {p.name: p.stat().st_size for p in sorted(folder.iterdir())}


def _latents(data, mu_all: np.ndarray) -> dict:
    out = {}
    for k, (name, T) in enumerate(data.sequences):
        o = data.offsets[name]
        out[f"{name}.mu"] = np.ascontiguousarray(mu_all[o:o + T], dtype=np.float32)
        if data.codes is not None:      # a corrective model's pose codes: the rest of what its decoder takes
            out[f"{name}.pose_code"] = np.ascontiguousarray(data.codes[o:o + T], dtype=np.float32)
        out[f"{name}.root_position"] = data.root_position[k]
        out[f"{name}.root_rotation"] = data.root_rotation[k]
    return out


def write_shape_folder(torch, model_dir: Path, model, manifest: dict, data, mu_all: np.ndarray, checkpoint: dict,
                       pending: bool = False, keep_checkpoint: bool = False) -> dict:
    """Build the folder beside MODEL_DIR, check the ONNX parts against torch, then swap it into place (or, with
    ``pending``, into MODEL_DIR/.pending-shape, where the appearance training picks it up).  Returns
    {file name: bytes}.

    The training files (shape.pt, checkpoint.pt) go in with ``keep_checkpoint`` only, and always into the
    pending folder (the run that finishes the appearance part decides, :func:`write_appearance_part`).  The
    checkpoints written while training are in the folder this one replaces, so they go with it."""
    training_files = pending or keep_checkpoint
    manifest = {**manifest, "files": {**mf.PLAYBACK_FILES, **(mf.TRAINING_FILES if training_files else {})}}
    with _writing(model_dir):
        build = build_dir_beside(model_dir, "build")
        try:
            export_shape(torch, model, build, data.features[:8], None if data.codes is None else data.codes[:8])
            mu_all = encoded_latents(build / mf.ENCODER_ONNX, data.features, mu_all)
            np.savez_compressed(build / mf.LATENTS, **_latents(data, mu_all))      # np.load reads either
            if training_files:
                _save_torch(torch, {"format": "deep4d-pose2shape-weights", "config": model.config,
                                    "state_dict": state_to_cpu(model.state_dict())}, build / mf.WEIGHTS)
                _save_torch(torch, checkpoint, build / mf.CHECKPOINT)
            write_json_atomic(build / mf.MODEL_JSON, manifest)
            files = _files(build)
            if pending:
                mark_training(model_dir)
                replace_folder(build, model_dir / PENDING_SHAPE)
            else:
                replace_folder(build, model_dir)
        except BaseException:
            remove_tree(build)
            raise
    return files


def write_appearance_part(torch, model_dir: Path, shape_dir: Path, model, section: dict, z_check: np.ndarray,
                          keep_checkpoint: bool = False, space: dict | None = None) -> dict:
    """The shape part's files + the appearance part, built beside MODEL_DIR and swapped into place.

    The appearance training checkpoint is not kept in the finished folder (a finished appearance training is
    not resumed), so the old folder's goes with it; ``appearance.pt`` is written with ``keep_checkpoint`` only.
    The shape part's training files come along when its training was this run's (the pending folder) and
    ``keep_checkpoint``, or when they were already in MODEL_DIR (``--parts appearance`` leaves them alone)."""
    manifest = read_json(shape_dir / mf.MODEL_JSON, what="Deep4D model.json", kind="model")
    with _writing(model_dir):
        return _write_appearance_part(torch, model_dir, shape_dir, model, section, z_check, manifest,
                                      keep_checkpoint, space)


def _write_appearance_part(torch, model_dir, shape_dir, model, section, z_check, manifest, keep, space) -> dict:
    build = build_dir_beside(model_dir, "build")
    try:
        files = {}
        for key, name in {**mf.DEFAULT_FILES, **manifest.get("files", {})}.items():
            if key.startswith("appearance"):
                continue
            if key in mf.TRAINING_FILES and shape_dir.name == PENDING_SHAPE and not keep:
                continue
            src = shape_dir / name
            if src.is_file():
                shutil.copy2(src, build / name)
                files[key] = name
        export_appearance(torch, model, build, z_check)
        files["appearance_decoder"] = mf.APPEARANCE_ONNX
        if space is not None:         # the captured frames' poses and latents, for poses far from them
            with open(build / mf.APPEARANCE_SPACE, "wb") as f:
                np.savez_compressed(f, **space)
            files["appearance_space"] = mf.APPEARANCE_SPACE
        if keep:
            _save_torch(torch, {"format": "deep4d-pose2appearance-weights", "config": model.config,
                                "state_dict": state_to_cpu(model.state_dict())}, build / mf.APPEARANCE_WEIGHTS)
            files["appearance_weights"] = mf.APPEARANCE_WEIGHTS
        manifest["parts"] = ["shape", "appearance"]
        manifest["appearance"] = section
        manifest["files"] = files
        write_json_atomic(build / mf.MODEL_JSON, manifest)
        files = _files(build)
        replace_folder(build, model_dir)
    except BaseException:
        remove_tree(build)
        raise
    return files


def shape_digest(shape_dir: Path) -> str:
    """What an appearance part depends on in its shape part: the decoder and the latents."""
    h = hashlib.sha256()
    for name in (mf.DECODER_ONNX, mf.LATENTS):
        checksums._hash_file(h, shape_dir / name)
    return h.hexdigest()


def check_shape_source(shape_dir: Path, capture: Capture) -> mf.ModelFolder:
    """The shape part appearance training builds on: present, complete, and trained on this capture."""
    where = shape_dir.parent if shape_dir.name == PENDING_SHAPE else shape_dir
    if not (shape_dir / mf.MODEL_JSON).is_file():
        raise Deep4DError(f"{where}: no trained shape model to build the appearance part on (train with --parts "
                          "shape,appearance, or --parts shape first)")
    model = mf.ModelFolder.open(shape_dir)
    if model.manifest["capture"].get("checksum") != checksums.capture_checksum(capture):
        raise Deep4DError(f"{where}: the shape model was trained on another capture (or {capture.root} changed "
                          "since); train both parts on this capture")
    model.check_capture(capture)
    return model
