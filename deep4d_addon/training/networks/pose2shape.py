"""Pose2Shape (Deep4D, Regateiro et al. 2021, section 3.2): a variational encoder from the pose to a 128-d
latent code and a decoder from the latent code to every mesh vertex.

Two variants share the encoder design (MLP -> mean mu and diagonal log-variance of a Gaussian, prior
N(0, I), trained with vertex error + omega * KL):

``paper``
    The pose input is the root-relative joint positions; the decoder is an MLP whose last layer outputs all
    3V vertex coordinates (scaled to the capture's size).

``deep4d+`` (default; see training/config.py for what it measurably buys)
    The pose input adds joint velocities in the root frame over a few frame lags, so the decoder can
    predict cloth that lags behind the body; the decoder's MLP outputs K coefficients of a PCA basis of the
    training meshes (mean shape + K components as a fixed last linear layer), plus a linear skip path from
    the latent code.  The basis is orthonormal, so the vertex error of a frame equals the coefficient error
    plus the constant part of the frame outside the basis: training runs on K numbers per frame instead of
    3V, and the exported decoder is small and fast.

``corrective`` (default since issue 13; see :mod:`deep4d_addon.model.shapebase`)
    The deep4d+ network, trained on what a base misses: a skinned base driven by the joint rotations where
    the capture has them (each vertex's corrective in the root frame, or in the frame of the joint it moves
    with), else a ridge from the landmark positions.  The corrective is zero at a zero latent, and the encoder scales its latent
    by a gate that falls to zero away from the training poses, so unseen motion decodes to the base.  With
    velocity features, a second gate measures their distance from the training frames'; it scales the latent
    too (models trained before 2026-12-18, ``vgate_on`` absent) or, trained with velocity dropout
    (``vgate_on: "input"``), the normalised velocity inputs, so unseen velocities fall back to the pose-only
    prediction the network also learnt.  The decoder takes the latent followed by the frame's pose code (what
    the base needs).

Both are exported to ONNX by :func:`export_onnx` straight from the weights (``onnx.helper``; no tracing), so
the export does not depend on torch's exporter of the day; training then compacts both files
(``deep4d_addon.model.onnx_compact``: weight matrices float16, the PCA basis int8).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .localmask import group_read as _group_read, local_masks
from .onnxgraph import Graph

VARIANTS = ("corrective", "deep4d+", "paper")


def _nearest_rms(x: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """(N,) each row's distance to the nearest row of ``table``, RMS over its 3-vectors (a gate's distance)."""
    d2 = (x * x).sum(dim=1, keepdim=True) - 2.0 * x @ table.T + (table ** 2).sum(dim=1)
    return torch.sqrt(torch.clamp(d2.min(dim=1).values, min=0.0) / (table.shape[1] // 3))


class Pose2Shape(nn.Module):
    """Encoder + decoder.  ``config`` is a plain dict (stored in shape.pt and model.json)."""

    def __init__(self, config: dict):
        super().__init__()
        self.config = dict(config)
        D = int(config["in_dim"])
        L = int(config["latent_dim"])
        V = int(config["num_vertices"])
        self.latent_dim = L
        self.num_vertices = V
        self.pca = config["decoder"] == "pca"
        self.corrective = bool(config.get("corrective"))
        # Where the velocity gate acts: on the latent (models trained before, "latent": unseen velocities fall
        # back to the base), or on the encoder's normalised velocity inputs ("input": they fall back to the
        # pose-only prediction the network was also trained to give, see training.shape velocity_dropout).
        self.vgate_input = config.get("vgate_on") == "input"
        self.local = None       # a local corrective's config (see local_masks), corrective models only
        dims = [D] + [int(h) for h in config["enc_hidden"]]
        self.enc = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.head = nn.Linear(dims[-1], 2 * L)
        self.enc_skip = nn.Linear(D, L, bias=False) if config.get("enc_skip") else None
        with torch.no_grad():
            self.head.bias[L:].fill_(-4.0)       # start with little sampling noise
        dims = [L] + [int(h) for h in config["dec_hidden"]]
        self.dec = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        out_dim = int(config["pca_k"]) if self.pca else 3 * V
        self.out = nn.Linear(dims[-1], out_dim)
        self.skip = nn.Linear(L, out_dim, bias=False) if config.get("skip") else None
        self.register_buffer("in_mean", torch.zeros(D))
        self.register_buffer("in_std", torch.ones(D))
        self.register_buffer("out_mean", torch.zeros(3 * V))
        if self.pca:
            self.register_buffer("basis", torch.zeros(out_dim, 3 * V))   # rows: components scaled by sigma
        else:
            self.register_buffer("out_scale", torch.ones(()))
        if self.corrective:     # the gate (shapebase.gate) and the training poses it measures distance to
            self.register_buffer("gate_table", torch.zeros(int(config["gate_frames"]), int(config["gate_dims"])))
            self.register_buffer("gate_params", torch.tensor([1.0, 0.0, 0.0]))    # scale, start, 1 / width
            # The second gate: the velocity features' distance (each feature over its training spread) from
            # the nearest training frame's (models trained before have none: vgate_dims absent).
            Dv = int(config.get("vgate_dims", 0))
            if Dv:
                self.register_buffer("vgate_table", torch.zeros(int(config["gate_frames"]), Dv))
                self.register_buffer("vgate_inv_std", torch.ones(Dv))
                self.register_buffer("vgate_params", torch.tensor([1.0, 0.0, 0.0]))
            self.local = config.get("local")
            if self.local:      # the local corrective (an experiment): one pose gate per vertex group
                G = len(self.local["reads"])
                self.register_buffer("gate_group_read", torch.as_tensor(_group_read(self.local), dtype=torch.float32))
                self.register_buffer("gate_group_inv", torch.ones(G))
                self.register_buffer("latent_group", torch.as_tensor(self.local["latent_group"], dtype=torch.long))
            base, J = config["base"], int(config["base_joints"])
            if base == "lbs":
                self.register_buffer("base_coefficients", torch.zeros(4 * J, V))
                self.register_buffer("base_constant", torch.zeros(V, 3))
                self.register_buffer("base_frame", torch.zeros(V, dtype=torch.long))
                if config.get("base_skin_joints"):
                    self.register_buffer("base_support", torch.zeros(V, int(config["base_skin_joints"]),
                                                                     dtype=torch.long))
            else:
                self.register_buffer("base_W", torch.zeros(3 * J, out_dim))
                self.register_buffer("base_b", torch.zeros(out_dim))
            if self.local:
                self._mask_weights()

    def _mask_weights(self) -> None:
        """A local corrective: each weight matrix's mask (:func:`local_masks`) as a buffer, the weights
        multiplied by it and a hook on their gradients, so no step ever connects a vertex group to another's
        joints."""
        for name, mask in local_masks(self.config).items():
            param = self.get_parameter(name)
            m = torch.as_tensor(mask, dtype=param.dtype)
            self.register_buffer("mask_" + name.replace(".", "_"), m, persistent=False)
            with torch.no_grad():
                param.mul_(m)
            param.register_hook(lambda g, b="mask_" + name.replace(".", "_"): g * getattr(self, b))

    def apply_masks(self) -> None:
        """Zero again what the local masks keep at zero (after weights were set from outside)."""
        for name in local_masks(self.config):
            with torch.no_grad():
                self.get_parameter(name).mul_(getattr(self, "mask_" + name.replace(".", "_")))

    @staticmethod
    def act(x):
        return nn.functional.elu(x)

    def encode(self, raw_features: torch.Tensor, velocity_scale: torch.Tensor | None = None):
        """(mu, logvar); ``velocity_scale`` (N,) scales each frame's normalised velocity features (0: the
        frame as if moving at the training frames' mean velocity, which is how a velocity-gated model reads
        velocities it has not seen)."""
        x = (raw_features - self.in_mean) / self.in_std
        if velocity_scale is not None:
            D = self.gate_table.shape[1]
            x = torch.cat([x[:, :D], x[:, D:] * velocity_scale[:, None]], dim=1)
        h = x
        for lin in self.enc:
            h = self.act(lin(h))
        mu, logvar = self.head(h).chunk(2, dim=-1)
        if self.enc_skip is not None:
            mu = mu + self.enc_skip(x)
        return mu, logvar

    def distance(self, raw_features: torch.Tensor) -> torch.Tensor:
        """(N,) RMS over joints of the distance from the nearest training pose (corrective models)."""
        D = self.gate_table.shape[1]
        return _nearest_rms(raw_features[:, :D], self.gate_table)

    def group_distance(self, raw_features: torch.Tensor) -> torch.Tensor:
        """(N, G) a local corrective's distance per vertex group: RMS over the joints the group reads from the
        nearest training pose in those joints, over the group's own scale (``gate_group_inv``)."""
        D = self.gate_table.shape[1]
        diff = raw_features[:, None, :D] - self.gate_table[None]              # (N, F, D): differences, not
        d2 = (diff * diff) @ self.gate_group_read.T                           # |x|^2 - 2xt + |t|^2 (a group on
        return torch.sqrt(d2.min(dim=1).values * self.gate_group_inv)        # the root reads ~0 +- rounding)

    def velocity_distance(self, raw_features: torch.Tensor) -> torch.Tensor | None:
        """(N,) RMS over the (joint, lag) 3-vectors of the velocity features, each over its training spread,
        from the nearest training frame's; None without the second gate."""
        if not hasattr(self, "vgate_table"):
            return None
        D, Dv = self.gate_table.shape[1], self.vgate_table.shape[1]
        return _nearest_rms(raw_features[:, D:D + Dv] * self.vgate_inv_std, self.vgate_table)

    @staticmethod
    def _falloff(params, distance, n):
        scale, start, inv_width = params
        if float(inv_width) == 0.0:
            return scale.expand(n)
        x = torch.relu(distance() - start) * inv_width
        return scale * torch.exp(-0.5 * x * x)

    def velocity_gate(self, raw_features: torch.Tensor) -> torch.Tensor | None:
        """(N,) the second gate's value, None without one."""
        if not hasattr(self, "vgate_params"):
            return None
        return self._falloff(self.vgate_params, lambda: self.velocity_distance(raw_features), raw_features.shape[0])

    def gate(self, raw_features: torch.Tensor) -> torch.Tensor:
        """(N,) what the latent is scaled by: the pose gate, times the velocity gate where that acts on the
        latent; (N, L) for a local corrective (each latent unit by its vertex group's gate)."""
        if self.local:
            n = raw_features.shape[0]
            d = self.group_distance(raw_features)
            g = self._falloff(self.gate_params, lambda: d, n)
            g = (g if g.dim() == 2 else g[:, None].expand(n, d.shape[1]))[:, self.latent_group]
        else:
            g = self._falloff(self.gate_params, lambda: self.distance(raw_features), raw_features.shape[0])
        if hasattr(self, "vgate_params") and not self.vgate_input:
            v = self.velocity_gate(raw_features)
            g = g * (v[:, None] if g.dim() == 2 else v)
        return g

    def gate_latent(self, raw_features: torch.Tensor) -> torch.Tensor:
        """The gate as it multiplies the latent: (N, 1) or (N, L)."""
        g = self.gate(raw_features)
        return g if g.dim() == 2 else g[:, None]

    def encode_gated(self, raw_features: torch.Tensor) -> torch.Tensor:
        """mu as the exported encoder gives it: scaled by the gate for corrective models (and, where the
        velocity gate acts on the input, encoded with the velocity features it scales)."""
        if not self.corrective:
            return self.encode(raw_features)[0]
        vs = self.velocity_gate(raw_features) if self.vgate_input else None
        return self.encode(raw_features, vs)[0] * self.gate_latent(raw_features)

    def outputs(self, z: torch.Tensor) -> torch.Tensor:
        """PCA coefficients (in units of each component's sigma) or normalised coordinates; for corrective
        models minus those of a zero latent, so a zero latent adds nothing to the base."""
        if not self.corrective:
            return self._outputs(z)
        o = self._outputs(torch.cat([z, torch.zeros_like(z[:1])]))       # one pass: the frames and a zero
        return o[:-1] - o[-1:]

    def _outputs(self, z: torch.Tensor) -> torch.Tensor:
        h = z
        for lin in self.dec:
            h = self.act(lin(h))
        o = self.out(h)
        if self.skip is not None:
            o = o + self.skip(z)
        return o

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(N, L) -> (N, 3V) root-frame vertex coordinates (x0, y0, z0, x1, ...)."""
        o = self.outputs(z)
        if self.pca:
            return self.out_mean + o @ self.basis
        return self.out_mean + self.out_scale * o

    def forward(self, raw_features: torch.Tensor, sample: bool = True, velocity_scale=None):
        mu, logvar = self.encode(raw_features, velocity_scale)
        z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu) if sample else mu
        return mu, logvar, z


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)), summed over the latent dimensions, mean over the batch."""
    return 0.5 * (mu.pow(2) + logvar.exp() - logvar - 1.0).sum(dim=-1).mean()


