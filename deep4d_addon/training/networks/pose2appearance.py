"""Pose2Appearance (Deep4D, Regateiro et al. 2021, section 3.3): the Pose2Shape latent code -> the frame's texture.

Both architectures share the paper's front end: the latent (the Pose2Shape mu of the frame, normalised by the
training frames' mean and spread, baked into the graph) goes through four fully connected layers of 512
(leaky ReLU 0.2, equalised learning rate), then a convolutional generator grown one block per resolution
from 4x4 (PGGAN-style blocks: nearest 2x upsampling, two 3x3 convolutions each followed by leaky ReLU 0.2 and
pixel normalisation; equalised learning rate everywhere; linear 1x1 "toRGB" layers).  Training is
progressive (see ``training.train_appearance``): at each stage one block is added and faded in.

``arch: "conv"`` (``--appearance-widths paper``)
    The paper's generator: the blocks go up to the texture size, toRGB at every resolution gives that level
    of detail.  The paper's widths (PGGAN's: 512 up to 32x32, then halving: 256 at 64, 128 at 128, 64 at
    256, 32 at 512, 16 at 1024) make it 23.9 M parameters at 1024^2 (96 MB); on 2 CPU cores onnxruntime
    takes hundreds of ms for one texture (``bench/bench_texture.py``), too slow to play back.

``arch: "basis"`` (the default, ``--appearance-widths basis``)
    A learnt low-rank appearance model with a small convolutional residual:

    * ``J`` full-resolution *pattern* images ``P_j`` (pattern 0 starts as the mean training texture, the
      others as its fine detail) hold everything static and sharp (prints, seams, the cloth's weave);
    * low-resolution *maps* at ``R = map_res`` (64 for textures of 256 and up) say per texel how much of
      each pattern shows (gains ``G_j``, 3 channels each) plus an additive colour offset ``O``:
      ``maps = bias + sum_k c_k B_k + up(conv residual)``, with ``K`` basis map sets ``B_k`` mixed by
      coefficients ``c`` that the FC layers predict (plus a linear path from the latent, started at the
      ridge regression onto the PCA of the training textures), and the small PGGAN-style conv generator
      (the residual, ``conv_widths``, up to 32x32) adding what is not low-rank;
    * the texture at a level of detail ``s`` is ``sum_j avgpool(P_j, s) * resize(G_j, s) + resize(O, s)``
      (bilinear, or average pooling below R).

    Shading, folds and occlusion change smoothly over the surface while the printed detail stays put, so
    sharp, pose-dependent textures cost a few multiply-adds per texel at full resolution: ~1 ms at 256^2 and
    ~40 ms at 1024^2 on 2 cores, instead of convolutions at every resolution.

Images inside torch are (N, 3, H, W) with row 0 at the BOTTOM (Blender's order: the training targets are
flipped on loading), RGB as 8-bit value / 255.

ONNX export (:func:`export_onnx`, straight from the weights with ``onnx.helper``): input ``latent`` (N, 128)
float32; one output per level of detail ``lod_<s>`` (N, s, s, 4) float32, rows bottom to top, RGB clipped
to [0, 1], alpha 1: exactly what ``bpy.types.Image.pixels.foreach_set`` takes.  Patterns and basis are
stored as float16 (cast back at load by onnxruntime's constant folding, as are the per-level average-pooled
patterns), which halves the file; training then compacts it (``deep4d_addon.model.onnx_compact``: the MLP's
matrices float16, the basis int8).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .onnxgraph import Graph

LRELU = 0.2
PIXNORM_EPS = 1e-8
MIN_LOD = 16

# Channel widths per resolution of the conv generator (4x4 up).  PGGAN's (Karras et al. 2018, table 2; the
# paper's): 512 up to 32x32, then halving: 256 at 64, 128 at 128, 64 at 256, 32 at 512, 16 at 1024.  With the
# four FC layers and the dense layer to 4x4x512 that is 24 M parameters at 1024^2, 96 MB as float32 (the
# paper reports a 94 MB decoder).
PAPER_WIDTHS = {4: 512, 8: 512, 16: 512, 32: 512, 64: 256, 128: 128, 256: 64, 512: 32, 1024: 16, 2048: 8,
                4096: 4}
# The basis architecture's optional convolutional residual (``conv_widths`` setting), a small generator up to
# 32x32 adding to the maps.  Not in the default: on the demo capture it did not improve the validation
# textures (42.19 dB with it, 42.32 dB without, same schedule) and cost 40 % more training time, a 16 instead
# of 9 MB decoder and a few ms per decode.
RESIDUAL_WIDTHS = [128, 128, 64, 32]
FC_WIDTHS = [512, 512, 512, 512]


def lod_sizes(texture_size: int) -> list[int]:
    """The levels of detail of a model for square textures of ``texture_size`` (a power of two >= 16)."""
    out, s = [], MIN_LOD
    while s <= texture_size:
        out.append(s)
        s *= 2
    return out


def default_map_res(texture_size: int) -> int:
    return int(min(64, max(16, texture_size // 4)))


def make_config(arch: str, texture_size: int, latent_dim: int = 128, *, conv_widths=None, basis_k: int = 64,
                map_res: int | None = None, patterns: int = 2, fc=None) -> dict:
    """The network configuration (a plain dict, stored in appearance.pt and model.json)."""
    S = int(texture_size)
    if arch == "conv":
        n = int(round(math.log2(S))) - 1            # blocks 4, 8, ..., S
        widths = list(conv_widths) if conv_widths is not None else [PAPER_WIDTHS[4 * 2 ** i] for i in range(n)]
        if len(widths) != n:
            raise ValueError(f"conv widths: {len(widths)} given, a {S}x{S} generator has {n} blocks")
        return {"arch": "conv", "texture_size": S, "latent_dim": int(latent_dim), "fc": list(fc or FC_WIDTHS),
                "conv_widths": [int(w) for w in widths], "lods": lod_sizes(S)}
    if arch == "basis":
        R = int(map_res or default_map_res(S))
        widths = list(conv_widths or [])
        top = 4 * 2 ** (len(widths) - 1) if widths else 0
        while widths and top > R:                   # the residual never goes above the map resolution
            widths.pop()
            top //= 2
        return {"arch": "basis", "texture_size": S, "latent_dim": int(latent_dim), "fc": list(fc or FC_WIDTHS),
                "conv_widths": [int(w) for w in widths], "basis_k": int(basis_k), "map_res": R,
                "patterns": int(patterns), "lods": lod_sizes(S)}
    raise ValueError(f"unknown appearance architecture {arch!r}")


# -- layers ---------------------------------------------------------------------------------------------------

class EqLinear(nn.Module):
    """Fully connected layer with equalised learning rate: weights N(0, 1), scaled by gain / sqrt(fan_in)."""

    def __init__(self, fan_in: int, fan_out: int, gain: float = math.sqrt(2.0), init_std: float = 1.0):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(fan_out, fan_in) * init_std)
        self.bias = nn.Parameter(torch.zeros(fan_out))
        self.scale = gain / math.sqrt(fan_in)

    def forward(self, x):
        return F.linear(x, self.weight * self.scale, self.bias)

    def effective(self):
        return (self.weight * self.scale).detach(), self.bias.detach()


class EqConv2d(nn.Module):
    """k x k convolution (same padding) with equalised learning rate."""

    def __init__(self, cin: int, cout: int, k: int, gain: float = math.sqrt(2.0), init_std: float = 1.0):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(cout, cin, k, k) * init_std)
        self.bias = nn.Parameter(torch.zeros(cout))
        self.scale = gain / math.sqrt(cin * k * k)
        self.pad = k // 2

    def forward(self, x):
        return F.conv2d(x, self.weight * self.scale, self.bias, padding=self.pad)

    def effective(self):
        return (self.weight * self.scale).detach(), self.bias.detach()


def pixel_norm(x):
    return x * torch.rsqrt(x.pow(2).mean(dim=1, keepdim=True) + PIXNORM_EPS)


def act(x):
    return F.leaky_relu(x, LRELU)


class Block(nn.Module):
    """One resolution of the generator: (2x nearest upsampling,) 3x3 conv, lrelu, pixnorm, 3x3 conv, lrelu, pixnorm."""

    def __init__(self, cin: int, cout: int, first: bool = False):
        super().__init__()
        self.first = first
        self.conv1 = EqConv2d(cin, cout, 3)
        self.conv2 = EqConv2d(cout, cout, 3) if not first else None

    def forward(self, x):
        if not self.first:
            x = F.interpolate(x, scale_factor=2, mode="nearest")
        x = pixel_norm(act(self.conv1(x)))
        if self.conv2 is not None:
            x = pixel_norm(act(self.conv2(x)))
        return x


# -- the network ----------------------------------------------------------------------------------------------

class Pose2Appearance(nn.Module):
    """Latent code -> texture at every level of detail.  ``config`` from :func:`make_config`."""

    def __init__(self, config: dict):
        super().__init__()
        self.config = dict(config)
        self.arch = config["arch"]
        S = self.texture_size = int(config["texture_size"])
        L = self.latent_dim = int(config["latent_dim"])
        self.lods = [int(s) for s in config["lods"]]
        self.register_buffer("z_mean", torch.zeros(L))
        self.register_buffer("z_std", torch.ones(L))
        dims = [L] + [int(w) for w in config["fc"]]
        self.fc = nn.ModuleList(EqLinear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        widths = [int(w) for w in config["conv_widths"]]
        self.widths = widths
        self.conv_res = [4 * 2 ** i for i in range(len(widths))]
        H = dims[-1]
        if widths:
            self.to4 = EqLinear(H, widths[0] * 16, gain=math.sqrt(2.0) / 4)
            self.blocks = nn.ModuleList([Block(widths[0], widths[0], first=True)] +
                                        [Block(a, b) for a, b in zip(widths[:-1], widths[1:])])
        else:
            self.to4 = None
            self.blocks = nn.ModuleList()
        if self.arch == "conv":
            self.out_ch = 3
            self.heads = nn.ModuleList(EqConv2d(w, 3, 1, gain=1.0) for w in widths)
        else:
            K, R, J = int(config["basis_k"]), int(config["map_res"]), int(config["patterns"])
            self.K, self.R, self.J = K, R, J
            self.out_ch = 3 * (J + 1)              # gains of each pattern, then the offset
            self.coef = EqLinear(H, K, gain=1.0, init_std=0.01)
            self.coef_skip = nn.Linear(L, K, bias=False)
            nn.init.zeros_(self.coef_skip.weight)
            self.basis = nn.Parameter(torch.zeros(K, self.out_ch, R, R))
            self.map_bias = nn.Parameter(torch.zeros(self.out_ch, R, R))
            with torch.no_grad():
                self.map_bias[0:3].fill_(1.0)        # pattern 0 fully on
            self.patterns = nn.Parameter(torch.zeros(J, 3, S, S))
            self.heads = nn.ModuleList(EqConv2d(w, self.out_ch, 1, gain=1.0, init_std=0.01) for w in widths)

    # -- pieces ---------------------------------------------------------------------------------------------
    def hidden(self, z):
        h = (z - self.z_mean) / self.z_std
        for lin in self.fc:
            h = act(lin(h))
        return h

    def features(self, h, top: int):
        """Generator features at every resolution up to ``top`` (a dict res -> (N, C, r, r))."""
        out = {}
        if self.to4 is None or top < 4:
            return out
        x = pixel_norm(act(self.to4(h).view(h.shape[0], self.widths[0], 4, 4)))
        for r, blk in zip(self.conv_res, self.blocks):
            if r > top:
                break
            x = blk(x)
            out[r] = x
        return out

    def head_out(self, feats, r: int):
        return self.heads[self.conv_res.index(r)](feats[r])

    def _grown(self, feats, top: int, alpha: float):
        """The generator's output at ``top``, the newest block faded in with weight ``alpha``."""
        y = self.head_out(feats, top)
        if alpha < 1.0 and top // 2 in feats:
            prev = F.interpolate(self.head_out(feats, top // 2), scale_factor=2, mode="nearest")
            y = alpha * y + (1.0 - alpha) * prev
        return y

    def maps(self, z, stage: int, alpha: float = 1.0):
        """Basis architecture: the low-resolution maps (N, 3(J+1), R, R) at a training stage."""
        h = self.hidden(z)
        zn = (z - self.z_mean) / self.z_std
        c = self.coef(h) + self.coef_skip(zn)
        m = self.map_bias + torch.einsum("nk,kchw->nchw", c, self.basis)
        if self.conv_res:
            top = min(stage, self.conv_res[-1], self.R)
            feats = self.features(h, top)
            if feats:
                y = self._grown(feats, max(feats), alpha if stage <= self.conv_res[-1] else 1.0)
                if y.shape[-1] != self.R:
                    y = F.interpolate(y, size=(self.R, self.R), mode="bilinear", align_corners=False)
                m = m + y
        return m

    def pattern_at(self, r: int):
        f = self.texture_size // r
        return self.patterns if f == 1 else F.avg_pool2d(self.patterns, f)

    def compose(self, maps, r: int):
        """The basis architecture's texture at resolution ``r`` from its maps."""
        if r > self.R:
            m = F.interpolate(maps, size=(r, r), mode="bilinear", align_corners=False)
        elif r < self.R:
            m = F.avg_pool2d(maps, self.R // r)
        else:
            m = maps
        P = self.pattern_at(r)
        img = m[:, 3 * self.J:]
        for j in range(self.J):
            img = img + P[j] * m[:, 3 * j:3 * j + 3]
        return img

    def images(self, z, stage: int, alpha: float = 1.0, extra=()) -> dict:
        """{resolution: (N, 3, r, r)}: the stage's output (its newest block faded in with ``alpha``) and the
        lower levels listed in ``extra``."""
        want = sorted({int(stage), *(int(r) for r in extra if r < stage)})
        out = {}
        if self.arch == "conv":
            h = self.hidden(z)
            feats = self.features(h, stage)
            for r in want:
                out[r] = self._grown(feats, r, alpha) if r == stage else self.head_out(feats, r)
            return out
        m = self.maps(z, stage, alpha)
        for r in want:
            out[r] = self.compose(m, r)
        if alpha < 1.0 and stage // 2 >= 1:
            prev = F.interpolate(self.compose(m, stage // 2), scale_factor=2, mode="nearest")
            out[stage] = alpha * out[stage] + (1.0 - alpha) * prev
        return out

    def forward(self, z):
        """Every level of detail of the grown model, (N, 3, s, s) each."""
        return self.images(z, self.texture_size, 1.0, extra=self.lods)


def count_parameters(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


# -- ONNX export ----------------------------------------------------------------------------------------------

class _Graph(Graph):
    """The shared builder plus the generator's layers."""

    def f32(self, array, hint: str, half: bool = False) -> str:
        """A float constant, stored as float16 and cast back when ``half`` (onnxruntime folds the cast)."""
        from onnx import TensorProto
        if half:
            return self.op("Cast", [self.const(np.asarray(array, dtype=np.float16), hint + "_f16")],
                           to=TensorProto.FLOAT)
        return self.const(np.asarray(array, dtype=np.float32), hint)

    def conv(self, x: str, layer: EqConv2d, hint: str) -> str:
        w, b = layer.effective()
        k = w.shape[-1]
        return self.op("Conv", [x, self.const(w.numpy().astype(np.float32), hint + "_w"),
                                self.const(b.numpy().astype(np.float32), hint + "_b")],
                       kernel_shape=[k, k], pads=[k // 2] * 4)

    def lrelu(self, x: str) -> str:
        return self.op("LeakyRelu", [x], alpha=LRELU)

    def pixnorm(self, x: str) -> str:
        sq = self.op("Mul", [x, x])
        mean = self.op("ReduceMean", [sq], axes=[1], keepdims=1)
        inv = self.op("Reciprocal", [self.op("Sqrt", [self.op("Add", [mean, self.const(
            np.array(PIXNORM_EPS, np.float32), "eps")])])])
        return self.op("Mul", [x, inv])

    def resize(self, x: str, factor: float, mode: str, nhwc: bool) -> str:
        scales = [1.0, factor, factor, 1.0] if nhwc else [1.0, 1.0, factor, factor]
        attrs = {"mode": mode}
        if mode == "linear":
            attrs["coordinate_transformation_mode"] = "half_pixel"
        else:
            attrs["coordinate_transformation_mode"] = "asymmetric"
            attrs["nearest_mode"] = "floor"
        return self.op("Resize", [x, "", self.const(np.array(scales, np.float32), "scales")], **attrs)

    def avgpool(self, x: str, f: int, nhwc: bool) -> str:
        if f == 1:
            return x
        if nhwc:
            x = self.op("Transpose", [x], perm=[0, 3, 1, 2])
        x = self.op("AveragePool", [x], kernel_shape=[f, f], strides=[f, f])
        if nhwc:
            x = self.op("Transpose", [x], perm=[0, 2, 3, 1])
        return x


def _finish(g: _Graph, rgb: str, out: str) -> str:
    """(N, 3, s, s) -> (N, s, s, 4): RGB clipped to [0, 1], alpha exactly 1, channels last.

    Measured on 2 cores at 1024^2, combining the levels channels-first and transposing once at the end is
    faster than resizing and combining channels-last (51 vs 76 ms for the basis architecture's last stage).
    """
    x = g.op("Clip", [rgb, g.const(np.array(0.0, np.float32), "lo"), g.const(np.array(1.0, np.float32), "hi")])
    x = g.op("Pad", [x, g.const(np.array([0, 0, 0, 0, 0, 1, 0, 0], np.int64), "pads"),
                     g.const(np.array(1.0, np.float32), "alpha")], mode="constant")
    return g.op("Transpose", [x], perm=[0, 2, 3, 1], out=out)


def _front(g: _Graph, model: Pose2Appearance) -> tuple[str, str]:
    """latent -> (normalised latent, hidden features)."""
    sd = {k: v.detach().to("cpu", torch.float32) for k, v in model.state_dict().items()}
    zn = g.op("Mul", [g.op("Sub", ["latent", g.const(sd["z_mean"].numpy(), "z_mean")]),
                      g.const((1.0 / sd["z_std"]).numpy(), "z_inv_std")])
    h = zn
    for i, lin in enumerate(model.fc):
        w, b = lin.effective()
        h = g.lrelu(g.gemm(h, w.numpy(), b.numpy(), f"fc{i}"))
    return zn, h


def _features(g: _Graph, model: Pose2Appearance, h: str, top: int) -> dict:
    feats = {}
    if model.to4 is None:
        return feats
    w, b = model.to4.effective()
    x = g.gemm(h, w.numpy(), b.numpy(), "to4")
    x = g.op("Reshape", [x, g.const(np.array([-1, model.widths[0], 4, 4], np.int64), "shape4")])
    x = g.pixnorm(g.lrelu(x))
    for r, blk in zip(model.conv_res, model.blocks):
        if r > top:
            break
        if not blk.first:
            x = g.resize(x, 2.0, "nearest", nhwc=False)
        x = g.pixnorm(g.lrelu(g.conv(x, blk.conv1, f"b{r}c1")))
        if blk.conv2 is not None:
            x = g.pixnorm(g.lrelu(g.conv(x, blk.conv2, f"b{r}c2")))
        feats[r] = x
    return feats


def appearance_onnx(model: Pose2Appearance, half: bool = True):
    """The grown model as an ONNX graph: ``latent`` (N, L) -> ``lod_<s>`` (N, s, s, 4) for every level."""
    model = model.eval()
    g = _Graph("pose2appearance")
    zn, h = _front(g, model)
    outputs = []
    if model.arch == "conv":
        feats = _features(g, model, h, model.texture_size)
        for s in model.lods:
            rgb = g.conv(feats[s], model.heads[model.conv_res.index(s)], f"rgb{s}")
            outputs.append(_finish(g, rgb, out=f"lod_{s}"))
    else:
        K, R, J, C = model.K, model.R, model.J, model.out_ch
        with torch.no_grad():
            basis = model.basis.detach().float().reshape(K, C * R * R).numpy()
            bias = model.map_bias.detach().float().reshape(C * R * R).numpy()
            patterns = model.patterns.detach().float().numpy()              # (J, 3, S, S)
        wc, bc = model.coef.effective()
        # c = W_h h + b + W_z zn, as one Gemm on [h, zn].
        hz = g.op("Concat", [h, zn], axis=1)
        W = np.concatenate([wc.numpy(), model.coef_skip.weight.detach().numpy()], axis=1)
        c = g.gemm(hz, W, bc.numpy(), "coef")
        m = g.op("Add", [g.op("MatMul", [c, g.f32(basis, "basis", half)]), g.const(bias, "map_bias")])
        m = g.op("Reshape", [m, g.const(np.array([-1, C, R, R], np.int64), "maps_shape")])
        if model.conv_res:
            feats = _features(g, model, h, min(model.conv_res[-1], R))
            top = max(feats)
            y = g.conv(feats[top], model.heads[model.conv_res.index(top)], f"maps{top}")
            if top != R:
                y = g.resize(y, R / top, "linear", nhwc=False)
            m = g.op("Add", [m, y])
        groups = [g.op("Slice", [m, g.const(np.array([3 * j], np.int64), "st"),
                                 g.const(np.array([3 * j + 3], np.int64), "en"),
                                 g.const(np.array([1], np.int64), "ax")]) for j in range(J + 1)]
        full = [g.f32(patterns[j][None], f"pattern{j}", half) for j in range(J)]
        S = model.texture_size
        for s in model.lods:
            if s > R:
                ms = [g.resize(x, s / R, "linear", nhwc=False) for x in groups]
            else:
                ms = [g.avgpool(x, R // s, nhwc=False) for x in groups]
            y = ms[J]
            for j in range(J):
                y = g.op("Add", [y, g.op("Mul", [g.avgpool(full[j], S // s, nhwc=False), ms[j]])])
            outputs.append(_finish(g, y, out=f"lod_{s}"))
    return g.model([("latent", ["N", model.latent_dim])], [(f"lod_{s}", ["N", s, s, 4]) for s in model.lods],
                   "Deep4D Pose2Appearance decoder: latent code -> texture per level of detail, "
                   "(N, s, s, 4) float32 RGBA, rows bottom to top, RGB = 8-bit value / 255")


def export_onnx(model: Pose2Appearance, path, half: bool = True) -> None:
    import onnx
    onnx.save_model(appearance_onnx(model, half=half), str(path))


def random_model(config: dict, seed: int = 0) -> Pose2Appearance:
    """A model with random weights of the right scale (benchmarks, tests): patterns and maps in range."""
    torch.manual_seed(seed)
    m = Pose2Appearance(config)
    with torch.no_grad():
        if m.arch == "basis":
            m.patterns.uniform_(0.0, 1.0)
            m.patterns[1:].mul_(0.2)
            m.basis.normal_(0.0, 0.01)
            m.coef_skip.weight.normal_(0.0, 0.1)
            for head in m.heads:
                head.weight.normal_(0.0, 0.01)
        else:
            for head in m.heads:
                head.bias.fill_(0.5)
    return m.eval()
