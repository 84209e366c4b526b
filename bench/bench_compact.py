"""A model folder against its compacted copy (issue 26): bytes per file, output differences, decode speed.

    .venv/bin/python bench/bench_compact.py MODEL_DIR [--capture CAPTURE] [--out COPY_DIR] [--frames 200]
        [--passes 5] [--obj-png BYTES]

MODEL_DIR is read only: it is copied (to ``--out``, else a temporary folder) and the copy compacted with
``deep4d_addon.model.onnx_compact.compact_folder`` (with ``--capture``, the model's own capture, its latents
baked again through the compacted encoder, as training does).  Printed: each file's bytes before and after, the
folder's and the playback files' ratios to OBJ + PNG when ``--obj-png BYTES`` is given, the largest and RMS
differences of the shape decoder's vertices (m) and the appearance decoder's full-size texture (0-1) on the
captured latents and on random ones, and the batch-1 decode time of ``--frames`` captured latents through
ShapeDecoder and AppearanceDecoder, both folders in alternating passes of the same run (best and median).
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np

from _common import load_average, timed
from deep4d_addon.model import decoding
from deep4d_addon.model.modelfile import ModelFolder
from deep4d_addon.model.onnx_compact import compact_folder

ENCODER = "shape_encoder.onnx"


def _codes(model: ModelFolder, frames: int) -> np.ndarray:
    codes = np.concatenate([model.latents(s["name"])[0] for s in model.manifest["capture"]["sequences"]])
    return np.ascontiguousarray(codes[np.linspace(0, len(codes) - 1, frames).astype(int)], np.float32)


def _diff(a: np.ndarray, b: np.ndarray) -> str:
    d = np.abs(a.astype(np.float64) - b)
    return f"max {d.max():.3e}  rms {np.sqrt(np.mean(d ** 2)):.3e}"


def _decoders(path: Path):
    m = ModelFolder.open(path)
    return m, decoding.ShapeDecoder(m), (decoding.AppearanceDecoder(m) if m.has_appearance else None)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_dir", type=Path)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--capture", type=Path, help="the model's capture: bake the latents through the new encoder")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--passes", type=int, default=5)
    ap.add_argument("--obj-png", type=int, default=0, help="bytes of the capture as OBJ + PNG (Table 2)")
    args = ap.parse_args(argv)
    tmp = None
    out = args.out
    if out is None:
        tmp = tempfile.TemporaryDirectory()
        out = Path(tmp.name) / "compact"
    shutil.copytree(args.model_dir, out)
    capture = None
    if args.capture is not None:
        from deep4d_addon.io.capture import Capture
        capture = Capture.open(args.capture)
    compact_folder(out, capture)
    print(f"{'file':28s} {'before':>12s} {'after':>12s}")
    for p in sorted(args.model_dir.iterdir()):
        if p.is_file():
            print(f"{p.name:28s} {p.stat().st_size:12,d} {(out / p.name).stat().st_size:12,d}")
    total = {d: sum(p.stat().st_size for p in d.iterdir() if p.is_file()) for d in (args.model_dir, out)}
    play = {d: total[d] - ((d / ENCODER).stat().st_size if (d / ENCODER).is_file() else 0) for d in total}
    print(f"{'folder':28s} {total[args.model_dir]:12,d} {total[out]:12,d}")
    print(f"{'playback (all but encoder)':28s} {play[args.model_dir]:12,d} {play[out]:12,d}")
    if args.obj_png:
        for what, t in (("folder", total), ("playback", play)):
            print(f"  {what} ratio to OBJ + PNG: {args.obj_png / t[args.model_dir]:.1f}x -> "
                  f"{args.obj_png / t[out]:.1f}x")

    (m0, s0, a0), (m1, s1, a1) = _decoders(args.model_dir), _decoders(out)
    codes = _codes(m0, args.frames)
    rng = np.random.default_rng(0)
    rand = (rng.standard_normal(codes.shape) * codes.std(axis=0) + codes.mean(axis=0)).astype(np.float32)
    m1_codes = _codes(m1, args.frames)
    print(f"baked latents, after - before: max {np.abs(m1_codes - codes).max():.3e}")
    for what, z in (("captured", codes), ("random", rand)):
        print(f"vertices ({what}, m): {_diff(s0.decode(z).copy(), s1.decode(z))}")
        if a0 is not None:
            L = m0.latent_dim
            print(f"texture  ({what}, 0-1): {_diff(a0.decode(z[:50, :L]).copy(), a1.decode(z[:50, :L]))}")

    print(f"decode, batch 1, {len(codes)} latents; {load_average()}")
    cases = [("shape", s0.decode, s1.decode)]
    if a0 is not None:
        L = m0.latent_dim
        cases.append(("texture", lambda z: a0.decode(z[:L]), lambda z: a1.decode(z[:L])))
    for what, f0, f1 in cases:
        runs = {"before": [], "after": []}
        for _ in range(args.passes):           # alternating, so that a change of load hits both
            for key, f in (("before", f0), ("after", f1)):
                runs[key].append(timed(lambda i: f(codes[i]), passes=1, calls=len(codes)).best)
        b, a = (np.array(runs[k]) * 1e3 for k in ("before", "after"))
        print(f"  {what:8s} ms/frame  before best {b.min():.3f} median {np.median(b):.3f}   after best "
              f"{a.min():.3f} median {np.median(a):.3f}   after/before (best) {a.min() / b.min():.3f}")
    print(load_average())
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
