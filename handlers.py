"""Persistent application handlers: every frame change writes each Deep4D character's frame.

The handler asks one place, :meth:`Player.frame_source`, what the current frame shows (today: a captured
frame of a sequence; later a decoded latent from a model, a motion-graph track or mocap), then writes the
vertices with ``foreach_set`` and the texture into the character's one reused Image.  Buffers are allocated
once per character and reused.  Errors never escape a handler: the object keeps its last mesh and
``Object.deep4d.status`` says why.
"""
from __future__ import annotations

import os

import bpy
import numpy as np
from bpy.app.handlers import persistent

from .deep4d_addon import imageio
from .deep4d_addon.capture import Capture
from .deep4d_addon.errors import Deep4DError


class Player:
    """Per-object playback state: the open capture, reusable buffers, what was written last."""

    def __init__(self):
        self.capture = None
        self.capture_path = None
        self.vert_buf = None
        self.pix_buf = None
        self.last_key = None

    def open_capture(self, path: str) -> Capture:
        if self.capture is None or self.capture_path != path:
            self.capture = Capture.open(path)
            self.capture_path = path
            self.last_key = None
        return self.capture

    def frame_source(self, scene, obj):
        """(sequence, frame index) shown at the scene's current frame, held at the ends."""
        s = obj.deep4d
        seq = next((q for q in s.sequences if q.name == s.sequence), None)
        if seq is None:
            raise Deep4DError(f"sequence {s.sequence!r} is not one of this character's")
        k = scene.frame_current - s.frame_start
        return seq.name, int(min(max(k, 0), seq.frames - 1))

    def apply(self, scene, obj) -> None:
        from .character import resolve_path
        s = obj.deep4d
        path = resolve_path(s.capture_dir)
        if not os.path.isfile(os.path.join(path, "capture.json")):
            raise Deep4DError(f"capture folder not found: {path or '(none)'}")
        cap = self.open_capture(path)
        name, k = self.frame_source(scene, obj)
        key = (path, name, k, obj.data.as_pointer(), s.texture.as_pointer() if s.texture else 0)
        if key == self.last_key:
            return
        mesh = obj.data
        verts = cap.vertices(name)
        if verts.shape[1] != len(mesh.vertices):
            raise Deep4DError(f"{path}: {verts.shape[1]} vertices per frame, the object's mesh has "
                              f"{len(mesh.vertices)}")
        if self.vert_buf is None or self.vert_buf.size != verts.shape[1] * 3:
            self.vert_buf = np.empty(verts.shape[1] * 3, dtype=np.float32)
        self.vert_buf[:] = verts[k].reshape(-1)
        mesh.vertices.foreach_set("co", self.vert_buf)
        mesh.update()
        image = s.texture
        if image is not None and cap.has_textures:
            pixels = imageio.read_png(cap.texture_path(name, k))
            self.write_image(image, pixels)
        self.last_key = key

    def write_image(self, image, pixels: np.ndarray) -> None:
        """uint8 (H, W, 3), row 0 at the top, into a Blender Image (float RGBA, row 0 at the bottom)."""
        h, w = pixels.shape[:2]
        if tuple(image.size) != (w, h):
            image.scale(w, h)
        n = w * h * 4
        if self.pix_buf is None or self.pix_buf.size != n:
            self.pix_buf = np.ones(n, dtype=np.float32)
        view = self.pix_buf.reshape(h, w, 4)
        np.multiply(pixels[::-1, :, :3], np.float32(1.0 / 255.0), out=view[:, :, :3], casting="unsafe")
        image.pixels.foreach_set(self.pix_buf)
        image.update()


_players: dict[int, Player] = {}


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
def on_load_post(*_args):
    _players.clear()
    for scene in bpy.data.scenes:
        if any(o.deep4d.is_character for o in scene.objects):
            scene.render.use_lock_interface = True
            refresh_scene(scene)


@persistent
def on_save_pre(filepath=None, *_args):
    """Store capture paths relative to the .blend being saved, so the folder can move (and go to a farm)."""
    blend = filepath if isinstance(filepath, str) and filepath else bpy.data.filepath
    if not blend:
        return
    base = os.path.dirname(os.path.abspath(blend))
    for obj in bpy.data.objects:
        s = obj.deep4d
        if not s.is_character or not s.capture_dir or s.capture_dir.startswith("//"):
            continue
        try:
            rel = os.path.relpath(os.path.abspath(bpy.path.abspath(s.capture_dir)), base)
        except ValueError:  # another drive on Windows
            continue
        s.capture_dir = "//" + rel.replace(os.sep, "/")


_handlers = (
    (bpy.app.handlers.frame_change_pre, on_frame_change_pre),
    (bpy.app.handlers.load_post, on_load_post),
    (bpy.app.handlers.save_pre, on_save_pre),
)


def register():
    for lst, fn in _handlers:
        if fn not in lst:
            lst.append(fn)


def unregister():
    for lst, fn in _handlers:
        while fn in lst:
            lst.remove(fn)
    _players.clear()
