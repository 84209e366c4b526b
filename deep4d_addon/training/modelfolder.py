"""The model folder training writes: built beside MODEL_DIR under a hidden name, checked, then swapped into
place (``fileio.replace_folder``: the previous model stays until the new one is complete).  With both parts
the new shape part waits in ``MODEL_DIR/.pending-shape`` while the appearance part trains on its latents."""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np

from .. import modelfile as mf
from ..capture import Capture
from ..errors import Deep4DError
from ..fileio import build_dir_beside, read_json, remove_tree, replace_folder, write_json_atomic
from .checkpoint import state_to_cpu
from .config import PENDING_SHAPE
from .export import export_appearance, export_shape


def check_model_dir(model_dir: Path) -> None:
    """MODEL_DIR may be missing, empty or a Deep4D model folder; never anything else (it gets replaced)."""
    if not model_dir.exists():
        return
    if not model_dir.is_dir():
        raise Deep4DError(f"{model_dir}: exists and is not a folder; choose another model folder")
    names = {p.name for p in model_dir.iterdir()}
    if not names or names & {mf.MODEL_JSON, mf.CHECKPOINT, mf.APPEARANCE_CHECKPOINT, PENDING_SHAPE}:
        return
    raise Deep4DError(f"{model_dir}: exists and is not a Deep4D model folder (no {mf.MODEL_JSON}); choose "
                      "another folder, it would be replaced")


def _files(folder: Path) -> dict:
    return {p.name: p.stat().st_size for p in sorted(folder.iterdir())}


def _latents(data, mu_all: np.ndarray) -> dict:
    out = {}
    for k, (name, T) in enumerate(data.sequences):
        o = data.offsets[name]
        out[f"{name}.mu"] = np.ascontiguousarray(mu_all[o:o + T], dtype=np.float32)
        out[f"{name}.root_position"] = data.root_position[k]
        out[f"{name}.root_rotation"] = data.root_rotation[k]
    return out


def write_shape_folder(torch, model_dir: Path, model, manifest: dict, data, mu_all: np.ndarray, checkpoint: dict,
                       pending: bool = False) -> dict:
    """Build the folder beside MODEL_DIR, check the ONNX parts against torch, then swap it into place (or, with
    ``pending``, into MODEL_DIR/.pending-shape, where the appearance training picks it up).  Returns
    {file name: bytes}."""
    build = build_dir_beside(model_dir, "build")
    try:
        export_shape(torch, model, build, data.features[:8])
        np.savez(build / mf.LATENTS, **_latents(data, mu_all))
        torch.save({"format": "deep4d-pose2shape-weights", "config": model.config,
                    "state_dict": state_to_cpu(model.state_dict())}, build / mf.WEIGHTS)
        torch.save(checkpoint, build / mf.CHECKPOINT)
        write_json_atomic(build / mf.MODEL_JSON, manifest)
        files = _files(build)
        if pending:
            model_dir.mkdir(parents=True, exist_ok=True)
            replace_folder(build, model_dir / PENDING_SHAPE)
        else:
            replace_folder(build, model_dir)
    except BaseException:
        remove_tree(build)
        raise
    return files


def write_appearance_part(torch, model_dir: Path, shape_dir: Path, model, section: dict, z_check: np.ndarray) -> dict:
    """The shape part's files + the appearance part, built beside MODEL_DIR and swapped into place.

    The appearance training checkpoint is not kept in the finished folder (a finished appearance training is
    not resumed; ``appearance.pt`` holds the weights), so the old folder's goes with it."""
    build = build_dir_beside(model_dir, "build")
    try:
        manifest = read_json(shape_dir / mf.MODEL_JSON, what="Deep4D model.json")
        for key, name in {**mf.DEFAULT_FILES, **manifest.get("files", {})}.items():
            if key.startswith("appearance"):
                continue
            src = shape_dir / name
            if src.is_file():
                shutil.copy2(src, build / name)
        export_appearance(torch, model, build, z_check)
        torch.save({"format": "deep4d-pose2appearance-weights", "config": model.config,
                    "state_dict": state_to_cpu(model.state_dict())}, build / mf.APPEARANCE_WEIGHTS)
        manifest["parts"] = ["shape", "appearance"]
        manifest["appearance"] = section
        manifest["files"] = {**{k: v for k, v in manifest.get("files", {}).items() if not k.startswith("appearance")},
                             **mf.APPEARANCE_FILES}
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
        mf._hash_file(h, shape_dir / name)
    return h.hexdigest()


def check_shape_source(shape_dir: Path, capture: Capture) -> mf.ModelFolder:
    """The shape part appearance training builds on: present, complete, and trained on this capture."""
    where = shape_dir.parent if shape_dir.name == PENDING_SHAPE else shape_dir
    if not (shape_dir / mf.MODEL_JSON).is_file():
        raise Deep4DError(f"{where}: no trained shape model to build the appearance part on (train with --parts "
                          "shape,appearance, or --parts shape first)")
    model = mf.ModelFolder.open(shape_dir)
    if model.manifest["capture"].get("checksum") != mf.capture_checksum(capture):
        raise Deep4DError(f"{where}: the shape model was trained on another capture (or {capture.root} changed "
                          "since); train both parts on this capture")
    model.check_capture(capture)
    return model