# -- ONNX export -------------------------------------------------------------------------------------------

def _weights(model: Pose2Shape) -> dict:
    return {k: v.detach().to("cpu", torch.float32).numpy().copy() for k, v in model.state_dict().items()}


def encoder_onnx(model: Pose2Shape):
    w = _weights(model)
    L = model.latent_dim
    D = int(model.config["in_dim"])
    g = Graph("pose2shape_encoder")
    mu_out = "mu_raw" if model.corrective else "mu"       # a corrective model's mu goes through the gate
    x = g.op("Sub", ["pose", g.const(w["in_mean"], "in_mean")])
    x = g.op("Mul", [x, g.const((1.0 / w["in_std"]).astype(np.float32), "in_inv_std")])
    if model.corrective and model.vgate_input:      # the velocity gate scales the normalised velocities
        D3 = int(w["gate_table"].shape[1])
        vg = _velocity_gate_onnx(g, w, D3)
        if vg is not None:
            x = g.op("Concat", [_slice(g, x, 0, D3, 1), g.op("Mul", [_slice(g, x, D3, D, 1), vg])], axis=1)
    xn = x
    for i in range(len(model.enc)):
        x = g.op("Elu", [g.gemm(x, w[f"enc.{i}.weight"], w[f"enc.{i}.bias"], f"enc{i}")], alpha=1.0)
    if model.enc_skip is not None:      # one Gemm for [h, x] @ [W_mu | W_skip]
        hx = g.op("Concat", [x, xn], axis=1)
        g.gemm(hx, np.concatenate([w["head.weight"][:L], w["enc_skip.weight"]], axis=1), w["head.bias"][:L],
               "mu", out=mu_out)
    else:
        g.gemm(x, w["head.weight"][:L], w["head.bias"][:L], "mu", out=mu_out)
    g.gemm(x, w["head.weight"][L:], w["head.bias"][L:], "logvar", out="logvar")
    if model.corrective:
        _gate_onnx(g, w, "mu_raw", int(w["gate_table"].shape[1]), velocity=not model.vgate_input)
        return g.model([("pose", ["N", D])], [("mu", ["N", L]), ("logvar", ["N", L]), ("distance", ["N"])],
                       "Deep4D Pose2Shape encoder: raw pose features -> gated latent (mu, logvar), distance (m) "
                       "from the nearest training pose")
    return g.model([("pose", ["N", D])], [("mu", ["N", L]), ("logvar", ["N", L])],
                   "Deep4D Pose2Shape encoder: raw pose features -> latent Gaussian (mu, logvar)")


