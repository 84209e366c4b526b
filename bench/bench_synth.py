"""The synthetic capture's figures: generation time, size on disk, and how far LBS is from it.

    .venv/bin/python bench/bench_synth.py [--preset demo] [--seed 0] [--out DIR]

Generates the preset (timed), prints its size, then fits the fairest linear-blend skinning (free weights
and rest positions per bone, least squares on ALL frames) and prints the residual RMSE overall and per
body part: the cloth should be far off, the skin-tight head (the baseline within the same fit) near zero.
Last, the time of one paper-scale (1024^2) texture frame from a baked layout (best of 3).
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

from deep4d_addon.rig import lbs
from deep4d_addon import synth
from deep4d_addon.synth import body, rig, texture  # noqa: E402
from deep4d_addon.io.capture import Capture


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="demo", choices=("tiny", "demo", "full"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp()) / f"synth_{args.preset}"
    t0 = time.perf_counter()
    synth.generate(out, args.preset, seed=args.seed, overwrite=True)
    seconds = time.perf_counter() - t0
    cap = Capture.open(out)
    info = cap.summary()
    print(f"preset {args.preset}, seed {args.seed}: generated in {seconds:.1f} s; {info['vertices']:,} vertices, "
          f"{info['faces']:,} faces, {info['frames']} frames, {info['texture_size'][0]}² textures, "
          f"{info['bytes_on_disk'] / 1e6:.1f} MB on disk")
    R = np.concatenate([cap.rotations(s.name) for s in cap.sequences])
    P = np.concatenate([cap.joints(s.name) for s in cap.sequences])
    V = np.concatenate([cap.vertices(s.name) for s in cap.sequences])
    err = np.linalg.norm(lbs.fit_lbs(R, P, V).predict(R, P) - V, axis=2)
    print(f"fitted LBS residual, all frames: RMSE {1000 * np.sqrt((err ** 2).mean()):.2f} mm")
    parts = cap.meta.get("source", {}).get("parts", {})
    for name, (lo, hi) in parts.items():
        print(f"  {name:<12} {1000 * np.sqrt((err[:, lo:hi] ** 2).mean()):8.2f} mm")

    big = body.build_mesh(body.make_parts(rig.make_skeleton(), 1.0), 1024)
    baker = texture.TextureBaker(big, 1024, 0)
    rng = np.random.default_rng(0)
    V = len(big.vertices)
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        baker.frame(rng.uniform(size=V), rng.uniform(size=V), rng.uniform(size=V))
        best = min(best, time.perf_counter() - t)
    print(f"1024^2 texture frame from the baked layout: {1000 * best:.0f} ms (best of 3)")


if __name__ == "__main__":
    main()
