"""Training out of Blender's process: ``python -m deep4d_addon train CAPTURE MODEL_DIR [--parts …]``.

Parts: ``shape`` (Pose2Shape, ``shape.py``) and ``appearance`` (Pose2Appearance, ``appearance.py``, trained on
the shape part's latents); the default is both when the capture has textures, shape alone otherwise.  Every
JSON line carries ``"part": "shape"`` or ``"part": "appearance"``; ``epoch``/``epochs`` count the current
part's training.  With both parts MODEL_DIR is replaced once, when both are done (see :func:`train`).

The package
-----------
* ``loop.py`` - the one training loop both parts run: cancel (signals or a message), checkpoints (periodic
  and on cancel), resume, the best epoch, early stopping, the ``start``/``epoch``/``checkpoint``/``stopped``/
  ``cancelled`` lines, torchrun's collectives.  A part supplies only its step, its validation figure, its
  fields of those lines and its checkpoint header.
* ``checkpoint.py`` - checkpoints written atomically, read back with every check (missing, unreadable, other
  format or version, other capture or textures, other variant or widths).
* ``config.py`` - presets, variant settings, appearance widths/budgets and growth schedule, device (``--device
  cuda`` without CUDA is refused) and threads.
* ``shape.py``, ``appearance.py`` - each part's data, model, step, validation and model-folder content; the
  shape part's jobs beside it: ``shapedata.py`` (the frames, the split and its report, a corrective model's
  base), ``shapenet.py`` (the network's start: PCA, ridge start), ``gates.py`` (a corrective model's gates,
  chosen on validation) and ``shapemanifest.py`` (its figures, model.json and model folder).
* ``export.py`` - ONNX export of both parts, checked against torch; ``modelfolder.py`` - the model folder built
  beside MODEL_DIR and swapped into place, the pending shape folder, which folders may be MODEL_DIR;
  ``lock.py`` - one training at a time per model folder; ``parts.py`` - :func:`train`.

torch is imported lazily here (and in ``deep4d_addon.training.networks``) only; an interpreter without it gets a
Deep4DError telling the user to choose a training Python in the add-on preferences.

What it does
------------
1. Opens the capture; splits the frames of EACH sequence at random (seeded) into ~80 % training and ~20 %
   validation frames (``model.json: split``).
2. Builds the pose input (:class:`deep4d_addon.model.poseinput.PoseInput`): joints relative to the root frame
   (root position and heading removed; landmarks: centroid), plus joint velocities for ``deep4d+``;
   normalisation (mean/std over the training frames) is baked into the encoder and kept in model.json.
3. ``deep4d+``: PCA of the training meshes in the root frame (mean + K components) becomes the decoder's
   fixed last layer; training then runs on the K coefficients (exactly the vertex error, see models/).
   The network starts at the ridge regression from the pose input (factored through the latent code by
   the linear skip paths of encoder and decoder, see :func:`linear_init`), so it only learns what is not
   linear in the pose.
   ``corrective`` (the default): first a base is fitted on the training frames (``deep4d_addon.model.shapebase``:
   skinning in the root frame where the capture has joint rotations, else a ridge from the landmarks), and
   the network above learns what the base misses (each vertex's offset, in the root frame by default),
   with the velocity lags chosen on the validation frames; after training the gate that fades the
   corrective away from the training poses is chosen on the validation frames too (``model.json:
   corrective``).
4. Adam (lr 1e-3), loss = mean squared vertex error / the capture's shape variance + omega * KL; validation
   RMSE every epoch; the best epoch's weights are kept; stops when validation has not improved for
   ``patience`` epochs (early stopping) or at ``--epochs``.  ``deep4d+`` also halves the learning rate
   when validation stalls.
5. Writes MODEL_DIR atomically (built beside it under a temporary name, then renamed into place; the
   previous model stays until the new one is complete) with what playback reads: model.json,
   shape_encoder.onnx, shape_decoder.onnx and latents.npz (see ``deep4d_addon.model.modelfile``); with
   ``--keep-checkpoint`` also the training files shape.pt and checkpoint.pt.

Checkpoints (``MODEL_DIR/checkpoint.pt`` for the shape part, ``MODEL_DIR/appearance_checkpoint.pt`` for the
appearance part, written temp-then-rename) are saved every few epochs and when the process is asked to stop
(SIGTERM, SIGINT, or a ``cancel`` line on stdin when started with ``DEEP4D_CANCEL_ON_STDIN=1``, see
``deep4d_addon.core.cancel``): it finishes the current optimiser step, writes the checkpoint, prints
``{"event": "cancelled"}`` and exits with status 128 + the signal number (143 for a request by message); the
model files already in MODEL_DIR are left as they were.  ``--resume`` continues from the checkpoint (same
capture, and for the appearance the same textures, required; a checkpoint of another format, version or
variant is refused); ``--epochs`` is the total number of epochs, counted from the start of the first run.
A finished training removes its checkpoints (the folder that replaces MODEL_DIR has none) unless
``--keep-checkpoint``, which keeps the shape part's, so ``--resume --epochs N`` can train a finished model on;
``--resume`` on a finished model without one says so and what to do.  A finished appearance part is never
resumed (its checkpoint always goes; train ``--parts appearance`` again).

Under ``torchrun`` (WORLD_SIZE > 1) the shape part trains with DistributedDataParallel (gloo on CPU, nccl on
CUDA) and a DistributedSampler; only rank 0 prints and writes files, and the appearance part runs on rank 0.

JSON lines on stdout (one object a line; the Blender side reads them)
--------------------------------------------------------------------
``{"event": "start", "capture": path, "model_dir": path, "variant": "corrective", "preset": "tiny",
   "device": "cpu", "world_size": 1, "epochs": E, "start_epoch": 0, "frames": {"train": n, "val": n},
   "vertices": V, "joints": J, "pca_components": K or null, "deep4d": version, "torch": version}``

``{"event": "epoch", "epoch": e (1-based), "epochs": E, "loss": float, "recon": float, "kl": float,
   "val_rmse": metres, "best_val_rmse": metres, "best_epoch": int, "lr": float, "eta_s": seconds (upper
   bound: early stopping may end sooner), "elapsed_s": seconds}``
   (``loss = recon + kl_weight * kl``, the training-set means over the epoch; ``recon`` is the mean squared
   vertex error divided by the capture's mean squared deviation from the mean shape; ``kl`` is nats
   summed over the latent dimensions)

``{"event": "checkpoint", "epoch": e, "path": MODEL_DIR/checkpoint.pt}``

``{"event": "stopped", "epoch": e, "reason": "early stopping" | "epochs", "best_epoch": b}``

``{"event": "cancelled", "epoch": e, "signal": "SIGTERM" | "SIGINT" | "request", "checkpoint": path}`` (then
exit 128 + signal)

``{"event": "result", "model_dir": path, "val_rmse": metres, "train_rmse": metres, "best_epoch": b,
   "epochs_run": e, "seconds": s, "variant": ..., "preset": ..., "device": ..., "files": {name: bytes},
   "parts": ["shape", "appearance"], "appearance": {"val_psnr", "val_mse", "train_psnr", "train_mse", "lods",
   "texture_size", "widths", "seconds", ...}}`` (printed by the CLI as the last line; exit status 0; the shape
   fields are absent when only the appearance part was trained)

Appearance lines (see :func:`train_appearance`): ``start`` (``widths``, ``arch``, ``texture_size``, ``lods``,
``stages``, ``epochs``, ``frames``, ``parameters``, ``read_seconds``), ``progress`` while the textures are read
once (``"stage": "read textures"``), then per epoch ``{"event": "epoch", "part": "appearance", "epoch", "epochs",
"stage": "64x64", "fade": 0.5, "loss", "recon", "val_mse", "val_psnr", "best_val_psnr", "best_epoch", "lr",
"eta_s", "elapsed_s"}`` (no ``val_rmse``: that is the shape's, in metres), ``checkpoint``, ``stopped``,
``cancelled`` as for the shape.

Before anything is written
--------------------------
* MODEL_DIR is missing, empty, or a Deep4D model folder recognised by its manifest only: ``model.json``, or
  ``training.json`` ({"format": "deep4d-training"}), which a first training writes into MODEL_DIR with its
  first checkpoint (or its pending shape part), so that a training cancelled before its model was written
  still resumes.  A folder of anything else (a file named ``checkpoint.pt`` among the user's files included),
  a capture folder, the capture itself or a folder inside it is refused (``fileio.check_output_folder``).
* One training at a time: ``.<MODEL_DIR name>.train.lock`` beside MODEL_DIR, created atomically, holds the
  pid, host and start time; a second training is refused naming them; a lock whose process is gone from this
  host is stale and taken over; released on every way out (cancel included); under torchrun rank 0 holds it.
* The place is writable: creating the lock is the first write beside MODEL_DIR, and a file is created and
  removed in an existing MODEL_DIR; a read-only, full or impossible place (a path under a file) fails now.
* Every array of the capture is finite and within +-1e4 (``deep4d_addon.core.finite``), checked as it is read.

Errors a user can act on print ``error: ...`` on stderr and exit 2, as every command does; a write that fails
later (disk full) is one of them: ``MODEL_DIR/checkpoint.pt: cannot write (No space left on device)``, or
``MODEL_DIR: cannot write the model folder (...); the previous model, if any, is unchanged``.
"""
from __future__ import annotations

from ..core.cancel import Cancelled, CancelWatch
from .appearance import AppearancePart, init_appearance, psnr, train_appearance  # noqa: F401
from .config import (APPEARANCE_BUDGETS, APPEARANCE_CHECKPOINT_FORMAT, APPEARANCE_PRESETS,  # noqa: F401
                     CHECKPOINT_FORMAT, DEFAULT_APPEARANCE_WIDTHS, DEFAULT_VARIANT, LATENT_DIM, LEARNING_RATE, PARTS,
                     PENDING_SHAPE, PRESETS, VARIANT_SETTINGS, appearance_schedule, choose_preset, import_torch,
                     scale_schedule)
from .loop import Loop, Part, Ranks  # noqa: F401
from . import lock  # noqa: F401
from .modelfolder import check_model_dir, write_appearance_part, write_shape_folder  # noqa: F401
from .parts import resolve_parts, train  # noqa: F401
from .shape import ShapePart, train_shape  # noqa: F401
from .shapedata import Data  # noqa: F401
from .shapenet import fit_pca, linear_init  # noqa: F401

# Earlier names, kept for callers of the single-module version.
_scale_schedule = scale_schedule
_check_model_dir = check_model_dir
write_model_folder = write_shape_folder
