"""Microseconds per frame of the learnt-space lookup (``drive.LearntSpace.targets``, Stay Near Captured) as the
live drive asks it, one pose a frame: every captured pose measured (``pruned=False``, the lookup before the
groups) beside the grouped search (the default), in the same run, on the same poses.

    .venv/bin/python bench/bench_learnt_space.py [--capture out/demo/capture --model out/demo/model]
                                                 [--frames 300] [--repeats 5] [--copies 1 8]

Defaults to what ``make demo`` made.  The poses asked are a captured sequence's, in order, moved by Gaussian
noise (``--noise`` metres per coordinate: a mocap is never a captured pose), as a live drive asks them.
``--copies N``: the captured poses N times over (each copy moved by 1 cm of noise, its latents the same), to
show how each grows with a larger capture.  The search alone (the frames found, without the pose's root
frame and the blend of latents) is timed beside.  Rounds interleave the two lookups (one pass of each a round, the
median of the rounds printed with the slowest and fastest) so a change of load falls on both; every frame's
targets are checked equal between the two before anything is timed.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


def grown(space, copies: int, rng):
    """The space with its captured poses ``copies`` times over (copies after the first moved by 1 cm)."""
    if copies <= 1:
        return space
    poses = [space.poses] + [space.poses + rng.normal(0.0, 0.01, space.poses.shape) for _ in range(copies - 1)]
    space.poses = np.concatenate(poses)
    space.latents = np.concatenate([space.latents] * copies)
    space._sq = np.einsum("ij,ij->i", space.poses, space.poses)
    space._group()
    return space


def per_frame_us(fn, frames, rounds):
    """µs per frame of ``fn(f)`` over ``frames``, one pass per round: (median, slowest, fastest)."""
    out = []
    for _ in range(rounds):
        t = time.perf_counter()
        for f in frames:
            fn(f)
        out.append(1e6 * (time.perf_counter() - t) / len(frames))
    out.sort()
    return out[len(out) // 2], out[-1], out[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", default=str(ROOT / "out" / "demo" / "capture"))
    ap.add_argument("--model", default=str(ROOT / "out" / "demo" / "model"))
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5, help="rounds (the median is printed)")
    ap.add_argument("--noise", type=float, default=0.02, help="metres of noise on each asked pose")
    ap.add_argument("--copies", type=int, nargs="+", default=[1, 8])
    args = ap.parse_args(argv)
    if not (Path(args.capture) / "capture.json").is_file() or not (Path(args.model) / "model.json").is_file():
        raise SystemExit("need a capture and a trained model: run `make demo` first, or pass --capture/--model")
    from deep4d_addon.mocap import drive
    from deep4d_addon.io.capture import Capture
    from deep4d_addon.model.modelfile import ModelFolder
    from deep4d_addon.model.poseinput import to_root_frame
    print(f"{load()} at the start")
    model, cap = ModelFolder.open(args.model), Capture.open(args.capture)
    name = max(model.sequence_names, key=lambda n: cap.sequence(n).frames)
    joints = np.asarray(cap.joints(name), np.float64)
    rot = cap.rotations(name)
    rot = None if rot is None else np.asarray(rot, np.float64)
    rng = np.random.default_rng(0)
    moved = joints + rng.normal(0.0, args.noise, joints.shape)
    frames = [i % len(moved) for i in range(args.frames)]

    def one(f):
        return moved[f:f + 1], None if rot is None else rot[f:f + 1]

    rows = []
    for copies in args.copies:
        space = grown(drive.LearntSpace(model, cap), copies, np.random.default_rng(copies))
        for f in frames:                                        # the same targets, frame for frame
            a, b = space.targets(*one(f), pruned=False), space.targets(*one(f))
            if not np.array_equal(a, b):
                raise SystemExit(f"frame {f}: the grouped search's targets differ from measuring every pose")
        q = to_root_frame(moved, *space.pose_input.roots(moved, rot)).reshape(len(moved), -1)
        pair = {"every captured pose (before)": lambda f: space.targets(*one(f), pruned=False),
                "grouped search (now)": lambda f: space.targets(*one(f)),
                "search alone, every pose": lambda f: space.nearest_all(q[f:f + 1]),
                "search alone, grouped": lambda f: space.nearest(q[f])}
        rates = {k: [] for k in pair}
        for _ in range(args.repeats):
            for k, fn in pair.items():
                rates[k].append(per_frame_us(fn, frames, 1)[0])
        res = {}
        for k, r in rates.items():
            r.sort()
            res[k] = (r[len(r) // 2], r[-1], r[0])
        rows.append((copies, len(space.poses), len(space.centres), res))

    print(f"learnt space of {cap.root}: {model.latent_dim}-d latents, poses of {joints.shape[1]} joints "
          f"({3 * joints.shape[1]}-d), k = {drive.NEAREST}; {len(frames)} poses of {name!r} + {args.noise:g} m "
          f"noise, one a frame; median of {args.repeats} rounds (slowest-fastest)")
    print(f"{'captured poses':>15} {'groups':>7}  {'lookup':<30} {'µs/frame':>9} {'(range)':>17}")
    for copies, n, groups, res in rows:
        for k, (med, hi, lo) in res.items():
            print(f"{n:15,} {groups:7}  {k:<30} {med:9.1f} {f'({lo:.1f}-{hi:.1f})':>17}")
        before, now = res["every captured pose (before)"][0], res["grouped search (now)"][0]
        alone = res["search alone, grouped"][0] / res["search alone, every pose"][0]
        print(f"{'':15} {'':7}  {'now / before (search alone)':<30} {now / before:9.2f} {f'({alone:.2f})':>17}")
    print(f"{load()} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
