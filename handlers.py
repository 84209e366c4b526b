"""Persistent application handlers: every frame change writes each Deep4D character's frame.

What a frame shows is the engine's answer (:mod:`.deep4d_addon.playback`): the character's frame source
(made from its settings by :mod:`.sources`: the decoded sequence, the captured frames, or a track a script
attached) says which frame the scene frame shows, its vertices and point velocity, the root transform and
the texture at the level of detail asked for.  This module only copies those arrays into Blender data:
the ``position`` and ``velocity`` attributes with ``foreach_set``, ``matrix_basis``, and the pixels of the
character's one reused Image.  Buffers are allocated once per character and reused.  The Image gets the
viewport level of detail while working and the render one while rendering (``render_init`` /
``render_complete``) and in background mode.  Errors never escape a handler: the object keeps its last mesh
and ``Object.deep4d.status`` says why.
"""
from __future__ import annotations

import os

import bpy
from bpy.app.handlers import persistent
from mathutils import Matrix

from . import sources
from .deep4d_addon.errors import Deep4DError
from .deep4d_addon.playback import MotionBuffers, pick_lod

_rendering = False
_IDENTITY = Matrix.Identity(4)


class Player:
    """Per-object playback state: where its frames come from, and what was written into Blender last."""

    def __init__(self):
        self.sources = sources.ObjectSources()
        self.motion = None              # MotionBuffers: this frame's vertices and velocity
        self.shown = None               # (source, key, mesh pointer) of the vertices written last
        self.shown_texture = None       # (source, key, level of detail, image pointer) of the pixels written last

    @property
    def source(self):
        """The frame source played last (None before the first frame)."""
        return self.sources.attached or self.sources.source

    def apply(self, scene, obj) -> None:
        source = self.sources.current(obj)
        mesh = obj.data
        V = len(mesh.vertices)
        if source.num_vertices != V:
            raise Deep4DError(f"{source.name}: {source.num_vertices:,} vertices per frame, the object's mesh "
                              f"has {V:,}")
        frame = source.at(scene.frame_current, scene.frame_subframe, playing=animation_playing())
        shown = (source, frame.key, mesh.as_pointer())
        if shown != self.shown:
            motion = self.motion
            if motion is None or motion.num_vertices != V:
                motion = self.motion = MotionBuffers(V)
            self.shown = None
            motion.load(source, frame, scene.render.fps / scene.render.fps_base)
            write_shape(mesh, motion)
            self.shown = shown
        obj.matrix_basis = Matrix(frame.matrix)     # a nested sequence would be read column by column
        image = obj.deep4d.texture
        if image is not None and source.textures is not None:
            s = obj.deep4d
            lod = pick_lod(source.lods, s.render_texture if final_render() else s.viewport_texture)
            shown = (source, frame.key, lod, image.as_pointer())
            if shown != self.shown_texture:
                self.shown_texture = None
                write_pixels(image, source.texture(frame.key, lod))
                self.shown_texture = shown

    def close_textures(self) -> None:
        """Stop decoding ahead and drop decoded textures (the next frame decodes its texture again)."""
        self.sources.close()
        self.shown_texture = None


def write_shape(mesh, motion: MotionBuffers) -> None:
    """Vertices and the point velocity (Cycles motion blur: object space, metres per second) into a mesh."""
    # The position attribute takes the flat float32 buffer in one copy (``vertices.foreach_set("co")`` goes
    # vertex by vertex: 1 ms at 3,731 vertices); ``transform`` by the identity then tags the positions as
    # changed, so the mesh's bounds and normals are computed again (``update`` alone leaves the bounds).
    mesh.attributes["position"].data.foreach_set("vector", motion.co_flat)
    velocity = mesh.attributes.get("velocity")
    if velocity is None or velocity.domain != 'POINT' or velocity.data_type != 'FLOAT_VECTOR':
        if velocity is not None:
            mesh.attributes.remove(velocity)
        velocity = mesh.attributes.new("velocity", 'FLOAT_VECTOR', 'POINT')
    velocity.data.foreach_set("vector", motion.velocity_flat)
    mesh.transform(_IDENTITY)
    mesh.update()


