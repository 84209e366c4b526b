"""The demo (``make demo``): synthetic capture -> .blend with the character -> Cycles frame -> Pose2Shape and
Pose2Appearance training -> evaluation against the strongest baseline (classic LBS, textures) -> a Cycles
clip of a captured sequence played from latents (mesh and texture decoded every frame) -> the motion-graph
shot -> a shot driven by BVH mocap imported with Blender's own importer (``demo_mocap.blend``) -> where
../shared/data is there, a picture of the model against classic LBS on a clip it never saw
(``bench/bench_unseen_picture.py`` on martial_07) -> the report (``report/report.html``: Tables 1 and 2 with
pictures).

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

from deep4d_addon.io.capture import Capture
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.core.progress import ConsoleProgress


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


def setup_scene(cap: Capture, seq: str, frames: int):
    """Camera framing the first ``frames`` of the sequence, a sun and a fill light, a floor, Cycles settings."""
    import bpy
    import numpy as np
    from mathutils import Vector

    scene = bpy.context.scene
    verts = np.asarray(cap.vertices(seq)[:frames])
    lo = verts.reshape(-1, 3).min(axis=0)
    hi = verts.reshape(-1, 3).max(axis=0)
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
    dist = 1.25 * span / (2 * np.tan(cam_data.angle_y / 2))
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


def build_blend(cap: Capture, blend: Path, force: bool, frames: int) -> str:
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
    setup_scene(cap, seq, frames)
    blend.parent.mkdir(parents=True, exist_ok=True)
    # Saving stores the capture path relative to the .blend (the folder can move, or go to a farm).
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), relative_remap=True)
    print(f"saved {blend} (character {obj.name!r}, capture {obj.deep4d.capture_dir})")
    return seq


def train_model(cap: Capture, model_dir: Path, preset: str, force: bool) -> None:
    """Pose2Shape + Pose2Appearance for the character, baked onto it.

    A model of this very capture is reused; one without an appearance part gets it added (``--parts
    appearance`` keeps its shape part).
    """
    import bpy
    from deep4d_addon.model import modelfile
    obj = next(o for o in bpy.context.scene.objects if o.deep4d.is_character)
    bpy.context.view_layer.objects.active = obj
    parts = None
    if not force and (model_dir / "model.json").is_file():
        try:
            model = modelfile.ModelFolder.open(model_dir)
            model.check_capture(cap)
            parts = 'appearance' if cap.has_textures and not model.has_appearance else ''
        except Deep4DError as e:
            print(f"retraining: {e}")
    t0 = time.monotonic()
    if parts == '':
        print(f"reusing {model_dir}")
        result = bpy.ops.deep4d.load_model(directory=str(model_dir))
    else:
        result = bpy.ops.deep4d.train(model_dir=str(model_dir), preset=preset, parts=parts or 'AUTO')
        print(f"trained {parts or 'every part'} in {time.monotonic() - t0:.0f} s")
    if result != {'FINISHED'}:
        raise SystemExit("training failed")
    print(obj.deep4d.model_info)
    bpy.ops.wm.save_mainfile()


def evaluate(cap: Capture, model_dir: Path, out: Path, force: bool) -> dict:
    """``python -m deep4d_addon eval`` (every baseline, the strongest quoted), saved as JSON."""
    import subprocess
    path = out / "eval.json"
    if path.is_file() and not force and path.stat().st_mtime >= (model_dir / "model.json").stat().st_mtime:
        print(f"reusing {path}")
    else:
        r = subprocess.run([sys.executable, "-m", "deep4d_addon", "eval", str(model_dir), str(cap.root), "--json"],
                           capture_output=True, text=True, cwd=ROOT)
        if r.returncode != 0:
            raise SystemExit(f"eval failed: {r.stderr.strip()}")
        path.write_text(r.stdout)
    report = json.loads(path.read_text())
    for group in ("val", "test"):
        print(quote(report, group))
    return report


def _best(report: dict, group: str, key: str, lower: bool) -> tuple:
    """(name, value) of the strongest baseline of ``group`` by ``key`` (lowest, or highest if not ``lower``)."""
    found = [(name, b[group][key]) for name, b in report.get("baselines", {}).items()
             if isinstance(b, dict) and isinstance(b.get(group), dict) and b[group].get(key) is not None]
    if not found:
        return None, None
    return (min if lower else max)(found, key=lambda nv: nv[1])


def quote(report: dict, group: str) -> str:
    """One line for the demo: the model on ``group`` beside the strongest baseline of that group (mesh RMSE,
    stretch p99.9 against the capture's own; texture PSNR/SSIM)."""
    fig = report["overall"].get(group)
    if not fig:
        return f"{group}: no frames"
    name, value = _best(report, group, "mesh_rmse", lower=True)
    line = f"{group} mesh RMSE {1000 * fig['mesh_rmse']:.2f} mm"
    if name:
        line += f" (strongest baseline {name} {1000 * value:.2f} mm, ratio {fig['mesh_rmse'] / value:.2f})"
    st, cap = fig.get("stretch"), (report.get("capture_stretch") or {}).get("overall", {}).get(group)
    if st and cap:
        line += f"; stretch p99.9 {st['p99_9']:.3f} (capture {cap['p99_9']:.3f})"
    if fig.get("tex_psnr") is not None:
        tname, tvalue = _best(report, group, "tex_psnr", lower=False)
        line += f"; texture PSNR {fig['tex_psnr']:.2f} dB, SSIM {fig['tex_ssim']:.4f}"
        if tname:
            line += f" (best baseline {tname} {tvalue:.2f} dB)"
    return line


def render_clip(blend: Path, seq: str, frames: int, out_dir: Path, force: bool) -> list:
    """A short Cycles clip of a captured sequence played from its baked latents: mesh and texture decoded."""
    import bpy
    first = out_dir / "0001.png"
    pngs = [out_dir / f"{f:04d}.png" for f in range(1, frames + 1)]
    if not force and all(p.is_file() and p.stat().st_mtime >= blend.stat().st_mtime for p in pngs):
        print(f"reusing {out_dir}")
        return pngs
    scene = bpy.context.scene
    scene.camera = bpy.data.objects["Camera"]
    scene.frame_step = 1
    bpy.ops.deep4d.play_sequence(sequence=seq, frame_start=1)
    scene.frame_start, scene.frame_end = 1, frames
    scene.render.filepath = str(out_dir) + "/"
    scene.cycles.samples = 16
    scene.render.resolution_x = scene.render.resolution_y = 480
    t0 = time.monotonic()
    bpy.ops.render.render(animation=True)
    print(f"rendered {frames} frames with Cycles in {time.monotonic() - t0:.0f} s -> {out_dir}")
    assert first.is_file()
    return pngs


GRAPH_SHOT = ((1, "walk"), (40, "run"), (130, "jump"))     # scene frame: motion asked for
GRAPH_FRAMES, GRAPH_STEP = 220, 3


def render_graph_shot(blend: Path, model_dir: Path, out: Path, force: bool) -> list:
    """The motion-graph shot: the graph built and stored on the character, then walk, run and jump asked for
    as motion requests; the planned performance rendered with Cycles (every third frame) and the .blend saved
    with its graph and requests, so `blender -b demo.blend -a` renders the same shot on a farm."""
    import subprocess
    import bpy
    out_dir = out / "graph_clip"
    pngs = [out_dir / f"{f:04d}.png" for f in range(1, GRAPH_FRAMES + 1, GRAPH_STEP)]
    if not force and all(p.is_file() and p.stat().st_mtime >= (model_dir / "model.json").stat().st_mtime
                         for p in pngs):
        print(f"reusing {out_dir}")
        return pngs
    # The pictures: the engine's command line (the operator below builds the same graph in a child process).
    r = subprocess.run([sys.executable, "-m", "deep4d_addon", "graph", str(model_dir), str(out / "motion_graph.json"),
                        "--image", str(out / "motion_graph"), "--overwrite"], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"graph failed: {r.stderr.strip().splitlines()[-1]}")
    stats = json.loads(r.stdout)
    print(json.dumps({k: stats[k] for k in ("nodes", "edges", "transitions", "strongly_connected",
                                            "build_seconds")}))
    obj = next(o for o in bpy.context.scene.objects if o.deep4d.is_character)
    bpy.context.view_layer.objects.active = obj
    if bpy.ops.deep4d.build_motion_graph(force=True) != {'FINISHED'}:
        raise SystemExit("build_motion_graph failed")
    bpy.ops.deep4d.clear_motion_requests()
    obj.deep4d.sequence, obj.deep4d.frame_start = GRAPH_SHOT[0][1], 1
    for frame, motion in GRAPH_SHOT[1:]:
        if bpy.ops.deep4d.add_motion_request(frame=frame, motion=motion) != {'FINISHED'}:
            raise SystemExit(f"add_motion_request {frame}:{motion} failed")
    obj.deep4d.playback = 'GRAPH'
    seconds = _render_shot(bpy.context.scene, obj, blend, out_dir, GRAPH_FRAMES, GRAPH_STEP, "its performance")
    print(f"rendered {len(pngs)} frames of the planned performance in {seconds:.0f} s -> {out_dir}")
    return pngs


# Real mocap under ../shared/data/bvh, the first present: (folder, file, Blender importer scale, what it is).
# martial_07 (high kicks) is far from every trained motion; salsa_10 is never used (its header says 120 fps,
# SOURCES.md says it is probably 60).  Both files are in centimetres.
MOCAP_REAL = (("cmu_daz_acrnn", "martial_07.bvh", 0.01, "CMU martial arts"),
              ("mixamo_ganimator", "Walk-In-Circle.bvh", 0.01, "Mixamo"))
UNSEEN_BVH = ("cmu_daz_acrnn", "martial_07.bvh")                 # the unseen-motion picture's clip
MOCAP_FRAMES, MOCAP_STEP = 96, 12                                 # scene frames driven, every 12th rendered
MOCAP_SLOWER = 1.35                                               # the generated walk: slower than any trained


def write_generated_bvh(cap: Capture, path: Path) -> Path:
    """A BVH the project makes itself, of a motion the demo model never saw: a procedural walk of another
    seed (its own speed, turn and arm swing), played 1.35x slower (resampled to the capture's rate), on the
    capture's own skeleton, Y up in metres as BVH files usually are."""
    import numpy as np
    from deep4d_addon.io.bvh_write import write_bvh
    from deep4d_addon.rig.skeleton import Motion
    from deep4d_addon.rig.timing import resample
    from deep4d_addon.synth import motion as mocap, rig
    skel = rig.make_skeleton()
    frames = int(np.ceil(MOCAP_FRAMES / MOCAP_SLOWER)) + 2
    clip = mocap.make_clip("walk", skel, np.random.default_rng(2024), frames, 0, cap.fps).captured()
    slow = resample(Motion(clip.root_positions, clip.local_rotations, cap.fps / MOCAP_SLOWER), cap.fps)
    path.parent.mkdir(parents=True, exist_ok=True)
    fresh = path.with_name(path.stem + ".new.bvh")
    write_bvh(fresh, skel, slow)
    if path.is_file() and path.read_bytes() == fresh.read_bytes():
        fresh.unlink()                      # unchanged: keep its time, so a finished step 7 is reused
    else:
        os.replace(fresh, path)
    return path


def shared_bvh(folder: str, name: str) -> Path:
    return ROOT.parent / "shared" / "data" / "bvh" / folder / name


def mocap_source(cap: Capture, out: Path) -> tuple[Path, float, str]:
    """(BVH file, Blender importer scale, label): the first of :data:`MOCAP_REAL` present under
    ../shared/data/bvh/, else the generated one (which is always written, so a fresh machine has it too)."""
    generated = write_generated_bvh(cap, out / "mocap" / "slow_walk.bvh")
    for folder, name, scale, what in MOCAP_REAL:
        real = shared_bvh(folder, name)
        if real.is_file():
            return real, scale, f"{name} ({what}, from ../shared/data/bvh)"
    return generated, 1.0, f"{generated.name} (generated: a procedural walk of another seed, 1.35x slower)"


def render_mocap_shot(blend: Path, cap: Capture, model_dir: Path, out: Path, force: bool,
                      bvh: str | None = None) -> tuple[Path, list]:
    """The mocap shot, in its own file ``demo_mocap.blend`` (the character has one playback mode, so driving
    it in demo.blend would replace the graph shot saved there): demo.blend opened, a BVH imported with
    Blender's importer at the scene's frame rate, the character driven by that armature
    (``bpy.ops.deep4d.drive_from_armature``: retargeted onto its skeleton, encoded and baked; playback Mocap
    Drive), the armature shown beside it, saved, and every 12th of the first 96 frames rendered with Cycles."""
    import bpy
    mocap_blend = out / "demo_mocap.blend"
    out_dir = out / "mocap_clip"
    pngs = [out_dir / f"{f:04d}.png" for f in range(1, MOCAP_FRAMES + 1, MOCAP_STEP)]
    if bvh:
        path, scale, label = Path(bvh).absolute(), 1.0, Path(bvh).name
        if not path.is_file():
            raise SystemExit(f"{path}: BVH file not found")
    else:
        path, scale, label = mocap_source(cap, out)
    # The file the shot was made from, so that another default (the Mixamo walk before martial_07) is redone.
    stamp, source = out_dir / "source.json", json.dumps({"bvh": str(path), "scale": scale})
    if not force and mocap_blend.is_file() and stamp.is_file() and stamp.read_text() == source and all(
            p.is_file() and p.stat().st_mtime >= max(blend.stat().st_mtime, path.stat().st_mtime) for p in pngs):
        print(f"reusing {out_dir}")
        return mocap_blend, pngs
    stamp.unlink(missing_ok=True)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    before = set(bpy.data.objects)
    t0 = time.monotonic()
    if bpy.ops.import_anim.bvh(filepath=str(path), axis_forward='-Z', axis_up='Y', global_scale=scale,
                               update_scene_fps=False, use_fps_scale=True) != {'FINISHED'}:
        raise SystemExit(f"Blender's BVH importer failed on {path}")
    arm = next(o for o in bpy.data.objects if o not in before and o.type == 'ARMATURE')
    arm.name = "Mocap"
    obj = next(o for o in scene.objects if o.deep4d.is_character)
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    if bpy.ops.deep4d.drive_from_armature(armature=arm.name, preset='AUTO', frame_offset=1 - int(
            arm.animation_data.action.frame_range[0])) != {'FINISHED'}:
        raise SystemExit(f"drive_from_armature failed: {obj.deep4d.status}")
    arm.location.x += 1.2                        # the mocap skeleton walks beside the character
    arm.show_in_front = True
    print(f"drove {obj.name!r} with {label}: {obj.deep4d.mocap_frame_start}.."
          f"{obj.deep4d.mocap_frame_start + len(obj['deep4d_mocap_root_position']) // 3 - 1} "
          f"in {time.monotonic() - t0:.1f} s")
    seconds = _render_shot(scene, obj, mocap_blend, out_dir, MOCAP_FRAMES, MOCAP_STEP, "the mocap drive")
    stamp.write_text(source)
    print(f"rendered {len(pngs)} frames of the mocap drive in {seconds:.0f} s -> {out_dir}")
    return mocap_blend, pngs


def _render_shot(scene, obj, blend, out_dir, frames: int, step: int, what: str) -> float:
    """Frames 1..``frames`` every ``step`` of the character through a camera that follows it: the .blend saved
    first (as it renders), then Cycles at 320x320, 8 samples; the seconds it took."""
    import bpy
    scene.camera = _follow_camera(scene, obj)
    scene.frame_start, scene.frame_end, scene.frame_step = 1, frames, step
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), relative_remap=True)
    scene.render.filepath = str(out_dir) + "/"
    scene.cycles.samples = 8
    scene.render.resolution_x = scene.render.resolution_y = 320
    t0 = time.monotonic()
    bpy.ops.render.render(animation=True)
    if obj.deep4d.status:
        raise SystemExit(f"the character could not play {what}: {obj.deep4d.status}")
    return time.monotonic() - t0


