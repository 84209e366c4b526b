"""Blender side of the pictures of meshes: render coloured meshes and text, flat on, into PNGs (bpy only).

    .venv/bin/python blender_child/render_panels.py -- SCENE.npz OUT.png [SCENE2.npz OUT2.png ...]
    blender -b --factory-startup --python blender_child/render_panels.py -- SCENE.npz OUT.png

Run as a child process (``deep4d_addon.core.blender.run_script``; the engine never imports bpy) by the report
and the unseen-motion bench: the caller lays everything out in numpy,
already in the camera's frame (x right, y up, z towards the viewer, metres), and this script only draws it
with Workbench (studio light, vertex colours, white background, the Standard view transform so the colours
are those asked for) through an orthographic camera looking down -z.

``SCENE.npz``: ``image`` [width px, height px], ``view`` [centre x, centre y, width m] (the height follows
from the image's aspect); ``meshes`` (the count), and per mesh ``i``: ``v{i}`` (V, 3) vertices, ``f{i}``
(F, 3) triangles, ``c{i}`` (V, 3) sRGB colours in 0..1; ``texts``: JSON, a list of {"text", "x", "y",
"size" (em, metres), "align" ("LEFT" | "CENTER" | "RIGHT"), "colour" [r, g, b]}, ``x``/``y`` the baseline's
anchor.  Texts are drawn above every mesh.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np


def _mesh_object(bpy, name, verts, faces, colours):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(np.asarray(verts, dtype=np.float64).tolist(), [], np.asarray(faces, dtype=np.int64).tolist())
    mesh.shade_smooth()
    _paint(mesh, colours)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _paint(mesh, colours):
    attr = mesh.color_attributes.new("colour", 'BYTE_COLOR', 'POINT')
    rgba = np.ones((len(mesh.vertices), 4))
    rgba[:, :3] = np.clip(np.broadcast_to(np.asarray(colours, dtype=np.float64), (len(mesh.vertices), 3)), 0, 1)
    attr.data.foreach_set("color_srgb", rgba.ravel())
    mesh.color_attributes.active_color = attr


def _text_object(bpy, i, t, z):
    curve = bpy.data.curves.new(f"text{i}", 'FONT')
    curve.body = t["text"]
    curve.size = float(t["size"])
    curve.align_x = t.get("align", "LEFT")
    tmp = bpy.data.objects.new(f"text{i}", curve)
    bpy.context.scene.collection.objects.link(tmp)
    # Text as a mesh, so that it takes a vertex colour like everything else.
    mesh = bpy.data.meshes.new_from_object(tmp.evaluated_get(bpy.context.evaluated_depsgraph_get()))
    bpy.data.objects.remove(tmp)
    _paint(mesh, t.get("colour", (0.08, 0.08, 0.08)))
    obj = bpy.data.objects.new(f"text{i}", mesh)
    obj.location = (float(t["x"]), float(t["y"]), z)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def render(scene_npz: str, png: str) -> float:
    import bpy
    t0 = time.monotonic()
    data = np.load(scene_npz, allow_pickle=False)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = 'BLENDER_WORKBENCH'
    shading = scene.display.shading
    shading.light = 'STUDIO'
    shading.color_type = 'VERTEX'
    scene.display.render_aa = '8'
    scene.view_settings.view_transform = 'Standard'
    world = bpy.data.worlds.new("White")
    world.color = (1.0, 1.0, 1.0)
    scene.world = world
    width, height = (int(v) for v in data["image"])
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = 'PNG'
    scene.render.image_settings.color_mode = 'RGB'
    top = 0.0
    for i in range(int(data["meshes"])):
        v = data[f"v{i}"]
        _mesh_object(bpy, f"mesh{i}", v, data[f"f{i}"], data[f"c{i}"])
        top = max(top, float(v[:, 2].max()) if len(v) else 0.0)
    for i, t in enumerate(json.loads(str(data["texts"]))):
        _text_object(bpy, i, t, top + 1.0)
    cx, cy, view_w = (float(v) for v in data["view"])
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.data.type = 'ORTHO'
    cam.data.ortho_scale = max(view_w, view_w * height / width)      # the longer side
    cam.data.clip_start, cam.data.clip_end = 0.01, 1000.0
    cam.location = (cx, cy, top + 50.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.filepath = png
    bpy.ops.render.render(write_still=True)
    return time.monotonic() - t0


if __name__ == "__main__":
    ARGS = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    if not ARGS or len(ARGS) % 2:
        sys.exit(__doc__.split("\n\n")[1])
    for scene_npz, png in zip(ARGS[::2], ARGS[1::2]):
        seconds = render(scene_npz, png)
        print(f"RENDERED {png} in {seconds:.1f} s")
