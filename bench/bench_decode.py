"""Bare shape decodes per second (latent -> mesh, batch 1: the frame-change handler's case).

    .venv/bin/python bench/bench_decode.py [MODEL_DIR] [--vertices V] [--threads 2]

Without MODEL_DIR, decoders of the demo character's size (``--vertices``, default 4,102) with random
weights are built for both variants (speed does not depend on the weights).  Printed, per case: ms per
decode, decodes per second and the ratio to the baseline measured in the same run, which is the same
deep4d+ decoder evaluated with numpy matmuls (what the add-on would do without onnxruntime).  Also shown:
the paper variant's decoder (3V outputs from an MLP), ``session.run`` without the I/O binding, decode +
``to_world``, and the decoder file sizes.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deep4d_addon.model import decoding


def per_call(fn, n: int, repeats: int = 5) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t) / n)
    return best


class _FakeModel:
    """What ShapeDecoder needs from a ModelFolder, for a bare decoder file."""

    def __init__(self, path: Path, latent_dim: int, vertices: int):
        self.path = path
        self.latent_dim = latent_dim
        self.num_vertices = vertices

    def file(self, key):
        return self.path


def numpy_decoder(model):
    """The deep4d+ decoder as numpy matmuls on the same weights."""
    w = {k: v.detach().numpy().astype(np.float32) for k, v in model.state_dict().items()}
    layers = [(w[f"dec.{i}.weight"].T.copy(), w[f"dec.{i}.bias"]) for i in range(len(model.dec))]
    W_out, b_out = w["out.weight"].T.copy(), w["out.bias"]
    W_skip = w["skip.weight"].T.copy() if "skip.weight" in w else None
    basis, mean = w["basis"], w["out_mean"]
    V = model.num_vertices
    buf = np.empty(3 * V, dtype=np.float32)

    def decode(z, out=buf):
        h = z
        for W, b in layers:
            h = h @ W + b
            h = np.where(h > 0, h, np.expm1(np.minimum(h, 0)))
        c = h @ W_out + b_out
        if W_skip is not None:
            c += z @ W_skip
        np.matmul(c, basis, out=out)
        out += mean
        return out.reshape(V, 3)
    return decode


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model_dir", nargs="?")
    ap.add_argument("--vertices", type=int, default=4102)
    ap.add_argument("--threads", type=int, default=decoding.INTRA_OP_THREADS)
    ap.add_argument("-n", type=int, default=500, help="decodes per timing")
    args = ap.parse_args()
    import torch
    from deep4d_addon.training.networks.pose2shape import export_onnx, random_model
    from deep4d_addon.training import PRESETS, VARIANT_SETTINGS, LATENT_DIM

    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp())
    models = {}
    if args.model_dir:
        from deep4d_addon.model.modelfile import ModelFolder
        from deep4d_addon.training.networks.pose2shape import Pose2Shape
        mf = ModelFolder.open(args.model_dir)
        if not mf.file("weights").is_file():
            sys.exit(f"{args.model_dir}: no shape.pt (a finished training keeps it only with --keep-checkpoint)")
        ck = torch.load(mf.file("weights"), map_location="cpu", weights_only=True)
        m = Pose2Shape(ck["config"])
        m.load_state_dict(ck["state_dict"])
        models[f"{mf.variant} ({Path(args.model_dir).name})"] = (m.eval(), mf.file("decoder"))
        V = mf.num_vertices
    else:
        V = args.vertices
    demo = PRESETS["demo"]
    for variant in ("deep4d+", "paper"):
        s = VARIANT_SETTINGS[variant]
        hid = ("enc_hidden", "dec_hidden") if variant == "deep4d+" else ("paper_enc_hidden", "paper_dec_hidden")
        cfg = {"variant": variant, "in_dim": 22 * 3 * (1 + len(s["velocity_lags"])), "latent_dim": LATENT_DIM,
               "num_vertices": V, "enc_hidden": demo[hid[0]], "dec_hidden": demo[hid[1]],
               "decoder": s["decoder"], "skip": s["skip"], "enc_skip": s.get("enc_skip", False),
               "pca_k": demo["pca_k"]}
        m = random_model(cfg)
        enc, dec = tmp / f"{variant}_enc.onnx", tmp / f"{variant}_dec.onnx"
        export_onnx(m, enc, dec)
        models.setdefault(f"{variant} (random weights)", (m, dec))

    rng = np.random.default_rng(0)
    z = rng.normal(size=LATENT_DIM).astype(np.float32)
    rp = np.array([0.3, -1.0, 0.9], dtype=np.float32)
    rr = np.array([0.9, 0.0, 0.0, 0.43589], dtype=np.float32)
    print(f"{V:,} vertices, batch 1, onnxruntime intra-op threads {args.threads}, best of 5 x {args.n} decodes")

    base_model = next(m for k, (m, _) in models.items() if m.pca)
    np_dec = numpy_decoder(base_model)
    t_base = per_call(lambda: np_dec(z), args.n)
    rows = [("baseline: deep4d+ decoder in numpy", t_base, None)]
    for name, (m, path) in models.items():
        d = decoding.ShapeDecoder(_FakeModel(path, LATENT_DIM, V), threads=args.threads)
        rows.append((f"onnx {name}", per_call(lambda: d.decode(z), args.n), path.stat().st_size))
        if m.pca and "random" in name:
            world = np.empty((V, 3), dtype=np.float32)
            rows.append((f"onnx {name} + to_world", per_call(lambda: decoding.to_world(d.decode(z), rp, rr, world),
                                                            args.n), None))
            sess = d.session
            zz = z[None]
            rows.append((f"onnx {name}, session.run (no binding)",
                         per_call(lambda: sess.run(None, {"latent": zz}), args.n), None))
        with torch.no_grad():
            zt = torch.as_tensor(z[None])
            ref = m.decode(zt).numpy().reshape(V, 3)
        err = float(np.abs(d.decode(z) - ref).max())
        assert err < 1e-3, f"{name}: ONNX and torch disagree by {err}"
    print(f"{'case':<58} {'ms/frame':>9} {'frames/s':>10} {'vs baseline':>12} {'file MB':>8}")
    for name, t, size in rows:
        mb = f"{size / 1e6:8.2f}" if size else " " * 8
        print(f"{name:<58} {t * 1e3:9.3f} {1 / t:10.0f} {t_base / t:11.2f}x {mb}")


if __name__ == "__main__":
    main()
