"""Motion-graph build time against the number of frames, and planning time.

    .venv/bin/python bench/bench_graph.py MODEL_DIR [--sizes 600 1200 2000]

MODEL_DIR is a trained model (``make demo`` leaves one in out/demo/model: 600 frames of walk, run, jump and
wave).  Larger sizes are made from its decoded frames: every motion is repeated, each copy starting a few
frames later and with its codes and vertices nudged by a little noise, so the copies are distinct motions
of the same kind (the graph's work grows with frames, not with what they show).  Prints, per size, the
build seconds by stage, nodes, transitions, strong connectivity, and the planning time (median and max over
200 requests for random motions from random nodes), with the load average: absolute figures differ 2x
between machines, so compare sizes within one run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from deep4d_addon.model.modelfile import ModelFolder
from deep4d_addon.motiongraph import build, plan, similarity  # noqa: E402


class Stages:
    """A progress callback that times the build's stages."""

    def __init__(self):
        self.start, self.times, self.stage = time.perf_counter(), {}, None

    def __call__(self, stage, done, total):
        now = time.perf_counter()
        if stage != self.stage:
            if self.stage is not None:
                self.times[self.stage] = self.times.get(self.stage, 0.0) + now - self.start
            self.stage, self.start = stage, now

    def close(self):
        self("end", 0, 0)
        return {k: round(v, 2) for k, v in self.times.items()}


def scaled(frames: list, size: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    out = [dict(f) for f in frames]
    n, copy = sum(len(f["codes"]) for f in frames), 1
    while n < size:
        for f in frames:
            if n >= size:
                break
            shift = int(rng.integers(3, 12))
            g = {k: (v[shift:] if isinstance(v, np.ndarray) else v) for k, v in f.items()}
            g["name"] = f"{f['name']}_{copy}"
            g["codes"] = g["codes"] + rng.normal(0, 0.01, g["codes"].shape).astype(np.float32)
            g["vertices"] = g["vertices"] + rng.normal(0, 0.001, g["vertices"].shape).astype(np.float32)
            out.append(g)
            n += len(g["codes"])
        copy += 1
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model_dir")
    p.add_argument("--sizes", type=int, nargs="+", default=[600, 1200, 2000])
    args = p.parse_args(argv)
    model = ModelFolder.open(args.model_dir)
    base = similarity.decode_frames(model)
    rows = []
    for size in args.sizes:
        frames = scaled(base, size)
        stages = Stages()
        t0 = time.perf_counter()
        g, _ = build.build_graph(model, frames=frames, progress=stages)
        total = time.perf_counter() - t0
        tracks = {f["name"]: (f["codes"], f["root_position"], f["root_rotation"]) for f in frames}
        planner = plan.Planner(g)
        rng = np.random.default_rng(1)
        ms = []
        for _ in range(200):
            s = int(rng.integers(len(g.sequences)))
            target = int(rng.integers(len(g.sequences)))
            if target == s:
                target = (s + 1) % len(g.sequences)
            seq = g.sequences[s]
            node = (s, int(rng.integers(seq.core_start, seq.core_end + 1)))
            t = time.perf_counter()
            planner.path(node, lambda x, target=target: x[0] == target)
            ms.append(1000 * (time.perf_counter() - t))
        perf_t = time.perf_counter()
        plan.performance(g, tracks, [(40, g.sequence_names[1]), (140, g.sequence_names[2])], 300,
                         start_motion=g.sequence_names[0])
        rows.append({"frames": sum(len(f["codes"]) for f in frames), "motions": len(frames),
                     "build_s": round(total, 2), "stages_s": stages.close(), "nodes": g.stats["nodes"],
                     "transitions": g.stats["transitions"], "candidates": g.stats["candidates"],
                     "strongly_connected": g.stats["strongly_connected"],
                     "dropped_rough": g.stats["smoothness"]["dropped"],
                     "plan_ms_median": round(float(np.median(ms)), 3), "plan_ms_max": round(float(max(ms)), 3),
                     "performance_300_frames_ms": round(1000 * (time.perf_counter() - perf_t), 1),
                     "load_average": [round(x, 2) for x in os.getloadavg()]})
        print(json.dumps(rows[-1]), flush=True)
    first = rows[0]
    for r in rows[1:]:
        print(f"{r['frames']} frames: build {r['build_s'] / first['build_s']:.2f}x the {first['frames']}-frame "
              f"build ({r['frames'] / first['frames']:.2f}x the frames)")


if __name__ == "__main__":
    main()
