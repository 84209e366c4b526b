"""The demo (``make demo``): synthetic capture -> .blend with the Deep4D character -> a Cycles frame.

Run with the project's venv Python (Blender as a module).  Each step is skipped when its result is already
there and up to date, so re-running is quick; ``--force`` redoes everything.  Writes to ``out/demo/``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deep4d_addon.capture import Capture  # noqa: E402
from deep4d_addon.errors import Deep4DError  # noqa: E402
from deep4d_addon.progress import ConsoleProgress  # noqa: E402


def step(msg):
    print(f"\n== {msg}", flush=True)


def make_capture(out: Path, preset: str, seed: int, force: bool) -> Capture:
    cap_dir = out / "capture"
    if not force and (cap_dir / "capture.json").is_file():
        try:
            cap = Capture.open(cap_dir)
            src = cap.meta.get("source", {})
            if src.get("preset") == preset and src.get("seed") == seed:
                print(f"reusing {cap_dir} ({cap.total_frames} frames)")
                return cap
        except Deep4DError as e:
            print(f"regenerating: {e}")
    from deep4d_addon import synth
    t0 = time.monotonic()
    synth.generate(cap_dir, preset=preset, seed=seed, overwrite=True, progress=ConsoleProgress())
    print(f"generated {cap_dir} in {time.monotonic() - t0:.1f} s")
    return Capture.open(cap_dir)


def enable_addon():
    """Enable the add-on from this checkout (as package ``deep4d``) in the bpy module."""
    import bpy
    import addon_utils
    link_root = ROOT / "out" / ".addon"
    link_root.mkdir(parents=True, exist_ok=True)
    link = link_root / "deep4d"
    if not link.exists():
        os.symlink(ROOT, link, target_is_directory=True)
    if str(link_root) not in sys.path:
        sys.path.insert(0, str(link_root))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("deep4d", default_set=True, handle_error=None)
    if not hasattr(bpy.ops.deep4d, "import_capture"):
        raise SystemExit("the Deep4D add-on did not register")


def setup_scene(cap: Capture, seq: str):
    """Camera framing the sequence, a sun and a fill light, a floor, Cycles settings."""
    import bpy
    import numpy as np
    from mathutils import Vector

    scene = bpy.context.scene
    verts = cap.vertices(seq)
    lo = np.asarray(verts[::max(1, len(verts) // 20)]).reshape(-1, 3).min(axis=0)
    hi = np.asarray(verts[::max(1, len(verts) // 20)]).reshape(-1, 3).max(axis=0)
    centre = Vector(((lo + hi) / 2).tolist())
    height = float(hi[2] - lo[2])
    width = float(max(hi[0] - lo[0], hi[1] - lo[1]))

    bpy.ops.mesh.primitive_plane_add(size=max(20.0, 3 * width), location=(centre.x, centre.y, float(lo[2])))
    floor = bpy.context.active_object
    floor.name = "Floor"
    mat = bpy.data.materials.new("Floor")
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.35, 0.36, 0.38, 1.0)
    floor.data.materials.append(mat)

    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = 50
    cam = bpy.data.objects.new("Camera", cam_data)
    scene.collection.objects.link(cam)
    span = max(height, width * 0.75)
    dist = 1.3 * span / (2 * np.tan(cam_data.angle_y / 2)) + 1.0
    cam.location = centre + Vector((0.35 * dist, -dist, 0.1 * height))
    cam.rotation_euler = (centre - cam.location).to_track_quat('-Z', 'Y').to_euler()
    scene.camera = cam

    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", 'SUN'))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.8, 0.2, 0.6)
    scene.collection.objects.link(sun)
    fill = bpy.data.objects.new("Fill", bpy.data.lights.new("Fill", 'AREA'))
    fill.data.energy = 300.0
    fill.data.size = 3.0
    fill.location = centre + Vector((-3.0, -2.0, 2.0))
    fill.rotation_euler = (centre - fill.location).to_track_quat('-Z', 'Y').to_euler()
    scene.collection.objects.link(fill)
    world = bpy.data.worlds.new("World")
    if world.node_tree is None:
        world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.55, 0.6, 0.68, 1.0)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.6
    scene.world = world

    scene.render.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = 32
    scene.cycles.use_denoising = True
    scene.render.resolution_x = 640
    scene.render.resolution_y = 640
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = 'PNG'


def build_blend(cap: Capture, blend: Path, force: bool) -> str:
    import bpy
    enable_addon()
    if blend.is_file() and not force and blend.stat().st_mtime >= (cap.root / "capture.json").stat().st_mtime:
        bpy.ops.wm.open_mainfile(filepath=str(blend))
        print(f"reusing {blend}")
        obj = next(o for o in bpy.context.scene.objects if o.deep4d.is_character)
        return obj.deep4d.sequence
    scene = bpy.context.scene
    seq = cap.sequences[0].name
    scene.frame_start = 1
    scene.frame_end = cap.sequence(seq).frames
    scene.render.fps = int(round(cap.fps))
    result = bpy.ops.deep4d.import_capture(directory=str(cap.root))
    if result != {'FINISHED'}:
        raise SystemExit("import_capture failed")
    obj = bpy.context.active_object
    obj.deep4d.sequence = seq
    obj.deep4d.frame_start = 1
    setup_scene(cap, seq)
    blend.parent.mkdir(parents=True, exist_ok=True)
    # Saving stores the capture path relative to the .blend (the folder can move, or go to a farm).
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), relative_remap=True)
    print(f"saved {blend} (character {obj.name!r}, capture {obj.deep4d.capture_dir})")
    return seq


def render_frame(blend: Path, frame: int, png: Path, force: bool):
    import bpy
    if png.is_file() and not force and png.stat().st_mtime >= blend.stat().st_mtime:
        print(f"reusing {png}")
        return
    scene = bpy.context.scene
    scene.frame_set(frame)
    scene.render.filepath = str(png)
    t0 = time.monotonic()
    bpy.ops.render.render(write_still=True)
    print(f"rendered frame {frame} with Cycles in {time.monotonic() - t0:.1f} s -> {png}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="demo", choices=("tiny", "demo", "full"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "out" / "demo"))
    ap.add_argument("--force", action="store_true", help="redo every step")
    args = ap.parse_args(argv)
    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)

    step(f"1/3 synthetic capture (preset {args.preset}, seed {args.seed})")
    cap = make_capture(out, args.preset, args.seed, args.force)
    summary = cap.summary()
    print(json.dumps({k: summary[k] for k in ("frames", "vertices", "joints", "texture_size", "bytes_on_disk")}))

    step("2/3 .blend with the Deep4D character")
    blend = out / "demo.blend"
    seq = build_blend(cap, blend, args.force)

    step("3/3 Cycles render")
    frame = 1 + cap.sequence(seq).frames // 2
    png = out / f"frame_{frame:04d}.png"
    render_frame(blend, frame, png, args.force)

    print("\nDemo made:")
    print(f"  capture   {cap.root}  ({summary['frames']} frames, {summary['vertices']} vertices, "
          f"{summary['bytes_on_disk'] / 1e6:.1f} MB)")
    print(f"  blend     {blend}")
    print(f"  render    {png}")
    print(f"  open it:  blender {blend}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
