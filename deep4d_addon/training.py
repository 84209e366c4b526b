"""Training out of Blender's process: ``python -m deep4d_addon train CAPTURE MODEL_DIR [--parts …]``.

Parts: ``shape`` (Pose2Shape, below) and ``appearance`` (Pose2Appearance, :func:`train_appearance`, trained on
the shape part's latents); the default is both when the capture has textures, shape alone otherwise.  Every
JSON line carries ``"part": "shape"`` or ``"part": "appearance"``; ``epoch``/``epochs`` count the current
part's training.  With both parts MODEL_DIR is replaced once, when both are done (see :func:`train`).

torch is imported lazily here (and in ``deep4d_addon.models``) only; an interpreter without it gets a
Deep4DError telling the user to choose a training Python in the add-on preferences.

What it does
------------
1. Opens the capture; splits the frames of EACH sequence at random (seeded) into ~80 % training and ~20 %
   validation frames (``model.json: split``).
2. Builds the pose input (:class:`deep4d_addon.modelfile.PoseInput`): joints relative to the root frame
   (root position and heading removed; landmarks: centroid), plus joint velocities for ``deep4d+``;
   normalisation (mean/std over the training frames) is baked into the encoder and kept in model.json.
3. ``deep4d+``: PCA of the training meshes in the root frame (mean + K components) becomes the decoder's
   fixed last layer; training then runs on the K coefficients (exactly the vertex error, see models/).
   The network starts at the ridge regression from the pose input (factored through the latent code by
   the linear skip paths of encoder and decoder, see :func:`linear_init`), so it only learns what is not
   linear in the pose.
4. Adam (lr 1e-3), loss = mean squared vertex error / the capture's shape variance + omega * KL; validation
   RMSE every epoch; the best epoch's weights are kept; stops when validation has not improved for
   ``patience`` epochs (early stopping) or at ``--epochs``.  ``deep4d+`` also halves the learning rate
   when validation stalls.
5. Writes MODEL_DIR atomically (built beside it under a temporary name, then renamed into place; the
   previous model stays until the new one is complete): model.json, shape_encoder.onnx,
   shape_decoder.onnx, shape.pt, checkpoint.pt and latents.npz (see ``deep4d_addon.modelfile``).

Checkpoints (``MODEL_DIR/checkpoint.pt``, written temp-then-rename) are saved every few epochs and when
the process gets SIGTERM or SIGINT: it finishes the current optimiser step, writes the checkpoint, prints
``{"event": "cancelled"}`` and exits with status 128 + the signal number; the model files already in
MODEL_DIR are left as they were.  ``--resume`` continues from the checkpoint (same capture required);
``--epochs`` is the total number of epochs, counted from the start of the first run.

Under ``torchrun`` (WORLD_SIZE > 1) it trains with DistributedDataParallel (gloo on CPU, nccl on CUDA) and
a DistributedSampler; only rank 0 prints and writes files.

JSON lines on stdout (one object a line; the Blender side reads them)
--------------------------------------------------------------------
``{"event": "start", "capture": path, "model_dir": path, "variant": "deep4d+", "preset": "tiny",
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

``{"event": "cancelled", "epoch": e, "signal": "SIGTERM", "checkpoint": path}`` (then exit 128 + signal)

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

Errors a user can act on print ``error: ...`` on stderr and exit 2, as every command does.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from . import __version__
from . import modelfile as mf
from .capture import Capture
from .fileio import atomic_open, write_json_atomic
from .cancel import Cancelled, CancelWatch  # noqa: F401 (Cancelled is part of this module's API)
from .errors import Deep4DError

LATENT_DIM = 128
LEARNING_RATE = 1e-3
CHECKPOINT_FORMAT = "deep4d-train-checkpoint"
APPEARANCE_CHECKPOINT_FORMAT = "deep4d-appearance-checkpoint"
PENDING_SHAPE = ".pending-shape"      # inside MODEL_DIR: a new shape part waiting for its appearance part
PARTS = ("shape", "appearance")

# Epochs are upper bounds: early stopping usually ends sooner.
PRESETS = {
    "tiny": {"epochs": 200, "batch": 16, "min_epoch_samples": 256, "enc_hidden": [128, 128],
             "dec_hidden": [128, 128], "pca_k": 48, "paper_enc_hidden": [256, 128], "paper_dec_hidden": [128, 256],
             "patience": 40, "checkpoint_every": 5},
    "demo": {"epochs": 800, "batch": 32, "enc_hidden": [256, 256], "dec_hidden": [256, 256], "pca_k": 128,
             "paper_enc_hidden": [512, 256], "paper_dec_hidden": [256, 512], "patience": 80,
             "checkpoint_every": 10},
    "full": {"epochs": 1500, "batch": 64, "enc_hidden": [512, 512], "dec_hidden": [512, 512], "pca_k": 128,
             "paper_enc_hidden": [512, 256], "paper_dec_hidden": [256, 512], "patience": 120,
             "checkpoint_every": 10},
}
# Measured on the demo capture (synth demo, seed 0: 3,689 vertices, 600 frames, 480 train / 120 validation),
# 2 CPU cores, validation mesh RMSE: deep4d+ as below 4.25 mm in 37 s; without the ridge start 5.82 mm; with
# velocity lags [1, 4] 4.70 mm; without velocities 4.73 mm; the paper variant 6.34 mm in 374 s (decoder
# 23 MB); KL weight (400-epoch runs) 1e-6: 4.49 mm, 1e-5: 4.65 mm, 1e-4: 5.95 mm.  Baselines: ridge from
# the same input 4.91 mm, fitted LBS 16.55 mm.
# K = 128 = the latent size lets the start at the ridge solution be exact.
VARIANT_SETTINGS = {
    "deep4d+": {"velocity_lags": [1, 4, 8, 16], "decoder": "pca", "skip": True, "enc_skip": True,
                "linear_init": True, "lr_schedule": "plateau", "kl_weight": 1e-6},
    "paper": {"velocity_lags": [], "decoder": "vertices", "skip": False, "enc_skip": False, "linear_init": False,
              "lr_schedule": "constant", "kl_weight": 1e-6},
}
DEFAULT_VARIANT = "deep4d+"


def import_torch():
    # Idle OpenMP threads sleep instead of spinning: on a machine shared with other jobs, spinning threads wait
    # on each other (measured on 2 busy cores: 2.2-4.9 s an appearance step with spinning threads, 0.06-0.23 s
    # with this, 0.08-0.23 s with one thread).  Read when torch starts its thread pool, so set before importing.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        import torch  # noqa: F401
    except ImportError:
        raise Deep4DError(f"PyTorch is not installed in {sys.executable}; choose a training Python with torch "
                          "in the add-on preferences") from None
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise Deep4DError(f"the onnx package is not installed in {sys.executable}; pip install onnx there, or "
                          "choose another training Python in the add-on preferences") from None
    return torch


def choose_preset(capture: Capture, preset: str) -> str:
    if preset != "auto":
        if preset not in PRESETS:
            raise Deep4DError(f"--preset {preset!r}: choose auto, {', '.join(PRESETS)}")
        return preset
    return "tiny" if capture.total_frames < 300 else "demo"


# -- data ----------------------------------------------------------------------------------------------

class Data:
    """Every frame of the capture as the network sees it: raw pose features and root-frame vertices."""

    def __init__(self, capture: Capture, pose: mf.PoseInput, split: dict):
        feats, verts, roots_p, roots_r, index = [], [], [], [], []
        self.sequences = []
        for s in capture.sequences:
            joints = np.asarray(capture.joints(s.name))
            rots = capture.rotations(s.name)
            rots = None if rots is None else np.asarray(rots)
            pos, rot = pose.roots(joints, rots)
            feats.append(pose.features(joints, rots, roots=(pos, rot)))
            verts.append(mf.to_root_frame(capture.vertices(s.name), pos, rot).reshape(s.frames, -1))
            roots_p.append(pos.astype(np.float32))
            roots_r.append(rot.astype(np.float32))
            index.append(len(self.sequences))
            self.sequences.append((s.name, s.frames))
        self.features = np.concatenate(feats)
        self.vertices = np.concatenate(verts)             # (N, 3V) float32, root frame
        self.root_position = roots_p
        self.root_rotation = roots_r
        offsets = np.cumsum([0] + [T for _, T in self.sequences])
        self.offsets = {name: int(o) for (name, _), o in zip(self.sequences, offsets)}
        self.train_idx = np.concatenate([self.offsets[n] + np.asarray(split[n]["train"], dtype=np.int64)
                                         for n, _ in self.sequences])
        self.val_idx = np.concatenate([self.offsets[n] + np.asarray(split[n]["val"], dtype=np.int64)
                                       for n, _ in self.sequences])
        self.num_vertices = capture.num_vertices


def fit_pca(Y: np.ndarray, k: int):
    """Mean (3V,) and the top-k principal directions (k, 3V) with their standard deviations (k,)."""
    Y = np.asarray(Y, dtype=np.float64)
    mean = Y.mean(axis=0)
    Yc = Y - mean
    N, M = Yc.shape
    k = max(1, min(k, N - 1 if N > 1 else 1, M))
    if N <= M:
        evals, evecs = np.linalg.eigh(Yc @ Yc.T)
        order = np.argsort(evals)[::-1][:k]
        evals = np.maximum(evals[order], 1e-30)
        comps = (Yc.T @ evecs[:, order]) / np.sqrt(evals)
        comps = comps.T
    else:
        evals, evecs = np.linalg.eigh(Yc.T @ Yc)
        order = np.argsort(evals)[::-1][:k]
        evals = np.maximum(evals[order], 1e-30)
        comps = evecs[:, order].T
    # Re-orthonormalise (the Gram route loses a little precision on small components).
    q, r = np.linalg.qr(comps.T)
    comps = (q * np.sign(np.diag(r))).T
    sigma = np.sqrt(np.maximum(((Yc @ comps.T) ** 2).mean(axis=0), 1e-20))
    total_var = float((Yc ** 2).sum() / N)      # per frame, summed over coordinates
    return mean, comps, sigma, total_var


def linear_init(torch, model, X: np.ndarray, C: np.ndarray, sigma: np.ndarray) -> dict:
    """Start the network at the ridge regression from the pose features to the PCA coefficients.

    The ridge matrix (D x K, penalty by cross-validation) is factored through the latent code by SVD: the
    encoder's linear skip gets the left factor, the decoder's linear skip the right one, the output bias the
    intercept; the non-linear branches start near zero.  Training then only has to learn what is not linear
    in the pose, and starts from a model as good as the best linear one.
    """
    from .evaluation import RIDGE_BIAS, RidgeCV
    r = RidgeCV().fit(X, C * sigma)          # in metres, so cross-validation weighs as the loss does
    Wm, b = r.W[:-1], r.W[-1] * RIDGE_BIAS / sigma
    L = model.latent_dim
    # Factor in metres (so a rank cut drops what matters least for the vertex error), then back to sigma units.
    U, S, Vt = np.linalg.svd(Wm, full_matrices=False)
    k = min(L, len(S))
    A = U[:, :k] * np.sqrt(S[:k])                          # (D, k): x -> latent
    Bm = (Vt[:k].T * np.sqrt(S[:k])) / sigma[:, None]      # (K, k): latent -> coefficients
    with torch.no_grad():
        model.enc_skip.weight.zero_()
        model.enc_skip.weight[:k] = torch.as_tensor(A.T, dtype=torch.float32)
        model.skip.weight.zero_()
        model.skip.weight[:, :k] = torch.as_tensor(Bm, dtype=torch.float32)
        model.out.bias.copy_(torch.as_tensor(b, dtype=torch.float32))
        model.out.weight.mul_(0.01)
        model.head.weight[:L].mul_(0.01)
        model.head.bias[:L].zero_()
    return {"ridge_lambda": r.lam, "rank": int(k)}


# -- the training run ------------------------------------------------------------------------------------

def _emit_default(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _loop_checkpoint(torch, epoch, model, opt, sched, gen, best_state, best_val, best_epoch, bad_epochs, history,
                     stopped, elapsed_s) -> dict:
    """The training loop's state in a checkpoint (both parts); :func:`_restore_loop` reads it back."""
    return {"epoch": epoch, "model": _state_to_cpu(torch, model.state_dict()), "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict() if sched is not None else None, "best_state": best_state,
            "best_val": best_val, "best_epoch": best_epoch, "bad_epochs": bad_epochs, "history": history,
            "generator": gen.get_state(), "rng": torch.get_rng_state(), "stopped": stopped, "elapsed_s": elapsed_s}