def decoder_onnx(model: Pose2Shape):
    w = _weights(model)
    L, V = model.latent_dim, model.num_vertices
    g = Graph("pose2shape_decoder")
    x = "latent"
    for i in range(len(model.dec)):
        x = g.op("Elu", [g.gemm(x, w[f"dec.{i}.weight"], w[f"dec.{i}.bias"], f"dec{i}")], alpha=1.0)
    W, b = w["out.weight"], w["out.bias"]
    if model.pca:
        if model.skip is not None:           # one Gemm for [h, z] @ [W_out | W_skip]
            x = g.op("Concat", [x, "latent"], axis=1)
            W = np.concatenate([W, w["skip.weight"]], axis=1)
        coeff = g.gemm(x, W, b, "coeff")
        flat = g.gemm(coeff, w["basis"], w["out_mean"], "pca", trans_b=0)
    else:
        s = float(w["out_scale"])
        if model.skip is not None:
            x = g.op("Concat", [x, "latent"], axis=1)
            W = np.concatenate([W, w["skip.weight"]], axis=1)
        flat = g.gemm(x, W * s, b * s + w["out_mean"], "out")
    g.op("Reshape", [flat, g.const(np.array([-1, V, 3], dtype=np.int64), "shape")], out="vertices")
    return g.model([("latent", ["N", L])], [("vertices", ["N", V, 3])],
                   "Deep4D Pose2Shape decoder: latent code -> root-frame mesh vertices (metres)")


