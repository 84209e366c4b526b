"""Persistent application handlers: every frame change writes each Deep4D character's frame.

The handler asks one place, :meth:`Player.frame_source`, what the current frame shows (today: a captured
frame of a sequence; later a decoded latent from a model, a motion-graph track or mocap), then writes the
vertices with ``foreach_set`` and the texture into the character's one reused Image.  Buffers are allocated
once per character and reused.  Textures (decoded by the appearance model, or read from the capture) pass
through a bounded cache; while the timeline plays forward a worker thread decodes the next frames into it
(plain arrays only: Blender data is touched on the main thread alone).  The Image gets the viewport level of
detail while working and the render one while rendering (``render_init`` / ``render_complete``) and in
background mode.  Errors never escape a handler: the object keeps its last mesh and
``Object.deep4d.status`` says why.
"""
from __future__ import annotations

import os

import bpy
import numpy as np
from bpy.app.handlers import persistent
from mathutils import Matrix, Quaternion

from .deep4d_addon import imageio
from .deep4d_addon.capture import Capture
from .deep4d_addon.errors import Deep4DError


class Player:
    """Per-object playback state: open capture and model, baked latents as arrays, reusable buffers."""

    def __init__(self):
        self.capture = None
        self.capture_path = None
        self.model = None
        self.decoder = None
        self.model_path = None
        self.baked = None
        self.baked_key = None
        self.vert_buf = None
        self.last_key = None
        self.next_key = None            # the frame whose shape the look-ahead buffer holds
        self.last_texture_key = None    # what the Image holds now
        self.last_texture_frame = None  # the (source, sequence, frame) shown last, to see playback go forward
        self.tex_decoder = self.tex_worker_decoder = self.tex_decoder_path = None
        self.tex_cache = self.tex_cache_source = None
        self.tex_source = None          # (source key, decode, decode ahead, frames per sequence), reused per frame

    # -- sources -----------------------------------------------------------------------------------
    def open_capture(self, path: str) -> Capture:
        if self.capture is None or self.capture_path != path:
            if not os.path.isfile(os.path.join(path, "capture.json")):
                raise Deep4DError(f"capture folder not found: {path or '(none)'}")
            self.capture = Capture.open(path)
            self.capture_path = path
            self.last_key = self.last_texture_key = None
        return self.capture

    def open_decoder(self, path: str):
        if self.decoder is None or self.model_path != path:
            from .deep4d_addon import decoding, modelfile
            if not os.path.isfile(os.path.join(path, "model.json")):
                raise Deep4DError(f"model folder not found: {path or '(none)'}")
            self.model = modelfile.ModelFolder.open(path)
            self.decoder = decoding.ShapeDecoder(self.model)
            self.model_path = path
            self.last_key = None
        return self.decoder

    def baked_latents(self, obj):
        """{sequence: (mu (T, D), root_position (T, 3), root_rotation (T, 4))} from the object's properties."""
        key = (obj.session_uid, obj.deep4d.bake_version)
        if self.baked is None or self.baked_key != key:
            self.baked = read_baked(obj)
            self.baked_key = key
            self.last_key = None
        return self.baked

    def frame_source(self, scene, obj):
        """(sequence, frame index) shown at the scene's current frame, held at the ends.

        This is the one place that says what a frame shows; motion-graph and mocap tracks will answer here.
        """
        s = obj.deep4d
        seq = next((q for q in s.sequences if q.name == s.sequence), None)
        if seq is None:
            raise Deep4DError(f"sequence {s.sequence!r} is not one of this character's")
        k = scene.frame_current - s.frame_start
        return seq.name, int(min(max(k, 0), seq.frames - 1))

    # -- writing -----------------------------------------------------------------------------------
    def _vertex_buffers(self, n: int):
        """Reused (n, 3) float32 buffers: this frame's vertices, the next frame's, and the velocity."""
        if self.vert_buf is None or self.vert_buf.shape != (3, n, 3):
            self.vert_buf = np.empty((3, n, 3), dtype=np.float32)
            self.next_key = None
        return self.vert_buf[0], self.vert_buf[1], self.vert_buf[2]

    def apply(self, scene, obj) -> None:
        from .character import resolve_path
        s = obj.deep4d
        name, k = self.frame_source(scene, obj)
        mesh = obj.data
        V = len(mesh.vertices)
        if s.playback == 'MODEL':
            decoder = self.open_decoder(resolve_path(s.model_dir))
            baked = self.baked_latents(obj)
            if name not in baked:
                raise Deep4DError(f"no baked latents for sequence {name!r}; load the model again")
            mu, root_pos, root_rot = baked[name]
            if decoder.num_vertices != V:
                raise Deep4DError(f"the model decodes {decoder.num_vertices} vertices, the object's mesh has {V}")
            frames = len(mu)
            source = ('MODEL', self.model_path, self.baked_key)

            def shape(i, out):
                decoder.decode(mu[i], out=out)
        else:
            cap = self.open_capture(resolve_path(s.capture_dir))
            verts = cap.vertices(name)
            if verts.shape[1] != V:
                raise Deep4DError(f"{self.capture_path}: {verts.shape[1]} vertices per frame, the object's mesh "
                                  f"has {V}")
            frames = len(verts)
            source = ('CAPTURE', self.capture_path)

            def shape(i, out):
                out[:] = verts[i]
        key = (source, name, k, mesh.as_pointer())
        if key != self.last_key:
            cur, nxt, vel = self._vertex_buffers(V)
            if self.next_key == key:
                cur[:] = nxt            # playing forward: last frame's look-ahead is this frame
            else:
                shape(k, cur)
            mesh.vertices.foreach_set("co", cur.reshape(-1))
            # Cycles motion blur: a point velocity (object space, metres per second) from the next frame's shape.
            if k + 1 < frames:
                shape(k + 1, nxt)
                np.subtract(nxt, cur, out=vel)
                vel *= np.float32(scene.render.fps / scene.render.fps_base)
                self.next_key = (source, name, k + 1, mesh.as_pointer())
            else:
                vel[:] = 0.0
                self.next_key = None
            velocity = mesh.attributes.get("velocity")
            if velocity is None or velocity.domain != 'POINT' or velocity.data_type != 'FLOAT_VECTOR':
                if velocity is not None:
                    mesh.attributes.remove(velocity)
                velocity = mesh.attributes.new("velocity", 'FLOAT_VECTOR', 'POINT')
            velocity.data.foreach_set("vector", vel.reshape(-1))
            mesh.update()
            self.last_key = key
        if s.playback == 'MODEL':
            # The root between frames too, so Cycles blurs the character's travel (subframes while rendering).
            t = min(max(scene.frame_current_final - s.frame_start, 0.0), frames - 1.0)
            i0 = int(np.floor(t))
            i1 = min(i0 + 1, frames - 1)
            f = float(t - i0)
            obj.matrix_basis = root_matrix(root_pos[i0] * (1 - f) + root_pos[i1] * f,
                                           slerp_wxyz(root_rot[i0], root_rot[i1], f))
        else:
            obj.matrix_basis = IDENTITY
        self.apply_texture(obj, name, k)

    # -- textures ----------------------------------------------------------------------------------
    def texture_source(self, obj):
        """What the character's texture comes from now: (source key, decode, worker decode, frame count) or None.

        ``decode(name, i)`` returns a new float32 (s, s, 4) array, rows bottom-up (``Image.pixels`` order).
        With a model that has an appearance part, MODEL playback decodes the baked latent at the level of
        detail chosen by :func:`texture_lod`; otherwise the captured PNGs are read, when the capture is here.
        """
        from .character import resolve_path
        s = obj.deep4d
        if s.playback == 'MODEL' and self.model is not None and self.model.has_appearance:
            if self.tex_decoder is None or self.tex_decoder_path != self.model_path:
                from .deep4d_addon import decoding
                self.close_textures()
                self.tex_decoder = decoding.AppearanceDecoder(self.model)
                self.tex_worker_decoder = decoding.AppearanceDecoder(self.model, threads=WORKER_THREADS)
                self.tex_decoder_path = self.model_path
            lod = texture_lod(self.tex_decoder.lods, s)
            source = ('MODEL', self.model_path, self.baked_key, lod)
            if self.tex_source is not None and self.tex_source[0] == source:
                return self.tex_source          # the same closures as last frame
            baked = self.baked
            main, worker = self.tex_decoder, self.tex_worker_decoder

            def decode(name, i, dec=main):
                out = np.empty((lod, lod, 4), dtype=np.float32)
                return dec.decode(baked[name][0][i], lod=lod, out=out)

            def decode_ahead(name, i):
                return decode(name, i, worker)
            frames = {n: len(b[0]) for n, b in baked.items()}
            self.tex_source = (source, decode, decode_ahead, frames)
            return self.tex_source
        try:
            cap = self.open_capture(resolve_path(s.capture_dir))
        except Deep4DError:
            if s.playback == 'MODEL':
                return None     # a model without appearance plays without its capture; the texture stays
            raise
        if not cap.has_textures:
            return None
        source = ('CAPTURE', self.capture_path)
        if self.tex_source is not None and self.tex_source[0] == source:
            return self.tex_source

        def read(name, i):
            from .deep4d_addon.appearance import to_blender_pixels
            return to_blender_pixels(imageio.read_png(cap.texture_path(name, i)))
        frames = {q.name: q.frames for q in cap.sequences}
        self.tex_source = (source, read, read, frames)
        return self.tex_source

    def texture_cache(self, source, decode, decode_ahead):
        """The bounded cache of decoded textures for this source (a new one when the source changes)."""
        from .deep4d_addon.framecache import FrameCache
        if self.tex_cache is None or self.tex_cache_source != source:
            if self.tex_cache is not None:
                self.tex_cache.close()
            self.tex_cache = FrameCache(lambda key: decode(*key), worker_decode=lambda key: decode_ahead(*key),
                                        max_bytes=TEXTURE_CACHE_BYTES)
            self.tex_cache_source = source
        return self.tex_cache

    def apply_texture(self, obj, name: str, k: int) -> None:
        """Write frame k's texture into the character's one Image (decoded ahead while playing forward)."""
        image = obj.deep4d.texture
        if image is None:
            return
        found = self.texture_source(obj)
        if found is None:
            return
        source, decode, decode_ahead, frames = found
        cache = self.texture_cache(source, decode, decode_ahead)
        last, self.last_texture_frame = self.last_texture_frame, (source, name, k)
        key = (source, name, k, image.as_pointer())
        if key != self.last_texture_key:
            self.write_pixels(image, cache.get((name, k)))
            self.last_texture_key = key
        if (last is not None and last[:2] == (source, name) and k == last[2] + 1) or animation_playing():
            n = frames.get(name, 0)
            cache.prefetch([(name, i) for i in range(k + 1, min(k + 1 + PREFETCH, n))])
        # A frame the worker could not decode is decoded again on the main thread when it is shown, and
        # that reports the error for the frame at fault; nothing to report for frames not shown yet.
        cache.errors.clear()

    @staticmethod
    def write_pixels(image, pixels: np.ndarray) -> None:
        """float32 (h, w, 4), rows bottom-up, into a Blender Image (resized to match when it differs)."""
        h, w = pixels.shape[:2]
        if tuple(image.size) != (w, h):
            image.scale(w, h)
        image.pixels.foreach_set(pixels.reshape(-1))
        image.update()

    def close_textures(self) -> None:
        if self.tex_cache is not None:
            self.tex_cache.close()
        self.tex_cache = self.tex_cache_source = None
        self.tex_source = None          # (source key, decode, decode ahead, frames per sequence), reused per frame
        self.tex_decoder = self.tex_worker_decoder = self.tex_decoder_path = None
        self.last_texture_key = self.last_texture_frame = None


