"""What a training run is configured by: presets, variant settings, the appearance growth schedule, the device
and the threads.  No torch at import time (:func:`import_torch` brings it in, with a message naming the Python
when it is missing)."""
from __future__ import annotations

import math
import os
import sys

import numpy as np

from ..io.capture import Capture
from ..core.errors import Deep4DError

LATENT_DIM = 128
LEARNING_RATE = 1e-3
CHECKPOINT_FORMAT = "deep4d-train-checkpoint"
APPEARANCE_CHECKPOINT_FORMAT = "deep4d-appearance-checkpoint"
PENDING_SHAPE = ".pending-shape"      # inside MODEL_DIR: a new shape part waiting for its appearance part
PARTS = ("shape", "appearance")
DEVICES = ("auto", "cpu", "cuda")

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
# corrective (issue 13): deep4d+ trained on what a base misses (deep4d_addon/model/shapebase.py); the velocity lags
# are chosen on the validation frames among ``lag_choices`` (a ridge from each input to the residual).  The
# skinned base's residual takes ``pca_scale`` times the preset's principal components, stored as float16.
# Measured on the demo capture (seed 1, 390 training frames, 2 busy cores): the components' floor on the test
# frames is 2.15 mm at K = 96, 1.96 at 128, 1.74 at 192, 1.64 at 256, but a decode reads the whole basis (in
# float32 once loaded), so its time grows with K: K = 192 gave 2.94 mm test at 1.7-1.9x deep4d+'s decode time,
# K = 96 3.03 mm (deep4d+ 3.08).  ``corrective_frames``: "root" (every corrective in the root frame) or "joint"
# (in the frame of the joint each vertex rides on, shapebase.rigid_frames); joint frames measured no better
# (2.94 against 2.97 mm test at K = 192, the same within 1% on five unseen mocap motions) and cost a further
# 1.2-1.4x in decode time.  The longest lag of 32 frames took the linear corrective's test RMSE from 4.24 to
# 3.98 mm.  ``skin_joints``: each vertex of the skinned base on its 4 nearest joints (shapebase.fit_lbs_base).
# ``grad_clip``: the gradient's norm is clipped to 2 before each Adam step.  Without it, random split seed 4 of
# that capture diverged at the full rate (epoch 103: gradient norm 1-3 a step, then 8e4, then 1e12; the loss
# 0.05 -> 1.6e9), so the best epoch stayed 78 and the run stopped at 158 (test 3.44 mm against the ridge's 2.98);
# the learning rate had not been lowered yet (the plateau schedule was not the cause).  Chosen on the validation
# frames of 5 random and 5 block splits (mean validation RMSE): no clip 3.770 mm, clip 10 3.792, 5 3.772,
# 2 3.755 (test, random split: 2.73 +- 0.08 mm against the ridge's 3.38, per seed 0.70-0.91x; was 2.90 +- 0.31,
# 0.71-1.15x).  On the landmark captures (crane, horse; 5 random + 5 block splits each) no step's norm
# exceeds 0.34, so it never clips there and their models are unchanged.
# ``velocity_dropout``: in this fraction of each batch the frames' velocity features are set to the training
# mean (normalised: zero), so the one network also predicts from the pose alone; the velocity gate then scales
# the velocity inputs (Pose2Shape ``vgate_on: "input"``) and unseen velocities fall back to that pose-only
# prediction instead of the base.  Chosen on the validation frames of the demo capture's 5 random and 5 block
# splits (mean validation RMSE): none 3.746 mm, 0.05 3.749, 0.1 3.709, 0.2 3.715, 0.3 3.723, 0.5 3.791.  On
# their test frames 0.1 took block from 7.94 to 7.23 mm (the held-out jump block 17.1 -> 13.4 mm on seed 1)
# and random from 2.91 to 2.95 mm.
VARIANT_SETTINGS = {
    "corrective": {"velocity_lags": [1, 2, 4, 8, 16, 32], "lag_choices": [[], [1, 4, 8, 16], [1, 2, 4, 8, 16, 32]],
                   "decoder": "pca", "skip": True, "enc_skip": True, "linear_init": True, "lr_schedule": "plateau",
                   "kl_weight": 1e-6, "corrective": True, "pca_scale": 0.75, "corrective_frames": "root",
                   "skin_joints": 4, "grad_clip": 2.0, "velocity_dropout": 0.1, "base_rig": "classic"},
    "deep4d+": {"velocity_lags": [1, 4, 8, 16], "decoder": "pca", "skip": True, "enc_skip": True,
                "linear_init": True, "lr_schedule": "plateau", "kl_weight": 1e-6},
    "paper": {"velocity_lags": [], "decoder": "vertices", "skip": False, "enc_skip": False, "linear_init": False,
              "lr_schedule": "constant", "kl_weight": 1e-6},
}
DEFAULT_VARIANT = "corrective"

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