def write_pixels(image, pixels) -> None:
    """float32 (h, w, 4), rows bottom-up, into a Blender Image (resized to match when it differs)."""
    h, w = pixels.shape[:2]
    if tuple(image.size) != (w, h):
        image.scale(w, h)
    image.pixels.foreach_set(pixels.reshape(-1))
    image.update()


def final_render() -> bool:
    """True while rendering, and always in background mode (farm renders and scripts get the full texture)."""
    return _rendering or bpy.app.background


def animation_playing() -> bool:
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return False
    return any(w.screen is not None and w.screen.is_animation_playing for w in wm.windows)


_players: dict[int, Player] = {}


def clear_players() -> None:
    for p in _players.values():
        p.sources.close()
    _players.clear()


def player_for(obj) -> Player:
    key = obj.session_uid
    p = _players.get(key)
    if p is None:
        p = _players[key] = Player()
    return p


def refresh_object(scene, obj) -> None:
    """Write the current frame into one character now, recording success or the reason it failed."""
    s = obj.deep4d
    if not s.is_character or s.playback == 'NONE' or obj.type != 'MESH':
        return
    try:
        player_for(obj).apply(scene, obj)
    except (Deep4DError, OSError, ValueError) as e:
        msg = str(e)
        if s.status != msg:
            s.status = msg
            print(f"Deep4D: {obj.name}: {msg}")
        return
    if s.status:
        s.status = ""


def refresh_scene(scene) -> None:
    for obj in scene.objects:
        if obj.type == 'MESH' and obj.deep4d.is_character:
            refresh_object(scene, obj)


@persistent
def on_frame_change_pre(scene, depsgraph=None):
    refresh_scene(scene)


@persistent
def on_render_init(scene, *_args):
    """Final renders get the render texture size: rewrite the characters' textures before Cycles syncs."""
    global _rendering
    _rendering = True
    refresh_scene(scene)            # a no-op where the Image already has that size (background mode)


@persistent
def on_render_end(scene, *_args):
    """Back to the viewport texture size once the render is done or cancelled."""
    global _rendering
    _rendering = False
    refresh_scene(scene)


@persistent
def on_load_post_migrate(*_args):
    """Bring characters saved by an older Deep4D up to the current character schema (before they play)."""
    from .character import migrate_character
    for obj in bpy.data.objects:
        if obj.deep4d.is_character and migrate_character(obj):
            print(f"Deep4D: {obj.name}: brought up to character schema {obj['deep4d_schema']}")


@persistent
def on_load_post(*_args):
    clear_players()
    for scene in bpy.data.scenes:
        if any(o.deep4d.is_character for o in scene.objects):
            scene.render.use_lock_interface = True
            refresh_scene(scene)


@persistent
def on_save_pre(filepath=None, *_args):
    """Store capture and model paths relative to the .blend being saved, so the folder can move (and go to a farm)."""
    blend = filepath if isinstance(filepath, str) and filepath else bpy.data.filepath
    if not blend:
        return
    base = os.path.dirname(os.path.abspath(blend))
    for obj in bpy.data.objects:
        s = obj.deep4d
        if not s.is_character:
            continue
        for prop in ("capture_dir", "model_dir"):
            value = getattr(s, prop)
            if not value or value.startswith("//"):
                continue
            try:
                rel = os.path.relpath(os.path.abspath(bpy.path.abspath(value)), base)
            except ValueError:  # another drive on Windows
                continue
            setattr(s, prop, "//" + rel.replace(os.sep, "/"))


_handlers = (
    (bpy.app.handlers.frame_change_pre, on_frame_change_pre),
    (bpy.app.handlers.load_post, on_load_post_migrate),     # before on_load_post plays the characters
    (bpy.app.handlers.load_post, on_load_post),
    (bpy.app.handlers.save_pre, on_save_pre),
    (bpy.app.handlers.render_init, on_render_init),
    (bpy.app.handlers.render_complete, on_render_end),
    (bpy.app.handlers.render_cancel, on_render_end),
)


def register():
    for lst, fn in _handlers:
        if fn not in lst:
            lst.append(fn)


def unregister():
    for lst, fn in _handlers:
        while fn in lst:
            lst.remove(fn)
    clear_players()
