"""File > Export > Deep4D Performance (.abc/.usd): the active character's performance over the scene's frame
range, as the viewer sees it, through Blender's own Alembic or USD exporter.

Whatever the character plays (a captured sequence, a motion-graph performance, a mocap drive baked or live),
the frame handler shows it: the operator steps the scene's frames (``scene.frame_set``), reads the evaluated
mesh's vertices (world space) and the texture image's pixels, then the engine's
:func:`~deep4d_addon.export.cache.write_export` writes them with Blender in a child process, on a worker
thread.  Progress in the status bar and the header; *Esc* cancels at any point (the child is stopped,
nothing is left, the scene frame is restored).  Outputs are checked before the first frame is stepped.
"""
from __future__ import annotations

import os
import threading

import bpy
import numpy as np

from .. import character
from ..deep4d_addon.core.cancel import Cancelled
from ..deep4d_addon.core.errors import Deep4DError
from ..deep4d_addon.export import cache
from ..deep4d_addon.io.textures import to_rgb8
from .common import active_character, fail

LABEL = "Deep4D Performance (.abc/.usd)"


def _topology(mesh):
    """(faces (F, 3), uv (F, 3, 2)) of a triangle mesh (a Deep4D character's is)."""
    F = len(mesh.polygons)
    totals = np.empty(F, np.int32)
    mesh.polygons.foreach_get("loop_total", totals)
    if F == 0 or (totals != 3).any():
        raise Deep4DError(f"{mesh.name}: the mesh is not all triangles; only a Deep4D character's mesh exports")
    loops = np.empty(3 * F, np.int32)
    mesh.loops.foreach_get("vertex_index", loops)
    uv = np.zeros(6 * F, np.float32)
    if mesh.uv_layers.active is not None:
        mesh.uv_layers.active.data.foreach_get("uv", uv)
    return loops.reshape(F, 3), uv.reshape(F, 3, 2)


def _blender_binary():
    """The running Blender (a real one); None where this is the bpy module (the engine then uses it)."""
    path = bpy.app.binary_path
    return path if path and os.path.isfile(path) and "python" not in os.path.basename(path).lower() else None


class ExportJob:
    """The frames of one export, one :meth:`step` a frame, then :meth:`start_write` on a worker thread."""

    def __init__(self, context, obj, filepath: str, *, texture: bool, overwrite: bool):
        scene = context.scene
        self.scene, self.obj, self.out = scene, obj, filepath
        self.frame_was = scene.frame_current
        self.frames = list(range(scene.frame_start, scene.frame_end + 1))
        self.fps = scene.render.fps / scene.render.fps_base
        self.image = obj.deep4d.texture if texture else None
        s = obj.deep4d
        inputs = [character.resolve_path(p, obj) for p in (s.capture_dir, s.model_dir) if p]
        self.checked = cache.check_outputs(filepath, texture=self.image is not None, input_folders=inputs,
                                           overwrite=overwrite, overwrite_hint="tick Replace Existing")
        self.faces, self.uv = _topology(obj.data)
        self.vertices = np.empty((len(self.frames), len(obj.data.vertices), 3), np.float32)
        self.textures = [] if self.image is not None else None
        self.done = 0
        self.thread = self.result = self.error = None
        self.cancelled = False

    def step(self, context) -> bool:
        """Show the next frame and keep its vertices (and texture); False once every frame is kept."""
        if self.done >= len(self.frames):
            return False
        self.scene.frame_set(self.frames[self.done])
        ev = self.obj.evaluated_get(context.evaluated_depsgraph_get())
        mesh = ev.data
        co = np.empty(len(mesh.vertices) * 3, np.float32)
        mesh.vertices.foreach_get("co", co)
        m = np.array(ev.matrix_world, dtype=np.float64)
        np.copyto(self.vertices[self.done], co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3])   # a numpy array
        if self.image is not None:
            w, h = self.image.size
            px = np.empty(w * h * 4, np.float32)
            self.image.pixels.foreach_get(px)
            self.textures.append(to_rgb8(px.reshape(h, w, 4)))
        self.done += 1
        return True

    def restore(self) -> None:
        self.scene.frame_set(self.frame_was)

    def _check_cancel(self):
        if self.cancelled:
            raise Cancelled("export cancelled by request")

    def write(self) -> None:
        try:
            self.result = cache.write_export(
                self.vertices, self.faces, self.uv, self.out, fps=self.fps, start=self.frames[0],
                name=f"Deep4D_{self.obj.name}", textures=self.textures, blender_binary=_blender_binary(),
                checked=self.checked, cancel=self._check_cancel)
        except Exception as e:          # reported on the main thread, one line
            self.error = e

    def start_write(self) -> None:
        self.thread = threading.Thread(target=self.write, name="deep4d-export", daemon=True)
        self.thread.start()