def _gate_onnx(g: Graph, w: dict, mu: str, D3: int, velocity: bool = True) -> str:
    """Scale ``mu`` by the gate (with the velocity gate unless ``velocity`` is False: it acts on the
    input); adds the "distance" output (N,)."""
    table = w["gate_table"].astype(np.float32)
    scale, start, inv_width = (float(v) for v in w["gate_params"])
    pos = _slice(g, "pose", 0, D3, 1)
    cross = g.gemm(pos, -2.0 * table, (table.astype(np.float64) ** 2).sum(axis=1).astype(np.float32), "gate_pp")
    dist = _nearest_rms_onnx(g, pos, cross, D3, "")
    g.op("Reshape", [dist, g.const(np.array([-1], np.int64), "flat")], out="distance")
    if "gate_group_read" in w and inv_width != 0.0:     # a local corrective: a gate per vertex group
        gdist = _group_distance_onnx(g, w, pos)
        gate = g.op("Gather", [_falloff_onnx(g, gdist, scale, start, inv_width, "g_"),
                               g.const(w["latent_group"].astype(np.int64), "latent_group")], axis=1)
    else:
        gate = _falloff_onnx(g, dist, scale, start, inv_width, "")
    if velocity:
        vg = _velocity_gate_onnx(g, w, D3)
        if vg is not None:
            gate = g.op("Mul", [gate, vg])
    return g.op("Mul", [mu, gate], out="mu")


