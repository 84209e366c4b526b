"""Training throughput (frames per second of an epoch) and motion-graph build time against the number of
frames, on subsets of one capture.

    .venv/bin/python bench/bench_training.py [--capture out/demo/capture] [--sequences 1,2,4] [--epochs 4]
                                             [--appearance-epochs 13] [--no-appearance]

Each subset is the capture's first N sequences (a capture folder with copies of those sequences' files,
its ``capture.json`` listing only those).  On each: ``train SUBSET MODEL --preset tiny --epochs E`` (shape, and
the appearance at its minimum of one epoch per growth phase unless ``--no-appearance``), the frames per
second of an epoch read from its JSON lines (the images an epoch sees: the training frames, gone through as
many times as reach the tiny preset's ``min_epoch_samples``, 256, / the time between consecutive epoch
events: the shape's median from its second epoch on, the appearance's at the full texture size; the set-up
before the first epoch apart), then ``graph MODEL OUT.json --json-progress`` and its ``build_seconds``.
Prints each against the frames and, for each larger subset, the ratios to the smallest (time per frame
seen: 1x is linear; the graph's time against the frames squared).  With the demo capture at the defaults it
takes about three minutes; ``--capture out/tiny/capture --sequences 1,2 --appearance-epochs 9`` seconds.
"""
from __future__ import annotations

import argparse
import atexit
import json
import math
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT, load_average


def subset(capture: Path, k: int, out: Path) -> Path:
    """A capture of the first ``k`` sequences of ``capture``: copies of their files (a capture folder holds
    its own files: links out of it are refused), its manifest cut."""
    out.mkdir(parents=True)
    m = json.loads((capture / "capture.json").read_text())
    m["sequences"] = m["sequences"][:k]
    names = {s["name"] for s in m["sequences"]}
    bvh = m.get("source", {}).get("bvh")
    if isinstance(bvh, dict):
        m["source"]["bvh"] = {n: p for n, p in bvh.items() if n in names}
    for p in capture.iterdir():
        if p.name == "capture.json" or (p.is_dir() and p.name not in names and p.name != "bvh"):
            continue
        (shutil.copytree if p.is_dir() else shutil.copy2)(p, out / p.name)
    (out / "capture.json").write_text(json.dumps(m, indent=1))
    return out


def cli(*argv, timeout=1800):
    r = subprocess.run([sys.executable, "-m", "deep4d_addon", *map(str, argv)], capture_output=True, text=True,
                       cwd=ROOT, timeout=timeout)
    if r.returncode != 0:
        raise SystemExit(f"{argv[0]} failed: {r.stderr[-2000:]}")
    return [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]


def min_samples(part: str, preset: str = "tiny") -> int:
    """The fewest training images an epoch of ``part`` sees under ``preset``: a small set is gone through
    as many times as reach it (``min_epoch_samples``), so an epoch of 117 frames sees 351."""
    from deep4d_addon.training import config
    table = config.PRESETS if part == "shape" else config.APPEARANCE_BUDGETS
    return int(table[preset].get("min_epoch_samples", 0))