# Levels of detail of decoded textures: the Image gets the largest level the model has that is no larger than
# the setting (``viewport_texture`` while working, ``render_texture`` while rendering and in background mode).
TEXTURE_CACHE_BYTES = 256 << 20     # decoded textures kept per character (16 frames at 1024^2, 64 at 512^2)
PREFETCH = 8                    # frames decoded ahead on the worker while playing forward
WORKER_THREADS = 2              # onnxruntime threads of the worker's own decoder (1 thread: 339 instead of 399 fps)
_rendering = False


def final_render() -> bool:
    """True while rendering, and always in background mode (farm renders and scripts get the full texture)."""
    return _rendering or bpy.app.background


def pick_lod(lods, setting: str) -> int:
    """The largest of ``lods`` no larger than the setting ('FULL' or a size); the smallest if all are larger."""
    lods = sorted(int(v) for v in lods)
    if setting == 'FULL':
        return lods[-1]
    limit = int(setting)
    fit = [v for v in lods if v <= limit]
    return fit[-1] if fit else lods[0]


def texture_lod(lods, settings) -> int:
    return pick_lod(lods, settings.render_texture if final_render() else settings.viewport_texture)


def animation_playing() -> bool:
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return False
    return any(w.screen is not None and w.screen.is_animation_playing for w in wm.windows)


