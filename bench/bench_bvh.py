"""The BVH reader (``bvh.read_bvh``, streaming) against Blender's own BVH importer, and its peak memory.

    .venv/bin/python bench/bench_bvh.py                         (the default sizes, with Blender)
    .venv/bin/python bench/bench_bvh.py --sizes 1000000x100 --no-blender
    .venv/bin/python bench/bench_bvh.py --sizes 2x3000:x 20x10000 --no-blender    (many joints; all named x)

Each case writes a synthetic BVH of FRAMES x JOINTS (a chain of joints, three rotation channels each, six on
the root; values as ``%.4f``), then reads it in a fresh process (``read_bvh``: time and peak RSS from
/proc/self/status VmHWM, beside the size of the arrays it returns) and, where asked, imports it with
``bpy.ops.import_anim.bvh`` in another fresh process (bpy from the venv).  Prints one row per case: the
file's size, ours (s, peak MiB, (peak - the RSS before reading) / arrays), Blender's (s, peak MiB) and the time ratio ours / Blender's.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from _common import ROOT


def write_bvh(path: Path, frames: int, joints: int, seed: int = 0, name: str | None = None) -> int:
    """A chain of ``joints`` joints (``j0``, ``j1``, ... or all called ``name``), ``frames`` rows; returns the
    file's size in bytes."""
    out = ["HIERARCHY", f"ROOT {name or 'j0'}", "{", "\tOFFSET 0 0 0",
           "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for j in range(1, joints):
        out += [f"JOINT {name or f'j{j}'}", "{", "\tOFFSET 0 0.05 0", "\tCHANNELS 3 Zrotation Xrotation Yrotation"]
    out += ["End Site", "{", "\tOFFSET 0 0.05 0", "}"] + ["}"] * joints
    out += ["MOTION", f"Frames: {frames}", "Frame Time: 0.0083333"]
    rng = np.random.default_rng(seed)
    C = 3 + 3 * joints
    pattern = 1000                               # rows written once, repeated (the parse does not care)
    block = rng.uniform(-90, 90, (min(pattern, frames), C))
    import io
    buf = io.BytesIO()
    np.savetxt(buf, block, fmt="%.4f")
    rows = buf.getvalue()
    with open(path, "wb") as f:
        f.write(("\n".join(out) + "\n").encode())
        full, rest = divmod(frames, len(block))
        for _ in range(full):
            f.write(rows)
        if rest:
            f.write(b"\n".join(rows.split(b"\n")[:rest]) + b"\n")
    return path.stat().st_size


OURS = """
import json, re, sys, time
from deep4d_addon.io import bvh          # python -c in the repository root: the engine is on sys.path
status = lambda key: int(re.search(key + r':\\s*(\\d+)', open('/proc/self/status').read()).group(1)) / 1024
base = status('VmRSS')
t = time.perf_counter()
skel, motion, info = bvh.read_bvh(sys.argv[1])
dt = time.perf_counter() - t
arrays = sum(a.nbytes for a in (motion.root_positions, motion.local_rotations, motion.local_translations,
                                  skel.offsets) if a is not None)
print(json.dumps({"s": dt, "peak_mb": status('VmHWM'), "base_mb": base, "arrays_mb": arrays / 2**20,
                  "frames": motion.num_frames}))
"""

BLENDER = """
import json, re, sys, time
import bpy
t = time.perf_counter()
bpy.ops.import_anim.bvh(filepath=sys.argv[1], update_scene_fps=False, update_scene_duration=False)
dt = time.perf_counter() - t
kb = int(re.search(r'VmHWM:\\s*(\\d+)', open('/proc/self/status').read()).group(1))
print(json.dumps({"s": dt, "peak_mb": kb / 1024}))
"""


def child(code: str, *args, timeout=3600) -> dict:
    r = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(r.stderr[-2000:])
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", nargs="+", default=["1000x22", "10000x100", "2000x1000"],
                    help="FRAMESxJOINTS cases, FRAMESxJOINTS:NAME for joints all called NAME (default: %(default)s)")
    ap.add_argument("--no-blender", action="store_true", help="ours only")
    args = ap.parse_args(argv)
    print(f"{'case':<16} {'file MB':>8} {'ours s':>8} {'peak MiB':>9} {'grown/arrays':>12} {'Blender s':>10} "
          f"{'peak MiB':>9} {'ours/Blender':>12}")
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.sizes:
            dims, _, name = case.partition(":")
            frames, joints = (int(x) for x in dims.split("x"))
            path = Path(tmp) / f"{dims}_{name or 'j'}.bvh"
            size = write_bvh(path, frames, joints, name=name or None)
            ours = child(OURS, path)
            theirs = None if args.no_blender else child(BLENDER, path)
            line = (f"{case:<16} {size / 1e6:8.1f} {ours['s']:8.2f} {ours['peak_mb']:9.0f} "
                    f"{(ours['peak_mb'] - ours['base_mb']) / max(ours['arrays_mb'], 1e-9):12.2f}")
            if theirs:
                line += f" {theirs['s']:10.2f} {theirs['peak_mb']:9.0f} {ours['s'] / theirs['s']:12.3f}"
            print(line, flush=True)
            path.unlink()


if __name__ == "__main__":
    main()
