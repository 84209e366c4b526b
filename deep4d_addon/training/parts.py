"""Which parts to train, in what order, and the hand-over between them (:func:`train`)."""
from __future__ import annotations

import time
from pathlib import Path

from ..model import modelfile as mf
from ..io.capture import Capture
from ..core.errors import Deep4DError
from ..core.fileio import read_json
from . import checkpoint, lock
from .appearance import train_appearance
from .config import APPEARANCE_CHECKPOINT_FORMAT, DEFAULT_APPEARANCE_WIDTHS, PARTS, PENDING_SHAPE, check_widths, \
    import_torch
from .loop import Ranks, emit_stdout
from .modelfolder import check_model_dir, check_model_writable, shape_digest
from .shape import train_shape


def resolve_parts(parts, capture: Capture) -> tuple:
    """``parts`` (None, "shape,appearance", or a list) -> a tuple in training order; the default is both parts
    for a capture with textures, shape alone for a shape-only one."""
    if parts is None or parts == "" or parts == "auto":
        return ("shape", "appearance") if capture.has_textures else ("shape",)
    items = [p.strip() for p in (parts.split(",") if isinstance(parts, str) else parts) if p.strip()]
    bad = [p for p in items if p not in PARTS]
    if bad or not items:
        given = parts if isinstance(parts, str) else ",".join(map(str, parts))
        raise Deep4DError(f"--parts {given}: choose shape, appearance or shape,appearance")
    return tuple(p for p in PARTS if p in items)


def resumable_appearance(model_dir: Path, capture: Capture):
    """The shape folder an unfinished appearance checkpoint in MODEL_DIR builds on, or None."""
    ck = checkpoint.peek(import_torch(), model_dir / mf.APPEARANCE_CHECKPOINT, APPEARANCE_CHECKPOINT_FORMAT)
    if ck is None or ck.get("finished"):
        return None
    shape_dir = model_dir / PENDING_SHAPE if ck.get("shape_source") == "pending" else model_dir
    try:
        if shape_digest(shape_dir) != ck.get("shape_digest"):
            return None
    except OSError:
        return None
    return shape_dir


def _why_no_appearance(model_dir: Path) -> str:
    try:
        finished = "appearance" in read_json(model_dir / mf.MODEL_JSON, kind="model").get("parts", ())
    except Deep4DError:
        finished = False
    if finished:
        return (f"(the appearance part of {model_dir} is finished, and a finished part is not continued: train "
                "--parts appearance without --resume to train it again)")
    return "(train without --resume)"


def train(capture_path, model_dir, *, parts=None, preset: str = "auto", device: str = "auto", resume: bool = False,
          variant: str | None = None, epochs: int | None = None, seed: int = 0, kl_weight: float | None = None,
          threads: int | None = None, emit=None, settings: dict | None = None, appearance_widths: str | None = None,
          appearance_epochs: int | None = None, appearance_settings: dict | None = None,
          texture_cache_mb: int | None = None, split: dict | None = None, keep_checkpoint: bool = False) -> dict:
    """Train the parts of a Deep4D model on a capture and write MODEL_DIR atomically; returns the result dict.

    ``parts``: "shape", "appearance" or both (default: both when the capture has textures).  With both, the
    shape part is trained first and kept in MODEL_DIR/.pending-shape while the appearance part trains on its
    latents; MODEL_DIR is replaced only when both are done.  ``appearance`` alone adds (or replaces) the
    appearance part of the shape model already in MODEL_DIR, through the same atomic replace.  Retraining the
    shape part alone drops an appearance part (it decodes the old shape latents).

    ``split``: how the shape part splits the frames into train / validation / test (``train_shape``).

    The finished MODEL_DIR holds what playback reads; ``keep_checkpoint`` keeps the training files too
    (checkpoint.pt, for a later ``--resume --epochs N``, and the torch weights).  An unfinished training keeps
    its checkpoint whatever this says.

    ``--resume`` continues the part that was interrupted: the appearance part when MODEL_DIR holds an
    unfinished appearance checkpoint whose shape part is still there, else the shape part (as before).

    Before anything is written: MODEL_DIR must be missing, empty or a Deep4D model folder recognised by its
    manifest (``check_model_dir``), not overlapping the capture; no other training may hold its lock
    (``lock.py``; taken here, released on every way out); MODEL_DIR's place must take files.
    """
    import_torch()
    emit = emit or emit_stdout
    capture = Capture.open(capture_path)
    from ..io.importers import check_landmark_count
    check_landmark_count(capture)           # before any file is written (one landmark trained into NaN)
    model_dir = check_model_dir(Path(model_dir).absolute(), [capture.root])
    rank = Ranks().rank
    with lock.held(model_dir, rank):
        if rank == 0:
            check_model_dir(model_dir, [capture.root])       # again, under the lock
            check_model_writable(model_dir)
        return _train(capture, capture_path, model_dir, rank, parts=parts, preset=preset, device=device,
                      resume=resume, variant=variant, epochs=epochs, seed=seed, kl_weight=kl_weight,
                      threads=threads, emit=emit, settings=settings, appearance_widths=appearance_widths,
                      appearance_epochs=appearance_epochs, appearance_settings=appearance_settings,
                      texture_cache_mb=texture_cache_mb, split=split, keep_checkpoint=keep_checkpoint)


def _train(capture, capture_path, model_dir, rank, *, parts, preset, device, resume, variant, epochs, seed,
           kl_weight, threads, emit, settings, appearance_widths, appearance_epochs, appearance_settings,
           texture_cache_mb, split=None, keep_checkpoint=False) -> dict:
    parts = resolve_parts(parts, capture)
    if "appearance" in parts:
        from ..io.textures import check_textures
        check_textures(capture)            # fail before a long shape training, not after it
        check_widths(appearance_widths or DEFAULT_APPEARANCE_WIDTHS)
    t0 = time.monotonic()

    app_resume = resumable_appearance(model_dir, capture) if resume and "appearance" in parts else None
    result = {}
    shape_dir = model_dir
    if "shape" in parts and app_resume is None:
        result = train_shape(capture_path, model_dir, preset=preset, device=device, resume=resume, variant=variant,
                             epochs=epochs, seed=seed, kl_weight=kl_weight, threads=threads, emit=emit,
                             settings=settings, pending="appearance" in parts, split=split,
                             keep_checkpoint=keep_checkpoint)
        if not result:                     # a torchrun worker other than rank 0
            return {}
        if "appearance" in parts:
            shape_dir = model_dir / PENDING_SHAPE
    elif app_resume is not None:
        shape_dir = app_resume
    elif resume:
        raise Deep4DError(f"{model_dir / mf.APPEARANCE_CHECKPOINT}: no unfinished appearance training to resume "
                          + _why_no_appearance(model_dir))
    if "appearance" not in parts:
        result["parts"] = list(parts)
        return result
    if rank != 0:
        return {}
    app = train_appearance(capture, model_dir, shape_dir, resume=app_resume is not None, widths=appearance_widths,
                           preset=preset, epochs=appearance_epochs, seed=seed, device=device, threads=threads,
                           emit=emit, settings=appearance_settings, cache_mb=texture_cache_mb,
                           keep_checkpoint=keep_checkpoint)
    if not result:
        result = {"model_dir": str(model_dir)}
    result.update({"parts": list(parts) if app_resume is None else
                   (["shape", "appearance"] if shape_dir.name == PENDING_SHAPE else ["appearance"]),
                   "appearance": app["summary"], "files": app["files"],
                   "seconds": round(time.monotonic() - t0, 2)})
    return result