def _group_distance_onnx(g: Graph, w: dict, pos: str) -> str:
    """:meth:`Pose2Shape.group_distance` (N, G) in the graph."""
    M = w["gate_group_read"].astype(np.float32)                              # (G, D3)
    diff = g.op("Sub", [g.op("Unsqueeze", [pos, g.const(np.array([1], np.int64), "gg_u1")]),
                        g.const(w["gate_table"].astype(np.float32), "gg_table")])                    # (N, F, D3)
    d2 = g.op("MatMul", [g.op("Mul", [diff, diff]), g.const(np.ascontiguousarray(M.T), "gg_readT")])  # (N, F, G)
    d2 = g.op("ReduceMin", [d2], axes=[1], keepdims=0)
    return g.op("Sqrt", [g.op("Mul", [d2, g.const(w["gate_group_inv"].astype(np.float32), "gg_inv")])])


def _velocity_gate_onnx(g: Graph, w: dict, D3: int) -> str | None:
    """The second gate (N, 1) from the "pose" input, None where it is the constant 1."""
    if "vgate_params" not in w:
        return None
    vscale, vstart, vinv = (float(v) for v in w["vgate_params"])
    if vinv == 0.0 and vscale == 1.0:
        return None
    if vinv == 0.0:
        return g.const(np.array(vscale, np.float32), "v_gate")
    # The table in float16 (training rounds it so: a short capture's model stays smaller than the capture).
    vt16 = w["vgate_table"].astype(np.float16)
    vt = vt16.astype(np.float32)
    Dv = vt.shape[1]
    vel = g.op("Mul", [_slice(g, "pose", D3, D3 + Dv, 1),
                       g.const(w["vgate_inv_std"].astype(np.float32), "v_inv_std")])
    table = g.op("Cast", [g.const(np.ascontiguousarray(vt16.T), "vgate_f16")], to=1)       # (Dv, M)
    minus2 = g.op("Mul", [table, g.const(np.array(-2.0, np.float32), "v_m2")])
    vcross = g.op("Add", [g.op("MatMul", [vel, minus2]),
                          g.const((vt.astype(np.float64) ** 2).sum(axis=1).astype(np.float32), "vgate_pp")])
    vdist = _nearest_rms_onnx(g, vel, vcross, Dv, "v_")
    return _falloff_onnx(g, vdist, vscale, vstart, vinv, "v_")


def _nearest_rms_onnx(g: Graph, x: str, cross: str, dims: int, prefix: str) -> str:
    """:func:`_nearest_rms` in the graph, given ``cross`` = -2 x T^T + |T|^2 (N, M) for the table T."""
    xx = g.op("ReduceSum", [g.op("Mul", [x, x]), g.const(np.array([1], np.int64), prefix + "ax1")], keepdims=1)
    d2 = g.op("ReduceMin", [g.op("Add", [cross, xx])], axes=[1], keepdims=1)
    d2 = g.op("Max", [d2, g.const(np.array(0.0, np.float32), prefix + "zero")])
    return g.op("Sqrt", [g.op("Mul", [d2, g.const(np.array(3.0 / dims, np.float32), prefix + "inv_n")])])


def _falloff_onnx(g: Graph, dist: str, scale: float, start: float, inv_width: float, prefix: str) -> str:
    """``scale * exp(-0.5 (relu(dist - start) * inv_width)^2)`` (a constant where ``inv_width`` is 0)."""
    if inv_width == 0.0:
        return g.const(np.array(scale, np.float32), prefix + "gate")
    x = g.op("Relu", [g.op("Sub", [dist, g.const(np.array(start, np.float32), prefix + "start")])])
    x = g.op("Mul", [x, g.const(np.array(inv_width, np.float32), prefix + "inv_width")])
    e = g.op("Exp", [g.op("Mul", [g.op("Mul", [x, x]), g.const(np.array(-0.5, np.float32), prefix + "half")])])
    return g.op("Mul", [e, g.const(np.array(scale, np.float32), prefix + "scale")])


