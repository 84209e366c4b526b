"""Frames per second of the mocap drive through the frame handler, beside captured and decoded playback of
the same character in the same run (issue 11's target: drive + decode at the frame rate of captured-sequence
playback).

    .venv/bin/python bench/bench_drive_handler.py [--demo out/demo] [--bvh FILE.bvh] [--frames 120] [--scene-fps F]
                                                  [--repeats 3]

Opens a copy of ``make demo``'s demo.blend in a temporary folder (its capture and model linked beside it,
nothing written into the demo), imports a BVH with Blender's importer (default: the demo's own procedural
``capture/bvh/walk.bvh``; ``--bvh`` a real file, e.g. ../shared/data/bvh/mixamo_ganimator/Walk-In-Circle.bvh,
skipped with a message when absent) and times ``scene.frame_set`` forward over the same frames, reading the
evaluated vertices back (``bench_handler.timed_frames``), with the character's full texture:
  * baselines: the captured sequence (playback 'CAPTURE') and its decoded latents (playback 'MODEL', with
    decode-ahead, and without it: a live drive cannot decode ahead);
  * mocap baked: ``drive_from_armature(preset='AUTO')``, a LatentTrack;
  * mocap live: the same with ``live=True`` (the armature evaluated in ``frame_change_post``), Stay Near
    Captured at 0 and at 0.5.
Prints frames per second (median of ``--repeats`` passes, slowest-fastest), ms per frame and each row's
frame time as a ratio to the captured and to the decoded playback; then the cost split of a live frame,
timed directly around each piece (armature read, retarget = ``LiveDrive.pose``, window + forward kinematics,
encode, learnt-space lookup, shape decode, texture decode, and the handler + Blender remainder).
"""
from __future__ import annotations

import argparse
import atexit
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "bench"))


def load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


def open_demo_copy(demo: Path, tmp: Path):
    """demo.blend copied into ``tmp`` with its capture and model linked beside it (its paths are relative)."""
    import bpy
    shutil.copyfile(demo / "demo.blend", tmp / "demo.blend")
    for name in ("capture", "model"):
        os.symlink(demo / name, tmp / name, target_is_directory=True)
    bpy.ops.wm.open_mainfile(filepath=str(tmp / "demo.blend"), load_ui=False)
    obj = next(o for o in bpy.data.objects if o.deep4d.is_character)
    return obj


class Split:
    """Seconds spent in named pieces, by wrapping bound methods on their instances."""

    def __init__(self):
        self.t: dict[str, float] = {}

    def wrap(self, owner, attr: str, name: str):
        fn = getattr(owner, attr)
        t = self.t
        t.setdefault(name, 0.0)

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                t[name] += time.perf_counter() - t0
        setattr(owner, attr, timed)
        return lambda: delattr(owner, attr)


def live_split(scene, obj, n: int, start: int):
    """ms per frame of each piece of a live frame over ``n`` frames forward (one pass after a warm-up)."""
    import bpy
    import numpy as np
    from deep4d import handlers
    scene.frame_set(start)
    source = handlers.existing_player(obj).source
    drive = source.drive
    split = Split()
    undo = [split.wrap(source, "evaluate", "evaluate (all of the drive)"),
            split.wrap(source.rest, "world_matrices", "armature read: bone matrices"),
            split.wrap(source.rest, "pose", "armature read: local rotations"),
            split.wrap(drive, "pose", "retarget (LiveDrive.pose)"),
            split.wrap(drive, "code", "LiveDrive.code"),
            split.wrap(drive.encoder, "encode_features", "encode (Pose2Shape encoder)"),
            split.wrap(source, "shape", "shape decode"),
            split.wrap(source, "texture", "texture decode")]
    if drive.learnt is not None:
        undo.append(split.wrap(drive.learnt, "targets", "learnt-space lookup"))
    dg = bpy.context.evaluated_depsgraph_get()
    buf = np.empty(len(obj.data.vertices) * 3, np.float32)
    t0 = time.perf_counter()
    for k in range(n):
        scene.frame_set(start + 1 + k)
        obj.evaluated_get(dg).data.vertices.foreach_get("co", buf)
    total = time.perf_counter() - t0
    for u in undo:
        u()
    assert handlers.existing_player(obj).source is source, "the live source was rebuilt during the split"
    t = {k: 1000 * v / n for k, v in split.t.items()}
    learnt = t.get("learnt-space lookup", 0.0)
    pieces = [
        ("armature read: bone matrices", t["armature read: bone matrices"]),
        ("armature read: local rotations", t["armature read: local rotations"]),
        ("retarget (LiveDrive.pose)", t["retarget (LiveDrive.pose)"]),
        ("window + features + pull", t["LiveDrive.code"] - t["encode (Pose2Shape encoder)"] - learnt),
        ("encode (Pose2Shape encoder)", t["encode (Pose2Shape encoder)"]),
        ("learnt-space lookup", learnt),
        ("shape decode", t["shape decode"]),
        ("texture decode (+ cache)", t["texture decode"]),
    ]
    rest = 1000 * total / n - sum(v for _, v in pieces)
    pieces.append(("handler + Blender (frame_set, writes, depsgraph)", rest))
    other = t["evaluate (all of the drive)"] - sum(v for name, v in pieces[:6])
    return pieces, 1000 * total / n, other


