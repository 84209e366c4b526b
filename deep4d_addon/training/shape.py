"""The shape part (Pose2Shape): its network, optimiser and step, and its validation, for the loop.

The loop (``loop.py``) runs it; :func:`train_shape` wires the two together.  Under torchrun each rank holds
the whole training set and trains its DistributedSampler share with DistributedDataParallel.  Its other jobs
live beside it: the data and the split (``shapedata``), the network's start (``shapenet``), a corrective
model's gates (``gates``) and the model folder it writes (``shapemanifest``).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..model import checksums
from ..model import duplicates
from ..model import modelfile as mf
from ..io.capture import Capture
from ..core.errors import Deep4DError
from . import checkpoint
from .config import (CHECKPOINT_FORMAT, LEARNING_RATE, import_torch, set_threads, shape_settings,
                     shape_threads, use_cuda)
from . import lock
from .gates import ShapeGates
from .loop import Loop, Part, Ranks
from .modelfolder import check_model_dir, check_model_writable
from .shapedata import ShapeData, residual
from .shapemanifest import ShapeManifest
from .shapenet import new_model


class ShapePart(ShapeData, ShapeGates, ShapeManifest, Part):
    """Pose2Shape for the loop: loss = mean squared vertex error / the capture's shape variance + omega * KL,
    validated by the vertex RMSE (metres) of the validation frames."""
    name = "shape"
    min_improvement = 1e-5
    history_keys = ("epoch", "loss", "recon", "kl", "val_rmse")

    def __init__(self, torch, capture: Capture, model_dir: Path, ckpt, *, variant, preset, cfg, seed, cuda,
                 dev, ranks: Ranks, t_start: float, split_spec: dict | None = None):
        self.split_spec = dict(split_spec or {})
        self.torch, self.capture, self.model_dir, self.ranks, self.t_start = torch, capture, model_dir, ranks, t_start
        self.variant, self.preset, self.cfg, self.seed, self.cuda, self.dev = variant, preset, cfg, seed, cuda, dev
        self.ckpt_path = model_dir / mf.CHECKPOINT
        self.checksum = checksums.capture_checksum(capture)
        self.epochs, self.patience = int(cfg["epochs"]), int(cfg["patience"])
        self.checkpoint_every = int(cfg["checkpoint_every"])
        self._data(ckpt)
        self._model(ckpt)
        self._targets()
        self._optimiser()
        self.epoch_times = []

    # -- the network, its targets and optimiser -----------------------------------------------------------

    def _model(self, ckpt) -> None:
        """A new model or the checkpoint's; under torchrun rank 0's buffers and weights on every rank."""
        torch = self.torch
        if ckpt is None:
            corrective = None if self.base is None else {"base": self.base, "pca": self.pca, "local": self.local}
            self.model, self.config = new_model(torch, self.cfg, self.variant, self.pose, self.Xtr_np,
                                                self.data.targets[self.data.train_idx], self.V, self.seed,
                                                corrective)
        else:
            from .networks.pose2shape import Pose2Shape, corrective_base
            self.config = dict(ckpt["config"])
            self.model = Pose2Shape(self.config)
            self.model.load_state_dict(ckpt["model"])
            if self.model.corrective:
                self.base = corrective_base(self.model)
                self.data.targets = residual(self.base, self.data)
                self.input_choice, self.gate_choice = ckpt.get("input_choice"), None
        self.shape_var = float(self.config["shape_variance"])
        # Broadcast what rank 0 computed so every rank trains on identical buffers (on the device: nccl needs it).
        self.model.to(self.dev)
        self.ranks.init(torch, self.dev, "nccl" if self.cuda else "gloo")
        if self.ranks.distributed:
            import torch.distributed as dist
            for b in self.model.buffers():
                dist.broadcast(b, 0)
            for p in self.model.parameters():
                dist.broadcast(p.data, 0)

    def _target_of(self, idx):
        """(outputs the network should give, squared error outside them) for frames ``idx``: PCA coefficients in
        sigma units plus the per-frame remainder outside the basis, or the normalised coordinates."""
        Yc = self.data.targets[idx].astype(np.float64) - self.out_mean
        if self.model.pca:
            C = (Yc @ self.B.T) / self.sig2
            rest = np.maximum((Yc ** 2).sum(axis=1) - ((C ** 2) * self.sig2).sum(axis=1), 0.0)
            return C.astype(np.float32), rest
        return (Yc / self.out_s).astype(np.float32), np.zeros(len(idx))

    def _targets(self) -> None:
        torch, data, dev, model = self.torch, self.data, self.dev, self.model
        with torch.no_grad():
            self.out_mean = model.out_mean.double().cpu().numpy()
            if model.pca:
                self.B = model.basis.double().cpu().numpy()              # (K, 3V) = sigma_k * u_k
                self.sig2 = weight_np = (self.B ** 2).sum(axis=1)        # loss weight per output (m^2 per unit)
            else:
                self.out_s = float(model.out_scale)
                weight_np = np.full(3 * self.V, self.out_s * self.out_s)
        Ttr_np, self.rest_tr = self._target_of(data.train_idx)
        Tva_np, self.rest_va = self._target_of(data.val_idx) if len(data.val_idx) else (None, None)
        self.Xtr = torch.as_tensor(self.Xtr_np, device=dev)
        self.Ttr = torch.as_tensor(Ttr_np, device=dev)
        self.Xva = torch.as_tensor(data.features[data.val_idx], device=dev) if Tva_np is not None else None
        self.Tva = torch.as_tensor(Tva_np, device=dev) if Tva_np is not None else None
        self.weight = torch.as_tensor(weight_np, dtype=torch.float32, device=dev)

    def _optimiser(self) -> None:
        torch, cfg, model = self.torch, self.cfg, self.model

        class Step(torch.nn.Module):
            def __init__(self, m):
                super().__init__()
                self.m = m

            def forward(self, x, velocity_scale=None):
                mu, logvar, z = self.m(x, sample=True, velocity_scale=velocity_scale)
                return self.m.outputs(z), mu, logvar

        self.step_module = Step(model)
        if self.ranks.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP
            self.step_module = DDP(self.step_module, device_ids=[self.dev.index] if self.cuda else None)
        try:
            self.opt = torch.optim.Adam(model.parameters(), lr=LEARNING_RATE, fused=True)
        except (RuntimeError, TypeError, ValueError):      # no fused kernel for this device / build
            self.opt = torch.optim.Adam(model.parameters(), lr=LEARNING_RATE)
        self.sched = None
        if cfg.get("lr_schedule") == "plateau":
            self.sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
                self.opt, mode="min", factor=0.5, patience=max(3, int(cfg["patience"]) // 3), min_lr=1e-5)
        self.omega = float(cfg["kl_weight"])
        # The gradient's norm is clipped to this before each step (0: not clipped; see config.VARIANT_SETTINGS).
        self.grad_clip = float(cfg.get("grad_clip") or 0.0)
        self.batch = int(cfg["batch"])
        # Velocity dropout: this fraction of each batch is trained with its velocity inputs at the training
        # mean, so the network also gives a pose-only prediction, which the velocity gate falls back to.
        self.vdrop = float(cfg.get("velocity_dropout") or 0.0) if model.vgate_input else 0.0
        self.passes = max(1, math.ceil(int(cfg.get("min_epoch_samples", 0)) / max(1, len(self.Xtr))))
        self.best_state = checkpoint.state_to_cpu(model.state_dict())
        self.gen = torch.Generator()
        self.gen.manual_seed(self.seed + 1)
        self.sampler = None
        if self.ranks.distributed:
            from torch.utils.data import DistributedSampler
            self.sampler = DistributedSampler(range(len(self.Xtr)), num_replicas=self.ranks.world,
                                              rank=self.ranks.rank, shuffle=True, seed=self.seed)

    # -- what the loop calls -----------------------------------------------------------------------------

    def notices(self) -> list:
        rep = self.split_report
        which = "test" if rep["test"]["frames"] else "val"
        msg = duplicates.duplicate_warning(rep[which], "test" if which == "test" else "validation")
        return [{"kind": "near_duplicates", "message": msg}] if msg else []

    def start_record(self, start_epoch: int) -> dict:
        n_val = 0 if self.Xva is None else len(self.Xva)
        return {"capture": str(self.capture.root), "model_dir": str(self.model_dir), "variant": self.variant,
                "preset": self.preset, "device": str(self.dev), "world_size": self.ranks.world,
                "epochs": self.epochs, "start_epoch": start_epoch,
                "frames": {"train": int(len(self.Xtr)), "val": int(n_val), "test": int(len(self.data.test_idx))}, "vertices": self.V,
                "joints": self.capture.num_joints,
                "pca_components": self.config["pca_k"] if self.model.pca else None, "deep4d": __version__,
                "torch": self.torch.__version__}

    def _order(self, e: int):
        torch = self.torch
        if self.sampler is not None:
            self.sampler.set_epoch(e)
            order = torch.as_tensor(list(iter(self.sampler)), dtype=torch.long)
        else:
            order = torch.randperm(len(self.Xtr), generator=self.gen)
        if self.passes > 1:      # small captures: an epoch is several passes, so it is worth a validation
            order = torch.cat([order] + [order[torch.randperm(len(order), generator=self.gen)]
                                         for _ in range(self.passes - 1)])
        return order

    def run_epoch(self, e: int, stop) -> dict | None:
        from .networks.pose2shape import kl_divergence
        torch, V = self.torch, self.V
        order = self._order(e)
        sums = torch.zeros(3, dtype=torch.float64, device=self.dev)
        n_seen = 0
        for s0 in range(0, len(order), self.batch):
            idx = order[s0:s0 + self.batch].to(self.dev)
            vs = None
            if self.vdrop:
                vs = (torch.rand(len(idx), generator=self.gen) >= self.vdrop).to(self.Xtr.dtype).to(self.dev)
            out, mu, logvar = self.step_module(self.Xtr[idx], vs)
            recon = (((out - self.Ttr[idx]) ** 2) * self.weight).sum(dim=1).mean() / (V * self.shape_var)
            kl = kl_divergence(mu, logvar)
            loss = recon + self.omega * kl
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if self.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
            self.opt.step()
            with torch.no_grad():
                sums += len(idx) * torch.stack([loss.detach(), recon.detach(), kl.detach()]).double()
            n_seen += len(idx)
            if stop():
                return None
        means = sums.cpu().numpy() / max(n_seen, 1)
        return {"loss": float(means[0]), "recon": float(means[1]), "kl": float(means[2])}

    def rmse(self, X, T, rest, mu=None) -> float:
        """Vertex RMSE (metres) of the frames ``X`` (or latents ``mu``) with targets ``T`` and remainders
        ``rest``.  A corrective model's latents go through its gate, as the exported encoder's do."""
        model = self.model
        model.eval()
        with self.torch.no_grad():
            if mu is None:
                mu = model.encode_gated(X)
            err = (((model.outputs(mu) - T) ** 2) * self.weight).sum(dim=1).double().cpu().numpy()
        model.train()
        return float(math.sqrt((err + rest).mean() / self.V))

    def validate(self, e: int, means: dict) -> float:
        if self.Xva is not None:
            return self.rmse(self.Xva, self.Tva, self.rest_va)
        return float(math.sqrt(means["recon"] * self.shape_var))

    def epoch_fields(self, e: int, val: float, means: dict, best_val: float) -> dict:
        return {**means, "val_rmse": val, "best_val_rmse": best_val}

    def eta(self, e: int, seconds: float) -> float:
        self.epoch_times.append(seconds)
        recent = self.epoch_times[-10:]
        return sum(recent) / len(recent) * (self.epochs - (e + 1))

    def header(self) -> dict:
        return {"format": CHECKPOINT_FORMAT, "version": checkpoint.VERSION, "deep4d": __version__,
                "variant": self.variant, "preset": self.preset, "settings": self.cfg, "seed": self.seed,
                "capture_checksum": self.checksum, "split": self.split, "protocol": self.protocol,
                "input": self.pose_spec, "input_choice": self.input_choice,
                "config": self.config}


def train_shape(capture_path, model_dir, *, preset: str = "auto", device: str = "auto", resume: bool = False,
                variant: str | None = None, epochs: int | None = None, seed: int = 0, kl_weight: float | None = None,
                threads: int | None = None, emit=None, settings: dict | None = None, pending: bool = False,
                split: dict | None = None, keep_checkpoint: bool = False) -> dict:
    """Train Pose2Shape on a capture and write MODEL_DIR.  Returns the result dict (see the package docstring;
    {} on a torchrun worker other than rank 0).

    ``settings`` overrides preset/variant settings by key (experiments and tests).  ``pending``: the finished
    shape part goes to MODEL_DIR/.pending-shape (an appearance part follows, see ``train``) instead of
    replacing MODEL_DIR.  ``split``: how to split the frames, ``{"kind", "held_out", "seed" (default: ``seed``),
    "val_fraction", "test_fraction"}`` (see ``protocol.make_split``); a resumed training keeps its own.
    ``keep_checkpoint``: the finished folder keeps checkpoint.pt and shape.pt (else only what playback reads).
    """
    torch = import_torch()
    t_start = time.monotonic()
    ranks = Ranks()
    cuda = use_cuda(torch, device)
    dev = torch.device(f"cuda:{ranks.local_rank}" if cuda else "cpu")
    if cuda:
        torch.cuda.set_device(dev)
    capture = Capture.open(capture_path)
    model_dir = check_model_dir(Path(model_dir).absolute(), [capture.root])
    with lock.held(model_dir, ranks.rank):
        if ranks.rank == 0:
            check_model_dir(model_dir, [capture.root])       # again, under the lock
            check_model_writable(model_dir)
        return _train_shape(torch, capture, model_dir, ranks, cuda, dev, t_start, preset=preset, resume=resume,
                            variant=variant, epochs=epochs, seed=seed, kl_weight=kl_weight, threads=threads,
                            emit=emit, settings=settings, pending=pending, split=split,
                            keep_checkpoint=keep_checkpoint)


def _train_shape(torch, capture, model_dir, ranks, cuda, dev, t_start, *, preset, resume, variant, epochs, seed,
                 kl_weight, threads, emit, settings, pending, split=None, keep_checkpoint=False) -> dict:
    ckpt = None
    if resume:
        ckpt = checkpoint.load(torch, model_dir / mf.CHECKPOINT, CHECKPOINT_FORMAT, what="training checkpoint",
                               capture_root=capture.root, checksum=checksums.capture_checksum(capture),
                               expect={"variant": variant})
        variant, preset, cfg, seed = ckpt["variant"], ckpt["preset"], dict(ckpt["settings"]), int(ckpt["seed"])
    else:
        variant, preset, cfg = shape_settings(capture, variant, preset, kl_weight, settings)
    set_threads(torch, threads, shape_threads(cfg, cuda, ranks.local_world))
    if epochs is not None:
        if epochs < 1:
            raise Deep4DError("--epochs must be at least 1")
        cfg["epochs"] = int(epochs)
    part = ShapePart(torch, capture, model_dir, ckpt, variant=variant, preset=preset, cfg=cfg, seed=seed, cuda=cuda,
                     dev=dev, ranks=ranks, t_start=t_start, split_spec=split)
    loop = Loop(part, emit, ckpt, ranks).run()
    if ranks.rank != 0:
        return {}
    return part.finish(loop, pending, keep_checkpoint)