def _follow_camera(scene, obj):
    """A copy of the demo's camera that keeps its offset from the character and looks at it (the planned
    performance runs far from where the walk starts); the floor is made large enough for it."""
    import bpy
    cam = bpy.data.objects.get("Graph Camera")
    if cam is None:
        base = bpy.data.objects["Camera"]
        cam = bpy.data.objects.new("Graph Camera", base.data)
        scene.collection.objects.link(cam)
        scene.frame_set(1)
        cam.location = base.location - obj.matrix_world.translation
        follow = cam.constraints.new('COPY_LOCATION')
        follow.target, follow.use_offset = obj, True
        look = cam.constraints.new('TRACK_TO')
        look.target, look.track_axis, look.up_axis = obj, 'TRACK_NEGATIVE_Z', 'UP_Y'
        floor = bpy.data.objects.get("Floor")
        if floor is not None:
            floor.scale = (4.0, 4.0, 1.0)
    return cam


def unseen_picture(model_dir: Path, out: Path, force: bool) -> Path | None:
    """Ground truth | model | classic LBS on three frames of martial_07, a motion the model never saw
    (``bench/bench_unseen_picture.py``, in a child process: it regenerates the character performing the clip
    and renders with Blender's Workbench), where ../shared/data has the clip; None where it has not or the
    bench failed (said in a line: the picture is an extra, the demo goes on)."""
    import subprocess
    bvh = shared_bvh(*UNSEEN_BVH)
    if not bvh.is_file():
        print(f"skipped: {bvh} is not there (the shared data)")
        return None
    png, figures = out / f"unseen_{bvh.stem}.png", out / f"unseen_{bvh.stem}.json"
    bench = ROOT / "bench" / "bench_unseen_picture.py"
    newest = max(p.stat().st_mtime for p in (model_dir / "model.json", bvh, bench))
    if not force and png.is_file() and figures.is_file() and png.stat().st_mtime >= newest:
        print(f"reusing {png}")
        return png
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, str(bench), str(model_dir), str(bvh), "--out", str(png), "--json",
                        str(figures), "--workdir", str(out / "unseen")], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        print(f"no unseen-motion picture (exit {r.returncode}):\n{(r.stdout + r.stderr).strip()[-2000:]}")
        return None
    print(r.stdout.strip())
    print(f"made {png} in {time.monotonic() - t0:.0f} s")
    return png


