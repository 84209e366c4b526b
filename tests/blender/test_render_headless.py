"""Farm path: a saved .blend reopened in a fresh process renders the character's frames with Cycles."""
import numpy as np
import pytest

from _support import ROOT, render_blend_in_fresh_process, run_blender_script
from deep4d_addon.io import pngio

pytestmark = pytest.mark.slow        # fresh Blender processes rendering with Cycles


def test_saved_blend_renders_captured_frames_in_a_fresh_process(tmp_path):
    # Build the capture and the .blend in one process...
    run_blender_script(f"""
        import bpy, addon_utils, numpy as np, sys
        sys.path.insert(0, {str(ROOT)!r})
        from deep4d_addon.io import objio, pngio
        from deep4d_addon.io.importers import import_mesh_folder
        from pathlib import Path
        src = Path({str(tmp_path / 'src')!r}); src.mkdir()
        n = 6
        xs, ys = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
        verts = np.stack([xs.ravel(), ys.ravel() + 1.0, np.zeros(n * n)], axis=1)   # Y up: a wall facing the camera
        faces = np.array([[r*n+c, r*n+c+1, (r+1)*n+c+1] for r in range(n-1) for c in range(n-1)]
                         + [[r*n+c, (r+1)*n+c+1, (r+1)*n+c] for r in range(n-1) for c in range(n-1)], np.int32)
        uv = ((verts[faces][:, :, :2] - [-1, 0]) / 2).astype(np.float32)
        for t in range(2):
            objio.write_obj(src / f"f{{t}}.obj", verts + [0.6 * t, 0, 0], faces, uv)
            pngio.write_png(src / f"f{{t}}.png", np.full((8, 8, 3), (230, 40, 40) if t == 0 else (40, 40, 230), np.uint8))
        import_mesh_folder(src, {str(tmp_path / 'cap')!r})
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(tmp_path / 'cap')!r})
        scene = bpy.context.scene
        scene.frame_start, scene.frame_end = 1, 2
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
        scene.collection.objects.link(cam); scene.camera = cam
        cam.location = (0.3, -6, 1.0); cam.rotation_euler = (1.5708, 0, 0)
        scene.render.engine = 'CYCLES'; scene.cycles.samples = 4; scene.cycles.use_denoising = False
        scene.render.resolution_x = scene.render.resolution_y = 48
        world = bpy.data.worlds.new("W"); scene.world = world
        world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0
        obj = bpy.context.active_object
        em = obj.active_material.node_tree
        # Emission so the texture colour reaches the pixels directly.
        bsdf = em.nodes["Principled BSDF"]
        em.links.new(em.nodes["Deep4D Texture"].outputs["Color"], bsdf.inputs["Emission Color"])
        bsdf.inputs["Emission Strength"].default_value = 1.0
        scene.render.filepath = {str(tmp_path / 'frame_')!r}
        scene.render.image_settings.file_format = 'PNG'
        bpy.ops.wm.save_as_mainfile(filepath={str(tmp_path / 'shot.blend')!r})
    """, tmp=tmp_path)
    # ...and render it in another, as `blender -b shot.blend -a` does on a farm.
    render_blend_in_fresh_process(tmp_path / "shot.blend", tmp=tmp_path)
    a = pngio.read_png(tmp_path / "frame_0001.png")[..., :3].astype(int)
    b = pngio.read_png(tmp_path / "frame_0002.png")[..., :3].astype(int)
    # Frame 1 shows the red texture, frame 2 the blue one, and the wall moved between them.
    assert a[..., 0].mean() > a[..., 2].mean() + 20, "frame 1 should be red"
    assert b[..., 2].mean() > b[..., 0].mean() + 20, "frame 2 should be blue"
    cols_a = np.where((a.max(axis=2) - a.min(axis=2)).max(axis=0) > 60)[0]
    cols_b = np.where((b.max(axis=2) - b.min(axis=2)).max(axis=0) > 60)[0]
    assert cols_b.mean() > cols_a.mean() + 2, "the mesh should move right between frames"


def test_motion_blur_comes_from_the_velocity_attribute(tmp_path):
    """The wall moves 0.6 m a frame; with motion blur its edges smear, and only the velocity attribute can
    cause that (the object does not move and the mesh is the same at every subframe)."""
    test_saved_blend_renders_captured_frames_in_a_fresh_process(tmp_path)
    run_blender_script(f"""
        import bpy, addon_utils
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.wm.open_mainfile(filepath={str(tmp_path / 'shot.blend')!r})
        scene = bpy.context.scene
        scene.cycles.samples = 16
        for blur in (False, True):
            scene.render.use_motion_blur = blur
            scene.render.motion_blur_shutter = 1.0
            scene.frame_set(1)
            scene.render.filepath = {str(tmp_path)!r} + ("/blur.png" if blur else "/sharp.png")
            bpy.ops.render.render(write_still=True)
        obj = next(o for o in scene.objects if o.deep4d.is_character)
        obj.data.attributes.remove(obj.data.attributes["velocity"])
        scene.render.filepath = {str(tmp_path / 'novel.png')!r}
        bpy.ops.render.render(write_still=True)   # motion blur on, velocity attribute gone
    """, tmp=tmp_path)
    sharp, blur, novel = (pngio.read_png(tmp_path / f"{n}.png")[..., :3].astype(float)
                          for n in ("sharp", "blur", "novel"))
    assert np.abs(blur - sharp).mean() > 3 * max(np.abs(novel - sharp).mean(), 0.5), \
        "motion blur did not come from the velocity attribute"
