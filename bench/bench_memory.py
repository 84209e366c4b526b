"""Peak memory while playing a planned performance of 2,000 frames, both ways, each in a fresh child process.

    .venv/bin/python bench/bench_memory.py [--capture out/demo/capture --model out/demo/model] [--frames 2000]
                                           [--graph GRAPH.json]

  * Deep4D: the character (capture imported, model loaded) playing a motion-graph performance (playback
    *Motion Graph*, the graph built by ``graph MODEL OUT.json`` unless ``--graph``, one motion request for each
    of the graph's motions spread over the performance, the scene's end at ``--frames``): ``scene.frame_set``
    forward through every frame, reading the evaluated vertices back (the handler decodes shape and texture).
  * Blender's own way: the same decoded frames, written once by a preparation child, as an Alembic cache
    (Blender's exporter on the character playing that performance) and a PNG sequence of its textures; a fresh
    child imports the cache (Blender's importer: a MeshSequenceCache modifier) and plays every frame with
    the frame's PNG loaded by Blender (``images.load`` + reading its pixels: in background mode an Image of
    source 'SEQUENCE' is never loaded, so the bench loads it as Blender does).

Peak resident memory is ``VmHWM`` read in each child (its own peak, not the parent's), after the set-up and
at the end; prints both children's figures, their frame times and the ratio Deep4D / Blender's way (target:
below 1x at 2,000 frames, issue 26), with the load average; then Deep4D again with its decoded-texture
cache (a source's ``cache_bytes``, ``playback.frames.TEXTURE_CACHE_BYTES`` = 256 MiB) at ``--cache-mb`` MiB;
then with an ``--no-ahead-mb`` MiB cache and no decode-ahead (the worker's own decoding state is the rest of
the growth); each Deep4D row says how much of its cache the textures held at the end.  The preparation
(graph, decoded frames, PNGs, Alembic file) is not measured.  ``--frames 200`` on the tiny capture and model
runs in well under a minute.
"""
from __future__ import annotations

import argparse
import atexit
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import ROOT, load_average, peak_rss_mb

RESULT = "BENCH_MEMORY "


# -- the children ----------------------------------------------------------------------------------------------

def _character(cfg: dict):
    """Blender with the add-on, the capture imported, the model loaded and the graph performance playing."""
    import bpy
    from _common import enable_addon_from_source
    deep4d = enable_addon_from_source(Path(cfg["tmp"]) / "addon")
    from deep4d.operators.graph_ops import store_graph
    scene = bpy.context.scene
    bpy.ops.deep4d.import_capture(directory=cfg["capture"])
    obj = bpy.context.active_object
    assert bpy.ops.deep4d.load_model(directory=cfg["model"]) == {'FINISHED'}
    s = obj.deep4d
    s.frame_start = 1
    scene.frame_start, scene.frame_end = 1, cfg["frames"]
    store_graph(obj, cfg["graph"])
    s.graph_version += 1
    s.playback = 'GRAPH'
    for frame, motion in cfg["requests"]:
        assert bpy.ops.deep4d.add_motion_request(frame=frame, motion=motion) == {'FINISHED'}
    deep4d.sources.changed(obj)
    return scene, obj


def _play(scene, obj, frames: int, after=None) -> float:
    """``frame_set`` 1 .. frames, reading the evaluated vertices back each frame; seconds per frame."""
    import bpy
    dg = bpy.context.evaluated_depsgraph_get()
    buf = np.empty(len(obj.data.vertices) * 3, np.float32)
    t = time.perf_counter()
    for f in range(1, frames + 1):
        scene.frame_set(f)
        obj.evaluated_get(dg).data.vertices.foreach_get("co", buf)
        if after is not None:
            after(f - 1)
    return (time.perf_counter() - t) / frames