def _quat_products() -> np.ndarray:
    """(16, 9): the rotation matrix of a unit quaternion q (w, x, y, z) is ``(q q^T).ravel() @ this``, row-major."""
    M = np.zeros((4, 4, 3, 3))
    w, x, y, z = range(4)

    def put(c, k, terms):
        for a, b, v in terms:
            M[a, b, c, k] += v / 2.0
            M[b, a, c, k] += v / 2.0
    put(0, 0, [(w, w, 1), (x, x, 1), (y, y, -1), (z, z, -1)])
    put(0, 1, [(x, y, 2), (w, z, -2)])
    put(0, 2, [(x, z, 2), (w, y, 2)])
    put(1, 0, [(x, y, 2), (w, z, 2)])
    put(1, 1, [(w, w, 1), (x, x, -1), (y, y, 1), (z, z, -1)])
    put(1, 2, [(y, z, 2), (w, x, -2)])
    put(2, 0, [(x, z, 2), (w, y, -2)])
    put(2, 1, [(y, z, 2), (w, x, 2)])
    put(2, 2, [(w, w, 1), (x, x, -1), (y, y, -1), (z, z, 1)])
    return M.reshape(16, 9)


def _quat_matrices(g: Graph, q: str) -> str:
    """(N, J, 4) quaternions (w, x, y, z; any length) -> (N, J, 3, 3) rotation matrices, in a few nodes: the
    products of the normalised quaternion's components times a constant (16, 9) matrix."""
    n = g.op("Max", [g.op("ReduceL2", [q], axes=[-1], keepdims=1), g.const(np.array(1e-12, np.float32), "eps")])
    u = g.op("Div", [q, n])
    outer = g.op("Mul", [g.op("Unsqueeze", [u, g.const(np.array([-1], np.int64), "u1")]),
                         g.op("Unsqueeze", [u, g.const(np.array([-2], np.int64), "u2")])])       # (N, J, 4, 4)
    flat = g.op("Reshape", [outer, g.const(np.array([0, 0, 16], np.int64), "r16")])
    R = g.op("MatMul", [flat, g.const(_quat_products().astype(np.float32), "qprod")])            # (N, J, 9)
    return g.op("Reshape", [R, g.const(np.array([0, 0, 3, 3], np.int64), "r33")])


def _slice(g: Graph, x: str, a: int, b: int, axis: int) -> str:
    """``x[..., a:b, ...]`` along ``axis``."""
    return g.op("Slice", [x, g.const(np.array([a], np.int64), "s0"), g.const(np.array([b], np.int64), "s1"),
                          g.const(np.array([axis], np.int64), "ax")])


def _turned(g: Graph, R: str, local: str, frame: np.ndarray, shape: str) -> str:
    """Each vertex's corrective ``local`` (N, V, 3) turned by the rotation of its frame: ``R`` (N, J, 3, 3) of
    the joints, ``frame`` (V,) (J: the root frame).  As three scaled columns: V tiny matrix products are slow
    in onnxruntime."""
    n = _slice(g, g.op("Shape", ["latent"]), 0, 1, 0)
    eye = g.op("Expand", [g.const(np.eye(3, dtype=np.float32).reshape(1, 1, 3, 3), "eye"),
                          g.op("Concat", [n, g.const(np.array([1, 3, 3], np.int64), "e133")], axis=0)])
    cols = g.op("Transpose", [g.op("Concat", [R, eye], axis=1)], perm=[0, 1, 3, 2])    # (N, J + 1, col, 3)
    Cv = g.op("Gather", [cols, g.const(frame.astype(np.int64), "frame")], axis=1)        # (N, V, col, 3)
    rot = None
    for k in range(3):
        term = g.op("Mul", [g.op("Reshape", [_slice(g, Cv, k, k + 1, 2), shape]), _slice(g, local, k, k + 1, 2)])
        rot = term if rot is None else g.op("Add", [rot, term])
    return rot


def _unit_basis(g: Graph, B: np.ndarray, sigma: np.ndarray, V: int, c_major: bool) -> str:
    """The PCA basis (K, 3V): unit components stored as float16 (training rounds them so) times their sigma
    (folded into one float32 constant when the session loads); ``c_major``: columns x of every vertex, then y,
    then z."""
    unit = (B / np.maximum(sigma, 1e-30)[:, None]).astype(np.float16)
    if c_major:
        unit = np.ascontiguousarray(unit.reshape(len(unit), V, 3).transpose(0, 2, 1).reshape(len(unit), 3 * V))
    return g.op("Mul", [g.op("Cast", [g.const(unit, "basis_f16")], to=1),
                        g.const(sigma.astype(np.float32)[:, None], "sigma")])


