"""The real performer driven by motion never captured: the shared Vlasic crane capture (meshes only, no
skeleton) fitted with a skeleton, trained, driven by a shared CMU BVH, rendered with Cycles (issue 25).

    .venv/bin/python scripts/demo_crane.py [--out out/crane] [--bvh FILE.bvh] [--epochs N] [--force]

Steps, each reused when its output is newer than its input (``--force`` redoes them):

1. ``import``: ../shared/data/meshseq/vlasic_crane (60 OBJ frames, 10,002 vertices) -> ``capture/`` (landmark
   input: mocap cannot drive a model of it);
2. ``rig``: the skeleton fit -> ``capture_rigged/`` (canonical humanoid placed on a detected rest frame;
   joints, rotations and skinning weights);
3. ``train --parts shape``: a Pose2Shape model of the fitted capture (skeleton input) -> ``model/``;
4. ``drive --meshes``: the BVH (default ../shared/data/bvh/cmu_mb_fairmotion/01_01.bvh) retargeted onto the
   fitted skeleton -> ``drive.json`` (per-frame stretch, distance from the captured poses);
5. Blender: the fitted capture imported, the model loaded, the BVH imported with Blender's importer and the
   character driven by it (``deep4d.drive_from_armature``), every 8th of the first 96 frames rendered with
   Cycles -> ``clip/``, and ``crane.blend`` saved.

Without the shared data the script says so in one line and exits 1.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

CRANE = ROOT.parent / "shared" / "data" / "meshseq" / "vlasic_crane"
BVH = ROOT.parent / "shared" / "data" / "bvh" / "cmu_mb_fairmotion" / "01_01.bvh"
FRAMES, STEP = 96, 8


def engine(*argv) -> dict:
    """``python -m deep4d_addon ARGV``; its JSON result (a failure ends the script with the engine's line)."""
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "deep4d_addon", *map(str, argv)], cwd=ROOT, capture_output=True,
                       text=True)
    if r.returncode != 0:
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")] or r.stderr.splitlines()[-1:]
        raise SystemExit(f"{argv[0]}: {lines[-1] if lines else 'failed'}")
    print(f"  {argv[0]} in {time.monotonic() - t0:.0f} s")
    try:
        return json.loads(r.stdout)
    except json.JSONDecodeError:
        return {}


def fresh(target: Path, *sources: Path) -> bool:
    """Whether ``target`` exists and is newer than every source."""
    if not target.exists():
        return False
    t = target.stat().st_mtime
    return all(t >= s.stat().st_mtime for s in sources if s.exists())


def render(capture: Path, model: Path, bvh: Path, out: Path) -> list:
    import bpy
    from demo import _follow_camera, enable_addon, setup_scene
    from deep4d_addon.io.capture import Capture
    enable_addon()
    cap = Capture.open(capture)
    setup_scene(cap, cap.sequences[0].name, cap.sequences[0].frames)
    scene = bpy.context.scene
    scene.render.fps = 30
    if bpy.ops.deep4d.import_capture(directory=str(capture)) != {'FINISHED'}:
        raise SystemExit(f"{capture}: could not import")
    obj = bpy.context.active_object
    if bpy.ops.deep4d.load_model(directory=str(model)) != {'FINISHED'}:
        raise SystemExit(f"{model}: could not load")
    before = set(bpy.data.objects)
    if bpy.ops.import_anim.bvh(filepath=str(bvh), axis_forward='-Z', axis_up='Y', update_scene_fps=False,
                               use_fps_scale=True) != {'FINISHED'}:
        raise SystemExit(f"Blender's BVH importer failed on {bvh}")
    arm = next(o for o in bpy.data.objects if o not in before and o.type == 'ARMATURE')
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    start = int(arm.animation_data.action.frame_range[0])
    if bpy.ops.deep4d.drive_from_armature(armature=arm.name, preset='AUTO', frame_offset=1 - start) != {'FINISHED'}:
        raise SystemExit(f"drive_from_armature failed: {obj.deep4d.status}")
    arm.hide_render = True
    clip = out / "clip"
    scene.camera = _follow_camera(scene, obj)
    scene.frame_start, scene.frame_end, scene.frame_step = 1, FRAMES, STEP
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "crane.blend"), relative_remap=True)
    scene.render.filepath = str(clip) + "/"
    scene.cycles.samples = 8
    scene.render.resolution_x = scene.render.resolution_y = 320
    t0 = time.monotonic()
    bpy.ops.render.render(animation=True)
    seconds = time.monotonic() - t0
    # The crane has no textures: the Status says the drive plays without them, which is not a failure.
    if obj.deep4d.status and "without textures" not in obj.deep4d.status:
        raise SystemExit(f"the character could not play the mocap drive: {obj.deep4d.status}")
    pngs = sorted(clip.glob("*.png"))
    print(f"  rendered {len(pngs)} frames with Cycles in {seconds:.0f} s -> {clip}")
    return pngs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "crane")
    ap.add_argument("--bvh", type=Path, default=BVH, help="the mocap (default CMU 01_01 from the shared data)")
    ap.add_argument("--epochs", type=int, default=None, help="shape training epochs (default: the demo preset's)")
    ap.add_argument("--force", action="store_true", help="redo every step")
    args = ap.parse_args(argv)
    if not CRANE.is_dir() or not args.bvh.is_file():
        print(f"demo_crane: the shared data is not here ({CRANE if not CRANE.is_dir() else args.bvh})")
        return 1
    out = args.out.absolute()
    out.mkdir(parents=True, exist_ok=True)
    capture, rigged, model = out / "capture", out / "capture_rigged", out / "model"
    print("1. import the crane's meshes")
    if args.force or not fresh(capture / "capture.json", CRANE):
        engine("import", CRANE, capture, *(["--overwrite"] if capture.exists() else []))
    print("2. fit a skeleton")
    if args.force or not fresh(rigged / "capture.json", capture / "capture.json"):
        engine("rig", capture, rigged, *(["--overwrite"] if rigged.exists() else []))
    print("3. train the shape model on the fitted capture")
    if args.force or not fresh(model / "model.json", rigged / "capture.json"):
        extra = ["--epochs", args.epochs] if args.epochs else []
        engine("train", rigged, model, "--parts", "shape", "--preset", "demo", *extra)
    print(f"4. drive it with {args.bvh.name}")
    result = engine("drive", model, args.bvh, out / "drive_codes.npy", "--overwrite")
    st = result.get("stretch") or {}
    print(f"  {result.get('frames')} frames; stretch p99.9 max {st.get('max')} (the capture's own: "
          f"{(st.get('captured') or {}).get('max')})")
    print("5. render the driven performer with Cycles")
    render(rigged, model, args.bvh, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
