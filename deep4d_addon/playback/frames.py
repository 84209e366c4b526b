"""What a character shows at each scene frame: frame sources for the Blender frame handler (numpy, no bpy).

A :class:`FrameSource` answers, for a scene frame and subframe, a :class:`Frame`: which of its frames is shown
(a hashable key), which one the next scene frame shows (for the point velocity and decode-ahead) and the
root transform (4x4, interpolated at subframes).  It writes a frame's vertices into a caller's buffer
(:meth:`FrameSource.shape`) and gives its texture at a level of detail (:meth:`FrameSource.texture`) through a
bounded :class:`~deep4d_addon.playback.framecache.FrameCache` that decodes the next frames ahead on worker threads
while playback goes forward (the workers get plain arrays only).  The frame handler only copies the arrays
into Blender data::

    decoders = ModelDecoders.open(model_folder)             # opened once, shared by every track of the model
    track = LatentTrack(mu, root_position, root_rotation, decoders, name="walk", timing=Timing(start=1))
    frame = track.at(scene_frame, subframe)                 # Frame(frame, key, next, matrix, ahead)
    motion = MotionBuffers(track.num_vertices)
    motion.load(track, frame, fps)                          # motion.co_flat, motion.velocity_flat: float32
    pixels = track.texture(frame.key, pick_lod(track.lods, '512'))   # (s, s, 4) float32, rows bottom-up

Two sources play what a capture holds: :class:`CapturedSequence` (the captured meshes and PNG textures, root
at the origin) and a :class:`LatentTrack` made from a sequence's baked latents (:func:`baked_tracks` checks
the arrays read from the character's ID properties).  Any other per-frame latent track (a motion-graph
performance, a mocap drive through the pose encoder) is a :class:`LatentTrack` built from its own arrays and
plays through the same handler; a source of another kind subclasses :class:`FrameSource`.  :class:`Timing` is the one place that maps scene frames to source frames
(start frame; hold, repeat or bounce outside the source's range).

:meth:`FrameSource.at` asks the source whether what it reads is still there (:meth:`FrameSource.check`) on
its first frame, then at most once every :data:`CHECK_EVERY` seconds of :func:`clock` (files on disk are not
events: a stat per frame was part of every frame's cost), and on every frame once a check failed: a source
that reads a capture (its meshes, or its PNGs under a shape-only model) raises ``capture folder not found:
ROOT`` (:func:`check_capture_folder`) while the folder is gone, even where the frame itself would come from an
open file or from frames decoded ahead.
"""
from __future__ import annotations

import math
import time
from typing import Hashable, NamedTuple

import numpy as np

from ..rig import quat
from ..core.errors import Deep4DError
from .baked import track_arrays
from .framecache import FrameCache
from .decoders import SHAPES_AHEAD, CapturedTextures, ModelDecoders, check_capture_folder

PREFETCH = 8                    # frames decoded ahead on the workers while playing forward
TEXTURE_CACHE_BYTES = 256 << 20     # decoded textures kept per source (16 frames at 1024^2, 64 at 512^2)
CHECK_EVERY = 1.0               # seconds: what is on disk (a capture folder) is looked at no more often
clock = time.monotonic          # the clock of CHECK_EVERY (tests set their own instead of sleeping)

HOLD, REPEAT, BOUNCE = "HOLD", "REPEAT", "BOUNCE"
MODES = (HOLD, REPEAT, BOUNCE)