class DEEP4D_OT_export_cache(bpy.types.Operator):
    """Export the active Deep4D character's performance over the scene's frame range as Alembic (with point
    velocities) or USD, its texture as an image sequence beside it"""
    bl_idname = "deep4d.export_cache"
    bl_label = "Export Performance"
    bl_options = {'REGISTER'}

    filepath: bpy.props.StringProperty(subtype='FILE_PATH', options={'SKIP_SAVE'})
    filter_glob: bpy.props.StringProperty(default="*.abc;*.usd;*.usdc;*.usda", options={'HIDDEN'})
    texture: bpy.props.BoolProperty(name="Texture", default=True,
                                    description="Also write the texture of every frame (OUT_texture/0001.png ...)")
    overwrite: bpy.props.BoolProperty(name="Replace Existing", default=False,
                                      description="Replace the file and its texture folder if an export wrote them")

    _job = None
    _timer = None

    @classmethod
    def poll(cls, context):
        return active_character(context) is not None

    def invoke(self, context, event):
        if not self.filepath:
            folder = os.path.dirname(bpy.data.filepath) if bpy.data.filepath else os.path.expanduser("~")
            self.filepath = os.path.join(folder, f"{bpy.path.clean_name(context.active_object.name)}.abc")
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def _start(self, context):
        obj = active_character(context)
        character.check_local(obj)
        return ExportJob(context, obj, bpy.path.abspath(self.filepath), texture=self.texture,
                         overwrite=self.overwrite)

    def execute(self, context):
        try:
            job = self._start(context)
        except Deep4DError as e:
            return fail(self, str(e))
        if bpy.app.background or context.window is None:        # no event loop: every step now
            try:
                while job.step(context):
                    pass
            finally:
                job.restore()
            job.write()
            return self._finish(job)
        self._job = job
        wm = context.window_manager
        wm.progress_begin(0, len(job.frames) + 1)
        self._timer = wm.event_timer_add(0.01, window=context.window)
        wm.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        job = self._job
        if event.type == 'ESC':
            job.cancelled = True
            if job.thread is None:
                job.restore()
                return self._end(context, {'CANCELLED'}, "Export cancelled; nothing was written")
        if event.type != 'TIMER':
            return {'RUNNING_MODAL'}
        try:
            if job.thread is None:
                if job.step(context):
                    context.window_manager.progress_update(job.done)
                    context.area and context.area.header_text_set(
                        f"Exporting frame {job.done}/{len(job.frames)} (Esc cancels)")
                    return {'RUNNING_MODAL'}
                job.restore()
                job.start_write()
            if job.thread.is_alive():
                return {'RUNNING_MODAL'}
        except Deep4DError as e:
            job.restore()
            return self._end(context, {'CANCELLED'}, str(e), error=True)
        status = self._finish(job)
        return self._end(context, status, None)

    def _finish(self, job):
        if isinstance(job.error, Cancelled) or job.cancelled:
            self.report({'WARNING'}, "Export cancelled; nothing was written")
            return {'CANCELLED'}
        if job.error is not None:
            return fail(self, str(job.error) if isinstance(job.error, Deep4DError) else
                        f"export failed: {type(job.error).__name__}: {job.error}")
        r = job.result
        tex = f", texture in {os.path.basename(r['texture'])}/" if r["texture"] else ""
        self.report({'INFO'}, f"Exported {r['frames']} frames to {r['export']}{tex} in {r['seconds']:.1f} s")
        return {'FINISHED'}

    def _end(self, context, status, message, error=False):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.area:
            context.area.header_text_set(None)
        if message:
            self.report({'ERROR'} if error else {'WARNING'}, message)
        self._job = None
        return status


def menu_export(self, context):
    self.layout.operator(DEEP4D_OT_export_cache.bl_idname, text=LABEL)


classes = (DEEP4D_OT_export_cache,)
