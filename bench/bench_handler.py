"""Frames per second through the frame handler, beside Blender's own way of playing the same frames.

    .venv/bin/python bench/bench_handler.py [--capture out/demo/capture --model out/demo/model] [--frames 240]
                                            [--no-1024] [--repeats 3] [--profile]

Defaults to what ``make demo`` made.  Rows, all measured in this run on this machine (``scene.frame_set``
forward through the longest sequence, reading the evaluated vertices back after each frame change, so
lazily evaluated paths cannot look faster than they are):
  * bare ONNX decodes (batch 1): the shape decoder, the appearance decoder at full size;
  * handler, shape only (the character's Image detached);
  * handler, full frame: shape + decoded texture at full size, with decode-ahead (what playback and a render
    farm see) and without it (every texture decoded on the main thread);
  * handler, viewport levels of detail (smaller textures, as the viewport setting gives);
  * handler, captured frames (the capture's meshes and PNG textures through the same cache);
  * handler, full frame at 1024^2: the demo's shape model with a 1024^2 appearance decoder of the default
    widths and random weights (speed does not depend on the weights), the Image scaled to 1024^2;
  * handler, full frame at 256^2 (issue 26's target): the demo's own texture size; on a capture of another
    size, the model with a 256^2 appearance decoder of the default widths and random weights;
  * Blender's own way: a Mesh Cache modifier on a PC2 file of the same frames, alone and with the frame's PNG
    loaded by Blender (``images.load`` + reading its pixels: what an image sequence on the material costs per
    frame; in background mode an Image of source 'SEQUENCE' is never loaded, so the bench loads the frame's
    PNG as Blender does).  The latter is the baseline;
  * the way Blender users play a capture today: the same frames written as an Alembic cache by Blender's own
    exporter (``wm.alembic_export`` of the PC2-driven object), imported by Blender's importer (a
    MeshSequenceCache modifier on a new object), alone and with the same PNG load (the image sequence).
Prints frames per second (the median of ``--repeats`` passes, with the slowest and fastest), ms per frame
and the ratio to the baseline, then the targets as ratios of frame times: the handler's shape-only frame to
the Mesh Cache modifier's (target at most 1.3x, issue 24; also measured in ``--pair-rounds`` rounds of one
pass of each, the median of the rounds' ratios, which a change of load on a shared machine moves less); its
full frame at the demo's texture size to Mesh Cache + PNG sequence (target at most 1x); issue 26's: the
handler's shape + 256^2 texture frame to MeshSequenceCache + PNG sequence (target at most 1x; also in
``--pair-rounds`` rounds), and Mesh Cache (PC2) beside MeshSequenceCache (Alembic), shape only.  A
like-for-like 256^2 comparison needs a capture with 256^2 PNGs (the demo's; the tiny capture's are 64^2:
``--capture out/tiny/capture --model out/tiny/model --no-1024 --frames 39`` runs in under a minute).
``--profile``: cProfile of one more shape-only pass (the functions that cost most, by their own time), where
the handler's per-frame Python shows.
"""
from __future__ import annotations

import argparse
import atexit
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from _common import (ROOT, activate, enable_addon_from_source, export_alembic, image_sequence_load, import_alembic,
                     load_average, mesh_cache, timed, write_pc2)

png_sequence_load = image_sequence_load        # the name other benches knew


REPEATS = 3


def timed_frames(scene, obj, frames, start, after=None):
    """Frames per second of ``frame_set`` followed by reading the evaluated vertices back (what a renderer
    or exporter sees), so lazily evaluated paths cannot look faster than they are; ``after(k)`` runs too.

    ``REPEATS`` passes over the same frames, each starting with the character's decoded textures dropped
    (so every pass decodes what the first did); returns (median, slowest, fastest) frames per second.
    """
    import bpy
    dg = bpy.context.evaluated_depsgraph_get()
    buf = np.empty(len(obj.data.vertices) * 3, np.float32)

    def reset():
        handlers = sys.modules.get("deep4d.handlers")
        if handlers is not None:
            handlers.player_for(obj).close_textures()
        scene.frame_set(start)

    def frame(k):
        scene.frame_set(start + 1 + k)
        obj.evaluated_get(dg).data.vertices.foreach_get("co", buf)
        if after is not None:
            after(1 + k)
    return timed(frame, passes=REPEATS, calls=frames, setup=reset, warmup=False).rates


