"""Blender side of ``export``: a mesh whose vertices follow a point cache, written with Blender's own Alembic or
USD exporter (bpy only).

    .venv/bin/python blender_child/export_cache.py -- JOB_FOLDER
    blender -b --factory-startup --python blender_child/export_cache.py -- JOB_FOLDER

Run as a child process by ``deep4d_addon.export.cache`` (through ``deep4d_addon.core.blender.run_script``; the
engine never imports bpy), which lays out JOB_FOLDER:

* ``job.json``: {"format": "alembic" | "usd", "out" (the file to write: a temporary name beside the export),
  "name" (the object's), "fps", "start" (the scene frame of the first frame), "frames", "texture" (the first
  PNG of the texture sequence where the export will find it, or null), "texture_now" (the same PNG where it is
  while exporting)};
* ``mesh.npz``: ``faces`` (F, 3) int32 triangles, ``uv`` (F, 3, 2) float32 per corner;
* ``points.pc2``: the world vertices of every frame, float32 (a PC2 point cache, start 0, one sample a frame).

The mesh plays the cache through a Mesh Cache modifier (the vertices are those of the file, bit for bit) and
carries a ``velocity`` point attribute (the next frame's vertices minus this one's, times the frame rate; zero on
the last frame), set by a frame handler each frame the exporter steps to: Alembic writes it as the mesh's
``.velocities`` (motion blur in other tools), USD as ``velocities``.  The material shows the texture sequence
(an image sequence, frame ``start`` showing ``0001.png``); USD names its first PNG, relative to the file.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

PC2_HEADER = 32


def read_points(path: Path, frames: int) -> np.ndarray:
    raw = np.memmap(path, dtype=np.float32, mode="r", offset=PC2_HEADER)
    return raw.reshape(frames, -1, 3)


def build_mesh(bpy, name, verts0, faces, uv):
    mesh = bpy.data.meshes.new(name)
    V, F = len(verts0), len(faces)
    mesh.vertices.add(V)
    mesh.vertices.foreach_set("co", np.ascontiguousarray(verts0, np.float32).ravel())
    mesh.loops.add(3 * F)
    mesh.polygons.add(F)
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * F, 3, dtype=np.int32))
    mesh.loops.foreach_set("vertex_index", np.ascontiguousarray(faces, np.int32).ravel())
    layer = mesh.uv_layers.new(name="UVMap")
    layer.data.foreach_set("uv", np.ascontiguousarray(uv, np.float32).ravel())
    mesh.update(calc_edges=True)
    mesh.validate(verbose=False)
    mesh.shade_smooth()
    return mesh


def texture_material(bpy, name, job):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = nodes.get("Principled BSDF")
    img = bpy.data.images.load(job["texture_now"], check_existing=False)
    img.source = 'SEQUENCE'
    img.name = f"{name}_texture"
    node = nodes.new("ShaderNodeTexImage")
    node.image = img
    node.image_user.frame_start = int(job["start"])
    node.image_user.frame_duration = int(job["frames"])
    node.image_user.use_auto_refresh = True
    img.filepath = job["texture"]               # where the export finds it (the sequence is moved there)
    mat.node_tree.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def set_fps(scene, fps: float) -> None:
    whole = max(1, int(round(fps)))
    scene.render.fps = whole
    scene.render.fps_base = whole / fps


def export(job_dir: str) -> float:
    import bpy
    t0 = time.monotonic()
    job_dir = Path(job_dir)
    job = json.loads((job_dir / "job.json").read_text(encoding="utf-8"))
    frames, start, fps = int(job["frames"]), int(job["start"]), float(job["fps"])
    with np.load(job_dir / "mesh.npz", allow_pickle=False) as z:
        faces, uv = z["faces"], z["uv"]
    points = read_points(job_dir / "points.pc2", frames)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    set_fps(scene, fps)
    scene.frame_start, scene.frame_end = start, start + frames - 1
    name = job["name"]
    mesh = build_mesh(bpy, name, points[0], faces, uv)
    with_velocity = bool(job.get("velocities", True))
    if with_velocity:
        mesh.attributes.new("velocity", 'FLOAT_VECTOR', 'POINT')
    obj = bpy.data.objects.new(name, mesh)
    scene.collection.objects.link(obj)
    cache = obj.modifiers.new("Deep4D cache", 'MESH_CACHE')
    cache.cache_format = 'PC2'
    cache.filepath = str(job_dir / "points.pc2")
    cache.frame_start = start
    cache.deform_mode = 'OVERWRITE'
    if job.get("texture"):
        mesh.materials.append(texture_material(bpy, name, job))
    velocity = np.zeros(points.shape[1:], np.float32)
    failed = []

    def set_velocity(scene_, depsgraph=None):
        try:
            k = min(max(scene_.frame_current - start, 0), frames - 1)
            if k + 1 < frames:
                np.subtract(points[k + 1], points[k], out=velocity)
                np.multiply(velocity, np.float32(fps), out=velocity)
            else:
                velocity.fill(0.0)
            mesh.attributes["velocity"].data.foreach_set("vector", velocity.ravel())
            mesh.update()
        except Exception as e:              # a handler's error is only printed by Blender: fail the export
            failed.append(f"frame {scene_.frame_current}: {type(e).__name__}: {e}")

    if with_velocity:
        bpy.app.handlers.frame_change_pre.append(set_velocity)
    scene.frame_set(start)
    if job["format"] == "alembic":
        bpy.ops.wm.alembic_export(filepath=job["out"], start=start, end=start + frames - 1, as_background_job=False,
                                  selected=False, uvs=True, packuv=False, normals=True, orcos=False,
                                  face_sets=False, export_custom_properties=False, evaluation_mode='RENDER')
    else:
        bpy.ops.wm.usd_export(filepath=job["out"], export_animation=True, export_materials=True,
                              export_textures_mode='KEEP', relative_paths=True, export_custom_properties=False,
                              evaluation_mode='RENDER')
    if with_velocity:
        bpy.app.handlers.frame_change_pre.remove(set_velocity)
    if failed:
        raise SystemExit(f"the velocities could not be set ({failed[0]})")
    if not Path(job["out"]).is_file():
        raise SystemExit(f"{job['out']}: Blender's {job['format']} exporter wrote nothing")
    return time.monotonic() - t0


if __name__ == "__main__":
    ARGS = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    if len(ARGS) != 1:
        sys.exit(__doc__.split("\n\n")[1])
    seconds = export(ARGS[0])
    print(f"EXPORTED in {seconds:.2f} s")
