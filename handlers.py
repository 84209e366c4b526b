"""Persistent application handlers: every frame change writes each Deep4D character's frame.

What a frame shows is the engine's answer (:mod:`.deep4d_addon.playback.frames`): the character's frame source
(made from its settings by :mod:`.sources`: the decoded sequence, the captured frames, or a track a script
attached) says which frame the scene frame shows, its vertices and point velocity, the root transform and
the texture at the level of detail asked for.  This module only copies those arrays into Blender data:
the ``position`` and ``velocity`` attributes with ``foreach_set``, ``matrix_basis``, and the pixels of the
character's one reused Image.  Buffers are allocated once per character and reused.  The Image gets the
viewport level of detail while working and the render one while rendering (``render_init`` /
``render_complete``) and in background mode.

No exception escapes a handler, whatever the character's properties, files or data hold: a frame that fails
leaves the object's last mesh, ``Object.deep4d.status`` says why (a Deep4DError's message, or the type and
message of an unexpected error, whose traceback goes to the console) and the console gets the message once
per change.  After a failure the character's frame source is built again on the next frame, so what was put
right in the meantime (a capture folder back in place, a property repaired) plays again by itself.

The frame handler is told of changes (:mod:`.playstate`) instead of looking for them on every frame: the
characters of a scene are listed once (:func:`characters`) and listed again after a load, an undo or redo, a
scene or collection edit (depsgraph updates) or a character made; what each one plays is looked at again
when a property's ``update=`` or an operator marks it stale.  What tells nothing (files on disk, an ID
property a script replaced) is looked at once every ``playback.CHECK_EVERY`` seconds, or as soon as a read
fails.

A character whose data would not keep what the handler writes is not played, and its status says why
(:func:`.character.read_only_reason`): one linked from another .blend (library data is read-only) or whose
mesh is linked.  A library override of a character with a local mesh plays, from its library's bake, with
its own playback settings (they are overridable).
"""
from __future__ import annotations

import os
import time
import traceback

import bpy
from bpy.app.handlers import persistent
from mathutils import Matrix

from . import character, overlay, playstate, sources
from .deep4d_addon.playback import frames as playback
from .deep4d_addon.core.errors import Deep4DError
from .deep4d_addon.playback.decoders import MotionBuffers
from .deep4d_addon.playback.frames import pick_lod
from .deep4d_addon.playback.overlay import PlaybackStats

_rendering = False
_IDENTITY = Matrix.Identity(4)
paused = playstate.paused           # (public here too) no character is played inside this block


def is_live(obj) -> bool:
    """The character is driven live by an armature: it is written after the depsgraph evaluated the frame
    (``frame_change_post``), when the armature's pose for that frame is known."""
    s = obj.deep4d
    return s.playback == 'MOCAP' and s.mocap_live


class Player:
    """Per-object playback state: where its frames come from, and what was written into Blender last."""

    def __init__(self):
        self.sources = sources.ObjectSources()
        self.motion = None              # MotionBuffers: this frame's vertices and velocity
        self.shown = None               # (source, key, mesh pointer) of the vertices written last
        self.shown_texture = None       # (source, key, level of detail, image pointer) of the pixels written last
        self.printed = None             # the last message printed to the console for this character
        self.overlay = overlay.Overlay()    # the Error Overlay's state (while the character has it on)
        self.stats = PlaybackStats()        # the panel's statistics line: decode times, level of detail

    @property
    def source(self):
        """The frame source played last (None before the first frame)."""
        return self.sources.attached or self.sources.source

    def apply(self, scene, obj, depsgraph=None) -> None:
        source = self.sources.current(obj)
        evaluate = getattr(source, "evaluate", None)        # a live drive: the armature's pose at this frame
        if evaluate is not None:
            evaluate(scene, depsgraph)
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
            t0 = time.perf_counter()
            motion.load(source, frame, scene.render.fps / scene.render.fps_base)
            self.stats.shape_ms.add((time.perf_counter() - t0) * 1000.0)
            self.stats.vertices = V
            write_shape(mesh, motion)
            self.shown = shown
        obj.matrix_basis = Matrix(frame.matrix)     # a nested sequence would be read column by column
        s = obj.deep4d
        if s.error_overlay:                         # after the shape: its colours compare what is shown
            self.overlay.apply(obj, source, frame, self.motion, self.sources, self.stats)
        elif self.overlay.shown is not None:        # turned off: nothing of it is kept
            self.overlay.forget()
            self.stats.overlay_ms.clear()
        image = s.texture
        if image is not None and source.textures is not None:
            lod = pick_lod(source.lods, s.render_texture if final_render() else s.viewport_texture)
            shown = (source, frame.key, lod, image.as_pointer())
            if shown != self.shown_texture:
                self.shown_texture = None
                t0 = time.perf_counter()
                pixels = source.texture(frame.key, lod)
                self.stats.texture_ms.add((time.perf_counter() - t0) * 1000.0)
                self.stats.lod = lod
                write_pixels(image, pixels)
                self.shown_texture = shown
        else:
            self.stats.lod = None

    def after_error(self) -> None:
        """A frame failed: nothing written is trusted and the source is built again on the next frame."""
        self.shown = self.shown_texture = None
        if self.motion is not None:
            self.motion.forget()
        self.overlay.forget()
        self.sources.after_error()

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
_printed: set = set()               # messages printed by _print_once (outside any one character's status)