def write_report(cap: Capture, model_dir: Path, out: Path, unseen: Path | None, force: bool) -> Path | None:
    """``python -m deep4d_addon report`` on the demo's model and capture: Tables 1 and 2 with pictures in
    ``out/report/report.html`` (quoting step 4's eval.json; the unseen-motion picture of step 8 when made).
    A failure is said in a line (the report is an extra, the demo is made)."""
    import subprocess
    rep = out / "report"
    page = rep / "report.html"
    sources = [model_dir / "model.json", out / "eval.json", *([unseen] if unseen else []),
               *(ROOT / "deep4d_addon" / "report").glob("*.py")]
    if not force and page.is_file() and page.stat().st_mtime >= max(p.stat().st_mtime for p in sources):
        print(f"reusing {page}")
        return page
    argv = [sys.executable, "-m", "deep4d_addon", "report", str(model_dir), str(cap.root), str(rep),
            "--eval", str(out / "eval.json"), "--overwrite"] + (["--unseen-picture", str(unseen)] if unseen else [])
    t0 = time.monotonic()
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        print(f"no report: {(r.stderr.strip().splitlines() or ['(no message)'])[-1]}")
        return None
    result = json.loads(r.stdout)
    ratios = ", ".join(f"{name} {ratio:.0f}x" for name, ratio in result["compression"].items() if ratio)
    print(f"made {page} in {time.monotonic() - t0:.0f} s; the model folder against the capture as {ratios}")
    return page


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
    ap.add_argument("--clip-frames", type=int, default=24, help="frames in the clip (default 24)")
    ap.add_argument("--mocap", metavar="FILE.bvh", help="BVH for the mocap shot (default: ../shared/data/bvh's "
                                                        "martial_07, else its Mixamo walk, else one the demo "
                                                        "writes)")
    ap.add_argument("--no-picture", action="store_true",
                    help="skip step 8, the unseen-motion picture (it needs ../shared/data)")
    ap.add_argument("--only-mocap", action="store_true",
                    help="only step 7, on the demo already made in --out (its demo.blend and model)")
    args = ap.parse_args(argv)
    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)

    if args.only_mocap:
        cap = Capture.open(out / "capture")
        enable_addon()
        step("7/9 mocap drive: a BVH imported with Blender's importer drives the character (Cycles)")
        mocap_blend, mshot = render_mocap_shot(out / "demo.blend", cap, out / "model", out, True, args.mocap)
        print(f"  mocap     {mocap_blend}, {mshot[0].parent}/  ({len(mshot)} frames)")
        return 0

    step(f"1/9 synthetic capture (preset {args.preset}, seed {args.seed})")
    cap = make_capture(out, args.preset, args.seed, args.force)
    summary = cap.summary()
    print(json.dumps({k: summary[k] for k in ("frames", "vertices", "joints", "texture_size", "bytes_on_disk")}))

    step("2/9 .blend with the Deep4D character")
    blend = out / "demo.blend"
    seq = build_blend(cap, blend, args.force, args.clip_frames)

    step("3/9 still frame of the captured sequence (Cycles)")
    frame = 1 + min(cap.sequence(seq).frames, args.clip_frames) // 2
    png = out / f"frame_{frame:04d}.png"
    render_frame(blend, frame, png, args.force)

    step(f"4/9 Pose2Shape + Pose2Appearance training (preset {args.preset}) and baking")
    model_dir = out / "model"
    train_model(cap, model_dir, args.preset, args.force)
    evaluate(cap, model_dir, out, args.force)

    step("5/9 Cycles clip played from latents (decoded mesh and texture)")
    clip_frames = min(cap.sequence(seq).frames, args.clip_frames)
    pngs = render_clip(blend, seq, clip_frames, out / "clip", args.force)

    step("6/9 motion graph: walk, then run, then jump, planned from motion requests (Cycles)")
    shot = render_graph_shot(blend, model_dir, out, args.force)

    step("7/9 mocap drive: a BVH imported with Blender's importer drives the character (Cycles)")
    mocap_blend, mshot = render_mocap_shot(blend, cap, model_dir, out, args.force, args.mocap)

    step("8/9 unseen motion: ground truth | model | classic LBS on martial_07 (bench/bench_unseen_picture.py)")
    unseen = None if args.no_picture else unseen_picture(model_dir, out, args.force)
    if args.no_picture:
        print("skipped (--no-picture)")

    step("9/9 report: Tables 1 and 2 with pictures (python -m deep4d_addon report)")
    report = write_report(cap, model_dir, out, unseen, args.force)

    print("\nDemo made:")
    print(f"  capture   {cap.root}  ({summary['frames']} frames, {summary['vertices']} vertices, "
          f"{summary['bytes_on_disk'] / 1e6:.1f} MB)")
    print(f"  blend     {blend}")
    print(f"  render    {png}")
    print(f"  model     {model_dir}  (eval: {out / 'eval.json'})")
    print(f"  clip      {pngs[0].parent}/  ({len(pngs)} frames of {seq!r}, mesh and texture decoded from latents)")
    print(f"  graph     {out / 'motion_graph_graph.png'}, {out / 'motion_graph_similarity.png'}")
    print(f"  shot      {shot[0].parent}/  ({len(shot)} frames: walk, run at frame 40, jump at frame 130)")
    print(f"  mocap     {mocap_blend}, {mshot[0].parent}/  ({len(mshot)} frames: the character driven by "
          "the armature 'Mocap', walking beside it)")
    if unseen is not None:
        print(f"  unseen    {unseen}  (ground truth | model | classic LBS, per-vertex error; figures in "
              f"{unseen.with_suffix('.json').name})")
    if report is not None:
        print(f"  report    {report}")
    print(f"  open it:  blender {blend}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