def main(argv=None):
    import bench_handler
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", default=str(ROOT / "out" / "demo"), help="what `make demo` made")
    ap.add_argument("--bvh", default=None, help="the mocap (default: the demo's capture/bvh/walk.bvh)")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=3, help="rounds: passes per case (the median is printed)")
    ap.add_argument("--scene-fps", type=float, default=None,
                    help="play the mocap in a scene at this rate (Blender's importer scales the action to it; "
                         "e.g. 24 on the 30 fps demo: the live window falls between scene frames)")
    args = ap.parse_args(argv)
    repeats = max(1, args.repeats)
    demo = Path(args.demo).resolve()
    if not (demo / "demo.blend").is_file() or not (demo / "model" / "model.json").is_file():
        raise SystemExit(f"{demo}: no demo.blend + model/: run `make demo` first, or pass --demo")
    bvh = Path(args.bvh) if args.bvh else demo / "capture" / "bvh" / "walk.bvh"
    if not bvh.is_file():
        print(f"skipped: {bvh} is not here")
        return 0

    import bpy
    from _support import activate, enable_addon_from_source, import_bvh
    print(f"{load()} at the start")
    tmp = Path(tempfile.mkdtemp(prefix="bench_drive_handler_"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)     # the copies and links made here
    enable_addon_from_source(tmp / "addon")
    from deep4d import handlers
    obj = open_demo_copy(demo, tmp)
    scene = bpy.context.scene
    if args.scene_fps:
        scene.render.fps, scene.render.fps_base = int(round(args.scene_fps)), 1.0
        arm = import_bvh(bvh, "BenchMocap", update_scene_fps=False, use_fps_scale=True)
    else:
        arm = import_bvh(bvh, "BenchMocap")
    activate(obj)
    s = obj.deep4d
    seq = s.sequence or "walk"
    from deep4d_addon.io.capture import Capture
    seq_frames = next(q.frames for q in Capture.open(demo / "capture").sequences if q.name == seq)
    a0, a1 = (int(round(f)) for f in arm.animation_data.action.frame_range)
    n = min(args.frames, seq_frames - 1, a1 - 1)
    assert s.texture is not None, "the demo character has no Image: the full-frame rows need one"
    start = 1

    assert bpy.ops.deep4d.play_sequence(sequence=seq, frame_start=start) == {'FINISHED'}
    s.mocap_learnt_space = 0.0
    t0 = time.perf_counter()
    assert bpy.ops.deep4d.drive_from_armature(armature=arm.name, preset='AUTO') == {'FINISHED'}
    bake_s = time.perf_counter() - t0
    assert s.playback == 'MOCAP' and not s.mocap_live
    assert bpy.ops.deep4d.drive_from_armature(armature=arm.name, preset='AUTO', live=True) == {'FINISHED'}
    assert s.mocap_live                                     # the bake is kept: mocap_live False plays it

    def playing(playback, *, prefetch=True, live=False, strength=0.0):
        def setup():
            s.playback, s.mocap_live, s.mocap_learnt_space = playback, live, strength
            scene.frame_set(start)                          # the source built for these settings
            src = handlers.player_for(obj).source
            src.prefetch = PREFETCH if prefetch else 0
        return setup

    from deep4d.deep4d_addon.playback.frames import PREFETCH
    cases = [("CAPTURE: captured mesh + PNG texture", playing('CAPTURE')),
             ("MODEL: decoded sequence (decode-ahead)", playing('MODEL')),
             ("MODEL: decoded sequence, no decode-ahead", playing('MODEL', prefetch=False)),
             ("MOCAP baked (LatentTrack)", playing('MOCAP')),
             ("MOCAP live, Stay Near Captured 0", playing('MOCAP', live=True)),
             ("MOCAP live, Stay Near Captured 0.5", playing('MOCAP', live=True, strength=0.5))]
    # Rounds: one pass of every case per round, so a change of load on a shared machine falls on all rows.
    rates = {name: [] for name, _ in cases}
    bench_handler.REPEATS = 1
    for _ in range(repeats):
        for name, setup in cases:
            setup()
            rates[name].append(bench_handler.timed_frames(scene, obj, n, start)[0])
            assert s.status == "", f"{name}: {s.status}"
    rows = []
    for name, r in rates.items():
        r.sort()
        rows.append((name, (r[len(r) // 2], r[0], r[-1])))
    capture, model = rows[0][1], rows[1][1]
    splits = {}
    for strength in (0.0, 0.5):
        playing('MOCAP', live=True, strength=strength)()
        splits[f"Stay Near Captured {strength:g}"] = live_split(scene, obj, n, start)

    # -- print ----------------------------------------------------------------------------------------
    V = len(obj.data.vertices)
    S = tuple(s.texture.size)
    print(f"demo character: {V:,} vertices, texture {S[0]}x{S[1]}, sequence {seq!r}; mocap {bvh.name} "
          f"({a1 - a0 + 1} frames, {len(arm.pose.bones)} bones); {n} frames from frame {start + 1}; "
          f"bake took {bake_s:.2f} s")
    print(f"median of {repeats} rounds, one pass of each case a round (slowest-fastest in brackets); ratios are frame times "
          "(higher = slower)")
    print(f"{'case':<44} {'frames/s':>9} {'(range)':>13} {'ms/frame':>9} {'/CAPTURE':>9} {'/MODEL':>7}")
    for name, (fps, lo, hi) in rows:
        print(f"{name:<44} {fps:9.0f} {f'({lo:.0f}-{hi:.0f})':>13} {1000 / fps:9.2f} "
              f"{capture[0] / fps:9.2f} {model[0] / fps:7.2f}")
    for label, (pieces, total, other) in splits.items():
        print(f"live frame, {label}: {total:.2f} ms (one pass, pieces timed directly)")
        for name, ms in pieces:
            print(f"  {name:<50} {ms:7.3f} ms {100 * ms / total:5.1f} %")
        print(f"  (evaluate's own glue, not above: {other:.3f} ms)")
    print(f"{load()} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