def child_prepare(cfg: dict) -> dict:
    """One pass of the performance: each frame's evaluated vertices in world space and its texture as a PNG;
    then those frames as an Alembic cache, written by Blender's exporter from a plain mesh object with a Mesh
    Cache modifier on them (the exporter steps the scene without the frame handler's changes to the mesh
    showing, so the character itself exports as one still mesh)."""
    import bpy
    from deep4d_addon.io import pngio
    from _common import export_alembic, mesh_cache, mesh_object, write_pc2
    scene, obj = _character(cfg)
    image = obj.deep4d.texture
    out = Path(cfg["pngs"])
    out.mkdir(parents=True, exist_ok=True)
    w, h = image.size
    px = np.empty(w * h * 4, np.float32)
    dg = bpy.context.evaluated_depsgraph_get()
    V = len(obj.data.vertices)
    frames = np.empty((cfg["frames"], V, 3), np.float32)

    def keep(k):
        m = np.array(obj.matrix_world, np.float64)
        obj.evaluated_get(dg).data.vertices.foreach_get("co", frames[k].reshape(-1))
        frames[k] = frames[k] @ m[:3, :3].T.astype(np.float32) + m[:3, 3].astype(np.float32)
        image.pixels.foreach_get(px)
        rgba = np.clip(px.reshape(h, w, 4)[::-1] * 255 + 0.5, 0, 255).astype(np.uint8)
        pngio.write_png(out / f"{k + 1:05d}.png", rgba[..., :3])
    _play(scene, obj, cfg["frames"], keep)
    assert obj.deep4d.status == "", obj.deep4d.status
    obj.deep4d.playback = 'NONE'
    pc2 = Path(cfg["tmp"]) / "performance.pc2"
    write_pc2(pc2, frames)
    faces = [tuple(p.vertices) for p in obj.data.polygons]
    plain = mesh_object("performance", frames[0], faces)
    mesh_cache(plain, pc2, 1)
    obj.hide_viewport = True
    nbytes = export_alembic(plain, Path(cfg["abc"]), 1, cfg["frames"])
    return {"alembic_bytes": nbytes, "pc2_bytes": pc2.stat().st_size, "texture": [w, h], "vertices": V,
            "png_bytes": sum(p.stat().st_size for p in out.iterdir())}


def child_deep4d(cfg: dict) -> dict:
    scene, obj = _character(cfg)
    scene.frame_set(1)
    source = sys.modules["deep4d.handlers"].player_for(obj).source
    if cfg.get("cache_mb") is not None:     # the decoded textures the source keeps (its cache made again)
        source.close()
        source.cache_bytes = int(cfg["cache_mb"]) << 20
        if cfg.get("prefetch") is not None:
            source.prefetch = int(cfg["prefetch"])
        scene.frame_set(1)
    setup = peak_rss_mb()
    per_frame = _play(scene, obj, cfg["frames"])
    assert obj.deep4d.status == "", obj.deep4d.status
    cache = source.texture_cache
    return {"setup_mb": setup, "peak_mb": peak_rss_mb(), "frame_s": per_frame,
            "cache_mb": cache.max_bytes / 2 ** 20, "cache_held_mb": cache.nbytes / 2 ** 20}


def child_alembic(cfg: dict) -> dict:
    import bpy
    from _common import image_sequence_load, import_alembic
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, cfg["frames"]
    obj = import_alembic(Path(cfg["abc"]))
    paths = sorted(Path(cfg["pngs"]).iterdir())
    assert len(paths) == cfg["frames"], len(paths)
    w, h = cfg["texture"]
    load = image_sequence_load(paths, np.empty(w * h * 4, np.float32))
    scene.frame_set(1)
    setup = peak_rss_mb()
    per_frame = _play(scene, obj, cfg["frames"], load)
    return {"setup_mb": setup, "peak_mb": peak_rss_mb(), "frame_s": per_frame}


CHILDREN = {"prepare": child_prepare, "deep4d": child_deep4d, "alembic": child_alembic}


def run_child(kind: str, cfg: dict, timeout: float) -> dict:
    """``kind`` in a fresh Python (the venv's, bpy as a module); its result line."""
    r = subprocess.run([sys.executable, __file__, "--child", kind, json.dumps(cfg)], capture_output=True,
                       text=True, timeout=timeout, cwd=ROOT)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith(RESULT)]
    if r.returncode != 0 or not lines:
        raise SystemExit(f"the {kind} child failed (exit {r.returncode}):\n{r.stdout[-1500:]}\n{r.stderr[-3000:]}")
    return json.loads(lines[-1][len(RESULT):])


# -- the parent ------------------------------------------------------------------------------------------------

