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

Both are exported to ONNX by :func:`export_onnx` straight from the weights (``onnx.helper``; no tracing), so
the export does not depend on torch's exporter of the day.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .onnxgraph import Graph

VARIANTS = ("deep4d+", "paper")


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

    @staticmethod
    def act(x):
        return nn.functional.elu(x)

    def encode(self, raw_features: torch.Tensor):
        x = (raw_features - self.in_mean) / self.in_std
        h = x
        for lin in self.enc:
            h = self.act(lin(h))
        mu, logvar = self.head(h).chunk(2, dim=-1)
        if self.enc_skip is not None:
            mu = mu + self.enc_skip(x)
        return mu, logvar

    def outputs(self, z: torch.Tensor) -> torch.Tensor:
        """PCA coefficients (in units of each component's sigma) or normalised coordinates."""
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

    def forward(self, raw_features: torch.Tensor, sample: bool = True):
        mu, logvar = self.encode(raw_features)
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
    x = g.op("Sub", ["pose", g.const(w["in_mean"], "in_mean")])
    x = g.op("Mul", [x, g.const((1.0 / w["in_std"]).astype(np.float32), "in_inv_std")])
    xn = x
    for i in range(len(model.enc)):
        x = g.op("Elu", [g.gemm(x, w[f"enc.{i}.weight"], w[f"enc.{i}.bias"], f"enc{i}")], alpha=1.0)
    if model.enc_skip is not None:      # one Gemm for [h, x] @ [W_mu | W_skip]
        hx = g.op("Concat", [x, xn], axis=1)
        g.gemm(hx, np.concatenate([w["head.weight"][:L], w["enc_skip.weight"]], axis=1), w["head.bias"][:L],
               "mu", out="mu")
    else:
        g.gemm(x, w["head.weight"][:L], w["head.bias"][:L], "mu", out="mu")
    g.gemm(x, w["head.weight"][L:], w["head.bias"][L:], "logvar", out="logvar")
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


def export_onnx(model: Pose2Shape, encoder_path, decoder_path) -> None:
    import onnx
    for m, path in ((encoder_onnx(model), encoder_path), (decoder_onnx(model), decoder_path)):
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
