"""Reading what importers read, against Blender's own readers measured in the same run.

    .venv/bin/python bench/bench_io.py

    .venv/bin/python bench/bench_io.py --frames     (the frame reads alone, no Blender)

Prints, per case, the engine's time, Blender's time and the ratio (engine / Blender; < 1 is faster).
Uses the real crane OBJ from ../shared/data where present, else a generated mesh of the same size, and the
real CMU 01_01.bvh (2,752 frames, 96 channels) against Blender's own BVH importer where present.

First, the frame handler's read (one frame of a capture's vertices into a reused buffer, once per scene
frame): ``Capture.vertices(name)[i]`` (ordinary reads, the file's size checked on every read) against the
read-only memory map it replaced, per frame, the page cache warm for both.
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deep4d_addon.io import bvh, imageio, meshio


def best(fn, n=5):
    t_best = float("inf")
    for _ in range(n):
        t = time.perf_counter()
        fn()
        t_best = min(t_best, time.perf_counter() - t)
    return t_best


def row(name, ours, theirs):
    print(f"{name:<38} {ours * 1e3:9.1f} ms {theirs * 1e3:11.1f} ms {ours / theirs:8.2f}")


def frame_reads(tmp: Path) -> None:
    from deep4d_addon.io.capture import FrameArray
    print(f"{'case':<38} {'read':>12} {'memmap':>14} {'ratio':>8}")
    rng = np.random.default_rng(2)
    for V, T in ((10_000, 240), (100_000, 48)):
        path = tmp / f"vertices_{V}.npy"
        np.save(path, rng.normal(size=(T, V, 3)).astype(np.float32))
        ours, theirs = FrameArray(path), np.load(path, mmap_mode="r", allow_pickle=False)
        out = np.empty((V, 3), np.float32)

        def every_frame(arr):
            def run():
                for t in range(T):
                    out[:] = arr[t]
            return run
        def every_frame_into():
            for t in range(T):
                ours.read_into(t, out)
        a, b = best(every_frame(ours)) / T, best(every_frame(theirs)) / T
        c = best(every_frame_into) / T
        print(f"{f'frame read a[i], {V:,} vertices':<38} {a * 1e6:9.1f} us {b * 1e6:11.1f} us {a / b:8.2f}")
        print(f"{f'frame read_into, {V:,} vertices':<38} {c * 1e6:9.1f} us {b * 1e6:11.1f} us {c / b:8.2f}")
        ours.close()
    print()


def main():
    tmp = Path(tempfile.mkdtemp())
    frame_reads(tmp)
    if "--frames" in sys.argv[1:]:
        return
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    print(f"{'case':<38} {'engine':>12} {'Blender':>14} {'ratio':>8}")

    crane = ROOT.parent / "shared" / "data" / "meshseq" / "vlasic_crane" / "mesh_0000.obj"
    if not crane.is_file():
        rng = np.random.default_rng(0)
        crane = tmp / "mesh.obj"
        meshio.write_obj(crane, rng.normal(size=(10002, 3)), rng.integers(0, 10002, (20000, 3)))

    def blender_obj():
        bpy.ops.wm.obj_import(filepath=str(crane))
        for o in list(bpy.data.objects):
            bpy.data.objects.remove(o)
    row(f"OBJ {crane.name} (10k v, 20k f)", best(lambda: meshio.read_obj(crane)), best(blender_obj))

    big_bvh = ROOT.parent / "shared" / "data" / "bvh" / "cmu_mb_fairmotion" / "01_01.bvh"
    if big_bvh.is_file():
        def blender_bvh():
            bpy.ops.import_anim.bvh(filepath=str(big_bvh))
            for o in list(bpy.data.objects):
                bpy.data.objects.remove(o)
            for a in list(bpy.data.actions):
                bpy.data.actions.remove(a)
        row("BVH 01_01.bvh (2,752 frames)", best(lambda: bvh.read_bvh(big_bvh), n=3), best(blender_bvh, n=3))

    rng = np.random.default_rng(1)
    for size in (256, 1024):
        img = (rng.random((size, size, 3)) * 40 + np.linspace(0, 200, size)[None, :, None]).astype(np.uint8)
        ours = tmp / f"ours_{size}.png"
        imageio.write_png(ours, img)
        # Blender writes the same pixels with libpng (which picks Average/Paeth rows) for the second case.
        im = bpy.data.images.new(f"t{size}", size, size, alpha=False)
        rgba = np.concatenate([img, np.full((size, size, 1), 255, np.uint8)], axis=2)[::-1]
        im.pixels.foreach_set((rgba.astype(np.float32) / 255).ravel())
        theirs = tmp / f"blender_{size}.png"
        im.filepath_raw = str(theirs)
        im.file_format = 'PNG'
        im.save()
        buf = np.empty(size * size * 4, np.float32)

        def blender_png(path):
            def run():
                b = bpy.data.images.load(str(path), check_existing=False)
                b.pixels.foreach_get(buf)
                bpy.data.images.remove(b)
            return run
        row(f"PNG {size}² (engine's file)", best(lambda: imageio.read_png(ours)), best(blender_png(ours)))
        row(f"PNG {size}² (Blender's file)", best(lambda: imageio.read_png(theirs)), best(blender_png(theirs)))
        row(f"PNG {size}² write", best(lambda: imageio.write_png(ours, img)),
            best(lambda: im.save()))


if __name__ == "__main__":
    main()
