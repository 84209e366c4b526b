"""Blender glue: a mesh-sequence object in the scene (Alembic/USD import, Mesh Cache, shape keys, any
modifier stack) evaluated frame by frame into a capture sequence."""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from .deep4d_addon.io import importers
from .deep4d_addon.core.errors import Deep4DError


def _triangles(mesh, where: str):
    """Vertex indices (F, 3) and corner UVs (F, 3, 2) or None of the evaluated mesh's triangulation."""
    mesh.calc_loop_triangles()
    n = len(mesh.loop_triangles)
    if n == 0:
        raise Deep4DError(f"{where}: no faces")
    verts = np.empty(n * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("vertices", verts)
    loops = np.empty(n * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("loops", loops)
    uv = None
    layer = mesh.uv_layers.active
    if layer is not None:
        all_uv = np.empty(len(mesh.loops) * 2, dtype=np.float32)
        layer.data.foreach_get("uv", all_uv)
        uv = all_uv.reshape(-1, 2)[loops].reshape(n, 3, 2)
    return verts.reshape(n, 3), uv


def _world_vertices(obj, mesh) -> np.ndarray:
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    m = np.array(obj.matrix_world, dtype=np.float64)
    return co @ m[:3, :3].T + m[:3, 3]


def _image_sequence_dir(obj) -> str | None:
    """Folder of an image-sequence texture used by the object's material, if there is one."""
    for slot in obj.material_slots:
        mat = slot.material
        if mat is None or mat.node_tree is None:    # (Material.use_nodes goes away in Blender 6)
            continue
        for node in mat.node_tree.nodes:
            if node.type == 'TEX_IMAGE' and node.image is not None and node.image.source == 'SEQUENCE':
                return os.path.dirname(bpy.path.abspath(node.image.filepath))
    return None


def _cache_files(obj) -> list[str]:
    """Files the object's modifiers stream its frames from (Alembic/USD caches, Mesh Cache files)."""
    files = []
    for mod in obj.modifiers:
        if mod.type == 'MESH_SEQUENCE_CACHE' and mod.cache_file is not None and mod.cache_file.filepath:
            files.append(bpy.path.abspath(mod.cache_file.filepath))
        elif mod.type == 'MESH_CACHE' and mod.filepath:
            files.append(bpy.path.abspath(mod.filepath))
    return files


def capture_from_object(context, obj, capture_dir: str, *, frame_start: int, frame_end: int, name=None,
                        texture_dir=None, skeleton=None, append=False, landmarks=importers.DEFAULT_LANDMARKS):
    """Write frames ``frame_start..frame_end`` of ``obj`` (world space) as a capture sequence.

    This only evaluates the object: the frames go to :func:`importers.write_mesh_sequence`, which checks
    them and writes the capture.  The scene's frame rate times the frames (a skeleton file's does not),
    except on append, where the capture keeps its own.
    """
    if obj is None or obj.type != 'MESH':
        raise Deep4DError("the active object is not a mesh")
    if frame_end < frame_start:
        raise Deep4DError(f"frame range {frame_start}..{frame_end} is empty")
    scene = context.scene
    n = frame_end - frame_start + 1
    name = name or importers._default_name(Path(obj.name))
    texture_dir = texture_dir or _image_sequence_dir(obj)
    textures = None
    if texture_dir:
        images = importers.list_files(Path(texture_dir), importers.IMAGE_EXTENSIONS) \
            if os.path.isdir(texture_dir) else []
        if len(images) < n:
            raise Deep4DError(f"{texture_dir}: {len(images)} texture images for {n} frames")
        textures = images[:n]
    track = importers.read_skeleton_file(skeleton, up_axis="Z") if skeleton else None
    if track is not None:
        track.fps = None

    def frames():
        depsgraph = context.evaluated_depsgraph_get()
        for t in range(n):
            scene.frame_set(frame_start + t)
            where = f"{obj.name} frame {frame_start + t}"
            ev = obj.evaluated_get(depsgraph)
            mesh = ev.to_mesh()
            try:
                faces, uv = _triangles(mesh, where)
                verts = _world_vertices(ev, mesh)
            finally:
                ev.to_mesh_clear()
            yield importers.MeshFrame(verts, faces, uv, where=where, label=f"frame {frame_start + t}",
                                      texture=textures[t] if textures is not None else None)

    wm = context.window_manager
    old_frame = scene.frame_current
    wm.progress_begin(0, n)
    try:
        return importers.write_mesh_sequence(
            capture_dir, frames(), count=n, name=name, source=obj.name, skeleton=track, append=append,
            default_fps=scene.render.fps / scene.render.fps_base, landmarks=landmarks,
            extra={"source": {"importer": "blender-object", "object": obj.name}},
            inputs=[texture_dir, skeleton, *_cache_files(obj)],
            progress=lambda _stage, done, _total: wm.progress_update(done))
    finally:
        wm.progress_end()
        scene.frame_set(old_frame)
