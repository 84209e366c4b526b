"""The appearance part (Pose2Appearance): trained on the shape part's latents, growing from 4x4 to the texture
size (each new block faded in, then stabilised; early stopping in the final phase only).

The loop (``loop.py``) runs it; :func:`train_appearance` wires the two together.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..model import checksums
from ..model import modelfile as mf
from ..io.capture import Capture
from ..evaluation.metrics import psnr
from ..core.errors import Deep4DError
from . import checkpoint
from .config import (APPEARANCE_CHECKPOINT_FORMAT, LATENT_DIM, LEARNING_RATE, appearance_schedule,
                     appearance_settings, appearance_threads, epoch_plan, import_torch, scale_schedule, set_threads,
                     use_cuda)
from . import lock
from .loop import Loop, Part, emit_stdout
from .modelfolder import (PENDING_SHAPE, check_model_dir, check_model_writable, check_shape_source, shape_digest,
                          write_appearance_part)
from .shapenet import fit_pca


UNSEEN_K = 16        # training frames blended for a pose far from them (measured on the demo under 5 unseen clips:
                     # PSNR +0.1 to +0.6 dB over the best of the mean and the nearest texture; k = 64 about the same)


def init_appearance(torch, model, Ztr: np.ndarray, store, tr_idx: np.ndarray) -> dict:
    """Latent normalisation; basis architecture: patterns from the mean texture, offset maps from the PCA of
    the training textures at the map resolution, coefficients from the ridge regression onto it."""
    from ..model.ridge import RIDGE_BIAS, RidgeCV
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
        b = r.W[-1] * RIDGE_BIAS / sigma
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


class AppearancePart(Part):
    """Pose2Appearance for the loop: loss = MSE of the stage's output (+ ``aux_weight`` x the lower levels'),
    validated by the MSE of the validation frames at the stage's resolution."""
    name = "appearance"
    min_improvement = 1e-4
    history_keys = ("epoch", "stage", "fade", "loss", "val_mse")

    def __init__(self, torch, capture: Capture, model_dir: Path, shape_dir: Path, ckpt, *, source: dict, widths,
                 cfg, schedule, seed, cuda, cache_mb, say, t_start: float):
        """``source``: what was checked before (``texture_size``, ``shape``: the shape ModelFolder,
        ``checksum``, ``texture_digest``)."""
        self.torch, self.capture, self.model_dir, self.shape_dir = torch, capture, model_dir, shape_dir
        self.widths, self.cfg, self.schedule, self.seed, self.cuda = widths, cfg, schedule, seed, cuda
        self.say, self.t_start = say, t_start
        self.dev = torch.device("cuda" if cuda else "cpu")
        self.S, self.shape = source["texture_size"], source["shape"]
        self.checksum, self.tex_digest = source["checksum"], source["texture_digest"]
        self.ckpt_path = model_dir / mf.APPEARANCE_CHECKPOINT
        self.shape_digest = shape_digest(shape_dir)
        self.shape_source = "pending" if shape_dir.name == PENDING_SHAPE else "model"
        self.epochs = sum(n for _, _, n in schedule)
        self.plan = epoch_plan(schedule)
        self.patience, self.checkpoint_every = int(cfg["patience"]), int(cfg["checkpoint_every"])
        self.batch_default = int(cfg["batch"])
        self.by_res = {int(k): int(v) for k, v in (cfg.get("batch_by_res") or {}).items()}
        self.aux_w = float(cfg.get("aux_weight", 0.0))
        self.min_samples = int(cfg.get("min_epoch_samples", 0))
        self.measured = {}         # resolution -> seconds of its last epoch (for the ETA)
        self._frames(cache_mb)
        self._model(ckpt)
        self._optimiser()

    # -- set-up ----------------------------------------------------------------------------------------

    def _frames(self, cache_mb) -> None:
        """Every frame's latent (the shape part's mu), its split, and the textures read once."""
        from ..io.textures import TextureStore
        capture, split = self.capture, self.shape.split
        # The shape part's split: training frames train, validation frames choose the epoch, test frames are
        # never looked at (a model from before test splits has none: every other frame validates, as then).
        frames, latents, role = [], [], []
        for s in capture.sequences:
            mu = self.shape.mu(s.name)
            sp = split.get(s.name, {"train": list(range(s.frames)), "val": []})
            tr = set(int(i) for i in sp["train"])
            te = set(int(i) for i in sp.get("test", []))
            for t in range(s.frames):
                frames.append((s.name, t))
                latents.append(mu[t])
                role.append("train" if t in tr else "test" if t in te else "val")
        self.frames = frames
        self.Z = np.asarray(latents, dtype=np.float32)
        role = np.asarray(role)
        is_train = role == "train"
        self.tr_idx = np.flatnonzero(is_train)
        self.va_idx = np.flatnonzero(role == "val")
        self.te_idx = np.flatnonzero(role == "test")
        if len(self.tr_idx) < 2:
            raise Deep4DError(f"{capture.root}: only {len(self.tr_idx)} training frame(s); a model needs more "
                              "frames")
        self.cache_bytes = int((cache_mb if cache_mb is not None else 2048) * (1 << 20))
        self.store = TextureStore(capture, frames, self.S, cache_bytes=self.cache_bytes)
        t_read = time.monotonic()
        self.store.scan(is_train, progress=lambda st, d, n: self.say(
            {"event": "progress", "stage": st, "done": d, "total": n}) if d == n or d % 200 == 0 else None)
        self.read_seconds = time.monotonic() - t_read

    def _model(self, ckpt) -> None:
        from .networks import pose2appearance as pa
        torch, cfg = self.torch, self.cfg
        if ckpt is not None:
            self.config = dict(ckpt["config"])
            self.model = pa.Pose2Appearance(self.config)
            self.model.load_state_dict(ckpt["model"])
            self.init_info = ckpt.get("init", {})
        else:
            torch.manual_seed(self.seed)
            self.config = pa.make_config(cfg["arch"], self.S, LATENT_DIM, conv_widths=cfg.get("conv_widths"),
                                         basis_k=int(cfg.get("basis_k", 64)), map_res=cfg.get("map_res"),
                                         patterns=int(cfg.get("patterns", 2)))
            self.model = pa.Pose2Appearance(self.config)
            self.init_info = init_appearance(torch, self.model, self.Z[self.tr_idx], self.store, self.tr_idx)
        self.model.to(self.dev)
        self.Zt = torch.as_tensor(self.Z, device=self.dev)
        self.lods = list(self.model.lods)
        self.n_params = pa.count_parameters(self.model)

    def _optimiser(self) -> None:
        torch, cfg = self.torch, self.cfg
        self.lr0 = float(cfg.get("lr", LEARNING_RATE))
        self.opt = torch.optim.Adam(self.model.parameters(), lr=self.lr0, betas=tuple(cfg.get("betas", (0.9, 0.999))))
        self.sched = None
        if cfg.get("lr_schedule") == "plateau":
            self.sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
                self.opt, mode="min", factor=0.5, patience=max(2, int(cfg["patience"]) // 3), min_lr=1e-5)
        self.final_len = next((n for _, p, n in self.schedule if p == "final"), 1)
        self.final_start = sum(n for _, p, n in self.schedule if p != "final")
        self.gen = torch.Generator()
        self.gen.manual_seed(self.seed + 2)
        self.best_state = None

    def _set_lr(self, e: int) -> None:
        """Cosine decay over the final phase (``lr_schedule: cosine``), the base rate before it."""
        cfg = self.cfg
        if cfg.get("lr_schedule") == "cosine":
            t = min(max(e - self.final_start, 0) / max(self.final_len, 1), 1.0)
            floor = float(cfg.get("lr_floor", 0.02))
            for g in self.opt.param_groups:
                g["lr"] = self.lr0 * (floor + (1 - floor) * 0.5 * (1.0 + math.cos(math.pi * t)))

    def _batch_for(self, r: int) -> int:
        b = self.batch_default
        for k, v in sorted(self.by_res.items()):
            if r >= k:
                b = v
        return b

    def _targets(self, idx: np.ndarray, full, rs) -> dict:
        """{r: (n, 3, r, r) float32 tensor} from the low-res store or the full-size batch."""
        F = self.torch.nn.functional
        out = {}
        ft = None
        for r in rs:
            if r <= self.store.low_res:
                out[r] = self.torch.as_tensor(self.store.low_at(idx, r), device=self.dev)
            else:
                if ft is None:
                    ft = self.torch.as_tensor(full, device=self.dev).permute(0, 3, 1, 2).float().mul_(1.0 / 255.0)
                out[r] = ft if r == self.S else F.avg_pool2d(ft, self.S // r)
        return out

    def mse(self, idx: np.ndarray, r: int, alpha: float) -> float:
        """MSE of the frames ``idx`` at resolution ``r`` (values in [0, 1])."""
        torch, model = self.torch, self.model
        model.eval()
        se, n = 0.0, 0
        with torch.no_grad():
            for s0 in range(0, len(idx), 32):
                sel = idx[s0:s0 + 32]
                full = self.store.full(sel) if r > self.store.low_res else None
                T = self._targets(sel, full, [r])[r]
                y = model.images(self.Zt[torch.as_tensor(sel, device=self.dev)], r, alpha)[r]
                se += float(((y.clamp(0, 1) - T) ** 2).sum().double())
                n += T.numel()
        model.train()
        return se / max(n, 1)

    def _fade_at_end(self, e: int) -> float:
        r, phase, i_phase, n_phase = self.plan[e]
        return 1.0 if phase != "fade" else min(1.0, (i_phase + 1) / n_phase)

    # -- what the loop calls -----------------------------------------------------------------------------

    def start_record(self, start_epoch: int) -> dict:
        return {"capture": str(self.capture.root), "model_dir": str(self.model_dir), "widths": self.widths,
                "arch": self.config["arch"], "texture_size": self.S, "lods": self.lods,
                "map_res": self.config.get("map_res"),
                "stages": [f"{r}x{r}" for r in sorted({r for r, _, _ in self.schedule})], "epochs": self.epochs,
                "start_epoch": start_epoch, "frames": {"train": int(len(self.tr_idx)), "val": int(len(self.va_idx))},
                "parameters": self.n_params, "device": str(self.dev), "threads": int(self.torch.get_num_threads()),
                "read_seconds": round(self.read_seconds, 2), "deep4d": __version__, "torch": self.torch.__version__}

    def run_epoch(self, e: int, stop) -> dict | None:
        from ..io.textures import Prefetcher
        torch, F, tr_idx = self.torch, self.torch.nn.functional, self.tr_idx
        r, phase, i_phase, n_phase = self.plan[e]
        self._set_lr(e)
        B = self._batch_for(r)
        passes = max(1, math.ceil(self.min_samples / max(1, len(tr_idx))))
        order = torch.cat([torch.randperm(len(tr_idx), generator=self.gen) for _ in range(passes)]).numpy()
        order = tr_idx[order]
        batches = [order[s0:s0 + B] for s0 in range(0, len(order), B)]
        aux = [lod for lod in self.lods if lod < r] if self.aux_w > 0 else []
        loader = Prefetcher(self.store, batches) if r > self.store.low_res else None
        sums = np.zeros(2)
        n_seen = 0
        try:
            it = iter(loader) if loader is not None else iter([None] * len(batches))
            for k, (sel, full) in enumerate(zip(batches, it)):
                alpha = min(1.0, (i_phase + (k + 1) / len(batches)) / n_phase) if phase == "fade" else 1.0
                T = self._targets(sel, full, [r] + aux)
                out = self.model.images(self.Zt[torch.as_tensor(sel, device=self.dev)], r, alpha, extra=aux)
                recon = F.mse_loss(out[r], T[r])
                loss = recon
                if aux:
                    loss = loss + self.aux_w * sum(F.mse_loss(out[lod], T[lod]) for lod in aux) / len(aux)
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                sums += len(sel) * np.array([float(loss.detach()), float(recon.detach())])
                n_seen += len(sel)
                if stop():
                    return None
        finally:
            if loader is not None:
                loader.close()
        return {"loss": float(sums[0] / max(n_seen, 1)), "recon": float(sums[1] / max(n_seen, 1))}

    def validate(self, e: int, means: dict) -> float:
        if len(self.va_idx):
            return self.mse(self.va_idx, self.plan[e][0], self._fade_at_end(e))
        return means["recon"]

    def tracks_best(self, e: int) -> bool:
        return self.plan[e][1] == "final"

    def epoch_fields(self, e: int, val: float, means: dict, best_val: float) -> dict:
        r = self.plan[e][0]
        return {"stage": f"{r}x{r}", "fade": round(self._fade_at_end(e), 4), **means, "val_mse": float(val),
                "val_psnr": psnr(val), "best_val_psnr": psnr(best_val) if best_val < math.inf else None}

    def eta(self, e: int, seconds: float) -> float:
        now_r = self.plan[e][0]
        self.measured[now_r] = seconds

        def epoch_seconds(r):
            if r in self.measured:
                return self.measured[r]
            return seconds * (64 * 64 + r * r) / (64 * 64 + now_r * now_r)     # not seen yet: scale by texels
        return sum(epoch_seconds(self.plan[x][0]) for x in range(e + 1, self.epochs))

    def header(self) -> dict:
        return {"format": APPEARANCE_CHECKPOINT_FORMAT, "version": checkpoint.VERSION, "deep4d": __version__,
                "widths": self.widths, "settings": self.cfg, "schedule": [list(x) for x in self.schedule],
                "seed": self.seed, "config": self.config, "capture_checksum": self.checksum,
                "texture_digest": self.tex_digest, "shape_digest": self.shape_digest,
                "shape_source": self.shape_source, "finished": False, "init": self.init_info}

    # -- the model folder ------------------------------------------------------------------------------------

    def finish(self, loop: Loop, keep_checkpoint: bool = False) -> dict:
        """The best final-phase weights on the CPU, their figures at full size, the model folder with both parts."""
        if loop.best_state is not None:
            self.model.load_state_dict(loop.best_state)
        self.model.to("cpu").eval()
        self.Zt = self.Zt.cpu()
        self.dev = self.torch.device("cpu")
        train_mse = self.mse(self.tr_idx, self.S, 1.0)
        val_mse = self.mse(self.va_idx, self.S, 1.0) if len(self.va_idx) else None
        test_mse = self.mse(self.te_idx, self.S, 1.0) if len(self.te_idx) else None
        summary = {"widths": self.widths, "arch": self.config["arch"], "texture_size": self.S, "lods": self.lods,
                   "train_mse": train_mse, "val_mse": val_mse, "train_psnr": psnr(train_mse),
                   "val_psnr": psnr(val_mse), "test_mse": test_mse, "test_psnr": psnr(test_mse),
                   "best_epoch": loop.best_epoch, "epochs_run": loop.epoch,
                   "stopped": loop.stopped, "seconds": round(loop.seconds, 2), "parameters": self.n_params}
        space = self._pose_space()
        section = self.section(loop, train_mse, val_mse)
        if space is not None:
            section["unseen_poses"] = {
                "file": "appearance_space.npz", "k": UNSEEN_K,
                "rule": "a pose the shape part's pose gate falls off for (g < 1) takes g x the texture of its code "
                        "plus (1 - g) x the texture of the inverse-distance blend of the latents of the k training "
                        "frames with the nearest root-frame joint positions (appearance_space.npz: poses, "
                        "latents), so under motion never captured the texture stays among the captured ones"}
        files = write_appearance_part(self.torch, self.model_dir, self.shape_dir, self.model, section, self.Z[:4],
                                      keep_checkpoint=keep_checkpoint, space=space)
        return {"summary": summary, "files": files}

    def _pose_space(self) -> dict | None:
        """The training frames' root-frame joint positions and latents, where the shape part's pose gate falls
        off (a corrective model): what the appearance decoder blends for poses far from every captured one."""
        gate = (self.shape.manifest.get("corrective") or {}).get("gate") or {}
        if gate.get("width") is None and float(gate.get("scale", 1.0)) == 1.0:
            return None
        pose = self.shape.pose_input
        J3 = 3 * pose.num_joints
        poses = []
        for s in self.capture.sequences:
            joints = np.asarray(self.capture.joints(s.name))
            rots = self.capture.rotations(s.name)
            feats = pose.features(joints, None if rots is None else np.asarray(rots))
            sp = self.shape.split.get(s.name, {"train": list(range(s.frames))})
            tr = np.sort(np.asarray(sp["train"], dtype=np.int64))          # as _frames orders them
            poses.append(feats[tr, :J3])
        return {"poses": np.concatenate(poses).astype(np.float32), "latents": self.Z[self.tr_idx].astype(np.float32)}

    def section(self, loop: Loop, train_mse: float, val_mse) -> dict:
        """``model.json: appearance``."""
        cfg, config, S, lods = self.cfg, self.config, self.S, self.lods
        return {
            "kind": "pose2appearance", "widths": self.widths, "arch": config["arch"], "texture_size": S, "lods": lods,
            "latent": "the shape part's mu of the frame (latents.npz), 128 values",
            "output": {"names": "lod_<size>", "shape": "(N, size, size, 4) float32",
                       "layout": "RGBA, rows from the bottom row to the top (Blender Image.pixels order), RGB = "
                                 "8-bit sRGB value / 255 clipped to [0, 1], alpha 1"},
            "network": {**config, "parameters": self.n_params, "activation": "leaky_relu 0.2",
                        "equalised_lr": True, "pixel_norm": True, "storage": "float16 patterns and basis"},
            "training": {"widths": self.widths, "stages": [list(x) for x in self.schedule], "epochs": self.epochs,
                         "epochs_run": loop.epoch, "stopped": loop.stopped, "batch": self.batch_default,
                         "batch_by_res": self.by_res, "optimizer": "adam", "lr": self.lr0,
                         "lr_schedule": cfg.get("lr_schedule"), "aux_weight": self.aux_w,
                         "patience": self.patience, "min_epoch_samples": self.min_samples, "seed": self.seed,
                         "device": "cuda" if self.cuda else "cpu", "threads": int(self.torch.get_num_threads()),
                         "texture_cache_mb": self.cache_bytes >> 20, "texture_reads": int(self.store.reads),
                         "init": self.init_info, "seconds": round(loop.seconds, 2),
                         "history": loop.history_record()},
            "metrics": {"train_mse": train_mse, "val_mse": val_mse, "train_psnr": psnr(train_mse),
                        "val_psnr": psnr(val_mse), "best_epoch": loop.best_epoch,
                        "size": S, "units": "MSE of RGB in [0, 1] at full size (torch, before 8-bit rounding)"},
            "textures": {"digest": self.tex_digest, "frames": int(len(self.frames))},
        }


def train_appearance(capture: Capture, model_dir: Path, shape_dir: Path, *, resume: bool = False, widths=None,
                     preset: str = "auto", epochs: int | None = None, seed: int = 0, device: str = "auto",
                     threads: int | None = None, emit=None, settings: dict | None = None,
                     cache_mb: int | None = None, keep_checkpoint: bool = False) -> dict:
    """Pose2Appearance on the shape part's latents (the shape model in ``shape_dir``); writes MODEL_DIR with both
    parts (atomically; the torch weights only with ``keep_checkpoint``, see ``write_appearance_part``).  Returns
    {"summary": ..., "files": {name: bytes}}.

    JSON lines (``"part": "appearance"``): ``progress`` while the textures are read; ``start``; per epoch
    ``{"event": "epoch", "part": "appearance", "epoch": e, "epochs": E (of the whole appearance training),
    "stage": "64x64", "fade": alpha at the end of the epoch (0 -> 1 while a block fades in, 1 when
    stabilising), "loss", "recon" (MSE of the stage's output), "val_mse", "val_psnr" (dB, at the stage's
    resolution, [0, 1] values), "best_val_psnr", "best_epoch", "lr", "eta_s", "elapsed_s"}``; ``checkpoint``;
    ``stopped``; ``cancelled``.
    """
    torch = import_torch()
    emit = emit or emit_stdout

    def say(obj):
        emit({**obj, "part": "appearance"})

    t_start = time.monotonic()
    cuda = use_cuda(torch, device)
    set_threads(torch, threads, appearance_threads())
    capture = capture if isinstance(capture, Capture) else Capture.open(capture)
    model_dir, shape_dir = Path(model_dir).absolute(), Path(shape_dir).absolute()
    model_dir = check_model_dir(model_dir, [capture.root])
    with lock.held(model_dir):
        check_model_dir(model_dir, [capture.root])           # again, under the lock
        check_model_writable(model_dir)
        return _train_appearance(torch, capture, model_dir, shape_dir, say, t_start, cuda, resume=resume,
                                 widths=widths, preset=preset, epochs=epochs, seed=seed, emit=emit,
                                 settings=settings, cache_mb=cache_mb, keep_checkpoint=keep_checkpoint)


def _train_appearance(torch, capture, model_dir, shape_dir, say, t_start, cuda, *, resume, widths, preset, epochs,
                      seed, emit, settings, cache_mb, keep_checkpoint=False) -> dict:
    from ..io.textures import check_textures, texture_digest
    S = check_textures(capture)
    source = {"texture_size": S, "shape": check_shape_source(shape_dir, capture),
              "checksum": checksums.capture_checksum(capture), "texture_digest": texture_digest(capture)}
    ckpt = None
    if resume:
        ckpt = checkpoint.load(torch, model_dir / mf.APPEARANCE_CHECKPOINT, APPEARANCE_CHECKPOINT_FORMAT,
                               what="appearance training checkpoint", capture_root=capture.root,
                               checksum=source["checksum"], digests={"texture_digest": source["texture_digest"]},
                               expect={"widths": widths})
        widths, cfg, seed = ckpt["widths"], dict(ckpt["settings"]), int(ckpt["seed"])
        schedule = [tuple(x) for x in ckpt["schedule"]]
    else:
        widths, cfg = appearance_settings(capture, widths, preset, settings)
        schedule = appearance_schedule(S, cfg)
        if epochs is not None:
            schedule = scale_schedule(schedule, int(epochs))
    part = AppearancePart(torch, capture, model_dir, shape_dir, ckpt, source=source, widths=widths, cfg=cfg,
                          schedule=schedule, seed=seed, cuda=cuda, cache_mb=cache_mb, say=say, t_start=t_start)
    loop = Loop(part, emit, ckpt).run()
    return part.finish(loop, keep_checkpoint)
