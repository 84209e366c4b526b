"""Shape decodes per second through the frame handler, beside Blender's own way of playing the same frames.

    .venv/bin/python bench/bench_handler.py [--capture out/demo/capture --model out/demo/model] [--frames 300]

Defaults to what ``make demo`` made.  Rows, all measured in this run on this machine:
  * bare ONNX decode (batch 1), the decoder alone;
  * handler, shape only: ``scene.frame_set`` with the character decoding each frame from its latent;
  * handler, shape + captured texture (until Pose2Appearance decodes it);
  * Blender's way: a Mesh Cache modifier on a PC2 file of the same frames (the baseline).
Every case reads the evaluated vertices back after each frame change.
Prints frames per second and the ratio to the baseline.
"""
from __future__ import annotations

import argparse
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def write_pc2(path: Path, frames: np.ndarray, fps: float) -> None:
    """Point Cache 2: header then float32 xyz per vertex per frame."""
    T, V, _ = frames.shape
    with open(path, "wb") as f:
        f.write(struct.pack("<12siiffi", b"POINTCACHE2\0", 1, V, 0.0, 1.0, T))
        f.write(np.ascontiguousarray(frames, dtype="<f4").tobytes())


def timed_frames(scene, obj, frames, start):
    """Frames per second of ``frame_set`` followed by reading the evaluated vertices back (what a renderer
    or exporter sees), so lazily evaluated paths cannot look faster than they are."""
    import bpy
    dg = bpy.context.evaluated_depsgraph_get()
    buf = np.empty(len(obj.data.vertices) * 3, np.float32)
    scene.frame_set(start)
    t = time.perf_counter()
    for k in range(frames):
        scene.frame_set(start + 1 + k)
        obj.evaluated_get(dg).data.vertices.foreach_get("co", buf)
    return frames / (time.perf_counter() - t)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", default=str(ROOT / "out" / "demo" / "capture"))
    ap.add_argument("--model", default=str(ROOT / "out" / "demo" / "model"))
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args(argv)
    cap_dir, model_dir = Path(args.capture), Path(args.model)
    if not (cap_dir / "capture.json").is_file() or not (model_dir / "model.json").is_file():
        raise SystemExit("need a capture and a trained model: run `make demo` first, or pass --capture/--model")

    import bpy
    from _support import enable_addon_from_source
    from deep4d_addon import decoding, modelfile
    from deep4d_addon.capture import Capture

    cap = Capture.open(cap_dir)
    seq = max(cap.sequences, key=lambda s: s.frames)
    n = min(args.frames, seq.frames - 1)

    model = modelfile.ModelFolder.open(model_dir)
    dec = decoding.ShapeDecoder(model)
    mu = model.latents(seq.name)[0]
    out = np.empty((model.num_vertices, 3), np.float32)
    dec.decode(mu[0], out=out)
    t = time.perf_counter()
    reps = 2000
    for i in range(reps):
        dec.decode(mu[i % len(mu)], out=out)
    bare = reps / (time.perf_counter() - t)

    enable_addon_from_source(Path(tempfile.mkdtemp()))
    scene = bpy.context.scene
    bpy.ops.deep4d.import_capture(directory=str(cap_dir))
    obj = bpy.context.active_object
    bpy.ops.deep4d.load_model(directory=str(model_dir))
    bpy.ops.deep4d.play_sequence(sequence=seq.name, frame_start=1)
    image = obj.deep4d.texture
    obj.deep4d.texture = None
    shape_only = timed_frames(scene, obj, n, 1)
    obj.deep4d.texture = image
    with_texture = timed_frames(scene, obj, n, 1)
    assert obj.deep4d.status == "", obj.deep4d.status

    # Blender's own way: the same frames from a PC2 file through a Mesh Cache modifier.
    pc2 = Path(tempfile.mkdtemp()) / "frames.pc2"
    write_pc2(pc2, np.asarray(cap.vertices(seq.name)), cap.fps)
    obj.deep4d.playback = 'NONE'
    obj.matrix_basis.identity()
    mod = obj.modifiers.new("cache", 'MESH_CACHE')
    mod.cache_format = 'PC2'
    mod.filepath = str(pc2)
    mod.frame_start = 1
    baseline = timed_frames(scene, obj, n, 1)

    V = model.num_vertices
    print(f"demo character: {V:,} vertices, sequence {seq.name!r}, {n} frames, {model.variant}")
    print(f"{'case':<52} {'frames/s':>10} {'ms/frame':>10} {'vs Mesh Cache':>14}")
    for name, fps in (("bare ONNX shape decode (batch 1)", bare),
                      ("handler: shape decode + foreach_set + root", shape_only),
                      ("handler: shape + captured 256² texture", with_texture),
                      ("Blender: Mesh Cache modifier on PC2 (baseline)", baseline)):
        print(f"{name:<52} {fps:10.0f} {1000 / fps:10.2f} {fps / baseline:14.2f}")


if __name__ == "__main__":
    main()