def clear_players() -> None:
    for p in _players.values():
        p.sources.close()
    _players.clear()
    sources.detach_all()
    _roster.clear()
    _printed.clear()                # a file opened afresh reports its messages again


def player_for(obj) -> Player:
    key = obj.session_uid
    p = _players.get(key)
    if p is None:
        p = _players[key] = Player()
    return p


def existing_player(obj):
    """The character's Player when it has played in this session (for the panel: no Player is made)."""
    return _players.get(obj.session_uid)


def failure_text(e: BaseException) -> str:
    """What the status says for an exception: a Deep4DError's (or an OSError's) own message; for any other
    type, its type and message as an unexpected error (its traceback goes to the console)."""
    if isinstance(e, (Deep4DError, OSError)):
        return str(e) or type(e).__name__
    text = str(e).splitlines()[0][:300] if str(e) else ""
    return f"unexpected {type(e).__name__}{': ' + text if text else ''} (see the console; please report it)"


def _report(obj, player: Player, message: str, error: BaseException | None = None) -> None:
    """Set the character's status to ``message`` ("" when it played) and print a new message once."""
    s = obj.deep4d
    if s.status != message:
        s.status = message
    if message and message != player.printed:
        _print(f"{obj.name}: {message}", error)
    player.printed = message or None


def refresh_object(scene, obj, depsgraph=None) -> None:
    """Write the current frame into one character now, recording success or the reason it failed.  Never
    raises.  ``depsgraph``: evaluated for this frame (a live drive reads its armature from it; None: the
    context's)."""
    try:
        s = obj.deep4d
        if not s.is_character or s.playback == 'NONE' or obj.type != 'MESH':
            return
        player = player_for(obj)
        reason = character.read_only_reason(obj)
        if reason:
            _report(obj, player, reason)
            return
        try:
            player.apply(scene, obj, depsgraph)
        except Exception as e:
            e = gone_instead(player.source, e)
            player.after_error()
            _report(obj, player, failure_text(e), e)
            return
        _report(obj, player, getattr(player.source, "note", ""))
    except Exception as e:              # even the status could not be written (a removed object, ...)
        _print_once(f"{getattr(obj, 'name_full', '?')}: {failure_text(e)}", e)


def gone_instead(source, error: BaseException) -> BaseException:
    """A read that failed (an OSError) where the source's files are gone: the source's own check says so
    (``capture folder not found: ...``, the message a person acts on); else the error itself."""
    check = getattr(source, "check", None)
    if isinstance(error, OSError) and check is not None:
        try:
            check()
        except Deep4DError as gone:
            return gone
        except Exception:
            pass
    return error


def _print(message: str, error: BaseException | None = None) -> None:
    """A message on the console, with the traceback of an error that is not one a person can act on."""
    print(f"Deep4D: {message}")
    if error is not None and not isinstance(error, (Deep4DError, OSError)):
        traceback.print_exception(error)


def _print_once(message: str, error: BaseException | None = None) -> None:
    if message not in _printed:
        _printed.add(message)
        _print(message, error)


