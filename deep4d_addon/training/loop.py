"""The one training loop both parts run (:class:`Loop`), and what a part supplies to it (:class:`Part`).

The loop owns everything the parts share: the cancel watch (SIGTERM/SIGINT, or a ``cancel`` line on stdin,
see ``deep4d_addon.core.cancel``) polled after every optimiser step; the checkpoint (every ``checkpoint_every``
epochs, and on cancel: written, the ``cancelled`` line printed, :class:`Cancelled` raised); resuming from a
checkpoint (read with every check by ``checkpoint.load`` before the part is built); keeping the best epoch's
weights; early stopping after ``patience`` epochs without improvement; the ``start``, ``warning``,
``epoch``, ``checkpoint``, ``stopped`` and ``cancelled`` lines; and, under torchrun, the cancel flag agreed by all ranks,
rank 0's validation figure, printing and writing on rank 0 only, and leaving the process group at the end.

A part supplies its data, model, optimiser and step (:meth:`Part.run_epoch`), its validation figure
(:meth:`Part.validate`, lower is better), its own fields of the ``start`` and ``epoch`` lines, and the header
of its checkpoint (:meth:`Part.header`).
"""
from __future__ import annotations

import math
import os
import signal
import time

from ..core import events
from ..core.cancel import Cancelled, CancelWatch
from . import checkpoint


def emit_stdout(obj: dict) -> None:
    """The default ``emit``: one JSON object a line on stdout (:func:`deep4d_addon.core.events.emit`)."""
    events.emit(obj)