def _skinned_root(g: Graph, w: dict, coeff: str, pc: str, B: np.ndarray, sigma: np.ndarray, J: int, V: int) -> None:
    """"vertices" = skinned base + corrective, every corrective in the root frame, in as few nodes as found
    fastest (issue 13; 5-8% less decode time than the former graph at batch 1 on the demo): the PCA computed
    per coordinate (x of every vertex, then y, then z) with the base's constant in its bias, the skinning
    product accumulated onto it in one Gemm, one Transpose to (N, V, 3).  The rotations come from the
    normalised outer product of each quaternion with itself (||q q^T|| = |q|^2) times one (19, 12) matrix per
    joint that also passes the positions through: one product for the whole design."""
    QP = _quat_products()
    W19 = np.zeros((19, 12), np.float32)                      # [q q^T (16) | p (3)] -> rows c of [R | p]
    for c in range(3):
        for a in range(3):
            W19[:16, 4 * c + a] = QP[:, 3 * c + a]
        W19[16 + c, 4 * c + 3] = 1.0
    const = (w["out_mean"].astype(np.float64).reshape(V, 3) + w["base_constant"]).T.ravel().astype(np.float32)
    pca = g.op("Gemm", [coeff, _unit_basis(g, B, sigma, V, True), g.const(const, "pca_b")])   # (N, 3V) x, y, z
    q = _slice(g, pc, 0, 4 * J, 1)
    outer = g.op("Mul", [g.op("Reshape", [q, g.const(np.array([0, J, 4, 1], np.int64), "qa")]),
                         g.op("Reshape", [q, g.const(np.array([0, J, 1, 4], np.int64), "qb")])])
    outer = g.op("LpNormalization", [g.op("Reshape", [outer, g.const(np.array([0, J, 16], np.int64), "q16")])],
                 axis=-1, p=2)
    p = g.op("Reshape", [_slice(g, pc, 4 * J, 7 * J, 1), g.const(np.array([0, J, 3], np.int64), "pj")])
    M = g.op("MatMul", [g.op("Concat", [outer, p], axis=2), g.const(W19, "w19")])            # (N, J, 12)
    M = g.op("Transpose", [g.op("Reshape", [M, g.const(np.array([0, J, 3, 4], np.int64), "j34")])],
             perm=[0, 2, 1, 3])                                                               # (N, 3, J, 4)
    design = g.op("Reshape", [M, g.const(np.array([-1, 4 * J], np.int64), "design")])       # (3N, 4J)
    s = g.op("Gemm", [design, g.const(w["base_coefficients"].astype(np.float32), "skin"),
                      g.op("Reshape", [pca, g.const(np.array([-1, V], np.int64), "nv")])])    # (3N, V)
    g.op("Transpose", [g.op("Reshape", [s, g.const(np.array([-1, 3, V], np.int64), "n3v")])], perm=[0, 2, 1],
         out="vertices")


def corrective_decoder_onnx(model: Pose2Shape):
    """code = [latent (L) | pose code (P)] -> vertices: base(pose code) + corrective(latent) (shapebase)."""
    from ...model.shapebase import pose_code_dim
    w = _weights(model)
    L, V = model.latent_dim, model.num_vertices
    J = int(model.config["base_joints"])
    kind = model.config["base"]
    P = pose_code_dim(kind, J)
    g = Graph("pose2shape_corrective_decoder")
    z = _slice(g, "latent", 0, L, 1)
    pc = _slice(g, "latent", L, L + P, 1)
    h, h0 = z, np.zeros((1, L), np.float64)
    for i in range(len(model.dec)):
        W_, b_ = w[f"dec.{i}.weight"], w[f"dec.{i}.bias"]
        h = g.op("Elu", [g.gemm(h, W_, b_, f"dec{i}")], alpha=1.0)
        a = h0 @ W_.T.astype(np.float64) + b_
        h0 = np.where(a > 0, a, np.expm1(np.minimum(a, 0.0)))
    W, ins = w["out.weight"], [h, z]
    bias = -(h0 @ W.T.astype(np.float64))[0]                  # the corrective of a zero latent, taken off
    Wcat = [W, w["skip.weight"]]
    B = w["basis"].astype(np.float64)
    sigma = np.sqrt((B ** 2).sum(axis=1))
    if kind == "linear":                                      # the base's coefficients, in sigma units
        Wcat.append((w["base_W"] / sigma).T)
        bias = bias + w["base_b"] / sigma
        ins.append(pc)
    coeff = g.gemm(g.op("Concat", ins, axis=1), np.concatenate(Wcat, axis=1), bias.astype(np.float32), "coeff")
    if kind == "linear":
        shape = g.const(np.array([-1, V, 3], dtype=np.int64), "shape")
        flat = g.gemm(coeff, w["basis"], w["out_mean"], "pca", trans_b=0)
        g.op("Reshape", [flat, shape], out="vertices")
    else:
        frame = w["base_frame"]
        if (frame == J).all():              # every corrective in the root frame (the default)
            _skinned_root(g, w, coeff, pc, B, sigma, J, V)
        else:
            shape = g.const(np.array([-1, V, 3], dtype=np.int64), "shape")
            local = g.op("Reshape", [g.op("Gemm", [coeff, _unit_basis(g, B, sigma, V, False),
                                                   g.const(w["out_mean"].astype(np.float32), "pca_b")]), shape])
            q = g.op("Reshape", [_slice(g, pc, 0, 4 * J, 1), g.const(np.array([0, J, 4], np.int64), "qj")])
            p = g.op("Reshape", [_slice(g, pc, 4 * J, 7 * J, 1), g.const(np.array([0, J, 3, 1], np.int64), "pj")])
            R = _quat_matrices(g, q)                                                    # (N, J, 3, 3)
            M = g.op("Transpose", [g.op("Concat", [R, p], axis=-1)], perm=[0, 2, 1, 3])  # (N, 3, J, 4)
            design = g.op("Reshape", [M, g.const(np.array([-1, 4 * J], np.int64), "design")])
            skin = g.op("MatMul", [design, g.const(w["base_coefficients"].astype(np.float32), "skin")])  # (3N, V)
            skin = g.op("Transpose", [g.op("Reshape", [skin, g.const(np.array([-1, 3, V], np.int64), "n3v")])],
                        perm=[0, 2, 1])
            base = g.op("Add", [skin, g.const(w["base_constant"].astype(np.float32), "constant")])
            g.op("Add", [base, _turned(g, R, local, frame, shape)], out="vertices")
    return g.model([("latent", ["N", L + P])], [("vertices", ["N", V, 3])],
                   "Deep4D Pose2Shape corrective decoder: [latent | pose code] -> root-frame mesh vertices (metres)")