# -- timing ----------------------------------------------------------------------------------------------
class Timing:
    """How scene frames map onto a source's frames ``0 .. frames - 1``.

    Scene frame ``start + k`` shows frame ``k``.  Outside that range ``mode`` says what is shown: ``HOLD``
    the first or last frame (what Deep4D does today), ``REPEAT`` the frames again from the first, ``BOUNCE``
    back and forth (as Stop-motion-OBJ offers).
    """

    __slots__ = ("start", "mode")

    def __init__(self, start: int = 1, mode: str = HOLD):
        if mode not in MODES:
            raise Deep4DError(f"playback mode {mode!r}: use one of {', '.join(MODES)}")
        self.start = int(start)
        self.mode = mode

    def __eq__(self, other) -> bool:
        return isinstance(other, Timing) and (self.start, self.mode) == (other.start, other.mode)

    def __repr__(self) -> str:
        return f"Timing(start={self.start}, mode={self.mode!r})"

    def index(self, frame: int, frames: int) -> int:
        """The source frame shown at integer scene frame ``frame``."""
        k = int(frame) - self.start
        if frames <= 1:
            return 0
        if self.mode == HOLD:
            return 0 if k < 0 else (frames - 1 if k >= frames else k)
        if self.mode == REPEAT:
            return k % frames
        period = 2 * (frames - 1)
        k %= period
        return k if k < frames else period - k

    def position(self, time: float, frames: int) -> tuple[int, int, float]:
        """(i0, i1, f): scene time ``time`` (frame + subframe) lies a fraction ``f`` of the way from source
        frame ``i0`` to ``i1`` (``f`` is 0.0 on whole frames)."""
        if frames <= 1:
            return 0, 0, 0.0
        t = float(time) - self.start
        last = frames - 1
        if self.mode == HOLD:
            t = 0.0 if t < 0.0 else (float(last) if t > last else t)
        elif self.mode == REPEAT:
            t %= frames
            if t > last:                        # between the last frame and the first one again
                return last, 0, t - last
        else:
            t %= 2 * last
            if t > last:
                t = 2 * last - t
        i0 = int(math.floor(t))
        i1 = i0 + 1 if i0 < last else last
        return i0, i1, t - i0


# -- levels of detail ------------------------------------------------------------------------------------
def pick_lod(lods, setting) -> int:
    """The largest of ``lods`` no larger than ``setting`` ('FULL' or a size); the smallest if all are larger."""
    sizes = sorted(int(v) for v in lods)
    if not sizes:
        raise Deep4DError("no texture levels of detail to choose from")
    if setting == 'FULL':
        return sizes[-1]
    limit = int(setting)
    fit = [v for v in sizes if v <= limit]
    return fit[-1] if fit else sizes[0]


# -- root transforms -------------------------------------------------------------------------------------
IDENTITY = np.eye(4)
IDENTITY.flags.writeable = False


