"""Decode speed of two model folders of one capture, alternated in one process (issue 13's target: the
corrective model's decode through the handler within 20 % of the deep4d+ model's).

    .venv/bin/python bench/bench_variants.py [--capture out/demo/capture] [--model out/demo/model]
                                             [--baseline DIR | --train-baseline] [--rounds 5] [--passes 3]

``--model`` is the model measured (default: what ``make demo`` made); ``--baseline`` the one it is compared
with, or ``--train-baseline`` trains one in a temporary folder first (``train --parts shape --variant
deep4d+ --preset demo``, ~30 s on two cores).  Per round, each model in turn (so a change of load on a shared
machine falls on both): bare shape decodes at batch 1 and batch 8 (per frame), and the frame handler with
the shape alone (``frame_set`` forward over the capture's longest sequence reading the evaluated vertices
back, ``bench_handler.timed_frames``: decode-ahead batches, foreach_set, root transform; the character's
Image detached; the median of ``--passes`` passes).  Both models are loaded onto the same character, one after the other, each round.

Prints per model the median over rounds of each figure (and the range), and the ratios model / baseline of
the medians and per round.
"""
from __future__ import annotations

import argparse
import atexit
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "bench"))


def bare(decoder, codes, batch: int, seconds: float = 0.4) -> float:
    """Seconds per frame of ``decoder.decode`` over ``codes`` in batches (best of 3 timings)."""
    n = len(codes) - batch + 1
    decoder.decode(codes[0] if batch == 1 else codes[:batch])
    best = float("inf")
    for _ in range(3):
        calls, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            i = calls % n
            decoder.decode(codes[i] if batch == 1 else codes[i:i + batch])
            calls += 1
        best = min(best, (time.perf_counter() - t0) / (calls * batch))
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", default=str(ROOT / "out" / "demo" / "capture"))
    ap.add_argument("--model", default=str(ROOT / "out" / "demo" / "model"))
    ap.add_argument("--baseline", default=None, help="the model folder compared with")
    ap.add_argument("--train-baseline", action="store_true", help="train a deep4d+ shape model as the baseline")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=179)
    ap.add_argument("--passes", type=int, default=3,
                    help="handler passes per model and round (their median is the round's figure)")
    args = ap.parse_args(argv)
    cap_dir, model_dir = Path(args.capture).resolve(), Path(args.model).resolve()
    if not (model_dir / "model.json").is_file() or not (cap_dir / "capture.json").is_file():
        raise SystemExit(f"{model_dir} or {cap_dir} is not there: run `make demo` first, or pass --capture/--model")
    tmp = Path(tempfile.mkdtemp(prefix="bench_variants_"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    if args.baseline:
        base_dir = Path(args.baseline).resolve()
    elif args.train_baseline:
        base_dir = tmp / "deep4d+"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "deep4d_addon", "train", str(cap_dir), str(base_dir), "--parts", "shape",
                        "--variant", "deep4d+", "--preset", "demo"], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        print(f"baseline: deep4d+ trained in {time.perf_counter() - t0:.0f} s")
    else:
        raise SystemExit("give --baseline DIR or --train-baseline")

    import bpy
    import bench_handler
    from _support import enable_addon_from_source
    from deep4d_addon.model import decoding, modelfile
    from deep4d_addon.io.capture import Capture

    print(f"load average {os.getloadavg()[0]:.2f} at the start")
    cap = Capture.open(cap_dir)
    seq = max(cap.sequences, key=lambda s: s.frames)
    n = min(args.frames, seq.frames - 1)
    models = {}
    for label, d in (("model", model_dir), ("baseline", base_dir)):
        mf = modelfile.ModelFolder.open(d)
        models[label] = (d, mf, decoding.ShapeDecoder(mf), np.ascontiguousarray(mf.latents(seq.name)[0], np.float32))
    enable_addon_from_source(tmp / "addon")
    scene = bpy.context.scene
    assert bpy.ops.deep4d.import_capture(directory=str(cap_dir)) == {'FINISHED'}
    obj = bpy.context.active_object
    bench_handler.REPEATS = max(1, args.passes)
    figures = {label: {"bare batch 1": [], "bare batch 8": [], "handler, shape only": []} for label in models}
    for _ in range(max(1, args.rounds)):
        for label, (d, mf, dec, codes) in models.items():
            f = figures[label]
            f["bare batch 1"].append(bare(dec, codes, 1))
            f["bare batch 8"].append(bare(dec, codes, 8))
            assert bpy.ops.deep4d.load_model(directory=str(d)) == {'FINISHED'}
            assert bpy.ops.deep4d.play_sequence(sequence=seq.name, frame_start=1) == {'FINISHED'}
            obj.deep4d.texture = None
            fps = bench_handler.timed_frames(scene, obj, n, 1)[0]
            assert obj.deep4d.status == "", obj.deep4d.status
            f["handler, shape only"].append(1.0 / fps)

    print(f"{seq.name!r}: {n} frames, {models['model'][1].num_vertices:,} vertices; "
          f"{args.rounds} rounds, each model in turn")
    for label, (d, mf, dec, _) in models.items():
        size = Path(mf.file("decoder")).stat().st_size / 1e6
        print(f"  {label}: {d} ({mf.variant}, shape_decoder.onnx {size:.2f} MB)")
    print(f"{'us per frame (median, range)':<30} {'model':>22} {'baseline':>22} {'ratio':>7}  per round")
    for key in figures["model"]:
        a, b = np.array(figures["model"][key]) * 1e6, np.array(figures["baseline"][key]) * 1e6
        print(f"{key:<30} {np.median(a):8.0f} ({a.min():.0f}-{a.max():.0f}){'':>3} {np.median(b):8.0f} "
              f"({b.min():.0f}-{b.max():.0f}){'':>3} {np.median(a) / np.median(b):6.2f}x  "
              f"{' '.join(f'{x:.2f}' for x in a / b)}")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
