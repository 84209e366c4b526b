"""A corrective model's gates, chosen once training is done on the validation frames: the pose gate (how far a
pose is from the training poses before the model falls back to its base) and the velocity gate (likewise for
the velocity features).  :class:`ShapeGates` is that part of :class:`deep4d_addon.training.shape.ShapePart`.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.errors import Deep4DError
from ..model import shapebase


# A gate that keeps the whole corrective everywhere (no fall-off).
OPEN_GATE = {"scale": 1.0, "width": None}


def _chosen(tried: list) -> dict:
    """A gate's choice among ``tried`` [(validation RMSE, params)]: the lowest RMSE, and among those within
    0.2 % of it the one that falls back to the base soonest (``shapebase.conservative_rank``)."""
    best = min(e for e, _ in tried)
    return min((c for e, c in tried if e <= best * 1.002 + 1e-9), key=shapebase.conservative_rank)


def _set_gate(torch, buffer, params: dict) -> None:
    """A gate's buffer (scale, start, 1 / width; 0: no fall-off) from its params."""
    width = params.get("width")
    with torch.no_grad():
        buffer.copy_(torch.tensor([float(params["scale"]), float(params.get("start", 0.0)),
                                   0.0 if width is None else 1.0 / float(width)]))


class ShapeGates:
    """Gate choice of the shape part; uses its ``torch``, ``model``, ``capture``, ``data``, ``base``, ``cfg``,
    ``model_dir``, ``rest_va`` and ``rmse``, and sets ``gate_choice``."""

    def choose_gate(self, Xva, Tva) -> None:
        """A corrective model's gate, chosen on the validation frames among ``shapebase.gate_candidates``:
        the lowest RMSE, and among those within 0.2% of it the one that falls back to the base soonest."""
        torch, model = self.torch, self.model
        if hasattr(model, "vgate_params"):      # chosen afresh after the pose gate (a resumed model had one)
            _set_gate(torch, model.vgate_params, OPEN_GATE)
        J = self.capture.num_joints
        table = model.gate_table.double().cpu().numpy().reshape(-1, J, 3)
        loo = shapebase.leave_one_out_distance(table)
        if getattr(model, "local", None) and Xva is not None:
            return self._choose_group_gates(table, Xva, Tva)
        if Xva is None:
            start = max(float(loo.max()), 1e-4)
            params, tried = {"scale": 1.0, "start": start, "width": start}, []
        else:
            model.eval()
            with torch.no_grad():
                mu_raw = model.encode(Xva)[0]
                dist = model.distance(Xva).double().cpu().numpy()
            candidates, held_out = self._gate_candidates(table, loo)
            tried = self._try_gates(lambda g: mu_raw * g[:, None], dist, candidates, Tva)
            if not math.isfinite(min(e for e, _ in tried)):
                raise Deep4DError(f"{self.model_dir}: the validation error is not a finite number; please report "
                                  "this")
            params = _chosen(tried)
        _set_gate(torch, model.gate_params, params)
        self.gate_choice = {**params, "chosen_on": "validation" if tried else "none (no validation frames)",
                            **({"held_out_motion": held_out} if tried and held_out else {}),
                            "training_pose_spacing_m": {"median": float(np.median(loo)) if len(loo) else None,
                                                        "max": float(loo.max()) if len(loo) else None},
                            "tried": [{"val_rmse": e, **c} for e, c in tried]}
        if hasattr(model, "vgate_params"):
            self.gate_choice["velocity"] = self._choose_velocity_gate(Xva, Tva)

    def _choose_group_gates(self, table, Xva, Tva) -> None:
        """A local corrective's pose gates, one per vertex group on the distance over the joints it reads:
        each group's distance is taken over its own reach (the held-out-motion quantile of that distance, as
        :meth:`_gate_candidates` takes the whole pose's), so one fall-off, chosen on the validation frames by
        the same rule, serves every group."""
        torch, model = self.torch, self.model
        motions = np.searchsorted(np.cumsum([T for _, T in self.data.sequences]), self.data.train_idx, side="right")
        q = float(self.cfg.get("gate_held_out_quantile", shapebase.HELD_OUT_QUANTILE))
        several = len(np.unique(motions)) >= 2
        caps, loos, crosses = [], [], []
        for joints in model.local["reads"]:
            sub = table[:, joints]
            loo = shapebase.leave_one_out_distance(sub)
            cross = shapebase.held_out_motion_distance(sub, motions) if several else loo
            cap = max(float(np.quantile(cross, q)) if several else float(loo.max()), 1e-4)
            caps.append(cap)
            loos.append(loo / cap)
            crosses.append(cross / cap)
        with torch.no_grad():
            model.gate_group_inv.copy_(torch.as_tensor([1.0 / (len(j) * c * c) for j, c in
                                                        zip(model.local["reads"], caps)]))
        loo_n, cross_n = np.concatenate(loos), np.concatenate(crosses)
        candidates = (shapebase.held_out_motion_candidates(loo_n, cross_n, q)[0] if several
                      else shapebase.gate_candidates(loo_n))
        model.eval()
        with torch.no_grad():
            mu_raw = model.encode(Xva)[0]
            dist = model.group_distance(Xva).double().cpu().numpy()
        lat = model.latent_group
        tried = self._try_gates(lambda g: mu_raw * g[:, lat], dist, candidates, Tva)
        params = _chosen(tried)
        _set_gate(torch, model.gate_params, params)
        self.gate_choice = {**params, "chosen_on": "validation", "per_group": {
            "groups": len(caps), "reach_m": caps, "distance": "RMS over the joints each group reads, over its reach",
            "rule": f"each group's reach is the {q:g} quantile of its training frames' distances to the other "
                    "motions' frames" if several else "each group's reach is its largest leave-one-out distance"},
            "tried": [{"val_rmse": e, **c} for e, c in tried]}
        if hasattr(model, "vgate_params"):
            self.gate_choice["velocity"] = self._choose_velocity_gate(Xva, Tva)

    def _gate_candidates(self, table, loo) -> tuple[list, dict | None]:
        """The pose gate's candidates: for a skinned base fitted on several motions those shut by the distance
        of a held-out motion (``shapebase.held_out_motion_candidates``), else ``shapebase.gate_candidates``."""
        data = self.data
        motions = np.searchsorted(np.cumsum([T for _, T in data.sequences]), data.train_idx, side="right")
        if self.base is None or self.base.kind != "lbs" or len(np.unique(motions)) < 2 \
                or self.cfg.get("gate_held_out_motion") is False:
            return shapebase.gate_candidates(loo), None
        cross = shapebase.held_out_motion_distance(table, motions)
        q = float(self.cfg.get("gate_held_out_quantile", shapebase.HELD_OUT_QUANTILE))
        cands, cap = shapebase.held_out_motion_candidates(loo, cross, q)
        return cands, {"shut_by_m": cap, "rule": f"the gate falls to 1.2 % by the {q:g} quantile of the training "
                                                "frames' distances to the other motions' frames",
                       "held_out_distance_m": {"quantile": q, "at_quantile": cap, "median": float(np.median(cross))}}

    def _try_gates(self, latents, distance: np.ndarray, candidates: list, Tva) -> list:
        """[(validation RMSE, candidate)]: the validation frames' latents ``latents(g)`` for each candidate's
        gate ``g`` (N,) at ``distance``."""
        tried = []
        for c in candidates:
            g = self.torch.as_tensor(shapebase.gate(distance, c), dtype=Tva.dtype, device=Tva.device)
            with self.torch.no_grad():
                mu = latents(g)
            tried.append((self.rmse(None, Tva, self.rest_va, mu=mu), c))
        return tried

    def _choose_velocity_gate(self, Xva, Tva) -> dict:
        """The second gate (on the velocity features' distance), chosen on the validation frames with the pose
        gate as chosen, by the same rule; without validation frames, none.  Where it acts on the input (a
        model trained with velocity dropout) each candidate encodes the frames anew, and shutting it outright
        (scale 0: the pose-only prediction everywhere) is a candidate too."""
        torch, model = self.torch, self.model
        vt = model.vgate_table.double().cpu().numpy()
        loo = shapebase.leave_one_out_distance(vt.reshape(len(vt), -1, 3))
        tried = []
        params = OPEN_GATE
        if Xva is not None:
            model.eval()
            with torch.no_grad():
                g_pose = model.gate_latent(Xva)             # the second gate is still open (inv_width 0)
                vdist = model.velocity_distance(Xva).double().cpu().numpy()
                mu_raw = None if model.vgate_input else model.encode(Xva)[0]
            candidates = shapebase.velocity_gate_candidates(loo)
            if model.vgate_input:       # the gate scales the velocity inputs: each candidate encodes anew
                candidates.append({"scale": 0.0, "width": None})
                tried = self._try_gates(lambda g: model.encode(Xva, g)[0] * g_pose, vdist, candidates, Tva)
            else:
                tried = self._try_gates(lambda g: mu_raw * (g_pose * g[:, None]), vdist, candidates, Tva)
            if math.isfinite(min(e for e, _ in tried)):
                params = _chosen(tried)
        _set_gate(torch, model.vgate_params, params)
        return {**params, "chosen_on": "validation" if tried else "none (no validation frames)",
                "measures": "RMS over the (joint, lag) velocity 3-vectors, each feature over its training spread, "
                            "to the nearest training frame's",
                "acts_on": "input" if model.vgate_input else "latent",
                "falls_back_to": ("the pose-only prediction (velocity features at the training mean)"
                                  if model.vgate_input else "the base"),
                "training_spacing": {"median": float(np.median(loo)) if len(loo) else None,
                                     "p90": float(np.quantile(loo, 0.9)) if len(loo) else None,
                                     "max": float(loo.max()) if len(loo) else None},
                "tried": [{"val_rmse": e, **c} for e, c in tried]}
