"""The finished shape part: the best epoch's weights and figures (train, validation, test), model.json (its
manifest, the corrective section, the base's own figures) and the model folder written from them.
:class:`ShapeManifest` is that part of :class:`deep4d_addon.training.shape.ShapePart`.
"""
from __future__ import annotations

import time

import numpy as np

from .. import __version__
from ..model import checksums
from ..model import modelfile as mf
from .config import LATENT_DIM, LEARNING_RATE
from .loop import Loop
from .modelfolder import write_shape_folder


class ShapeManifest:
    """The shape part's end: :meth:`finish` writes the model folder; uses the part's set-up (``data``,
    ``pose``, ``base``, ``config``, the training tensors) and its loop steps (``rmse``, ``choose_gate``)."""

    def finish(self, loop: Loop, pending: bool, keep_checkpoint: bool = False) -> dict:
        """The best epoch's weights on the CPU, their figures, the model folder (with the training files only
        with ``keep_checkpoint``, see ``write_shape_folder``); returns the result dict."""
        torch, model = self.torch, self.model
        model.load_state_dict(loop.best_state)
        model.to("cpu").eval()
        self.weight = self.weight.cpu()
        Xtr, Ttr = self.Xtr.cpu(), self.Ttr.cpu()
        Xva = self.Xva.cpu() if self.Xva is not None else None
        Tva = self.Tva.cpu() if self.Tva is not None else None
        if model.corrective:
            self.choose_gate(Xva, Tva)
        train_rmse = self.rmse(Xtr, Ttr, self.rest_tr)
        val_rmse = self.rmse(Xva, Tva, self.rest_va) if Xva is not None else None
        test_rmse = None
        if len(self.data.test_idx):        # after training: nothing above looked at these frames
            Tte, rest_te = self._target_of(self.data.test_idx)
            test_rmse = self.rmse(torch.as_tensor(self.data.features[self.data.test_idx]), torch.as_tensor(Tte),
                                  rest_te)
        model.eval()
        with torch.no_grad():
            mu_all = model.encode_gated(torch.as_tensor(self.data.features)).numpy().astype(np.float32)
        final_ckpt = loop.checkpoint()
        manifest = self.manifest(loop, train_rmse, val_rmse, test_rmse)
        files = write_shape_folder(torch, self.model_dir, model, manifest, self.data, mu_all, final_ckpt,
                                   pending=pending, keep_checkpoint=keep_checkpoint)
        return {"model_dir": str(self.model_dir), "val_rmse": val_rmse, "train_rmse": train_rmse,
                "test_rmse": test_rmse, "split": self.protocol, "split_report": self.split_report,
                "best_epoch": loop.best_epoch, "epochs_run": loop.epoch, "stopped": loop.stopped,
                "seconds": round(loop.elapsed(), 2), "variant": self.variant, "preset": self.preset,
                "device": "cuda" if self.cuda else "cpu", "files": files}

    def corrective_section(self) -> dict:
        """model.json ``corrective``: the base, the input chosen on validation and the gate."""
        base = self.base
        info = {"kind": base.kind, "fitted_on": "training frames"}
        if base.kind == "lbs":
            info["frames"] = {"joints": [int(n) for n in np.bincount(base.frame, minlength=base.joints + 1)[:-1]],
                              "root": int((base.frame == base.joints).sum()),
                              "meaning": "vertices whose corrective lives in each joint's frame (the root frame)"}
            rig = base.rig
            if rig is not None or self.cfg.get("base_rig") == "classic":
                info["model"] = ("classic linear blend skinning in the root frame: convex weights over each vertex's "
                                 "nearest joints smoothed over the mesh, one rest shape (the first training frame); k "
                                 "and the smoothing by cross-validation over the training motions")
                if rig is not None:
                    info["rig"] = rig
            else:
                info["model"] = ("free-weight linear blend skinning in the root frame, with a constant per vertex; each "
                                 "vertex's ridge penalty chosen by cross-validation over the training sequences "
                                 "(contiguous blocks for one sequence), shrinking towards its mean position"
                                 + (f"; each vertex on the {base.support.shape[1]} joints contributing most to it"
                                    if base.support is not None else ""))
            if base.penalty is not None:
                grid, counts = np.unique(base.penalty, return_counts=True)
                info["penalty"] = {"relative": [float(g) for g in grid], "vertices": [int(c) for c in counts]}
        else:
            info["model"] = "ridge from root-frame landmark positions to the training meshes' principal components"
            info["ridge_lambda"] = float(base.ridge_lambda)
        return {"base": info, "input_choice": self.input_choice, "gate": self.gate_choice}

    def _base_figures(self) -> dict:
        """``metrics.base``: the skinned base alone (a classic rig: what a practitioner would build) on the
        validation and test frames, and on held-out training motions (its cross-validation), for the panel to
        quote the model against; {} for other bases."""
        base, data = self.base, self.data
        if base is None or base.kind != "lbs" or base.rig is None:
            return {}
        out = {"model": "classic linear blend skinning (the corrective's base)",
               "held_out_motion_rmse": base.rig.get("rmse")}
        for key, idx in (("val_rmse", data.val_idx), ("test_rmse", data.test_idx)):
            if len(idx):          # the residual is the offset from the base, in a rotated frame: same length
                r = data.targets[idx].astype(np.float64)
                out[key] = float(np.sqrt((r * r).sum() / (len(idx) * data.num_vertices)))
        return {"base": out}

    def manifest(self, loop: Loop, train_rmse: float, val_rmse, test_rmse=None) -> dict:
        capture, config, cfg, data = self.capture, self.config, self.cfg, self.data
        digests = checksums.sequence_digests(capture)
        return {
            "format": mf.FORMAT, "version": mf.VERSION, "kind": "pose2shape", "variant": self.variant,
            "deep4d": __version__, "torch": self.torch.__version__, "latent_dim": LATENT_DIM,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "capture": {"path": str(capture.root), "checksum": self.checksum,
                        "topology": checksums.topology_digest(capture.faces), "vertices": self.V,
                        "faces": int(len(capture.faces)), "joints": capture.num_joints,
                        "joint_names": list(capture.joint_names), "parents": list(capture.parents),
                        "landmarks": capture.meta.get("landmarks"), "fps": capture.fps,
                        "sequences": [{"name": n, "frames": int(T), "digest": digests[n]} for n, T in data.sequences]},
            "input": self.pose_spec,
            "network": {k: config[k] for k in ("in_dim", "latent_dim", "enc_hidden", "dec_hidden", "decoder",
                                               "skip", "pca_k", "corrective", "base") if k in config}
            | {"activation": "elu", "code_dim": LATENT_DIM + self.pose.code_dim},
            **({"corrective": self.corrective_section()} if self.model.corrective else {}),
            "training": {"preset": self.preset, "epochs": self.epochs, "epochs_run": loop.epoch,
                         "stopped": loop.stopped, "batch": int(cfg["batch"]), "optimizer": "adam",
                         "lr": LEARNING_RATE, "lr_schedule": cfg.get("lr_schedule"), "kl_weight": self.omega,
                         "grad_clip": self.grad_clip or None,
                         "patience": self.patience, "seed": self.seed, "device": "cuda" if self.cuda else "cpu",
                         "world_size": self.ranks.world, "threads": int(self.torch.get_num_threads()),
                         "seconds": round(loop.seconds, 2), "history": loop.history_record()},
            "metrics": {"train_rmse": train_rmse, "val_rmse": val_rmse, "test_rmse": test_rmse,
                        "best_epoch": loop.best_epoch,
                        "units": "m", "latents": "mu of the encoder on the captured poses",
                        **self._base_figures()},
            "split": self.split,
            **({"protocol": self.protocol} if self.protocol else {}),
            "split_report": self.split_report,
            "files": dict(mf.PLAYBACK_FILES),         # + the training files where kept (write_shape_folder)
        }