def root_matrices(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(T, 4, 4) float64 object matrices from root positions (T, 3) and rotations (T, 4: w, x, y, z)."""
    position = np.asarray(position, dtype=np.float64)
    m = np.zeros(position.shape[:-1] + (4, 4))
    m[..., :3, :3] = quat.to_matrix(np.asarray(rotation, dtype=np.float64))
    m[..., :3, 3] = position
    m[..., 3, 3] = 1.0
    return m


def interpolate_root(p0, q0, p1, q1, f: float, out: np.ndarray) -> np.ndarray:
    """The root a fraction ``f`` of the way between two: positions lerped, rotations slerped, into ``out``."""
    q = quat.slerp(q0, q1, f)
    out[:3, :3] = quat.to_matrix(q)
    out[:3, 3] = np.asarray(p0, np.float64) * (1.0 - f) + np.asarray(p1, np.float64) * f
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


class Frame(NamedTuple):
    """What a source shows at one scene time."""
    frame: int              # the integer scene frame asked for
    key: Hashable           # the frame shown (equal keys of one source: the same shape and texture)
    next: Hashable          # the frame the next scene frame shows (== key where playback holds)
    matrix: np.ndarray      # (4, 4) float64 root transform at the subframe; read it before the next call
    ahead: bool             # playback goes forward (one frame after the last, or the timeline plays):
                            # the next frames are worth decoding ahead


class FrameSource:
    """What a character plays, frame by frame.  Subclasses set ``name``, ``frames``, ``num_vertices`` and
    ``textures`` and implement :meth:`shape` (and :meth:`root` when the root moves, :meth:`shapes` when a
    batch is cheaper than one frame at a time).

    Keys are ``(name, index)``.  Not thread-safe: one source per character, asked on the main thread; only
    its texture cache's worker runs elsewhere, on plain arrays.
    """

    name = ""
    frames = 0
    num_vertices = 0
    textures = None                 # a DecodedTextures, CapturedTextures or None (the Image is left alone)
    note = ""                       # what it cannot show while it plays (the character's status), if anything

    def __init__(self, *, timing: Timing | None = None):
        self.timing = timing or Timing()
        self.prefetch = PREFETCH        # textures decoded ahead on the worker (0: none)
        self.cache_bytes = TEXTURE_CACHE_BYTES
        self.texture_cache = None       # FrameCache of the current level of detail
        self._cache_lod = None
        self._last_frame = None         # the integer scene frame of the last whole-frame at()
        self._asked = None              # the Frame of the last at()
        self._checked = None            # clock() of the last check() that passed

    # -- what subclasses give ------------------------------------------------------------------------
    def shape(self, key, out: np.ndarray) -> None:
        """Write frame ``key``'s vertices (object space) into ``out``, float32 (num_vertices, 3)."""
        raise NotImplementedError

    def shapes(self, keys, out: np.ndarray) -> None:
        """Write the vertices of several frames into ``out`` (len(keys), num_vertices, 3)."""
        for n, key in enumerate(keys):
            self.shape(key, out[n])

    def root(self, i0: int, i1: int, f: float) -> np.ndarray:
        """The 4x4 root transform a fraction ``f`` of the way from frame ``i0`` to ``i1``."""
        return IDENTITY

    def check(self) -> None:
        """Raise a Deep4DError when what the frames are read from is gone (asked by :meth:`at` at most once
        every :data:`CHECK_EVERY` seconds: a file opened earlier can still be read after its folder was
        deleted, shapes and textures decoded ahead are in memory, and neither must hide that the capture is
        gone)."""
        check = getattr(self.textures, "check", None)
        if check is not None:
            check()

    def check_due(self) -> None:
        """:meth:`check` when it is due: the first frame, :data:`CHECK_EVERY` seconds after the last check
        that passed, and every frame after one that failed."""
        now = clock()
        last = self._checked
        if last is None or not 0.0 <= now - last < CHECK_EVERY:
            self._checked = None
            self.check()
            self._checked = now

    # -- the interface -------------------------------------------------------------------------------
    def key(self, index: int):
        return (self.name, index)

    def at(self, frame: int, subframe: float = 0.0, *, playing: bool = False) -> Frame:
        """The frame shown at scene frame ``frame`` + ``subframe`` (0 <= subframe < 1).

        The shape and texture follow the integer frame; the root follows the subframe too (motion blur).
        ``playing``: the timeline is playing (decode ahead even when frames are skipped).
        """
        self.check_due()
        frame = int(frame)
        frames, timing = self.frames, self.timing
        ahead = playing or (self._last_frame is not None and frame == self._last_frame + 1)
        if subframe == 0.0:
            self._last_frame = frame
        i0, i1, f = timing.position(frame + float(subframe), frames)
        asked = self._asked = Frame(frame, self.key(timing.index(frame, frames)),
                                    self.key(timing.index(frame + 1, frames)), self.root(i0, i1, f), ahead)
        return asked

    def upcoming(self, frame: int, n: int) -> list:
        """The distinct keys scene frames ``frame`` .. ``frame + n - 1`` show, in order."""
        keys = []
        for j in range(n):
            k = self.key(self.timing.index(frame + j, self.frames))
            if k not in keys:
                keys.append(k)
        return keys

    @property
    def lods(self) -> tuple:
        """Texture sizes this source can give (empty: it gives no texture)."""
        return self.textures.lods if self.textures is not None else ()

    def texture(self, key, lod: int) -> np.ndarray | None:
        """Frame ``key``'s texture at level ``lod`` (one of :attr:`lods`): float32 (s, s, 4), rows bottom-up
        (``Image.pixels`` order), owned by the cache (do not write into it); None without textures.

        When the last :meth:`at` asked for this key and playback goes forward, the textures of the next
        scene frames are decoded ahead on the worker.  A frame the worker could not decode is decoded again
        here when it is shown, which raises the error for the frame at fault.
        """
        if self.textures is None:
            return None
        cache = self._cache_for(int(lod))
        pixels = cache.get(key)
        asked = self._asked
        if asked is not None and asked.ahead and asked.key == key and self.prefetch > 0:
            cache.prefetch(self.upcoming(asked.frame + 1, self.prefetch))
        cache.errors.clear()
        return pixels

    def _cache_for(self, lod: int) -> FrameCache:
        if self.texture_cache is None or self._cache_lod != lod:
            self.close()
            textures = self.textures
            textures.check_lod(lod)
            workers = [lambda key, w=w: textures.decode(key[1], lod, worker=w) for w in range(textures.workers)]
            self.texture_cache = FrameCache(lambda key: textures.decode(key[1], lod), worker_decode=workers,
                                            max_bytes=self.cache_bytes)
            self._cache_lod = lod
        return self.texture_cache

    def close(self) -> None:
        """Stop the decode-ahead worker and drop decoded textures."""
        if self.texture_cache is not None:
            self.texture_cache.close()
        self.texture_cache = self._cache_lod = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {self.frames} frames, {self.timing!r})"