# ``--preset auto`` is ``demo`` at every capture size.  It used to be ``tiny`` below 300 frames, where ``tiny`` is
# no faster than ``demo`` (within +-20 %, either way, run to run) and no more accurate: its
# ``min_epoch_samples`` makes an epoch of a small capture several passes at batch 16 (>= 16 steps) against
# ``demo``'s one pass at batch 32, so each epoch costs 2.5-3.5x more, which its shorter patience only evens
# out; the fewer the frames, the more passes (a 48-frame capture: 9).  ``tiny`` is much faster only on large
# captures, where it is worse.  Measured on 2 shared CPU cores, ``train CAPTURE OUT --parts shape --preset P
# --threads 1``: the result's seconds (tiny and demo alternated, two runs each, load 2.6-3.8), epochs run
# until early stopping, test RMSE:
#     capture (frames, vertices)       tiny                        demo                        full
#     synth tiny (80, 935)             2.7, 3.0 s; 44; 12.5 mm     1.8, 3.2 s; 99; 12.7 mm     7.1 s; 183; 12.1 mm
#     synth demo "run" (120, 3,731)    7.0, 6.0 s; 141; 4.14 mm    8.7, 6.7 s; 408; 4.14 mm    -
#     synth demo "walk" (180, 3,731)   6.0, 6.3 s; 68; 2.17 mm     5.0, 4.9 s; 134; 2.08 mm    8.2 s; 194; 2.08 mm
#     synth demo (600, 3,731)          11.3 s; 134; 3.80 mm        60.7 s; 691; 3.25 mm        -
# (the 600-frame row and ``full`` in an earlier session at load 3-4.6, where demo took 3.3 s and 5.8 s on the
# first and third captures).  The appearance part of synth tiny (``--parts appearance --threads 1``): tiny
# 13.1 s, 10.4 s CPU, test 38.9 dB; demo 10.7 s, 7.5 s CPU, 39.0 dB.  ``full`` (512-wide layers, patience
# 120) was slower than ``demo`` wherever it ran, so auto never picks it.
def choose_preset(capture: Capture, preset: str) -> str:
    """The preset a training runs with: ``preset``, or for ``auto`` the one measured no slower than ``demo`` at
    the capture's size, which is ``demo`` itself (see above)."""
    if preset != "auto":
        if preset not in PRESETS:
            raise Deep4DError(f"--preset {preset!r}: choose auto, {', '.join(PRESETS)}")
        return preset
    return "demo"


def use_cuda(torch, device: str) -> bool:
    """Whether to train on CUDA for ``--device`` (auto, cpu, cuda); ``cuda`` without a CUDA device is refused."""
    if device not in DEVICES:
        raise Deep4DError(f"--device {device!r}: choose auto, cpu or cuda")
    if device == "cuda" and not torch.cuda.is_available():
        raise Deep4DError(f"--device cuda: no CUDA device is available to the torch in {sys.executable}")
    return device == "cuda" or (device == "auto" and torch.cuda.is_available())


def set_threads(torch, threads: int | None, default: int) -> None:
    if threads is not None and int(threads) < 1:
        raise Deep4DError(f"--threads {threads}: give at least 1")
    torch.set_num_threads(max(1, int(threads if threads is not None else default)))


def shape_threads(cfg: dict, cuda: bool, local_world: int) -> int:
    """Threads when ``--threads`` is not given: all cores (os.cpu_count(), shared among local torchrun workers)
    for the paper variant, whose 3V-wide layers gain from them; one for deep4d+, whose steps are small matrices:
    measured on 2 cores, one thread is as fast (2.1 vs 2.1-3.8 ms a step) and stays so when another process is
    busy, where two threads wait on each other (3.8-214 ms a step)."""
    if cfg["decoder"] == "pca" and not cuda:
        return 1
    return max(1, (os.cpu_count() or 1) // max(1, local_world))


def appearance_threads() -> int:
    return os.cpu_count() or 1


def shape_settings(capture: Capture, variant: str | None, preset: str, kl_weight, settings) -> tuple:
    """(variant, preset, settings) of a new shape training: the preset's and the variant's, then overrides."""
    from .networks.pose2shape import VARIANTS
    variant = variant or DEFAULT_VARIANT
    if variant not in VARIANTS:
        raise Deep4DError(f"--variant {variant!r}: choose {' or '.join(VARIANTS)}")
    preset = choose_preset(capture, preset)
    cfg = {**PRESETS[preset], **VARIANT_SETTINGS[variant]}
    if variant == "paper":
        cfg["enc_hidden"], cfg["dec_hidden"] = cfg["paper_enc_hidden"], cfg["paper_dec_hidden"]
    if kl_weight is not None:
        if not math.isfinite(float(kl_weight)) or float(kl_weight) < 0:
            raise Deep4DError(f"--kl-weight {kl_weight}: give a finite number, 0 or more")
        cfg["kl_weight"] = float(kl_weight)
    cfg.update(settings or {})
    return variant, preset, cfg


def check_widths(widths: str) -> str:
    if widths not in APPEARANCE_PRESETS:
        raise Deep4DError(f"--appearance-widths {widths!r}: choose {' or '.join(APPEARANCE_PRESETS)}")
    return widths


def appearance_settings(capture: Capture, widths: str | None, preset: str, settings) -> tuple:
    """(widths, settings) of a new appearance training: the widths preset, the capture preset's budget, overrides."""
    widths = check_widths(widths or DEFAULT_APPEARANCE_WIDTHS)
    preset = choose_preset(capture, preset)
    return widths, {**APPEARANCE_PRESETS[widths], **APPEARANCE_BUDGETS[preset], "preset": preset, **(settings or {})}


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


def scale_schedule(schedule: list, total: int) -> list:
    """The same phases with ``total`` epochs in all, shared as the preset shares them (at least 1 each)."""
    n = len(schedule)
    if total < n:
        raise Deep4DError(f"--appearance-epochs {total}: growing to the full size takes {n} phases, at least one "
                          f"epoch each (give {n} or more)")
    weights = np.array([max(e, 1) for _, _, e in schedule], dtype=np.float64)
    extra = np.floor((total - n) * weights / weights.sum()).astype(int)
    extra[-1] += total - n - int(extra.sum())
    return [(r, p, 1 + int(x)) for (r, p, _), x in zip(schedule, extra)]


def epoch_plan(schedule: list) -> list:
    """Epoch e (0-based) -> (resolution, phase, index within the phase, phase length)."""
    plan = []
    for r, phase, n in schedule:
        plan += [(r, phase, i, n) for i in range(n)]
    return plan
