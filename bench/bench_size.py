"""Size, as in the paper's Table 2: the capture as pipelines hold it against the model folder, every figure
measured in this run.

    .venv/bin/python bench/bench_size.py [--capture out/demo/capture --model out/demo/model]

The capture, every frame of every sequence, played by a Mesh Cache modifier on the imported character:
  * OBJ + PNG: one OBJ a frame written by Blender's own OBJ exporter (``wm.obj_export`` with
    ``export_animation``: positions, UVs and faces; no normals or materials), and the capture's PNGs;
  * Alembic + PNG: one Alembic cache written by Blender's own exporter (positions and UVs), the same PNGs;
  * Draco + JPEG: each frame's positions and faces through Draco (DracoPy, 14-bit positions, level 7; no
    UVs: a lower bound of what a Draco pipeline stores), each PNG as a JPEG at quality 90 (Pillow).
The model: the whole folder (what is delivered) and its playback part (all but the encoder, which only the
mocap drive reads).  Prints the bytes and, for each original, original / model folder (how many times
smaller the model is), with the load average; then the report's own Table 2 (``deep4d_addon.report.sizes``)
on the same capture and model, given this Alembic file, as a second measurement of the same rows.
"""
from __future__ import annotations

import argparse
import atexit
import io
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import ROOT, enable_addon_from_source, export_alembic, load_average, mesh_cache, write_pc2

ENCODER = ("shape_encoder.onnx",)


def folder_bytes(folder: Path, skip=()) -> int:
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file() and p.name not in skip)


def draco_bytes(frames, faces) -> int | None:
    try:
        import DracoPy
    except ImportError:
        return None
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    return sum(len(DracoPy.encode(np.ascontiguousarray(v, np.float64), faces, quantization_bits=14,
                                  compression_level=7)) for v in frames)


def jpeg_bytes(paths) -> int | None:
    try:
        from PIL import Image
    except ImportError:
        return None
    total = 0
    for p in paths:
        buf = io.BytesIO()
        with Image.open(p) as im:
            im.convert("RGB").save(buf, "JPEG", quality=90)
        total += buf.tell()
    return total


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", default=str(ROOT / "out" / "demo" / "capture"))
    ap.add_argument("--model", default=str(ROOT / "out" / "demo" / "model"))
    args = ap.parse_args(argv)
    cap_dir, model_dir = Path(args.capture), Path(args.model)
    if not (cap_dir / "capture.json").is_file() or not (model_dir / "model.json").is_file():
        raise SystemExit("need a capture and a trained model: run `make demo` first, or pass --capture/--model")
    import bpy
    from deep4d_addon.io.capture import Capture
    print(f"{load_average()} at the start")
    t0 = time.perf_counter()
    cap = Capture.open(cap_dir)
    frames = np.concatenate([np.asarray(cap.vertices(s.name)) for s in cap.sequences])
    T = len(frames)
    pngs = [cap.texture_path(s.name, k) for s in cap.sequences for k in range(s.frames)] if cap.has_textures else []
    tmp = Path(tempfile.mkdtemp(prefix="bench_size_"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)

    enable_addon_from_source(tmp / "addon")
    bpy.ops.deep4d.import_capture(directory=str(cap_dir))
    obj = bpy.context.active_object
    obj.deep4d.playback = 'NONE'
    obj.matrix_basis.identity()
    write_pc2(tmp / "all.pc2", frames)
    mesh_cache(obj, tmp / "all.pc2", 1)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, T
    objs = tmp / "obj"
    objs.mkdir()
    assert bpy.ops.wm.obj_export(filepath=str(objs / "frame.obj"), export_animation=True, start_frame=1,
                                 end_frame=T, export_selected_objects=True, export_uv=True,
                                 export_normals=False, export_materials=False, apply_modifiers=True,
                                 export_eval_mode='DAG_EVAL_VIEWPORT') == {'FINISHED'}
    written = sorted(objs.glob("*.obj"))
    assert len(written) == T, (len(written), T)
    obj_b = folder_bytes(objs)
    abc_b = export_alembic(obj, tmp / "all.abc", 1, T, uvs=True)
    png_b = sum(p.stat().st_size for p in pngs)
    draco_b = draco_bytes(frames, cap.faces)
    jpeg_b = jpeg_bytes(pngs)
    model_b = folder_bytes(model_dir)
    playback_b = folder_bytes(model_dir, skip=ENCODER)

    tex = f", {cap.texture_size[0]}² textures" if cap.has_textures else ""
    print(f"capture: {T} frames, {cap.num_vertices:,} vertices, {len(cap.faces):,} faces{tex}")
    print(f"{'':<28} {'MB':>10} {'/ model folder':>15} {'/ playback part':>16}")
    rows = [("OBJ + PNG", obj_b + png_b), ("Alembic + PNG", abc_b + png_b),
            ("Draco + JPEG", None if draco_b is None or jpeg_b is None else draco_b + jpeg_b),
            ("  OBJ (meshes only)", obj_b), ("  Alembic (meshes only)", abc_b), ("  Draco (meshes only)", draco_b),
            ("  PNG (textures only)", png_b), ("  JPEG q90 (textures only)", jpeg_b)]
    for name, b in rows:
        if b is None:
            print(f"{name:<28} {'(missing: DracoPy or Pillow)':>30}")
            continue
        print(f"{name:<28} {b / 1e6:10.2f} {b / model_b:14.1f}x {b / playback_b:15.1f}x")
    print(f"{'model folder':<28} {model_b / 1e6:10.2f}")
    print(f"{'  playback part (no encoder)':<28} {playback_b / 1e6:10.2f}")
    report_table(cap, model_dir, abc_b)
    print(f"measured in {time.perf_counter() - t0:.1f} s; {load_average()} at the end")


def report_table(cap, model_dir: Path, alembic_bytes: int) -> None:
    """Table 2 as the ``report`` command computes it (``report.sizes``: OBJ bytes as Blender's exporter writes
    them, counted without writing; Draco with UVs; the model folder by part), this bench's Alembic file
    given to it: the same originals measured a second way, side by side with the rows above."""
    from deep4d_addon.report import sizes
    t = sizes.table2(sizes.capture_sizes(cap), sizes.model_sizes(model_dir), alembic_bytes, None)
    print("report.sizes.table2 (the report's Table 2), this Alembic file:")
    for r in t["originals"]:
        if r["bytes"] is None:
            print(f"  {r['name']:<26} ({r['note']})")
            continue
        print(f"  {r['name']:<26} {r['bytes'] / 1e6:10.2f} {r['ratio_folder']:14.1f}x {r['ratio_playback']:15.1f}x")
    m = t["model"]
    print(f"  {'model folder':<26} {m['folder_bytes'] / 1e6:10.2f}; playback part {m['playback_bytes'] / 1e6:.2f}")


if __name__ == "__main__":
    main()
