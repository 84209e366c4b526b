"""Bare texture decodes per second at each level of detail (latent -> texture, batch 1, onnxruntime).

    .venv/bin/python bench/bench_texture.py [MODEL_DIR] [--sizes 256 1024] [--threads 2] [--budget 1.5]

For each texture size, decoders with random weights are built for the default widths (``basis``) and the
paper's (``paper``, the PGGAN-width generator) in the same run (speed does not depend on the weights), and
each level of detail is decoded through :class:`deep4d_addon.model.decoding.AppearanceDecoder` (one session per
level, on the graph cut down to that level).  Printed per level: ms per decode (best of several timed runs;
the median in brackets), decodes per second, and the ratio paper / basis (how many times faster the
default is).  Also printed: the decoder sizes and parameter counts, and the same level fetched from ONE
session of the whole graph (binding only that output): onnxruntime then still computes every level, which is
why the decoder prunes.  With MODEL_DIR, that trained model's decoder is timed as well.

Timings are wall-clock on a machine that may be shared; the load average is printed before and after.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deep4d_addon.model import decoding


def timed(fn, budget: float, min_runs: int = 5) -> tuple[float, float]:
    """(best, median) seconds per call over runs of a few calls each, about ``budget`` seconds in all."""
    fn()
    t = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t, 1e-6)
    per_run = max(1, int(0.1 / once))
    runs = max(min_runs, int(budget / (once * per_run)))
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        for _ in range(per_run):
            fn()
        times.append((time.perf_counter() - t) / per_run)
    return min(times), statistics.median(times)


class _Model:
    """What AppearanceDecoder needs from a ModelFolder, for a bare decoder file."""

    def __init__(self, path: Path, lods):
        self.path = path.parent
        self.latent_dim = 128
        self.lods = list(lods)
        self.has_appearance = True
        self._file = path

    def file(self, key):
        return self._file


def build(widths: str, size: int, folder: Path) -> tuple[Path, int, list]:
    from deep4d_addon.training.networks import pose2appearance as pa
    from deep4d_addon.training import APPEARANCE_PRESETS
    p = APPEARANCE_PRESETS[widths]
    cfg = pa.make_config(p["arch"], size, conv_widths=p.get("conv_widths"), basis_k=p.get("basis_k", 64),
                         patterns=p.get("patterns", 2))
    model = pa.random_model(cfg)
    path = folder / f"{widths}_{size}.onnx"
    pa.export_onnx(model, path)
    return path, pa.count_parameters(model), cfg["lods"]


def bench_decoder(label, path: Path, lods, threads: int, budget: float, latent) -> dict:
    dec = decoding.AppearanceDecoder(_Model(path, lods), threads=threads)
    out = {}
    for s in lods:
        buf = np.empty((s, s, 4), dtype=np.float32)
        best, med = timed(lambda: dec.decode(latent, lod=s, out=buf), budget)
        out[s] = (best, med)
        print(f"  {label:<14} {s:>5}^2: {best * 1000:8.2f} ms ({med * 1000:7.2f})  {1 / best:8.1f} /s", flush=True)
    return out


def bench_unpruned(path: Path, lods, threads: int, budget: float, latent) -> dict:
    """One session of the whole graph, only one output bound: what fetching a subset of outputs costs."""
    sess = decoding.open_session(path, threads)
    z = latent.reshape(1, -1)
    out = {}
    for s in (lods[0], lods[-1]):
        b = sess.io_binding()
        b.bind_cpu_input("latent", z)
        buf = np.empty((1, s, s, 4), dtype=np.float32)
        b.bind_output(f"lod_{s}", "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
        best, med = timed(lambda: sess.run_with_iobinding(b), budget)
        out[s] = (best, med)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model_dir", nargs="?")
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--threads", type=int, default=decoding.INTRA_OP_THREADS)
    ap.add_argument("--budget", type=float, default=1.5, help="seconds of timing per case")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper-width decoders")
    args = ap.parse_args()
    latent = np.random.default_rng(0).normal(size=128).astype(np.float32)
    print(f"onnxruntime {decoding._load_ort().__version__}, {args.threads} threads, {os.cpu_count()} cores; "
          f"load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for size in args.sizes:
            print(f"\n{size}x{size} textures (random weights)")
            res, info = {}, {}
            for widths in ("basis",) + (() if args.no_paper else ("paper",)):
                path, n, lods = build(widths, size, tmp)
                info[widths] = (path, n, lods)
                print(f"  {widths}: {n / 1e6:.2f} M parameters, decoder {path.stat().st_size / 1e6:.1f} MB",
                      flush=True)
                res[widths] = bench_decoder(widths, path, lods, args.threads, args.budget, latent)
            if "paper" in res:
                print("  paper / basis (times faster, best):  " +
                      "  ".join(f"{s}^2 {res['paper'][s][0] / res['basis'][s][0]:.1f}x" for s in res["basis"]))
            for widths, (path, _, lods) in info.items():
                un = bench_unpruned(path, lods, args.threads, args.budget, latent)
                lo, hi = lods[0], lods[-1]
                print(f"  {widths}: one session of the whole graph, fetching only lod_{lo}: {un[lo][0] * 1000:.2f} ms, "
                      f"only lod_{hi}: {un[hi][0] * 1000:.2f} ms; pruned lod_{lo}: {res[widths][lo][0] * 1000:.2f} ms "
                      f"({un[lo][0] / res[widths][lo][0]:.1f}x less)")
        if args.model_dir:
            from deep4d_addon.model.modelfile import ModelFolder
            model = ModelFolder.open(args.model_dir)
            a = model.appearance
            path = model.file("appearance_decoder")
            print(f"\ntrained model {args.model_dir}: {a['widths']}, {a['texture_size']}^2, decoder "
                  f"{path.stat().st_size / 1e6:.1f} MB")
            mu = model.latents(model.sequence_names[0])[0][0]
            dec = decoding.AppearanceDecoder(model, threads=args.threads)
            for s in dec.lods:
                buf = np.empty((s, s, 4), dtype=np.float32)
                best, med = timed(lambda: dec.decode(mu, lod=s, out=buf), args.budget)
                print(f"  trained        {s:>5}^2: {best * 1000:8.2f} ms ({med * 1000:7.2f})  {1 / best:8.1f} /s")
    print(f"\nload average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