def _restore_loop(torch, ckpt, opt, sched, gen) -> tuple:
    """Optimizer, scheduler and random state from a checkpoint; returns (start epoch, best validation, best
    epoch, epochs without improvement, history, best state, seconds already spent, why it stopped or None)."""
    opt.load_state_dict(ckpt["optimizer"])
    if sched is not None and ckpt.get("scheduler"):
        sched.load_state_dict(ckpt["scheduler"])
    gen.set_state(ckpt["generator"])
    torch.set_rng_state(ckpt["rng"])
    return (int(ckpt["epoch"]), float(ckpt["best_val"]), int(ckpt["best_epoch"]), int(ckpt["bad_epochs"]),
            list(ckpt.get("history", [])), ckpt.get("best_state"), float(ckpt.get("elapsed_s", 0.0)),
            ckpt.get("stopped"))


def _atomic_torch_save(torch, obj, path: Path) -> None:
    with atomic_open(path, "wb") as f:
        torch.save(obj, f)


def _check_model_dir(model_dir: Path) -> None:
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


def _state_to_cpu(torch, sd: dict) -> dict:
    return {k: v.detach().to("cpu").clone() for k, v in sd.items()}


def train_shape(capture_path, model_dir, *, preset: str = "auto", device: str = "auto", resume: bool = False,
                variant: str | None = None, epochs: int | None = None, seed: int = 0, kl_weight: float | None = None,
                threads: int | None = None, emit=None, settings: dict | None = None, pending: bool = False) -> dict:
    """Train Pose2Shape on a capture and write MODEL_DIR.  Returns the result dict (see the docstring).

    ``settings`` overrides preset/variant settings by key (experiments and tests).  ``pending``: the finished
    shape part goes to MODEL_DIR/.pending-shape (an appearance part follows, see :func:`train`) instead of
    replacing MODEL_DIR.
    """
    torch = import_torch()
    from .models.pose2shape import VARIANTS, Pose2Shape, kl_divergence
    import torch.distributed as dist

    t_start = time.monotonic()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    distributed = world > 1
    rank = int(os.environ.get("RANK", "0")) if distributed else 0
    local_rank = int(os.environ.get("LOCAL_RANK", "0")) if distributed else 0
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world))) if distributed else 1
    emit = emit or _emit_default
    say = (lambda obj: emit({**obj, "part": "shape"})) if rank == 0 else (lambda obj: None)

    if device not in ("auto", "cpu", "cuda"):
        raise Deep4DError(f"--device {device!r}: choose auto, cpu or cuda")
    if device == "cuda" and not torch.cuda.is_available():
        raise Deep4DError(f"--device cuda: no CUDA device is available to the torch in {sys.executable}")
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    dev = torch.device(f"cuda:{local_rank}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(dev)

    capture = Capture.open(capture_path)
    model_dir = Path(model_dir).absolute()
    _check_model_dir(model_dir)
    ckpt_path = model_dir / mf.CHECKPOINT
    checksum = mf.capture_checksum(capture)

    ckpt = None
    if resume:
        if not ckpt_path.is_file():
            raise Deep4DError(f"{ckpt_path}: no checkpoint to resume from (train without --resume)")
        try:
            ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise Deep4DError(f"{ckpt_path}: unreadable checkpoint ({str(e).splitlines()[0][:160]})") from None
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise Deep4DError(f"{ckpt_path}: not a Deep4D training checkpoint")
        if ckpt["capture_checksum"] != checksum:
            raise Deep4DError(f"{ckpt_path}: the checkpoint was trained on a different capture (or {capture.root} "
                              "changed since); train without --resume")
        if variant is not None and variant != ckpt["variant"]:
            raise Deep4DError(f"{ckpt_path}: the checkpoint is of the {ckpt['variant']!r} variant, not {variant!r}")
        variant = ckpt["variant"]
        preset = ckpt["preset"]
        cfg = dict(ckpt["settings"])
        seed = int(ckpt["seed"])
    else:
        variant = variant or DEFAULT_VARIANT
        if variant not in VARIANTS:
            raise Deep4DError(f"--variant {variant!r}: choose {' or '.join(VARIANTS)}")
        preset = choose_preset(capture, preset)
        cfg = {**PRESETS[preset], **VARIANT_SETTINGS[variant]}
        if variant == "paper":
            cfg["enc_hidden"], cfg["dec_hidden"] = cfg["paper_enc_hidden"], cfg["paper_dec_hidden"]
        if kl_weight is not None:
            cfg["kl_weight"] = float(kl_weight)
        cfg.update(settings or {})
    # Threads: all cores (os.cpu_count(), shared among local torchrun workers) for the paper variant, whose
    # 3V-wide layers gain from them; one for deep4d+, whose steps are small matrices: measured on 2 cores,
    # one thread is as fast (2.1 vs 2.1-3.8 ms a step) and stays so when another process is busy, where
    # two threads wait on each other (3.8-214 ms a step).  ``threads`` overrides.
    if threads is None:
        threads = 1 if (cfg["decoder"] == "pca" and not use_cuda) else \
            max(1, (os.cpu_count() or 1) // max(1, local_world))
    torch.set_num_threads(max(1, int(threads)))
    if epochs is not None:
        if epochs < 1:
            raise Deep4DError("--epochs must be at least 1")
        cfg["epochs"] = int(epochs)
    E = int(cfg["epochs"])

    # -- data, split, pose input -------------------------------------------------------------------
    if ckpt is not None:
        split = ckpt["split"]
        pose_spec = ckpt["input"]
    else:
        split = mf.sequence_split([(s.name, s.frames) for s in capture.sequences], seed=seed)
        pose_spec = {"root": mf.root_spec_for(capture), "joints": capture.num_joints,
                     "velocity_lags": list(cfg["velocity_lags"]), "fps": capture.fps,
                     "features": "root-relative joint positions" + (
                         " + joint velocities (m/s, root frame) over lags " + str(list(cfg["velocity_lags"]))
                         if cfg["velocity_lags"] else "")}
    pose = mf.PoseInput(pose_spec)
    data = Data(capture, pose, split)
    if len(data.train_idx) < 2:
        raise Deep4DError(f"{capture.root}: only {len(data.train_idx)} training frame(s); a model needs more frames")
    V = data.num_vertices
    Xtr_np = data.features[data.train_idx]
    if ckpt is None:
        mean = Xtr_np.mean(axis=0)
        std = Xtr_np.std(axis=0)
        std = np.where(std < 1e-6, 1.0, std)
        pose_spec["mean"] = [float(v) for v in mean]
        pose_spec["std"] = [float(v) for v in std]
        pose = mf.PoseInput(pose_spec)

    config = {"variant": variant, "in_dim": pose.dim, "latent_dim": LATENT_DIM, "num_vertices": V,
              "enc_hidden": list(cfg["enc_hidden"]), "dec_hidden": list(cfg["dec_hidden"]),
              "decoder": cfg["decoder"], "skip": bool(cfg["skip"]), "enc_skip": bool(cfg.get("enc_skip")),
              "pca_k": int(cfg["pca_k"])}
    Ytr = data.vertices[data.train_idx]
    if ckpt is None:
        torch.manual_seed(seed)
        if config["decoder"] == "pca":
            pmean, comps, sigma, total_var = fit_pca(Ytr, int(cfg["pca_k"]))
            config["pca_k"] = int(len(sigma))
        else:
            pmean = Ytr.astype(np.float64).mean(axis=0)
            total_var = float(((Ytr - pmean) ** 2).sum() / len(Ytr))
        config["shape_variance"] = total_var / V           # mean squared deviation per vertex, m^2
        model = Pose2Shape(config)
        with torch.no_grad():
            model.in_mean.copy_(torch.as_tensor(pose.mean))
            model.in_std.copy_(torch.as_tensor(pose.std))
            model.out_mean.copy_(torch.as_tensor(pmean, dtype=torch.float32))
            if model.pca:
                model.basis.copy_(torch.as_tensor(comps * sigma[:, None], dtype=torch.float32))
            else:
                model.out_scale.fill_(math.sqrt(total_var / (3 * V)))
        if cfg.get("linear_init") and model.pca and model.skip is not None and model.enc_skip is not None:
            config["linear_init"] = linear_init(torch, model, pose.normalise(Xtr_np),
                                                ((Ytr.astype(np.float64) - pmean) @ comps.T) / sigma, sigma)
    else:
        config = dict(ckpt["config"])
        model = Pose2Shape(config)
        model.load_state_dict(ckpt["model"])
    shape_var = float(config["shape_variance"])

    # Broadcast what rank 0 computed so every rank trains on identical buffers (on the device: nccl needs it).
    model.to(dev)
    if distributed:
        backend = "nccl" if use_cuda else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend)
        for b in model.buffers():
            dist.broadcast(b, 0)
        for p in model.parameters():
            dist.broadcast(p.data, 0)

    # Targets: PCA coefficients (in sigma units) plus the per-frame remainder outside the basis, or the
    # normalised coordinates.
    with torch.no_grad():
        out_mean = model.out_mean.double().cpu().numpy()
        if model.pca:
            B = model.basis.double().cpu().numpy()              # (K, 3V) = sigma_k * u_k
            sig2 = (B ** 2).sum(axis=1)
            weight_np = sig2                                    # loss weight per output (m^2 per unit)

            def targets(idx):
                Yc = data.vertices[idx].astype(np.float64) - out_mean
                C = (Yc @ B.T) / sig2
                rest = np.maximum((Yc ** 2).sum(axis=1) - ((C ** 2) * sig2).sum(axis=1), 0.0)
                return C.astype(np.float32), rest
        else:
            s = float(model.out_scale)
            weight_np = np.full(3 * V, s * s)

            def targets(idx):
                Yc = (data.vertices[idx].astype(np.float64) - out_mean) / s
                return Yc.astype(np.float32), np.zeros(len(idx))
    Ttr_np, rest_tr = targets(data.train_idx)
    Tva_np, rest_va = targets(data.val_idx) if len(data.val_idx) else (None, None)

    Xtr = torch.as_tensor(Xtr_np, device=dev)
    Ttr = torch.as_tensor(Ttr_np, device=dev)
    Xva = torch.as_tensor(data.features[data.val_idx], device=dev) if Tva_np is not None else None
    Tva = torch.as_tensor(Tva_np, device=dev) if Tva_np is not None else None
    weight = torch.as_tensor(weight_np, dtype=torch.float32, device=dev)

    class Step(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            mu, logvar, z = self.m(x, sample=True)
            return self.m.outputs(z), mu, logvar

    step_module = Step(model)
    if distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP
        step_module = DDP(step_module, device_ids=[dev.index] if use_cuda else None)
    try:
        opt = torch.optim.Adam(model.parameters(), lr=LEARNING_RATE, fused=True)
    except (RuntimeError, TypeError, ValueError):      # no fused kernel for this device / build
        opt = torch.optim.Adam(model.parameters(), lr=LEARNING_RATE)
    sched = None
    if cfg.get("lr_schedule") == "plateau":
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5,
                                                           patience=max(3, int(cfg["patience"]) // 3),
                                                           min_lr=1e-5)
    omega = float(cfg["kl_weight"])
    batch = int(cfg["batch"])
    patience = int(cfg["patience"])
    passes = max(1, math.ceil(int(cfg.get("min_epoch_samples", 0)) / max(1, len(Xtr))))

    start_epoch, best_val, best_epoch, bad_epochs, history, prior_s = 0, math.inf, 0, 0, [], 0.0
    best_state = _state_to_cpu(torch, model.state_dict())
    gen = torch.Generator()
    gen.manual_seed(seed + 1)
    if ckpt is not None:
        (start_epoch, best_val, best_epoch, bad_epochs, history, best_state, prior_s,
         stopped) = _restore_loop(torch, ckpt, opt, sched, gen)
        if start_epoch < E:       # a later --epochs asks for more: go on (early stopping re-checks)
            stopped = None
    else:
        stopped = None

    n_val = 0 if Xva is None else len(Xva)
    say({"event": "start", "capture": str(capture.root), "model_dir": str(model_dir), "variant": variant,
         "preset": preset, "device": str(dev), "world_size": world, "epochs": E, "start_epoch": start_epoch,
         "frames": {"train": int(len(Xtr)), "val": int(n_val)}, "vertices": V, "joints": capture.num_joints,
         "pca_components": config["pca_k"] if model.pca else None, "deep4d": __version__,
         "torch": torch.__version__})

    def val_rmse_of(X, T, rest) -> float:
        model.eval()
        with torch.no_grad():
            mu, _ = model.encode(X)
            err = (((model.outputs(mu) - T) ** 2) * weight).sum(dim=1).double().cpu().numpy()
        model.train()
        return float(math.sqrt((err + rest).mean() / V))

    def make_checkpoint(epoch: int) -> dict:
        return {"format": CHECKPOINT_FORMAT, "version": 1, "deep4d": __version__, "variant": variant,
                "preset": preset, "settings": cfg, "seed": seed, "capture_checksum": checksum, "split": split,
                "input": pose_spec, "config": config,
                **_loop_checkpoint(torch, epoch, model, opt, sched, gen, best_state, best_val, best_epoch,
                                   bad_epochs, history, stopped, prior_s + time.monotonic() - t_start)}

    def save_checkpoint(epoch: int) -> None:
        if rank == 0:
            model_dir.mkdir(parents=True, exist_ok=True)
            _atomic_torch_save(torch, make_checkpoint(epoch), ckpt_path)
            say({"event": "checkpoint", "epoch": epoch, "path": str(ckpt_path)})

    if distributed:
        from torch.utils.data import DistributedSampler
        sampler = DistributedSampler(range(len(Xtr)), num_replicas=world, rank=rank, shuffle=True, seed=seed)
    t_loop = time.monotonic()
    epoch_times = []
    epoch = start_epoch
    with CancelWatch() as sig:
        model.train()
        while epoch < E and stopped is None:
            t_ep = time.monotonic()
            if distributed:
                sampler.set_epoch(epoch)
                order = torch.as_tensor(list(iter(sampler)), dtype=torch.long)
            else:
                order = torch.randperm(len(Xtr), generator=gen)
            if passes > 1:      # small captures: an epoch is several passes, so it is worth a validation
                order = torch.cat([order] + [order[torch.randperm(len(order), generator=gen)]
                                             for _ in range(passes - 1)])
            sums = torch.zeros(3, dtype=torch.float64, device=dev)
            n_seen = 0
            interrupted = False
            for s0 in range(0, len(order), batch):
                idx = order[s0:s0 + batch].to(dev)
                out, mu, logvar = step_module(Xtr[idx])
                recon = (((out - Ttr[idx]) ** 2) * weight).sum(dim=1).mean() / (V * shape_var)
                kl = kl_divergence(mu, logvar)
                loss = recon + omega * kl
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                nb = len(idx)
                with torch.no_grad():
                    sums += nb * torch.stack([loss.detach(), recon.detach(), kl.detach()]).double()
                n_seen += nb
                flag = 1 if sig.signum is not None else 0
                if distributed:
                    t = torch.tensor([flag], device=dev)
                    dist.all_reduce(t, op=dist.ReduceOp.MAX)
                    flag = int(t.item())
                if flag:
                    interrupted = True
                    break
            if interrupted:
                # The epoch did not finish: the checkpoint resumes at its start with the weights reached.
                save_checkpoint(epoch)
                signum = sig.signum or signal.SIGTERM
                name = sig.requested or "SIGTERM"
                say({"event": "cancelled", "epoch": epoch, "signal": name, "checkpoint": str(ckpt_path)})
                if distributed:
                    dist.destroy_process_group()
                raise Cancelled(f"training cancelled {sig.describe()}; checkpoint saved at {ckpt_path} "
                                f"(run train again with --resume to continue)", signum)
            epoch += 1
            sums = sums.cpu().numpy()
            val = val_rmse_of(Xva, Tva, rest_va) if Xva is not None else \
                float(math.sqrt(sums[1] / max(n_seen, 1) * shape_var))
            if distributed:
                t = torch.tensor([val], dtype=torch.float64, device=dev)
                dist.broadcast(t, 0)
                val = float(t.item())
            if val < best_val * (1 - 1e-5):
                best_val, best_epoch, bad_epochs = val, epoch, 0
                best_state = _state_to_cpu(torch, model.state_dict())
            else:
                bad_epochs += 1
            if sched is not None:
                sched.step(val)
            epoch_times.append(time.monotonic() - t_ep)
            recent = epoch_times[-10:]
            eta = sum(recent) / len(recent) * (E - epoch)
            means = sums / max(n_seen, 1)
            rec = {"event": "epoch", "epoch": epoch, "epochs": E, "loss": float(means[0]),
                   "recon": float(means[1]), "kl": float(means[2]), "val_rmse": val, "best_val_rmse": best_val,
                   "best_epoch": best_epoch, "lr": float(opt.param_groups[0]["lr"]), "eta_s": round(eta, 2),
                   "elapsed_s": round(prior_s + time.monotonic() - t_start, 2)}
            history.append({k: rec[k] for k in ("epoch", "loss", "recon", "kl", "val_rmse")})
            say(rec)
            if bad_epochs >= patience:
                stopped = "early stopping"
            elif epoch >= E:
                stopped = "epochs"
            if stopped is None and epoch % int(cfg["checkpoint_every"]) == 0:
                save_checkpoint(epoch)
    if stopped is None:
        stopped = "epochs"
    say({"event": "stopped", "epoch": epoch, "reason": stopped, "best_epoch": best_epoch})
    train_seconds = prior_s + time.monotonic() - t_start

    if distributed:
        # Every collective is done: all ranks leave the group now (rank 0 leaving only at exit made gloo
        # abort the process, "terminate called without an active exception", under load).
        dist.barrier()
        dist.destroy_process_group()
    if rank != 0:
        return {}

    # -- the model folder -----------------------------------------------------------------------------
    model.load_state_dict(best_state)
    model.to("cpu").eval()
    weight_cpu = weight.cpu()
    Xtr, Ttr = Xtr.cpu(), Ttr.cpu()
    Xva = Xva.cpu() if Xva is not None else None
    Tva = Tva.cpu() if Tva is not None else None
    dev = torch.device("cpu")
    weight = weight_cpu
    train_rmse = val_rmse_of(Xtr, Ttr, rest_tr)
    val_rmse = val_rmse_of(Xva, Tva, rest_va) if Xva is not None else None
    model.eval()
    with torch.no_grad():
        mu_all = model.encode(torch.as_tensor(data.features))[0].numpy().astype(np.float32)

    final_ckpt = make_checkpoint(epoch)
    manifest = {
        "format": mf.FORMAT, "version": mf.VERSION, "kind": "pose2shape", "variant": variant,
        "deep4d": __version__, "torch": torch.__version__, "latent_dim": LATENT_DIM,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "capture": {"path": str(capture.root), "checksum": checksum, "topology": mf.topology_digest(capture.faces),
                    "vertices": V, "faces": int(len(capture.faces)), "joints": capture.num_joints,
                    "joint_names": list(capture.joint_names), "landmarks": capture.meta.get("landmarks"),
                    "fps": capture.fps,
                    "sequences": [{"name": n, "frames": int(T)} for n, T in data.sequences]},
        "input": pose_spec,
        "network": {k: config[k] for k in ("in_dim", "latent_dim", "enc_hidden", "dec_hidden", "decoder",
                                           "skip", "pca_k") if k in config} | {"activation": "elu"},
        "training": {"preset": preset, "epochs": E, "epochs_run": epoch, "stopped": stopped,
                     "batch": int(cfg["batch"]), "optimizer": "adam", "lr": LEARNING_RATE,
                     "lr_schedule": cfg.get("lr_schedule"), "kl_weight": omega, "patience": patience,
                     "seed": seed, "device": str(dev if not use_cuda else "cuda"), "world_size": world,
                     "threads": int(torch.get_num_threads()),
                     "seconds": round(train_seconds, 2)},
        "metrics": {"train_rmse": train_rmse, "val_rmse": val_rmse, "best_epoch": best_epoch,
                    "units": "m", "latents": "mu of the encoder on the captured poses"},
        "split": split,
        "files": dict(mf.DEFAULT_FILES),
    }
    files = write_model_folder(torch, model_dir, model, manifest, data, mu_all, final_ckpt, pending=pending)
    return {"model_dir": str(model_dir), "val_rmse": val_rmse, "train_rmse": train_rmse, "best_epoch": best_epoch,
            "epochs_run": epoch, "stopped": stopped, "seconds": round(time.monotonic() - t_start + prior_s, 2),
            "variant": variant, "preset": preset, "device": str("cuda" if use_cuda else "cpu"), "files": files}


def write_model_folder(torch, model_dir: Path, model, manifest: dict, data: Data, mu_all: np.ndarray,
                       checkpoint: dict, pending: bool = False) -> dict:
    """Build the folder beside MODEL_DIR, check the ONNX parts against torch, then swap it into place (or, with
    ``pending``, move it to MODEL_DIR/.pending-shape, where the appearance training picks it up)."""
    from .models.pose2shape import export_onnx
    build = model_dir.parent / f".{model_dir.name}.build-{uuid.uuid4().hex[:8]}"
    build.mkdir(parents=True)
    try:
        enc_path, dec_path = build / mf.ENCODER_ONNX, build / mf.DECODER_ONNX
        export_onnx(model, enc_path, dec_path)
        _verify_onnx(torch, model, enc_path, dec_path, data.features[:8])
        latents = {}
        for name, T in data.sequences:
            o = data.offsets[name]
            k = [n for n, _ in data.sequences].index(name)
            latents[f"{name}.mu"] = np.ascontiguousarray(mu_all[o:o + T], dtype=np.float32)
            latents[f"{name}.root_position"] = data.root_position[k]
            latents[f"{name}.root_rotation"] = data.root_rotation[k]
        np.savez(build / mf.LATENTS, **latents)
        torch.save({"format": "deep4d-pose2shape-weights", "config": model.config,
                    "state_dict": _state_to_cpu(torch, model.state_dict())}, build / mf.WEIGHTS)
        torch.save(checkpoint, build / mf.CHECKPOINT)
        write_json_atomic(build / mf.MODEL_JSON, manifest)
        files = {p.name: p.stat().st_size for p in sorted(build.iterdir())}
        if pending:
            target = model_dir / PENDING_SHAPE
            model_dir.mkdir(parents=True, exist_ok=True)
            if target.exists():
                trash = model_dir / f".pending-old-{uuid.uuid4().hex[:8]}"
                os.rename(target, trash)
                shutil.rmtree(trash, ignore_errors=True)
            os.rename(build, target)
        else:
            _swap_into_place(build, model_dir)
    except BaseException:
        shutil.rmtree(build, ignore_errors=True)
        raise
    return files


def _swap_into_place(build: Path, model_dir: Path) -> None:
    """Replace MODEL_DIR by the finished folder ``build`` (two renames; the old one is deleted afterwards)."""
    if model_dir.exists():
        trash = model_dir.parent / f".{model_dir.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(model_dir, trash)
        os.rename(build, model_dir)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.rename(build, model_dir)


def _verify_onnx(torch, model, enc_path: Path, dec_path: Path, features: np.ndarray) -> None:
    """The exported parts must give what torch gives (skipped where onnxruntime is not installed)."""
    try:
        import onnxruntime as ort
    except ImportError:
        return
    x = np.ascontiguousarray(features, dtype=np.float32)
    with torch.no_grad():
        mu_t, lv_t = model.encode(torch.as_tensor(x))
        v_t = model.decode(mu_t).numpy().reshape(len(x), -1, 3)
    enc = ort.InferenceSession(str(enc_path), providers=["CPUExecutionProvider"])
    dec = ort.InferenceSession(str(dec_path), providers=["CPUExecutionProvider"])
    mu_o, lv_o = enc.run(["mu", "logvar"], {"pose": x})
    v_o = dec.run(["vertices"], {"latent": mu_o})[0]
    tol_mu = 1e-4 * (1.0 + float(np.abs(mu_t.numpy()).max()))
    tol_v = 1e-5 + 1e-4 * float(np.abs(v_t).max())
    if np.abs(mu_o - mu_t.numpy()).max() > tol_mu or np.abs(v_o - v_t).max() > tol_v:
        raise Deep4DError(f"{dec_path.parent}: the exported ONNX model disagrees with the trained network "
                          f"(max differences {np.abs(mu_o - mu_t.numpy()).max():.2e}, "
                          f"{np.abs(v_o - v_t).max():.2e}); please report this")


# == both parts ===========================================================================================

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


def train(capture_path, model_dir, *, parts=None, preset: str = "auto", device: str = "auto", resume: bool = False,
          variant: str | None = None, epochs: int | None = None, seed: int = 0, kl_weight: float | None = None,
          threads: int | None = None, emit=None, settings: dict | None = None, appearance_widths: str | None = None,
          appearance_epochs: int | None = None, appearance_settings: dict | None = None,
          texture_cache_mb: int | None = None) -> dict:
    """Train the parts of a Deep4D model on a capture and write MODEL_DIR atomically; returns the result dict.

    ``parts``: "shape", "appearance" or both (default: both when the capture has textures).  With both, the
    shape part is trained first and kept in MODEL_DIR/.pending-shape while the appearance part trains on its
    latents; MODEL_DIR is replaced only when both are done.  ``appearance`` alone adds (or replaces) the
    appearance part of the shape model already in MODEL_DIR, through the same atomic replace.  Retraining the
    shape part alone drops an appearance part (it decodes the old shape latents).

    ``--resume`` continues the part that was interrupted: the appearance part when MODEL_DIR holds an
    unfinished appearance checkpoint whose shape part is still there, else the shape part (as before).
    """
    import_torch()
    emit = emit or _emit_default
    capture = Capture.open(capture_path)
    model_dir = Path(model_dir).absolute()
    _check_model_dir(model_dir)
    parts = resolve_parts(parts, capture)
    if "appearance" in parts:
        from .appearance import check_textures
        check_textures(capture)            # fail before a long shape training, not after it
        widths = appearance_widths or DEFAULT_APPEARANCE_WIDTHS
        if widths not in APPEARANCE_PRESETS:
            raise Deep4DError(f"--appearance-widths {widths!r}: choose {' or '.join(APPEARANCE_PRESETS)}")
    t0 = time.monotonic()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0")) if world > 1 else 0

    app_resume = None
    if resume and "appearance" in parts:
        app_resume = _resumable_appearance(model_dir, capture)
    result = {}
    shape_dir = model_dir
    if "shape" in parts and app_resume is None:
        result = train_shape(capture_path, model_dir, preset=preset, device=device, resume=resume, variant=variant,
                             epochs=epochs, seed=seed, kl_weight=kl_weight, threads=threads, emit=emit,
                             settings=settings, pending="appearance" in parts)
        if not result:                     # a torchrun worker other than rank 0
            return {}
        if "appearance" in parts:
            shape_dir = model_dir / PENDING_SHAPE
    elif app_resume is not None:
        shape_dir = app_resume
    elif resume:
        raise Deep4DError(f"{model_dir / mf.APPEARANCE_CHECKPOINT}: no unfinished appearance training to resume "
                          "(train without --resume)")
    if "appearance" not in parts:
        result["parts"] = list(parts)
        return result
    if rank != 0:
        return {}
    app = train_appearance(capture, model_dir, shape_dir, resume=app_resume is not None, widths=appearance_widths,
                           preset=preset, epochs=appearance_epochs, seed=seed, device=device, threads=threads, emit=emit,
                           settings=appearance_settings, cache_mb=texture_cache_mb)
    if not result:
        result = {"model_dir": str(model_dir)}
    result.update({"parts": list(parts) if app_resume is None else
                   (["shape", "appearance"] if shape_dir.name == PENDING_SHAPE else ["appearance"]),
                   "appearance": app["summary"], "files": app["files"],
                   "seconds": round(time.monotonic() - t0, 2)})
    return result


def _shape_digest(shape_dir: Path) -> str:
    import hashlib
    h = hashlib.sha256()
    for name in (mf.DECODER_ONNX, mf.LATENTS):
        mf._hash_file(h, shape_dir / name)
    return h.hexdigest()


def _check_shape_source(shape_dir: Path, capture: Capture) -> mf.ModelFolder:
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


def _resumable_appearance(model_dir: Path, capture: Capture):
    """The shape folder an unfinished appearance checkpoint in MODEL_DIR builds on, or None."""
    path = model_dir / mf.APPEARANCE_CHECKPOINT
    if not path.is_file():
        return None
    torch = import_torch()
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        return None
    if not isinstance(ck, dict) or ck.get("format") != APPEARANCE_CHECKPOINT_FORMAT or ck.get("finished"):
        return None
    shape_dir = model_dir / PENDING_SHAPE if ck.get("shape_source") == "pending" else model_dir
    try:
        if _shape_digest(shape_dir) != ck.get("shape_digest"):
            return None
    except OSError:
        return None
    return shape_dir


# == Pose2Appearance ======================================================================================

# Per growth phase, in epochs (an epoch is one pass over the training frames, or several passes adding up
# to at least ``min_epoch_samples`` images on a small capture): every resolution from 4x4 up is faded in
# over ``fade`` epochs, then stabilised over ``stable``; the last (full size) is stabilised for up to
# ``final`` epochs, with early stopping on the validation frames.
#
# Measured on the demo capture (synth demo, seed 0: 600 frames, 480 train / 120 validation, 256^2), 2 CPU
# cores shared with other jobs, the same 30-epoch final phase with cosine decay, validation PSNR at 256^2
# (torch): the default (K = 64, two patterns, no conv residual) 42.32 dB in 289 s; with the conv residual
# (RESIDUAL_WIDTHS) 42.19 dB in 408 s; K = 32 41.55 dB; one pattern: see the report.  The mean texture gives
# 30.1 dB.  A constant learning rate of 1e-3 (the paper's) peaked at 39.6 dB and then drifted down (39.6 ->
# 37.3 dB in 5 epochs); the cosine decay from 1e-3 fixes that.
APPEARANCE_PRESETS = {       # the widths presets: architecture and optimisation
    "basis": {"arch": "basis", "basis_k": 64, "patterns": 2, "conv_widths": None, "batch": 16,
              "lr_schedule": "cosine", "aux_weight": 0.25, "checkpoint_every": 5, "start_res": 4},
    "paper": {"arch": "conv", "conv_widths": None, "batch": 16, "batch_by_res": {512: 8, 1024: 4, 2048: 2, 4096: 1},
              "lr_schedule": "constant", "aux_weight": 0.25, "checkpoint_every": 2, "start_res": 4},
}
APPEARANCE_BUDGETS = {       # per capture preset (--preset): epochs per growth phase
    "tiny": {"fade": 2, "stable": 1, "final": 12, "patience": 6, "min_epoch_samples": 256},
    "demo": {"fade": 2, "stable": 1, "final": 40, "patience": 10, "min_epoch_samples": 0},
    "full": {"fade": 2, "stable": 1, "final": 30, "patience": 8, "min_epoch_samples": 0},
}
DEFAULT_APPEARANCE_WIDTHS = "basis"


def appearance_schedule(texture_size: int, cfg: dict) -> list:
    """[(resolution, phase, epochs)] for the growth phases (phase: "fade", "stable" or "final")."""
    S = int(texture_size)
    r = int(min(cfg.get("start_res", 4), S))
    out = []
    while r <= S:
        if r > cfg.get("start_res", 4):
            out.append((r, "fade", int(cfg["fade"])))
        out.append((r, "final" if r == S else "stable", int(cfg["final"] if r == S else cfg["stable"])))
        r *= 2
    return [(r, p, n) for r, p, n in out if n > 0 or p == "final"]


def _scale_schedule(schedule: list, total: int) -> list:
    """The same phases with ``total`` epochs in all, shared as the preset shares them (at least 1 each)."""
    n = len(schedule)
    if total < n:
        raise Deep4DError(f"--appearance-epochs {total}: growing to the full size takes {n} phases, at least one "
                          f"epoch each (give {n} or more)")
    weights = np.array([max(e, 1) for _, _, e in schedule], dtype=np.float64)
    extra = np.floor((total - n) * weights / weights.sum()).astype(int)
    extra[-1] += total - n - int(extra.sum())
    return [(r, p, 1 + int(x)) for (r, p, _), x in zip(schedule, extra)]


def train_appearance(capture: Capture, model_dir: Path, shape_dir: Path, *, resume: bool = False, widths=None,
                     preset: str = "auto", epochs: int | None = None, seed: int = 0, device: str = "auto", threads: int | None = None,
                     emit=None, settings: dict | None = None, cache_mb: int | None = None) -> dict:
    """Pose2Appearance on the shape part's latents; writes MODEL_DIR with both parts (atomically).

    JSON lines (``"part": "appearance"``): ``start``; per epoch ``{"event": "epoch", "part": "appearance",
    "epoch": e, "epochs": E (of the whole appearance training), "stage": "64x64", "fade": alpha at the end of
    the epoch (0 -> 1 while a block fades in, 1 when stabilising), "loss", "recon" (MSE of the stage's output),
    "val_mse", "val_psnr" (dB, at the stage's resolution, [0, 1] values), "best_val_psnr", "best_epoch", "lr",
    "eta_s", "elapsed_s"}``; ``checkpoint``; ``stopped``; ``cancelled``.
    """
    torch = import_torch()
    from .appearance import TextureStore, Prefetcher, check_textures, texture_digest
    from .models import pose2appearance as pa
    from .evaluation import RIDGE_BIAS, RidgeCV
    F = torch.nn.functional
    emit = emit or _emit_default

    def say(obj):
        emit({**obj, "part": "appearance"})

    t_start = time.monotonic()
    if device not in ("auto", "cpu", "cuda"):
        raise Deep4DError(f"--device {device!r}: choose auto, cpu or cuda")
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    dev = torch.device("cuda" if use_cuda else "cpu")
    torch.set_num_threads(max(1, int(threads or (os.cpu_count() or 1))))
    S = check_textures(capture)
    shape = _check_shape_source(shape_dir, capture)
    ckpt_path = model_dir / mf.APPEARANCE_CHECKPOINT
    checksum = mf.capture_checksum(capture)
    tex_digest = texture_digest(capture)
    shape_digest = _shape_digest(shape_dir)
    shape_source = "pending" if shape_dir.name == PENDING_SHAPE else "model"

    ckpt = None
    if resume:
        try:
            ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise Deep4DError(f"{ckpt_path}: unreadable checkpoint ({str(e).splitlines()[0][:160]})") from None
        if ckpt.get("capture_checksum") != checksum or ckpt.get("texture_digest") != tex_digest:
            raise Deep4DError(f"{ckpt_path}: the checkpoint was trained on a different capture (or {capture.root} "
                              "changed since); train without --resume")
        widths = ckpt["widths"]
        cfg = dict(ckpt["settings"])
        schedule = [tuple(x) for x in ckpt["schedule"]]
        seed = int(ckpt["seed"])
    else:
        widths = widths or DEFAULT_APPEARANCE_WIDTHS
        if widths not in APPEARANCE_PRESETS:
            raise Deep4DError(f"--appearance-widths {widths!r}: choose {' or '.join(APPEARANCE_PRESETS)}")
        preset = choose_preset(capture, preset)
        cfg = {**APPEARANCE_PRESETS[widths], **APPEARANCE_BUDGETS[preset], "preset": preset, **(settings or {})}
        schedule = appearance_schedule(S, cfg)
        if epochs is not None:
            schedule = _scale_schedule(schedule, int(epochs))
    E = sum(n for _, _, n in schedule)

    # -- frames, latents, textures ----------------------------------------------------------------------
    split = shape.split
    frames, latents, is_train = [], [], []
    for s in capture.sequences:
        mu = shape.latents(s.name)[0]
        sp = split.get(s.name, {"train": list(range(s.frames)), "val": []})
        tr = set(int(i) for i in sp["train"])
        for t in range(s.frames):
            frames.append((s.name, t))
            latents.append(mu[t])
            is_train.append(t in tr)
    Z = np.asarray(latents, dtype=np.float32)
    is_train = np.asarray(is_train)
    tr_idx = np.flatnonzero(is_train)
    va_idx = np.flatnonzero(~is_train)
    if len(tr_idx) < 2:
        raise Deep4DError(f"{capture.root}: only {len(tr_idx)} training frame(s); a model needs more frames")
    cache_bytes = int((cache_mb if cache_mb is not None else 2048) * (1 << 20))
    store = TextureStore(capture, frames, S, cache_bytes=cache_bytes)
    t_read = time.monotonic()
    store.scan(is_train, progress=lambda st, d, n: say({"event": "progress", "stage": st, "done": d, "total": n})
               if d == n or d % 200 == 0 else None)
    read_seconds = time.monotonic() - t_read

    if ckpt is not None:
        config = dict(ckpt["config"])
        model = pa.Pose2Appearance(config)
        model.load_state_dict(ckpt["model"])
        init_info = ckpt.get("init", {})
    else:
        torch.manual_seed(seed)
        config = pa.make_config(cfg["arch"], S, LATENT_DIM, conv_widths=cfg.get("conv_widths"),
                                basis_k=int(cfg.get("basis_k", 64)), map_res=cfg.get("map_res"),
                                patterns=int(cfg.get("patterns", 2)))
        model = pa.Pose2Appearance(config)
        init_info = _init_appearance(torch, model, Z[tr_idx], store, tr_idx, RidgeCV, RIDGE_BIAS)
    model.to(dev)
    Zt = torch.as_tensor(Z, device=dev)
    lods = list(model.lods)

    lr0 = float(cfg.get("lr", LEARNING_RATE))
    opt = torch.optim.Adam(model.parameters(), lr=lr0, betas=tuple(cfg.get("betas", (0.9, 0.999))))
    sched = None
    if cfg.get("lr_schedule") == "plateau":
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5,
                                                           patience=max(2, int(cfg["patience"]) // 3), min_lr=1e-5)
    final_len = next((n for _, p, n in schedule if p == "final"), 1)
    final_start = sum(n for _, p, n in schedule if p != "final")

    def set_lr(e: int) -> None:
        """Cosine decay over the final phase (``lr_schedule: cosine``), the base rate before it."""
        if cfg.get("lr_schedule") == "cosine":
            t = min(max(e - final_start, 0) / max(final_len, 1), 1.0)
            for g in opt.param_groups:
                g["lr"] = lr0 * (float(cfg.get("lr_floor", 0.02)) + (1 - float(cfg.get("lr_floor", 0.02))) *
                                 0.5 * (1.0 + math.cos(math.pi * t)))
    gen = torch.Generator()
    gen.manual_seed(seed + 2)
    start_epoch, best_val, best_epoch, bad, history, prior_s = 0, math.inf, 0, 0, [], 0.0
    best_state = None
    stopped = None
    if ckpt is not None:
        start_epoch, best_val, best_epoch, bad, history, best_state, prior_s, stopped = _restore_loop(
            torch, ckpt, opt, sched, gen)

    n_params = pa.count_parameters(model)
    say({"event": "start", "capture": str(capture.root), "model_dir": str(model_dir), "widths": widths,
         "arch": config["arch"], "texture_size": S, "lods": lods, "map_res": config.get("map_res"),
         "stages": [f"{r}x{r}" for r in sorted({r for r, _, _ in schedule})], "epochs": E,
         "start_epoch": start_epoch, "frames": {"train": int(len(tr_idx)), "val": int(len(va_idx))},
         "parameters": n_params, "device": str(dev), "threads": int(torch.get_num_threads()),
         "read_seconds": round(read_seconds, 2), "deep4d": __version__, "torch": torch.__version__})

    # Epoch e (0-based) -> (resolution, phase, index within the phase, phase length).
    plan = []
    for r, phase, n in schedule:
        plan += [(r, phase, i, n) for i in range(n)]
    batch_default = int(cfg["batch"])
    by_res = {int(k): int(v) for k, v in (cfg.get("batch_by_res") or {}).items()}
    aux_w = float(cfg.get("aux_weight", 0.0))
    patience = int(cfg["patience"])

    def batch_for(r):
        b = batch_default
        for k, v in sorted(by_res.items()):
            if r >= k:
                b = v
        return b

    def targets(idx: np.ndarray, full, rs):
        """{r: (n, 3, r, r) float32 tensor} from the low-res store or the full-size batch."""
        out = {}
        ft = None
        for r in rs:
            if r <= store.low_res:
                out[r] = torch.as_tensor(store.low_at(idx, r), device=dev)
            else:
                if ft is None:
                    ft = torch.as_tensor(full, device=dev).permute(0, 3, 1, 2).float().mul_(1.0 / 255.0)
                out[r] = ft if r == S else F.avg_pool2d(ft, S // r)
        return out

    def evaluate_set(idx: np.ndarray, r: int, alpha: float) -> float:
        model.eval()
        se, n = 0.0, 0
        with torch.no_grad():
            for s0 in range(0, len(idx), 32):
                sel = idx[s0:s0 + 32]
                full = store.full(sel) if r > store.low_res else None
                T = targets(sel, full, [r])[r]
                y = model.images(Zt[torch.as_tensor(sel, device=dev)], r, alpha)[r]
                se += float(((y.clamp(0, 1) - T) ** 2).sum().double())
                n += T.numel()
        model.train()
        return se / max(n, 1)

    def make_checkpoint(epoch: int, finished: bool = False) -> dict:
        return {"format": APPEARANCE_CHECKPOINT_FORMAT, "version": 1, "deep4d": __version__, "widths": widths,
                "settings": cfg, "schedule": [list(x) for x in schedule], "seed": seed, "config": config,
                "capture_checksum": checksum, "texture_digest": tex_digest, "shape_digest": shape_digest,
                "shape_source": shape_source, "finished": finished, "init": init_info,
                **_loop_checkpoint(torch, epoch, model, opt, sched, gen, best_state, best_val, best_epoch, bad,
                                   history, stopped, prior_s + time.monotonic() - t_start)}

    def save_checkpoint(epoch: int) -> None:
        model_dir.mkdir(parents=True, exist_ok=True)
        _atomic_torch_save(torch, make_checkpoint(epoch), ckpt_path)
        say({"event": "checkpoint", "epoch": epoch, "path": str(ckpt_path)})

    measured = {}         # resolution -> seconds of its last epoch (for the ETA)

    def epoch_seconds(r, now_r, now_dt):
        if r in measured:
            return measured[r]
        return now_dt * (64 * 64 + r * r) / (64 * 64 + now_r * now_r)     # not seen yet: scale by texels

    epoch = start_epoch
    min_samples = int(cfg.get("min_epoch_samples", 0))
    with CancelWatch() as sig:
        model.train()
        while epoch < E and stopped is None:
            t_ep = time.monotonic()
            r, phase, i_phase, n_phase = plan[epoch]
            set_lr(epoch)
            B = batch_for(r)
            passes = max(1, math.ceil(min_samples / max(1, len(tr_idx))))
            order = torch.cat([torch.randperm(len(tr_idx), generator=gen) for _ in range(passes)]).numpy()
            order = tr_idx[order]
            batches = [order[s0:s0 + B] for s0 in range(0, len(order), B)]
            aux = [l for l in lods if l < r] if aux_w > 0 else []
            need_full = r > store.low_res
            loader = Prefetcher(store, batches) if need_full else None
            sums = np.zeros(2)
            n_seen = 0
            interrupted = False
            try:
                it = iter(loader) if loader is not None else iter([None] * len(batches))
                for k, (sel, full) in enumerate(zip(batches, it)):
                    if phase == "fade":
                        alpha = min(1.0, (i_phase + (k + 1) / len(batches)) / n_phase)
                    else:
                        alpha = 1.0
                    T = targets(sel, full, [r] + aux)
                    out = model.images(Zt[torch.as_tensor(sel, device=dev)], r, alpha, extra=aux)
                    recon = F.mse_loss(out[r], T[r])
                    loss = recon
                    if aux:
                        loss = loss + aux_w * sum(F.mse_loss(out[l], T[l]) for l in aux) / len(aux)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    sums += len(sel) * np.array([float(loss.detach()), float(recon.detach())])
                    n_seen += len(sel)
                    if sig.signum is not None:
                        interrupted = True
                        break
            finally:
                if loader is not None:
                    loader.close()
            if interrupted:
                save_checkpoint(epoch)
                name = sig.requested
                say({"event": "cancelled", "epoch": epoch, "signal": name, "checkpoint": str(ckpt_path)})
                raise Cancelled(f"training cancelled {sig.describe()}; checkpoint saved at {ckpt_path} "
                                f"(run train again with --resume to continue)", sig.signum)
            epoch += 1
            alpha = 1.0 if phase != "fade" else min(1.0, (i_phase + 1) / n_phase)
            val = evaluate_set(va_idx, r, alpha) if len(va_idx) else sums[1] / max(n_seen, 1)
            final = phase == "final"
            if final:
                if val < best_val * (1 - 1e-4):
                    best_val, best_epoch, bad = val, epoch, 0
                    best_state = _state_to_cpu(torch, model.state_dict())
                else:
                    bad += 1
                if sched is not None:
                    sched.step(val)
            dt = time.monotonic() - t_ep
            measured[r] = dt
            eta = sum(epoch_seconds(plan[e][0], r, dt) for e in range(epoch, E))
            rec = {"event": "epoch", "epoch": epoch, "epochs": E, "stage": f"{r}x{r}", "fade": round(alpha, 4),
                   "loss": float(sums[0] / max(n_seen, 1)), "recon": float(sums[1] / max(n_seen, 1)),
                   "val_mse": float(val), "val_psnr": _psnr(val),
                   "best_val_psnr": _psnr(best_val) if best_val < math.inf else None, "best_epoch": best_epoch,
                   "lr": float(opt.param_groups[0]["lr"]), "eta_s": round(eta, 2),
                   "elapsed_s": round(prior_s + time.monotonic() - t_start, 2)}
            history.append({k: rec[k] for k in ("epoch", "stage", "fade", "loss", "val_mse")})
            say(rec)
            if final and bad >= patience:
                stopped = "early stopping"
            elif epoch >= E:
                stopped = "epochs"
            if stopped is None and epoch % int(cfg["checkpoint_every"]) == 0:
                save_checkpoint(epoch)
    if stopped is None:
        stopped = "epochs"
    say({"event": "stopped", "epoch": epoch, "reason": stopped, "best_epoch": best_epoch})
    train_seconds = prior_s + time.monotonic() - t_start

    # -- the model folder ---------------------------------------------------------------------------------
    if best_state is not None:
        model.load_state_dict(best_state)
    model.to("cpu").eval()
    Zt = Zt.cpu()
    dev = torch.device("cpu")
    train_mse = evaluate_set(tr_idx, S, 1.0)
    val_mse = evaluate_set(va_idx, S, 1.0) if len(va_idx) else None
    summary = {"widths": widths, "arch": config["arch"], "texture_size": S, "lods": lods,
               "train_mse": train_mse, "val_mse": val_mse, "train_psnr": _psnr(train_mse),
               "val_psnr": _psnr(val_mse) if val_mse is not None else None, "best_epoch": best_epoch,
               "epochs_run": epoch, "stopped": stopped, "seconds": round(train_seconds, 2), "parameters": n_params}
    section = {
        "kind": "pose2appearance", "widths": widths, "arch": config["arch"], "texture_size": S, "lods": lods,
        "latent": "the shape part's mu of the frame (latents.npz), 128 values",
        "output": {"names": "lod_<size>", "shape": "(N, size, size, 4) float32",
                   "layout": "RGBA, rows from the bottom row to the top (Blender Image.pixels order), RGB = 8-bit "
                             "sRGB value / 255 clipped to [0, 1], alpha 1"},
        "network": {**config, "parameters": n_params, "activation": "leaky_relu 0.2",
                    "equalised_lr": True, "pixel_norm": True, "storage": "float16 patterns and basis"},
        "training": {"widths": widths, "stages": [list(x) for x in schedule], "epochs": E, "epochs_run": epoch,
                     "stopped": stopped, "batch": batch_default, "batch_by_res": by_res, "optimizer": "adam",
                     "lr": lr0, "lr_schedule": cfg.get("lr_schedule"), "aux_weight": aux_w,
                     "patience": patience, "min_epoch_samples": min_samples, "seed": seed,
                     "device": "cuda" if use_cuda else "cpu", "threads": int(torch.get_num_threads()),
                     "texture_cache_mb": cache_bytes >> 20, "texture_reads": int(store.reads),
                     "init": init_info, "seconds": round(train_seconds, 2)},
        "metrics": {"train_mse": train_mse, "val_mse": val_mse, "train_psnr": _psnr(train_mse),
                    "val_psnr": _psnr(val_mse) if val_mse is not None else None, "best_epoch": best_epoch,
                    "size": S, "units": "MSE of RGB in [0, 1] at full size (torch, before 8-bit rounding)"},
        "textures": {"digest": tex_digest, "frames": int(len(frames))},
    }
    files = write_appearance_part(torch, model_dir, shape_dir, model, section, Z[:4])
    return {"summary": summary, "files": files}


def _psnr(mse):
    if mse is None:
        return None
    return float(10.0 * math.log10(1.0 / max(float(mse), 1e-12)))


def _init_appearance(torch, model, Ztr: np.ndarray, store, tr_idx: np.ndarray, RidgeCV, ridge_bias) -> dict:
    """Latent normalisation; basis architecture: patterns from the mean texture, offset maps from the PCA of
    the training textures at the map resolution, coefficients from the ridge regression onto it."""
    F = torch.nn.functional
    mean_z = Ztr.mean(axis=0)
    std_z = Ztr.std(axis=0)
    std_z = np.where(std_z < 1e-6, 1.0, std_z)
    info = {}
    with torch.no_grad():
        model.z_mean.copy_(torch.as_tensor(mean_z))
        model.z_std.copy_(torch.as_tensor(std_z))
        mean_full = torch.as_tensor(store.mean).permute(2, 0, 1)[None].float()        # (1, 3, S, S)
        if model.arch == "conv":
            colour = mean_full.mean(dim=(0, 2, 3))
            for head in model.heads:
                head.bias.copy_(colour)
            return info
        S, R, K = model.texture_size, model.R, model.K
        mean_R = F.avg_pool2d(mean_full, S // R) if S > R else mean_full
        model.patterns[0].copy_(mean_full[0])
        if model.J > 1:
            smooth = F.interpolate(mean_R, size=(S, S), mode="bilinear", align_corners=False) if S > R else mean_R
            model.patterns[1].copy_((mean_full - smooth)[0])
        X = store.low_at(tr_idx, R).reshape(len(tr_idx), -1) - mean_R.numpy().reshape(1, -1)
        pm, comps, sigma, _ = fit_pca(X, K)
        k = len(sigma)
        zn = (Ztr - mean_z) / std_z
        coeff = ((X - pm) @ comps.T) / sigma                 # (N, k), unit variance
        r = RidgeCV().fit(zn, coeff * sigma)
        W = r.W[:-1] / sigma                                 # (L, k)
        b = r.W[-1] * ridge_bias / sigma
        J = model.J
        basis = np.zeros((K, 3 * (J + 1), R, R), dtype=np.float32)
        basis[:k, 3 * J:] = (comps * sigma[:, None]).reshape(k, 3, R, R)
        model.basis.copy_(torch.as_tensor(basis))
        model.map_bias[3 * J:].copy_(torch.as_tensor(pm.reshape(3, R, R), dtype=torch.float32))
        model.coef_skip.weight.zero_()
        model.coef_skip.weight[:k].copy_(torch.as_tensor(W.T, dtype=torch.float32))
        model.coef.bias.zero_()
        model.coef.bias[:k].copy_(torch.as_tensor(b, dtype=torch.float32))
        info = {"pca_components": int(k), "ridge_lambda": float(r.lam),
                "pca_energy": float((sigma ** 2).sum() / max(float((X - pm).var(axis=0).sum()), 1e-30))}
    return info


def write_appearance_part(torch, model_dir: Path, shape_dir: Path, model, section: dict, z_check: np.ndarray) -> dict:
    """The shape part's files + the appearance part, built beside MODEL_DIR and swapped into place.

    The appearance training checkpoint is not kept in the finished folder (a finished appearance training is
    not resumed; ``appearance.pt`` holds the weights), so the old folder's goes with it."""
    from .models.pose2appearance import export_onnx
    build = model_dir.parent / f".{model_dir.name}.build-{uuid.uuid4().hex[:8]}"
    build.mkdir(parents=True)
    try:
        manifest = json.loads((shape_dir / mf.MODEL_JSON).read_text(encoding="utf-8"))
        for key, name in {**mf.DEFAULT_FILES, **manifest.get("files", {})}.items():
            if key.startswith("appearance"):
                continue
            src = shape_dir / name
            if src.is_file():
                shutil.copy2(src, build / name)
        onnx_path = build / mf.APPEARANCE_ONNX
        export_onnx(model, onnx_path)
        _verify_appearance_onnx(torch, model, onnx_path, z_check)
        torch.save({"format": "deep4d-pose2appearance-weights", "config": model.config,
                    "state_dict": _state_to_cpu(torch, model.state_dict())}, build / mf.APPEARANCE_WEIGHTS)
        manifest["parts"] = ["shape", "appearance"]
        manifest["appearance"] = section
        manifest["files"] = {**{k: v for k, v in manifest.get("files", {}).items() if not k.startswith("appearance")},
                             **mf.APPEARANCE_FILES}
        write_json_atomic(build / mf.MODEL_JSON, manifest)
        files = {p.name: p.stat().st_size for p in sorted(build.iterdir())}
        _swap_into_place(build, model_dir)
    except BaseException:
        shutil.rmtree(build, ignore_errors=True)
        raise
    return files


def _verify_appearance_onnx(torch, model, path: Path, z: np.ndarray) -> None:
    """Every level of the exported decoder gives what torch gives (float16 storage: within 2/255)."""
    try:
        import onnxruntime as ort
    except ImportError:
        return
    z = np.ascontiguousarray(z, dtype=np.float32)
    with torch.no_grad():
        ref = model(torch.as_tensor(z))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    outs = sess.run([f"lod_{s}" for s in model.lods], {"latent": z})
    for s, o in zip(model.lods, outs):
        t = ref[s].clamp(0, 1).permute(0, 2, 3, 1).numpy()
        err = float(np.abs(o[..., :3] - t).max())
        if o.shape != (len(z), s, s, 4) or err > 2.0 / 255 or not np.all(o[..., 3] == 1.0):
            raise Deep4DError(f"{path}: the exported ONNX model disagrees with the trained network at {s}x{s} "
                              f"(max difference {err:.2e}); please report this")