IDENTITY = Matrix.Identity(4)


def slerp_wxyz(a, b, f: float) -> Quaternion:
    qa = Quaternion((float(a[0]), float(a[1]), float(a[2]), float(a[3])))
    if f <= 0.0:
        return qa
    return qa.slerp(Quaternion((float(b[0]), float(b[1]), float(b[2]), float(b[3]))), f)


def root_matrix(position, rotation) -> Matrix:
    """Object matrix of the character from the captured root (parent it to an empty to move it) (position, quaternion w, x, y, z)."""
    m = Quaternion((float(rotation[0]), float(rotation[1]), float(rotation[2]), float(rotation[3]))).to_matrix().to_4x4()
    m.translation = (float(position[0]), float(position[1]), float(position[2]))
    return m


# Baked model state on the character, as plain ID properties so a saved .blend describes itself:
#   obj["deep4d_latents"][seq]        float32 array, T x latent_dim (row-major)
#   obj["deep4d_root_position"][seq]  float32 array, T x 3
#   obj["deep4d_root_rotation"][seq]  float32 array, T x 4 (w, x, y, z)
#   obj["deep4d_latent_dim"]          int
LATENTS, ROOT_POSITION, ROOT_ROTATION, LATENT_DIM = (
    "deep4d_latents", "deep4d_root_position", "deep4d_root_rotation", "deep4d_latent_dim")


def read_baked(obj) -> dict:
    if LATENTS not in obj:
        raise Deep4DError("no latents baked on this character; train or load a model")
    dim = int(obj.get(LATENT_DIM, 128))
    out = {}
    for seq in obj[LATENTS].keys():
        mu = np.array(obj[LATENTS][seq], dtype=np.float32).reshape(-1, dim)
        pos = np.array(obj[ROOT_POSITION][seq], dtype=np.float32).reshape(-1, 3)
        rot = np.array(obj[ROOT_ROTATION][seq], dtype=np.float32).reshape(-1, 4)
        if not (len(mu) == len(pos) == len(rot)):
            raise Deep4DError(f"baked latents of {seq!r} are inconsistent; load the model again")
        out[seq] = (mu, pos, rot)
    return out


_players: dict[int, Player] = {}


def clear_players() -> None:
    for p in _players.values():
        p.close_textures()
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