class LatentTrack(FrameSource):
    """Per-frame latent codes played through a model: the shape decoder gives each frame's vertices (in the
    root's frame), the root moves the object, and the textures are the appearance decoder's (or ``textures``,
    e.g. the capture's own PNGs of the same frames when the model has no appearance part).

    The decoded captured sequence is a LatentTrack of that sequence's baked latents; a motion-graph
    performance or a mocap drive is a LatentTrack of its own arrays.  Root position/rotation default to
    the origin.
    """

    def __init__(self, latents, root_position, root_rotation, decoders: ModelDecoders, *, name: str = "track",
                 timing: Timing | None = None, textures=None):
        super().__init__(timing=timing)
        self.name = str(name)
        self.decoders = decoders
        self.latents, self.root_position, self.root_rotation = track_arrays(
            self.name, latents, root_position, root_rotation, decoders.latent_dim)
        self.frames = len(self.latents)
        self.num_vertices = decoders.num_vertices
        self.textures = textures if textures is not None else decoders.textures(self.latents)
        self._matrices = root_matrices(self.root_position, self.root_rotation)
        self._matrices.flags.writeable = False
        self._between = np.eye(4)
        self._batch = np.empty((SHAPES_AHEAD, self.latents.shape[1]), np.float32)

    def shape(self, key, out: np.ndarray) -> None:
        self.decoders.shape.decode(self.latents[key[1]], out=out)

    def shapes(self, keys, out: np.ndarray) -> None:
        n = len(keys)
        if n == 1:
            return self.shape(keys[0], out[0])
        if n > len(self._batch):
            self._batch = np.empty((n, self.latents.shape[1]), np.float32)
        z = self._batch[:n]
        for m, key in enumerate(keys):
            z[m] = self.latents[key[1]]
        self.decoders.shape.decode(z, out=out)

    def root(self, i0: int, i1: int, f: float) -> np.ndarray:
        if f == 0.0 or i0 == i1:
            return self._matrices[i0]
        return interpolate_root(self.root_position[i0], self.root_rotation[i0], self.root_position[i1],
                                self.root_rotation[i1], f, self._between)