def with_appearance(model_dir: Path, tmp: Path, size: int) -> Path:
    """A copy of the demo model whose appearance part is a ``size``^2 decoder of the default widths (random
    weights: speed does not depend on them): the handler's cost at that texture size, on the demo's character."""
    import json
    import shutil
    from bench_texture import build
    folder = tmp / f"model_{size}"
    shutil.copytree(model_dir, folder)
    path, _, lods = build("basis", size, tmp)
    m = json.loads((folder / "model.json").read_text())
    shutil.copyfile(path, folder / m["files"]["appearance_decoder"])
    m["appearance"]["texture_size"], m["appearance"]["lods"] = size, lods
    (folder / "model.json").write_text(json.dumps(m))
    return folder


def with_appearance_1024(model_dir: Path, tmp: Path) -> Path:
    """:func:`with_appearance` at the paper's texture size, 1024^2."""
    return with_appearance(model_dir, tmp, 1024)


def main(argv=None):
    global REPEATS
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", default=str(ROOT / "out" / "demo" / "capture"))
    ap.add_argument("--model", default=str(ROOT / "out" / "demo" / "model"))
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--no-1024", action="store_true", help="skip the 1024^2 row")
    ap.add_argument("--repeats", type=int, default=REPEATS, help="passes per case (the median is printed)")
    ap.add_argument("--profile", action="store_true", help="cProfile one more shape-only pass")
    ap.add_argument("--pair-rounds", type=int, default=5,
                    help="rounds of one shape-only handler pass and one Mesh Cache pass (the target's ratio)")
    args = ap.parse_args(argv)
    REPEATS = max(1, args.repeats)
    cap_dir, model_dir = Path(args.capture), Path(args.model)
    if not (cap_dir / "capture.json").is_file() or not (model_dir / "model.json").is_file():
        raise SystemExit("need a capture and a trained model: run `make demo` first, or pass --capture/--model")

    import bpy
    from deep4d_addon.model import decoding, modelfile
    from deep4d_addon.io.capture import Capture

    print(f"{load_average()} at the start")
    cap = Capture.open(cap_dir)
    seq = max(cap.sequences, key=lambda s: s.frames)
    n = min(args.frames, seq.frames - 1)
    tmp = Path(tempfile.mkdtemp())
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)     # the copies and links made here

    model = modelfile.ModelFolder.open(model_dir)
    dec = decoding.ShapeDecoder(model)
    mu = model.latents(seq.name)[0]
    out = np.empty((model.num_vertices, 3), np.float32)

    def bare(fn, reps):
        return timed(lambda i: fn(i % len(mu)), passes=REPEATS, calls=reps).rates
    rows = [("bare ONNX shape decode (batch 1)", bare(lambda i: dec.decode(mu[i], out=out), 2000))]
    S = 0
    if model.has_appearance:
        tex = decoding.AppearanceDecoder(model)
        S = tex.texture_size
        tbuf = np.empty((S, S, 4), np.float32)
        rows.append((f"bare ONNX texture decode {S}² (batch 1)", bare(lambda i: tex.decode(mu[i], out=tbuf), 300)))

    enable_addon_from_source(tmp)
    from deep4d import handlers
    scene = bpy.context.scene
    bpy.ops.deep4d.import_capture(directory=str(cap_dir))
    obj = bpy.context.active_object
    bpy.ops.deep4d.load_model(directory=str(model_dir))
    bpy.ops.deep4d.play_sequence(sequence=seq.name, frame_start=1)
    image = obj.deep4d.texture
    obj.deep4d.texture = None
    shape_only = timed_frames(scene, obj, n, 1)
    rows.append(("handler: shape decode + foreach_set + root", shape_only))
    if args.profile:
        import cProfile
        import pstats
        prof = cProfile.Profile()
        prof.enable()
        timed_frames(scene, obj, n, 1)
        prof.disable()
        print(f"cProfile of {REPEATS} shape-only passes of {n} frames:")
        pstats.Stats(prof).sort_stats("tottime").print_stats(15)
    obj.deep4d.texture = image
    full = None
    if S:
        full = timed_frames(scene, obj, n, 1)
        rows.append((f"handler: full frame, shape + {S}² texture", full))
        source = handlers.player_for(obj).source
        prefetch, source.prefetch = source.prefetch, 0
        rows.append((f"handler: full frame {S}², no decode-ahead", timed_frames(scene, obj, n, 1)))
        source.prefetch = prefetch
        final_render = handlers.final_render
        handlers.final_render = lambda: False          # the viewport's setting, as in the interface
        for size in (128, 64):
            if size < S:
                obj.deep4d.viewport_texture = str(size)
                rows.append((f"handler: viewport, shape + {size}² texture", timed_frames(scene, obj, n, 1)))
        handlers.final_render = final_render
    obj.deep4d.playback = 'CAPTURE'
    rows.append(("handler: captured mesh + PNG texture", timed_frames(scene, obj, n, 1)))
    obj.deep4d.playback = 'MODEL'
    model_256 = None
    if S:
        model_256 = model_dir if S == 256 else with_appearance(model_dir, tmp, 256)
        if S != 256:
            bpy.ops.deep4d.load_model(directory=str(model_256))
            rows.append(("handler: full frame, shape + 256² texture", timed_frames(scene, obj, n, 1)))
            assert tuple(image.size) == (256, 256), tuple(image.size)
    full_256 = next((r for name, r in rows if name.startswith("handler: full frame, shape + 256²")), None)
    if S and not args.no_1024:
        big = with_appearance_1024(model_dir, tmp)
        bpy.ops.deep4d.load_model(directory=str(big))
        rows.append(("handler: full frame, shape + 1024² texture", timed_frames(scene, obj, min(n, 120), 1)))
        assert tuple(image.size) == (1024, 1024), tuple(image.size)
    assert obj.deep4d.status == "", obj.deep4d.status

    # Blender's own way: the same frames from a PC2 file through a Mesh Cache modifier (+ the PNG).
    pc2 = tmp / "frames.pc2"
    write_pc2(pc2, np.asarray(cap.vertices(seq.name)))
    obj.deep4d.playback = 'NONE'
    obj.matrix_basis.identity()
    mod = mesh_cache(obj, pc2, 1)
    mesh_cache_fps = timed_frames(scene, obj, n, 1)
    rows.append(("Blender: Mesh Cache modifier on PC2", mesh_cache_fps))
    baseline = None
    w = 0
    if cap.has_textures:
        w, h = cap.texture_size
        paths = [cap.texture_path(seq.name, k) for k in range(seq.frames)]
        load = png_sequence_load(paths, np.empty(w * h * 4, np.float32))
        baseline = timed_frames(scene, obj, n, 1, after=lambda k: load(k))
        rows.append((f"Blender: Mesh Cache + {w}² PNG sequence (baseline)", baseline))
    with_png = baseline

    # The way Blender users play a capture today: the same frames as an Alembic cache, written by Blender's
    # own exporter from the PC2-driven object (scene frames 1 .. n + 1), imported by Blender's importer (a
    # MeshSequenceCache modifier on a new object), alone and with the frame's PNG (the image sequence).
    abc = tmp / "frames.abc"
    abc_bytes = export_alembic(obj, abc, 1, n + 1)
    mod.show_viewport = False
    abc_obj = import_alembic(abc)
    abc_mod = abc_obj.modifiers[0]
    alembic = timed_frames(scene, abc_obj, n, 1)
    rows.append(("Blender: MeshSequenceCache on Alembic", alembic))
    alembic_png = None
    if cap.has_textures:
        alembic_png = timed_frames(scene, abc_obj, n, 1, after=lambda k: load(k))
        rows.append((f"Blender: MeshSequenceCache + {w}² PNG sequence", alembic_png))
    abc_mod.show_viewport = False
    mod.show_viewport = True
    baseline = (baseline or rows[-1][1])[0]

    # The shape-only target in rounds: one handler pass, then one Mesh Cache pass, so that a change of load
    # on a shared machine falls on both; the ratio of each round, their median printed.
    pair = []
    if args.pair_rounds:
        global_repeats, REPEATS = REPEATS, 1
        for _ in range(args.pair_rounds):
            mod.show_viewport = False
            obj.deep4d.texture = None
            obj.deep4d.playback = 'MODEL'
            handler_fps = timed_frames(scene, obj, n, 1)[0]
            obj.deep4d.playback = 'NONE'
            obj.matrix_basis.identity()
            mod.show_viewport = True
            pair.append(timed_frames(scene, obj, n, 1)[0] / handler_fps)
        REPEATS = global_repeats
        pair.sort()

    # The texture target in rounds too: one pass of the handler with its 256^2 texture, then one of the
    # Alembic cache + PNG sequence.
    tex_pair = []
    if args.pair_rounds and alembic_png is not None and model_256 is not None:
        global_repeats, REPEATS = REPEATS, 1
        activate(obj)                               # the import made the Alembic object active
        bpy.ops.deep4d.load_model(directory=str(model_256))
        obj.deep4d.texture = image
        for _ in range(args.pair_rounds):
            mod.show_viewport = abc_mod.show_viewport = False
            obj.deep4d.playback = 'MODEL'
            handler_fps = timed_frames(scene, obj, n, 1)[0]
            assert tuple(image.size) == (256, 256), tuple(image.size)
            obj.deep4d.playback = 'NONE'
            obj.matrix_basis.identity()
            abc_mod.show_viewport = True
            tex_pair.append(timed_frames(scene, abc_obj, n, 1, after=lambda k: load(k))[0] / handler_fps)
        REPEATS = global_repeats
        tex_pair.sort()

    V = model.num_vertices
    print(f"demo character: {V:,} vertices, sequence {seq.name!r}, {n} frames, {model.variant}")
    print(f"median of {REPEATS} passes (slowest-fastest in brackets)")
    print(f"{'case':<52} {'frames/s':>10} {'(range)':>13} {'ms/frame':>9} {'vs baseline':>12}")
    for name, (fps, lo, hi) in rows:
        print(f"{name:<52} {fps:10.0f} {f'({lo:.0f}-{hi:.0f})':>13} {1000 / fps:9.2f} {fps / baseline:12.2f}")
    # Targets, as ratios of median frame times (lower is better).
    print(f"shape only: handler / Mesh Cache {mesh_cache_fps[0] / shape_only[0]:.2f}x (target <= 1.3x)")
    if pair:
        print(f"shape only, {len(pair)} rounds of one pass each: handler / Mesh Cache median "
              f"{pair[len(pair) // 2]:.2f}x ({pair[0]:.2f}-{pair[-1]:.2f}; target <= 1.3x)")
    if full is not None and with_png is not None:
        print(f"full frame {S}²: handler / (Mesh Cache + PNG sequence) {with_png[0] / full[0]:.2f}x "
              "(target <= 1x)")
    if full_256 is not None and alembic_png is not None:
        note = "" if w == 256 else f" (the capture's PNGs are {w}²: like for like needs a 256² capture, the demo's)"
        print(f"shape + 256²: handler / (MeshSequenceCache + {w}² PNG sequence) {alembic_png[0] / full_256[0]:.2f}x"
              f" (target <= 1x){note}")
        if tex_pair:
            print(f"shape + 256², {len(tex_pair)} rounds of one pass each: handler / (MeshSequenceCache + PNG) "
                  f"median {tex_pair[len(tex_pair) // 2]:.2f}x ({tex_pair[0]:.2f}-{tex_pair[-1]:.2f}; target <= 1x)")
        print(f"shape only: handler / MeshSequenceCache {alembic[0] / shape_only[0]:.2f}x; "
              f"Mesh Cache (PC2) / MeshSequenceCache (Alembic) {alembic[0] / mesh_cache_fps[0]:.2f}x; "
              f"Alembic file {abc_bytes / 1e6:.1f} MB, PC2 {pc2.stat().st_size / 1e6:.1f} MB, {n + 1} frames")
    print(f"{load_average()} at the end")


if __name__ == "__main__":
    main()
