"""Training checkpoints, the same for both parts: written atomically, read back with every check.

A checkpoint is a dict saved by ``torch.save``: the part's header (``format``, ``version``, ``deep4d``, what the
part needs to rebuild its model and data, the capture checksum it was trained on) followed by the loop's
state (:func:`loop_state`: epoch, weights, optimiser, scheduler, best weights so far, random states, ...).
Formats: ``deep4d-train-checkpoint`` (``MODEL_DIR/checkpoint.pt``, the shape part) and
``deep4d-appearance-checkpoint`` (``MODEL_DIR/appearance_checkpoint.pt``).

A checkpoint lives while its training is unfinished (cancelled, interrupted, failed): a finished training
replaces MODEL_DIR with a folder that holds only what playback reads, the checkpoints going with the old
folder, unless ``train --keep-checkpoint`` (the shape part's checkpoint.pt then stays, for ``--resume
--epochs N``; a finished appearance part is never resumed).
"""
from __future__ import annotations

import time
from pathlib import Path

from .. import __version__
from ..model import modelfile as mf
from ..core.errors import Deep4DError
from ..core.fileio import WriteError, _reason, atomic_open, deep4d_folder_kind, write_json_atomic

VERSION = 1


def write_torch(torch, obj, f) -> None:
    """``torch.save(obj, f)`` into an open file; a failed write is the OSError it is (torch wraps the file's
    OSError in a RuntimeError, "unexpected pos ..."), so the caller names the file and the reason."""
    try:
        torch.save(obj, f)
    except RuntimeError as e:
        if isinstance(e.__context__, OSError):
            raise e.__context__ from None
        raise


def mark_training(folder: Path) -> None:
    """Before training writes its first file into MODEL_DIR (a checkpoint, the pending shape part): a folder
    without a Deep4D model manifest gets ``training.json``, which marks it as a Deep4D training in progress
    (what lets ``train --resume`` continue there, and a later training replace it; see
    ``fileio.check_output_folder``).  A finished training replaces the whole folder, this file with it."""
    folder = Path(folder)
    if deep4d_folder_kind(folder) in (mf.FORMAT, mf.TRAINING_FORMAT):
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise WriteError(f"{folder}: cannot write ({_reason(e)})", folder, _reason(e)) from None
    write_json_atomic(folder / mf.TRAINING_JSON, {
        "format": mf.TRAINING_FORMAT, "version": VERSION, "deep4d": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "about": "a Deep4D model folder whose first training has not finished: 'train CAPTURE THIS_FOLDER "
                 "--resume' continues it; a finished training replaces this folder with the model"})


def save(torch, obj: dict, path: Path) -> None:
    """``torch.save`` through a temporary file and a rename (a reader never sees half a checkpoint), into a
    folder marked as Deep4D's (:func:`mark_training`).  A failed write raises a WriteError naming ``path``."""
    path = Path(path)
    mark_training(path.parent)
    with atomic_open(path, "wb") as f:
        write_torch(torch, obj, f)


def _read(torch, path: Path):
    import pickle
    import re
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's own text advises loading the file unsafely: say in our words what is wrong with it.
        text = str(e)
        found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
        if found:
            raise Deep4DError(f"{path}: refused: the file holds Python objects ({found.group(1)}), not only tensors "
                              "and plain values; Deep4D never loads code from a checkpoint (train without --resume)") \
                from None
        detail = re.search(r"WeightsUnpickler error:\s*(.+?)\s*(?:\n\s*\n|Check the documentation|$)", text, re.S)
        reason = " ".join(detail.group(1).split())[:160] if detail else (text.splitlines() or ["not a pickle"])[0][:160]
        raise Deep4DError(f"{path}: unreadable checkpoint (not a PyTorch checkpoint: {reason})") from None
    except Exception as e:
        raise Deep4DError(f"{path}: unreadable checkpoint ({(str(e).splitlines() or [type(e).__name__])[0][:160]})") \
            from None


def load(torch, path: Path, fmt: str, *, what: str, capture_root, checksum: str, digests: dict | None = None,
         expect: dict | None = None) -> dict:
    """The checkpoint at ``path`` to resume from, refused (a Deep4DError naming the file) when it is missing,
    unreadable, of another format or version, trained on another capture (``checksum`` and each of
    ``digests``: {key: value} that must match), or when one of ``expect`` ({key: value}, None = any) differs.
    ``what`` names the kind in the message ("training checkpoint")."""
    path = Path(path)
    if not path.is_file():
        raise Deep4DError(f"{path}: no checkpoint to resume from" + _why_none(path.parent))
    ckpt = _read(torch, path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise Deep4DError(f"{path}: not a Deep4D {what}")
    if ckpt.get("version") != VERSION:
        raise Deep4DError(f"{path}: a {what} of version {ckpt.get('version')!r}; this Deep4D reads version "
                          f"{VERSION} (train without --resume)")
    if ckpt.get("capture_checksum") != checksum or any(ckpt.get(k) != v for k, v in (digests or {}).items()):
        raise Deep4DError(f"{path}: the checkpoint was trained on a different capture (or {capture_root} "
                          "changed since); train without --resume")
    for key, value in (expect or {}).items():
        if value is not None and value != ckpt.get(key):
            raise Deep4DError(f"{path}: the checkpoint is of the {ckpt.get(key)!r} {key}, not {value!r}")
    return ckpt


def _why_none(folder: Path) -> str:
    """What to do when ``--resume`` finds no checkpoint in ``folder``."""
    if deep4d_folder_kind(folder) == mf.FORMAT:
        return (f": the training of the model in {folder} finished, and a finished training removes its checkpoint "
                "unless trained with --keep-checkpoint; train without --resume to train it again from the start "
                "(with --keep-checkpoint to be able to continue it later with --resume --epochs N)")
    return " (train without --resume)"


def peek(torch, path: Path, fmt: str):
    """The checkpoint at ``path`` if it is a readable one of format ``fmt``, else None (never raises)."""
    if not Path(path).is_file():
        return None
    try:
        ckpt = _read(torch, path)
    except Deep4DError:
        return None
    return ckpt if isinstance(ckpt, dict) and ckpt.get("format") == fmt else None


def state_to_cpu(sd: dict) -> dict:
    return {k: v.detach().to("cpu").clone() for k, v in sd.items()}


def loop_state(torch, *, epoch, model, opt, sched, gen, best_state, best_val, best_epoch, bad_epochs, history,
               stopped, elapsed_s) -> dict:
    """The training loop's part of a checkpoint (the same for both parts)."""
    return {"epoch": epoch, "model": state_to_cpu(model.state_dict()), "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict() if sched is not None else None, "best_state": best_state,
            "best_val": best_val, "best_epoch": best_epoch, "bad_epochs": bad_epochs, "history": history,
            "generator": gen.get_state(), "rng": torch.get_rng_state(), "stopped": stopped, "elapsed_s": elapsed_s}
