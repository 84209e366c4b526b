"""Blender glue: a mesh-sequence object in the scene (Alembic/USD import, Mesh Cache, shape keys, any
modifier stack) evaluated frame by frame into a capture sequence."""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from .deep4d_addon import capture as capfmt
from .deep4d_addon import importers
from .deep4d_addon.errors import Deep4DError


def _triangles(mesh):
    """Vertex indices (F, 3) and corner UVs (F, 3, 2) or None of the evaluated mesh's triangulation."""
    mesh.calc_loop_triangles()
    n = len(mesh.loop_triangles)
    if n == 0:
        raise Deep4DError(f"{mesh.name}: no faces")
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
        if mat is None or not mat.use_nodes:
            continue
        for node in mat.node_tree.nodes:
            if node.type == 'TEX_IMAGE' and node.image is not None and node.image.source == 'SEQUENCE':
                return os.path.dirname(bpy.path.abspath(node.image.filepath))
    return None


def capture_from_object(context, obj, capture_dir: str, *, frame_start: int, frame_end: int, name=None,
                        texture_dir=None, skeleton=None, append=False, landmarks=importers.DEFAULT_LANDMARKS):
    """Write frames ``frame_start..frame_end`` of ``obj`` (world space) as a capture sequence."""
    if obj is None or obj.type != 'MESH':
        raise Deep4DError("the active object is not a mesh")
    if frame_end < frame_start:
        raise Deep4DError(f"frame range {frame_start}..{frame_end} is empty")
    scene = context.scene
    n = frame_end - frame_start + 1
    name = capfmt.check_sequence_name(name or importers._default_name(Path(obj.name)))
    texture_dir = texture_dir or _image_sequence_dir(obj)
    textures = None
    if texture_dir:
        images = importers.list_files(Path(texture_dir), importers.IMAGE_EXTENSIONS) \
            if os.path.isdir(texture_dir) else []
        if len(images) < n:
            raise Deep4DError(f"{texture_dir}: {len(images)} texture images for {n} frames")
        textures = images[:n]
    track = importers.read_skeleton_file(skeleton, up_axis="Z") if skeleton else None
    if track is not None and track.frames != n:
        raise Deep4DError(f"{os.path.basename(skeleton)}: {track.frames} skeleton frames for {n} scene frames")

    depsgraph = context.evaluated_depsgraph_get()
    old_frame = scene.frame_current
    try:
        scene.frame_set(frame_start)
        ev = obj.evaluated_get(depsgraph)
        mesh = ev.to_mesh()
        faces, uv = _triangles(mesh)
        v0 = _world_vertices(ev, mesh)
        ev.to_mesh_clear()
        if textures is not None and uv is None:
            raise Deep4DError(f"{obj.name}: textures given but the mesh has no UV map")
        tex_size = importers.imageio.image_size(textures[0]) if textures else (0, 0)
        if track is None:
            lm = importers.select_landmarks(v0, landmarks)
            joint_names, parents = importers.landmark_names(lm), [-1] * len(lm)
        else:
            lm, joint_names, parents = None, track.names, track.parents
        extra = {"source": {"importer": "blender-object", "object": obj.name}}
        if lm is not None:
            extra["landmarks"] = [int(i) for i in lm]
        if textures is None:
            extra["appearance"] = False
        wm = context.window_manager
        wm.progress_begin(0, n)
        with capfmt.CaptureWriter(capture_dir, fps=scene.render.fps / scene.render.fps_base, joints=joint_names,
                                  parents=parents, faces=faces,
                                  uv=uv if uv is not None else np.zeros((len(faces), 3, 2), np.float32),
                                  texture_size=tex_size, append=append, extra=extra) as writer:
            seq = writer.add_sequence(name, n, with_rotations=track is not None and track.rotations is not None)
            for t in range(n):
                scene.frame_set(frame_start + t)
                ev = obj.evaluated_get(depsgraph)
                mesh = ev.to_mesh()
                try:
                    f_t, uv_t = _triangles(mesh)
                    where = f"{obj.name} frame {frame_start + t}"
                    if f_t.shape != faces.shape or not np.array_equal(f_t, faces):
                        raise Deep4DError(f"{where}: topology differs from frame {frame_start} "
                                          f"({len(f_t)} vs {len(faces)} triangles)")
                    if (uv_t is None) != (uv is None) or (uv is not None and not np.allclose(uv_t, uv, atol=1e-5)):
                        raise Deep4DError(f"{where}: UV layout differs from frame {frame_start}")
                    verts = _world_vertices(ev, mesh)
                finally:
                    ev.to_mesh_clear()
                pixels = None
                if textures is not None:
                    px, info = importers.imageio.read_image(textures[t])
                    pixels = importers.imageio.to_rgb8(px, info)
                    if (pixels.shape[1], pixels.shape[0]) != tuple(tex_size):
                        raise Deep4DError(f"{textures[t]}: texture is {pixels.shape[1]}x{pixels.shape[0]}, "
                                          f"the first is {tex_size[0]}x{tex_size[1]}")
                seq.write_frame(t, vertices=verts, joints=verts[lm] if track is None else track.positions[t],
                                rotations=None if track is None or track.rotations is None else track.rotations[t],
                                texture=pixels, source=where)
                wm.progress_update(t + 1)
    finally:
        context.window_manager.progress_end()
        scene.frame_set(old_frame)
    return {"capture": capture_dir, "sequence": name, "frames": n, "vertices": int(len(v0))}