def requests_for(graph_path: Path, frames: int) -> list:
    """One request for each of the graph's motions after the first, spread evenly over the performance, then
    back to the first: (scene frame, motion)."""
    names = [q["name"] for q in json.loads(Path(graph_path).read_text())["sequences"]]
    order = names[1:] + names[:1]
    step = frames // (len(order) + 1)
    return [[1 + step * (i + 1), m] for i, m in enumerate(order)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", default=str(ROOT / "out" / "demo" / "capture"))
    ap.add_argument("--model", default=str(ROOT / "out" / "demo" / "model"))
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--graph", help="a graph file of the model (default: built here with the graph command)")
    ap.add_argument("--cache-mb", type=int, nargs="*", default=[32],
                    help="also play with the decoded-texture cache at these MiB (default 32; none: --cache-mb)")
    ap.add_argument("--no-ahead-mb", type=int, default=8,
                    help="also play with this cache and no decode-ahead (default 8 MiB; -1: not)")
    ap.add_argument("--timeout", type=float, default=900, help="seconds each child may take")
    ap.add_argument("--child", choices=sorted(CHILDREN), help=argparse.SUPPRESS)
    ap.add_argument("config", nargs="?", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(RESULT + json.dumps(CHILDREN[args.child](json.loads(args.config))), flush=True)
        return
    cap_dir, model_dir = Path(args.capture).resolve(), Path(args.model).resolve()
    if not (cap_dir / "capture.json").is_file() or not (model_dir / "model.json").is_file():
        raise SystemExit("need a capture and a trained model: run `make demo` first, or pass --capture/--model")
    print(f"{load_average()} at the start")
    tmp = Path(tempfile.mkdtemp(prefix="bench_memory_"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    graph = Path(args.graph) if args.graph else tmp / "graph.json"
    if not args.graph:
        r = subprocess.run([sys.executable, "-m", "deep4d_addon", "graph", str(model_dir), str(graph)],
                           capture_output=True, text=True, cwd=ROOT, timeout=args.timeout)
        if r.returncode != 0:
            raise SystemExit(f"graph failed: {r.stderr[-2000:]}")
    cfg = {"capture": str(cap_dir), "model": str(model_dir), "graph": str(graph.resolve()), "frames": args.frames,
           "requests": requests_for(graph, args.frames), "tmp": str(tmp), "pngs": str(tmp / "pngs"),
           "abc": str(tmp / "performance.abc")}
    t = time.perf_counter()
    prep = run_child("prepare", cfg, args.timeout)
    print(f"prepared {args.frames} frames in {time.perf_counter() - t:.0f} s: "
          f"Alembic {prep['alembic_bytes'] / 1e6:.1f} MB (PC2 {prep['pc2_bytes'] / 1e6:.1f} MB), "
          f"{prep['texture'][0]}² PNGs {prep['png_bytes'] / 1e6:.1f} MB, {prep['vertices']:,} vertices; requests "
          + ", ".join(f"{f}:{m}" for f, m in cfg["requests"]))
    cfg["texture"] = prep["texture"]
    ours = run_child("deep4d", cfg, args.timeout)
    peer = run_child("alembic", cfg, args.timeout)
    smaller = [(f"Deep4D, texture cache {mb} MiB (default 256)", run_child("deep4d", {**cfg, "cache_mb": mb},
                                                                            args.timeout)) for mb in args.cache_mb]
    if args.no_ahead_mb >= 0:
        smaller.append((f"Deep4D, texture cache {args.no_ahead_mb} MiB, no decode-ahead",
                        run_child("deep4d", {**cfg, "cache_mb": args.no_ahead_mb, "prefetch": 0}, args.timeout)))
    print(f"{'way':<60} {'after set-up':>12} {'peak':>9} {'ms/frame':>9} {'peak / peer':>12}")
    for name, r in (("Deep4D: motion-graph performance, shape + texture", ours),
                    *smaller,
                    ("Blender: MeshSequenceCache (Alembic) + PNG sequence", peer)):
        held = f"  (texture cache: {r['cache_held_mb']:.0f} of {r['cache_mb']:.0f} MiB held)" if "cache_mb" in r else ""
        print(f"{name:<60} {r['setup_mb']:9.0f} MiB {r['peak_mb']:5.0f} MiB {r['frame_s'] * 1e3:9.2f} "
              f"{r['peak_mb'] / peer['peak_mb']:11.2f}x{held}")
    print(f"peak memory at {args.frames} frames: Deep4D / Blender's way {ours['peak_mb'] / peer['peak_mb']:.2f}x "
          f"(target < 1x); growth while playing {ours['peak_mb'] - ours['setup_mb']:.0f} MiB vs "
          f"{peer['peak_mb'] - peer['setup_mb']:.0f} MiB; frame time {ours['frame_s'] / peer['frame_s']:.2f}x")
    print(f"{load_average()} at the end")


if __name__ == "__main__":
    main()