def guarded(fn):
    """A handler that never raises: what escapes ``fn`` is printed once (traceback included), not raised
    into Blender."""
    def handler(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Exception as e:
            _print_once(f"{fn.__name__}: {failure_text(e)}", e)
    handler.__name__, handler.__qualname__, handler.__doc__ = fn.__name__, fn.__qualname__, fn.__doc__
    return persistent(handler)


_roster: dict = {}      # scene session_uid -> ((epoch, objects in the file), clock(), [character objects])


def characters(scene) -> list:
    """The scene's characters (mesh objects with ``deep4d.is_character``), listed again only when told
    (:func:`.playstate.mark_all_stale`), when the file's number of objects changed (a script linking,
    appending or overriding one outside the event loop, where no depsgraph update tells), or
    :data:`~.deep4d_addon.playback.frames.CHECK_EVERY` seconds after the last listing; not on every frame."""
    key = scene.session_uid
    entry = _roster.get(key)
    told = (playstate.epoch(), len(bpy.data.objects))
    now = playback.clock()
    if entry is None or entry[0] != told or not 0.0 <= now - entry[1] < playback.CHECK_EVERY:
        entry = _roster[key] = (told, now, [o for o in scene.objects if o.type == 'MESH' and o.deep4d.is_character])
    return entry[2]


def refresh_scene(scene, live=None, depsgraph=None) -> None:
    """Write every character's frame (``live`` True / False: only those driven live / the others)."""
    for obj in characters(scene):
        try:
            if live is not None and is_live(obj) != live:
                continue
        except ReferenceError:          # removed since it was listed: list them again next time
            playstate.mark_all_stale()
            continue
        refresh_object(scene, obj, depsgraph)


@guarded
def on_frame_change_pre(scene, depsgraph=None):
    if not playstate.is_paused():
        refresh_scene(scene, live=False)


@guarded
def on_frame_change_post(scene, depsgraph=None):
    """Characters driven live: the armatures are evaluated for the new frame now.  What is written here is
    evaluated in the frame change's second pass, so viewport and render (``-a`` too) show it."""
    if not playstate.is_paused():
        refresh_scene(scene, live=True, depsgraph=depsgraph)


@guarded
def on_depsgraph_update_post(scene, depsgraph=None):
    """A scene or collection edited (objects linked or removed, the frame range, the frame rate): every
    character is looked at again; a character tagged (its custom properties edited in the panel,
    ``update_tag``): that one.  A live drive's armature, its pose or action edited: forget its poses and show
    the edit.  (Frame changes send no depsgraph update: what the handler writes there tells nothing.)"""
    if playstate.is_paused() or depsgraph is None:
        return
    ids = None
    for u in depsgraph.updates:
        if isinstance(u.id, (bpy.types.Scene, bpy.types.Collection)):
            playstate.mark_all_stale()
        elif isinstance(u.id, bpy.types.Object):
            obj = u.id.original
            if obj.type == 'MESH' and obj.deep4d.is_character:
                playstate.mark_stale(obj)       # tagged: e.g. a custom property removed in its panel
    if not _players:
        return
    for obj in characters(scene):
        try:
            if not is_live(obj):
                continue
        except ReferenceError:
            playstate.mark_all_stale()
            continue
        player = existing_player(obj)
        source = player.source if player is not None else None
        if source is None or not hasattr(source, "watches"):
            continue
        if ids is None:
            ids = {u.id.original for u in depsgraph.updates if u.id is not None}
        try:
            edited = source.watches(ids)
        except Deep4DError:
            edited = True           # the armature is gone: the frame says so
        if edited:
            source.forget()
            refresh_object(scene, obj, depsgraph)


@guarded
def on_undo_redo(*_args):
    """An undo or redo gives back other data (the settings, the bakes, which objects there are): every
    character is looked at again, and the 3D views' Solid colour follows the Error Overlays brought back."""
    playstate.mark_all_stale()
    overlay.sync_shading()


@guarded
def on_render_init(scene, *_args):
    """Final renders get the render texture size: rewrite the characters' textures before Cycles syncs."""
    global _rendering
    _rendering = True
    refresh_scene(scene)            # a no-op where the Image already has that size (background mode)


@guarded
def on_render_end(scene, *_args):
    """Back to the viewport texture size once the render is done or cancelled."""
    global _rendering
    _rendering = False
    refresh_scene(scene)


@guarded
def on_load_post_migrate(*_args):
    """Bring characters saved by an older Deep4D up to the current character schema (before they play)."""
    for obj in bpy.data.objects:
        try:
            if obj.deep4d.is_character and character.migrate_character(obj):
                print(f"Deep4D: {obj.name}: brought up to character schema {obj['deep4d_schema']}")
        except Exception as e:
            _print_once(f"{obj.name_full}: not migrated: {failure_text(e)}", e)


@guarded
def on_load_post(*_args):
    clear_players()
    playstate.mark_all_stale()
    for scene in bpy.data.scenes:
        if any(o.deep4d.is_character for o in scene.objects):
            if scene.library is None:
                scene.render.use_lock_interface = True
            refresh_scene(scene)


@guarded
def on_save_pre(filepath=None, *_args):
    """Store capture and model paths relative to the .blend being saved, so the folder can move (and go to a farm)."""
    blend = filepath if isinstance(filepath, str) and filepath else bpy.data.filepath
    if not blend:
        return
    base = os.path.dirname(os.path.abspath(blend))
    for obj in bpy.data.objects:
        s = obj.deep4d
        if not s.is_character or character.library_of(obj) is not None:
            continue        # a linked character's paths are relative to its library and not saved here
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
    (bpy.app.handlers.frame_change_post, on_frame_change_post),
    (bpy.app.handlers.depsgraph_update_post, on_depsgraph_update_post),
    (bpy.app.handlers.load_post, on_load_post_migrate),     # before on_load_post plays the characters
    (bpy.app.handlers.load_post, on_load_post),
    (bpy.app.handlers.save_pre, on_save_pre),
    (bpy.app.handlers.render_init, on_render_init),
    (bpy.app.handlers.render_complete, on_render_end),
    (bpy.app.handlers.render_cancel, on_render_end),
    (bpy.app.handlers.undo_post, on_undo_redo),
    (bpy.app.handlers.redo_post, on_undo_redo),
)


playstate.set_refresher(refresh_object)


def register():
    playstate.set_refresher(refresh_object)
    for lst, fn in _handlers:
        if fn not in lst:
            lst.append(fn)


def unregister():
    for lst, fn in _handlers:
        while fn in lst:
            lst.remove(fn)
    playstate.set_refresher(None)
    clear_players()