class Ranks:
    """This process's place under torchrun (WORLD_SIZE > 1), or a single process; the collectives the loop uses."""

    def __init__(self):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.distributed = self.world > 1
        env = os.environ if self.distributed else {}
        self.rank = int(env.get("RANK", "0"))
        self.local_rank = int(env.get("LOCAL_RANK", "0"))
        self.local_world = int(env.get("LOCAL_WORLD_SIZE", str(self.world))) if self.distributed else 1
        self.device = None
        self._torch = None

    def init(self, torch, device, backend: str) -> None:
        """Join the process group (distributed only); ``device`` is where collectives' tensors live."""
        self._torch, self.device = torch, device
        if self.distributed:
            import torch.distributed as dist
            if not dist.is_initialized():
                dist.init_process_group(backend)

    def any(self, flag: bool) -> bool:
        """``flag`` on any rank (all ranks stop at the same step)."""
        if not self.distributed:
            return bool(flag)
        import torch.distributed as dist
        t = self._torch.tensor([1 if flag else 0], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(int(t.item()))

    def from_rank0(self, value: float) -> float:
        """Rank 0's ``value`` on every rank (they decide early stopping alike)."""
        if not self.distributed:
            return value
        import torch.distributed as dist
        t = self._torch.tensor([value], dtype=self._torch.float64, device=self.device)
        dist.broadcast(t, 0)
        return float(t.item())

    def leave(self, barrier: bool = True) -> None:
        """Every collective is done: all ranks leave the group now (rank 0 leaving only at exit made gloo abort
        the process, "terminate called without an active exception", under load)."""
        if self.distributed:
            import torch.distributed as dist
            if dist.is_initialized():
                if barrier:
                    dist.barrier()
                dist.destroy_process_group()


class Part:
    """What one part of the model gives the loop.  Subclasses set the attributes in ``__init__``:

    ``torch``, ``model``, ``opt``, ``sched`` (or None; stepped with the validation figure), ``gen`` (the
    torch.Generator that orders the batches), ``epochs``, ``patience``, ``checkpoint_every``, ``ckpt_path``,
    ``t_start`` (time.monotonic() when the part's training began) and ``best_state`` (the weights kept when no
    epoch improves; None: the weights at the end).
    """
    name = "part"
    min_improvement = 1e-5        # relative: a figure below best * (1 - this) is an improvement
    history_keys: tuple = ()      # the epoch line's keys kept in the checkpoint's history

    def start_record(self, start_epoch: int) -> dict:
        """The ``start`` line (without ``event`` and ``part``)."""
        raise NotImplementedError

    def run_epoch(self, e: int, stop) -> dict | None:
        """Train epoch ``e`` (0-based); after each optimiser step, ``stop()`` true ends it early: return None.
        Else the training-set means of the epoch ({"loss": ..., "recon": ..., ...})."""
        raise NotImplementedError

    def validate(self, e: int, means: dict) -> float:
        """The figure of epoch ``e`` that early stopping and the scheduler watch (lower is better)."""
        raise NotImplementedError

    def notices(self) -> list:
        """``warning`` lines (without ``event`` and ``part``) printed after ``start``."""
        return []

    def tracks_best(self, e: int) -> bool:
        """Whether epoch ``e`` competes for the best epoch (and counts towards patience, steps the scheduler)."""
        return True

    def epoch_fields(self, e: int, val: float, means: dict, best_val: float) -> dict:
        """The part's own fields of the ``epoch`` line, between ``epochs`` and ``best_epoch``."""
        raise NotImplementedError

    def eta(self, e: int, seconds: float) -> float:
        """Seconds left after epoch ``e`` (0-based) took ``seconds`` (an upper bound)."""
        raise NotImplementedError

    def header(self) -> dict:
        """The checkpoint's part fields (format, version, settings, capture checksum, ...); the loop adds its state."""
        raise NotImplementedError


class Loop:
    """Runs a :class:`Part` from epoch 0 or from a checkpoint to early stopping, ``epochs`` or a cancel."""

    def __init__(self, part: Part, emit=None, ckpt: dict | None = None, ranks: Ranks | None = None):
        self.part = part
        self.torch = part.torch
        self.ranks = ranks or Ranks()
        emit = emit or emit_stdout
        rank0 = self.ranks.rank == 0
        self.say = (lambda obj: emit({**obj, "part": part.name})) if rank0 else (lambda obj: None)
        self.epoch, self.best_val, self.best_epoch, self.bad_epochs = 0, math.inf, 0, 0
        self.history, self.best_state, self.prior_s, self.stopped = [], part.best_state, 0.0, None
        self.seconds = 0.0
        if ckpt is not None:
            self._restore(ckpt)
        self.start_epoch = self.epoch

    def _restore(self, ckpt: dict) -> None:
        part = self.part
        part.opt.load_state_dict(ckpt["optimizer"])
        if part.sched is not None and ckpt.get("scheduler"):
            part.sched.load_state_dict(ckpt["scheduler"])
        part.gen.set_state(ckpt["generator"])
        self.torch.set_rng_state(ckpt["rng"])
        self.epoch, self.best_val = int(ckpt["epoch"]), float(ckpt["best_val"])
        self.best_epoch, self.bad_epochs = int(ckpt["best_epoch"]), int(ckpt["bad_epochs"])
        self.history, self.best_state = list(ckpt.get("history", [])), ckpt.get("best_state")
        self.prior_s, self.stopped = float(ckpt.get("elapsed_s", 0.0)), ckpt.get("stopped")
        if self.epoch < part.epochs:     # a later --epochs asks for more: go on (early stopping re-checks)
            self.stopped = None

    def elapsed(self) -> float:
        """Seconds of training so far, earlier runs (before a resume) included."""
        return self.prior_s + time.monotonic() - self.part.t_start

    def checkpoint(self) -> dict:
        """The checkpoint as it would be written now: the part's header, then the loop's state."""
        p = self.part
        return {**p.header(), **checkpoint.loop_state(
            self.torch, epoch=self.epoch, model=p.model, opt=p.opt, sched=p.sched,
            gen=p.gen, best_state=self.best_state, best_val=self.best_val, best_epoch=self.best_epoch,
            bad_epochs=self.bad_epochs, history=self.history, stopped=self.stopped, elapsed_s=self.elapsed())}

    def save_checkpoint(self) -> None:
        if self.ranks.rank == 0:
            checkpoint.save(self.torch, self.checkpoint(), self.part.ckpt_path)
            self.say({"event": "checkpoint", "epoch": self.epoch, "path": str(self.part.ckpt_path)})

    def run(self) -> "Loop":
        """Train to the end; prints ``start`` ... ``stopped``.  Raises Cancelled (after the checkpoint) on request."""
        self.say({"event": "start", **self.part.start_record(self.epoch)})
        for notice in self.part.notices():
            self.say({"event": "warning", **notice})
        with CancelWatch() as watch:
            self.part.model.train()
            while self.epoch < self.part.epochs and self.stopped is None:
                self._one_epoch(watch)
        if self.stopped is None:
            self.stopped = "epochs"
        self.say({"event": "stopped", "epoch": self.epoch, "reason": self.stopped, "best_epoch": self.best_epoch})
        self.seconds = self.elapsed()
        self.ranks.leave()
        return self

    def _one_epoch(self, watch: CancelWatch) -> None:
        part, t_epoch, e = self.part, time.monotonic(), self.epoch
        means = part.run_epoch(e, lambda: self.ranks.any(watch.requested is not None))
        if means is None:
            self._cancelled(watch)
        self.epoch = epoch = e + 1
        val = self.ranks.from_rank0(part.validate(e, means))
        tracked = part.tracks_best(e)
        if tracked:
            if val < self.best_val * (1 - part.min_improvement):
                self.best_val, self.best_epoch, self.bad_epochs = val, epoch, 0
                self.best_state = checkpoint.state_to_cpu(part.model.state_dict())
            else:
                self.bad_epochs += 1
            if part.sched is not None:
                part.sched.step(val)
        eta = part.eta(e, time.monotonic() - t_epoch)
        rec = {"event": "epoch", "epoch": epoch, "epochs": part.epochs,
               **part.epoch_fields(e, val, means, self.best_val), "best_epoch": self.best_epoch,
               "lr": float(part.opt.param_groups[0]["lr"]), "eta_s": round(eta, 2),
               "elapsed_s": round(self.elapsed(), 2)}
        self.history.append({k: rec[k] for k in part.history_keys})
        self.say(rec)
        if tracked and self.bad_epochs >= part.patience:
            self.stopped = "early stopping"
        elif epoch >= part.epochs:
            self.stopped = "epochs"
        if self.stopped is None and epoch % int(part.checkpoint_every) == 0:
            self.save_checkpoint()

    def history_record(self) -> list[dict]:
        """The epoch lines kept (the part's ``history_keys``), figures to 6 significant digits, for model.json's
        ``training.history``: what the report's training curves read.  Non-finite figures become None."""
        def short(v):
            if isinstance(v, float):
                return float(f"{v:.6g}") if math.isfinite(v) else None
            return v
        return [{k: short(v) for k, v in rec.items()} for rec in self.history]

    def _cancelled(self, watch: CancelWatch) -> None:
        # The epoch did not finish: the checkpoint resumes at its start with the weights reached.
        self.save_checkpoint()
        path = self.part.ckpt_path
        self.say({"event": "cancelled", "epoch": self.epoch, "signal": watch.requested or "SIGTERM",
                  "checkpoint": str(path)})
        self.ranks.leave(barrier=False)
        how = watch.describe() if watch.requested is not None else "on another process's request"
        raise Cancelled(f"training cancelled {how}; checkpoint saved at {path} (run train again with --resume "
                        "to continue)", watch.signum or int(signal.SIGTERM))