class LiveTrack(FrameSource):
    """One code at a time, set by whoever computes it as the scene frame changes (the live mocap drive: a
    frame handler evaluates an armature, retargets and encodes its pose): every scene frame shows the code
    set last, through the model's decoders.

    Nothing is known ahead, so nothing is decoded ahead and the point velocity is zero (bake the drive for
    motion blur); a new code is a new key (shape and texture decoded again), the same code again is not.
    The texture is decoded when it is shown, by the main decoder (two threads).  Starting it on the
    one-thread decode-ahead worker as soon as the code was set, to overlap the shape's decode, was slower
    on two cores (bench/bench_drive_handler.py: 0.97-1.19x the captured sequence's frame time, against
    0.88-0.92x decoded where shown, in one run)."""

    def __init__(self, decoders: ModelDecoders, *, name: str = "live track"):
        super().__init__()
        self.name = str(name)
        self.decoders = decoders
        self.frames = 1
        self.num_vertices = decoders.num_vertices
        self.latents = np.zeros((1, decoders.latent_dim), np.float32)
        self.textures = decoders.textures(self.latents)
        self.prefetch = 0
        self._texture_buffers = {}
        self.revision = 0
        self.is_set = False
        self._matrix = np.eye(4)

    def set(self, code, root_position, root_rotation) -> None:
        code = np.asarray(code, dtype=np.float32).reshape(-1)
        if code.shape != (self.decoders.latent_dim,) or not np.isfinite(code).all():
            raise Deep4DError(f"{self.name}: a code of shape {code.shape} (finite: "
                              f"{bool(np.isfinite(code).all())}), the model takes ({self.decoders.latent_dim},)")
        m = root_matrices(np.asarray(root_position, np.float64).reshape(1, 3),
                          np.asarray(root_rotation, np.float64).reshape(1, 4))[0]
        if self.is_set and np.array_equal(code, self.latents[0]) and np.array_equal(m, self._matrix):
            return
        self.revision += 1
        self.latents[0] = code
        self._matrix = m
        self.is_set = True

    def key(self, index: int):
        return (self.name, 0, self.revision)

    def at(self, frame: int, subframe: float = 0.0, *, playing: bool = False) -> Frame:
        self.check_due()
        if not self.is_set:
            raise Deep4DError(f"{self.name}: no pose evaluated yet")
        key = self.key(0)
        self._asked = Frame(int(frame), key, key, self._matrix, False)
        return self._asked

    def upcoming(self, frame: int, n: int) -> list:
        return [self.key(0)]

    def shape(self, key, out: np.ndarray) -> None:
        self.decoders.shape.decode(self.latents[0], out=out)

    def texture(self, key, lod: int) -> np.ndarray | None:
        """The texture of the code set last (``key``), decoded into one buffer per level of detail that is
        reused from frame to frame: a live code never comes back, so nothing is cached (a new 1 MiB array
        a frame, kept until the cache is full, cost page faults; the buffer is the caller's to read, not
        write, until the next code)."""
        if self.textures is None:
            return None
        self.textures.check_lod(int(lod))
        buf = self._texture_buffers.get(int(lod))
        if buf is None:
            buf = self._texture_buffers[int(lod)] = [None, np.empty((int(lod), int(lod), 4), np.float32)]
        if buf[0] != key:
            buf[0] = None                               # a failed decode leaves no stale key behind
            self.decoders.appearance.decode(self.latents[0], lod=int(lod), out=buf[1])
            buf[0] = key
        return buf[1]

    def close(self) -> None:
        super().close()
        self._texture_buffers = {}


class CapturedSequence(FrameSource):
    """A capture's sequence as it was captured: its meshes (world space: the root stays at the origin) and
    PNG textures."""

    def __init__(self, capture, sequence: str, *, timing: Timing | None = None):
        super().__init__(timing=timing)
        self.name = str(sequence)
        self.capture = capture
        self.vertices = capture.vertices(sequence)
        if self.vertices.ndim != 3 or self.vertices.shape[2] != 3 or len(self.vertices) == 0:
            raise Deep4DError(f"{capture.root}: sequence {sequence!r} has vertices of shape "
                              f"{self.vertices.shape}, expected (frames, vertices, 3)")
        self.frames = int(self.vertices.shape[0])
        self.num_vertices = int(self.vertices.shape[1])
        self.textures = CapturedTextures(capture, sequence) if capture.has_textures else None

    def check(self) -> None:
        check_capture_folder(self.capture.root)

    def shape(self, key, out: np.ndarray) -> None:
        read_into = getattr(self.vertices, "read_into", None)     # a capture's FrameArray: no new array
        if read_into is not None and out.dtype == np.float32 and out.flags.c_contiguous:
            read_into(key[1], out)
        else:
            out[...] = self.vertices[key[1]]


# -- baked latents ---------------------------------------------------------------------------------------
def decoded_sequence(baked: dict, sequence: str, decoders: ModelDecoders, *, timing: Timing | None = None,
                     textures=None) -> LatentTrack:
    """The LatentTrack of one captured sequence's baked latents (from :func:`baked_tracks`)."""
    if sequence not in baked:
        have = ", ".join(sorted(baked)) or "none"
        raise Deep4DError(f"no baked latents for sequence {sequence!r} (baked: {have}); load the model again")
    mu, pos, rot = baked[sequence]
    if mu.shape[1] != decoders.latent_dim:
        raise Deep4DError(f"sequence {sequence!r}: baked latents are {mu.shape[1]}-d, the model decodes "
                          f"{decoders.latent_dim}-d latents; load the model again")
    return LatentTrack(mu, pos, rot, decoders, name=sequence, timing=timing, textures=textures)