def export_onnx(model: Pose2Shape, encoder_path, decoder_path) -> None:
    import onnx
    dec = corrective_decoder_onnx(model) if model.corrective else decoder_onnx(model)
    for m, path in ((encoder_onnx(model), encoder_path), (dec, decoder_path)):
        onnx.save_model(m, str(path))


def random_model(config: dict, seed: int = 0) -> Pose2Shape:
    """A model of the given configuration with random weights and a random orthonormal basis (benchmarks)."""
    torch.manual_seed(seed)
    m = Pose2Shape(config)
    with torch.no_grad():
        if m.pca:
            q, _ = torch.linalg.qr(torch.randn(3 * m.num_vertices, int(config["pca_k"])))
            m.basis.copy_(q.T * 0.01)
        else:
            m.out_scale.fill_(0.05)
    return m.eval()


# -- corrective models: the base, and the whole decode in numpy (export checks, tests) --------------------

def corrective_base(model: Pose2Shape):
    """The base of a corrective model (``shapebase.LbsBase`` or ``LinearBase``) from its buffers."""
    from ...model import shapebase
    w = _weights(model)
    J = int(model.config["base_joints"])
    if model.config["base"] == "lbs":
        return shapebase.LbsBase(w["base_coefficients"].astype(np.float64), w["base_constant"].astype(np.float64),
                                 w["base_frame"].astype(np.int64), J,
                                 support=w["base_support"].astype(np.int64) if "base_support" in w else None)
    basis = w["basis"].astype(np.float64)
    sigma = np.sqrt((basis ** 2).sum(axis=1))
    return shapebase.LinearBase(w["base_W"].astype(np.float64), w["base_b"].astype(np.float64),
                                w["out_mean"].astype(np.float64), basis / sigma[:, None],
                                float(model.config.get("base_lambda", 0.0)))


def corrective_vertices(model: Pose2Shape, mu: torch.Tensor, codes: np.ndarray) -> np.ndarray:
    """(N, V, 3) float64 root-frame vertices of a corrective model for latents ``mu`` and pose codes."""
    w = _weights(model)
    V = model.num_vertices
    with torch.no_grad():
        o = model.outputs(mu).double().cpu().numpy()
    basis = w["basis"].astype(np.float64)
    base = corrective_base(model)
    if model.config["base"] == "lbs":
        local = (w["out_mean"] + o @ basis).reshape(len(o), V, 3)
        return base.predict(codes) + base.from_local(codes, local)
    sigma = np.sqrt((basis ** 2).sum(axis=1))
    coeff = o + base.coefficients_of(codes) / sigma
    return (w["out_mean"] + coeff @ basis).reshape(len(o), V, 3)
