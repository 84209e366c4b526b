"""What the Error Overlay costs a frame: the decoded sequence played through the frame handler with the
overlay off and on, in alternating passes of one run.

    .venv/bin/python bench/bench_overlay.py --capture CAPTURE --model MODEL [--sequence walk] [--rounds 4]

Defaults to what ``make demo`` made.  Each round plays the sequence forward once with the overlay off and once
with it on (``scene.frame_set``, textures already cached by a first pass, so both see the same decode-ahead);
prints the median frame time of each, their difference, and the overlay's own time (the panel's moving mean:
reading the captured frame, the distances and colours, writing the attribute).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import ROOT, enable_addon_from_source, load_average


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--capture", default=str(ROOT / "out" / "demo" / "capture"))
    p.add_argument("--model", default=str(ROOT / "out" / "demo" / "model"))
    p.add_argument("--sequence", default="walk")
    p.add_argument("--rounds", type=int, default=4)
    a = p.parse_args(argv)
    addon = enable_addon_from_source(Path(tempfile.mkdtemp(prefix="bench-overlay-")))
    import bpy
    bpy.ops.deep4d.import_capture(directory=a.capture)
    obj = bpy.context.active_object
    bpy.ops.deep4d.load_model(directory=a.model)
    bpy.ops.deep4d.play_sequence(sequence=a.sequence, frame_start=1)
    scene, n = bpy.context.scene, obj.deep4d.sequences[a.sequence].frames
    for f in range(1, n + 1):                   # textures decoded and cached once
        scene.frame_set(f)
    times, own = {False: [], True: []}, []
    stats = addon.handlers.existing_player(obj).stats
    for r in range(2 * a.rounds):
        on = r % 2 == 1
        obj.deep4d.error_overlay = on
        scene.frame_set(1)
        for f in range(2, n + 1):
            t0 = time.perf_counter()
            scene.frame_set(f)
            times[on].append(time.perf_counter() - t0)
        if on:
            own.append(stats.overlay_ms.mean)
    off, on = (1000 * float(np.median(times[k])) for k in (False, True))
    print(f"{len(obj.data.vertices):,} vertices, {n} frames x {a.rounds} rounds; {load_average()}")
    print(f"frame, overlay off: {off:.3f} ms (median)")
    print(f"frame, overlay on:  {on:.3f} ms (median), +{on - off:.3f} ms")
    print(f"the overlay's own time: {float(np.median(own)):.3f} ms a frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