def per_epoch(events: list, part: str, least: int = 0) -> dict:
    """Training frames, the samples an epoch sees (the frames, passes enough times to reach ``least``),
    set-up seconds and samples per second of an epoch for ``part``."""
    start = next(e for e in events if e["event"] == "start" and e["part"] == part)
    epochs = [e for e in events if e["event"] == "epoch" and e["part"] == part]
    frames = start["frames"]["train"]
    samples = frames * max(1, math.ceil(least / max(1, frames)))
    if part == "appearance":            # the last growth phase: the full texture size
        last = epochs[-1].get("stage")
        epochs = [e for e in epochs if e.get("stage") == last] or epochs
        prev = [e for e in events if e["event"] == "epoch" and e["part"] == part]
        i = prev.index(epochs[0])
        times = [b["elapsed_s"] - a["elapsed_s"] for a, b in zip(prev[i - 1:], prev[i:])] if i else []
    else:
        times = [b["elapsed_s"] - a["elapsed_s"] for a, b in zip(epochs, epochs[1:])]
    s = statistics.median(times) if times else float("nan")
    return {"frames": frames, "samples": samples, "setup_s": epochs[0]["elapsed_s"] if part == "shape" else None,
            "epoch_s": s, "fps": samples / s if times else float("nan"), "stage": epochs[-1].get("stage")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", default=str(ROOT / "out" / "demo" / "capture"))
    ap.add_argument("--sequences", default="1,2,4", help="subset sizes, in sequences (default 1,2,4)")
    ap.add_argument("--epochs", type=int, default=4, help="shape epochs per training (default 4)")
    ap.add_argument("--appearance-epochs", type=int, default=13,
                    help="appearance epochs (default 13: one per growth phase to 256^2)")
    ap.add_argument("--no-appearance", action="store_true", help="train the shape only")
    args = ap.parse_args(argv)
    capture = Path(args.capture).resolve()
    if not (capture / "capture.json").is_file():
        raise SystemExit("need a capture: run `make demo` first, or pass --capture")
    total = len(json.loads((capture / "capture.json").read_text())["sequences"])
    sizes = sorted({min(int(k), total) for k in args.sequences.split(",")})
    tmp = Path(tempfile.mkdtemp(prefix="bench_training_"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    print(f"{load_average()} at the start")
    rows = []
    for k in sizes:
        sub = subset(capture, k, tmp / f"cap{k}")
        model = tmp / f"model{k}"
        argv = ["train", sub, model, "--preset", "tiny", "--epochs", args.epochs]
        argv += ["--parts", "shape"] if args.no_appearance else ["--appearance-epochs", args.appearance_epochs]
        t = time.perf_counter()
        ev = cli(*argv)
        wall = time.perf_counter() - t
        row = {"sequences": k, "capture_frames": sum(s["frames"] for s in
                                                     json.loads((sub / "capture.json").read_text())["sequences"]),
               "train_wall_s": wall, "shape": per_epoch(ev, "shape", min_samples("shape"))}
        if not args.no_appearance:
            row["appearance"] = per_epoch(ev, "appearance", min_samples("appearance"))
        g = [e for e in cli("graph", model, tmp / f"graph{k}.json", "--json-progress") if e.get("event") == "result"]
        row["graph_s"] = g[-1]["build_seconds"] if g and "build_seconds" in g[-1] else float("nan")
        rows.append(row)
        print(f"  {k} sequence(s), {row['capture_frames']} frames: trained in {wall:.0f} s", flush=True)

    print("frames/s: the images an epoch sees (the training frames, repeated to the preset's minimum of "
          f"{min_samples('shape')}) / its seconds")
    print(f"{'frames':>7} {'train':>6} {'seen':>5} {'shape set-up s':>15} {'shape frames/s':>15} "
          f"{'appearance frames/s':>20} {'graph build s':>14}")
    for r in rows:
        a = r.get("appearance")
        app = f"{a['fps']:12.1f} ({a['stage']})" if a else f"{'-':>20}"
        print(f"{r['capture_frames']:7d} {r['shape']['frames']:6d} {r['shape']['samples']:5d} "
              f"{r['shape']['setup_s']:15.1f} {r['shape']['fps']:15.0f} {app:>20} {r['graph_s']:14.2f}")
    base = rows[0]
    for r in rows[1:]:
        f = r["capture_frames"] / base["capture_frames"]
        parts = [f"shape time per frame seen {base['shape']['fps'] / r['shape']['fps']:.2f}x"]
        if "appearance" in r:
            parts.append(f"appearance {base['appearance']['fps'] / r['appearance']['fps']:.2f}x")
        parts.append(f"graph build {r['graph_s'] / base['graph_s']:.2f}x the time for {f:.2f}x the frames "
                     f"({r['graph_s'] / base['graph_s'] / f ** 2:.2f}x of quadratic)")
        print(f"{r['capture_frames']} vs {base['capture_frames']} frames: " + ", ".join(parts))
    print(f"{load_average()} at the end")


if __name__ == "__main__":
    main()
