"""The decoders a character's frame sources share: the model's ONNX parts opened once, the decoded and the
captured textures (a bounded cache decoding ahead on worker threads), and the buffers a frame's shape is
decoded into (numpy and onnxruntime, no bpy)."""
from __future__ import annotations

import os

import numpy as np

from ..core.errors import Deep4DError
from ..io.capture_format import CAPTURE_JSON


TEXTURE_WORKERS = 2             # decode-ahead threads, each with its own appearance decoder ...
WORKER_THREADS = 1              # ... of one onnxruntime thread (2 x 1 beats 1 x 2 threads on 2 cores)


def check_capture_folder(root) -> None:
    """The one message for a capture that is not there (moved, renamed, deleted, its drive unmounted):
    ``capture folder not found: ROOT``, at open and whenever a source playing from it checks
    (:meth:`FrameSource.check_due`)."""
    root = os.fspath(root) if root else ""
    if not root or not os.path.isfile(os.path.join(root, CAPTURE_JSON)):
        raise Deep4DError(f"capture folder not found: {root or '(none)'}")


# -- frames and sources ----------------------------------------------------------------------------------
SHAPES_AHEAD = 8                # shapes decoded in one batch while playing forward


class MotionBuffers:
    """A frame's vertices and point velocity (object space, per second) in reused float32 buffers.

    After :meth:`load`, ``co_flat`` and ``velocity_flat`` are flat float32 views for ``foreach_set``
    (``co``/``velocity`` the same memory as (V, 3)).  The velocity is the next scene frame's shape minus this
    one's, times the frame rate (zero where playback holds).  While playback goes forward the shapes of the
    next ``ahead`` scene frames are decoded in one batch (a batch of 8 costs about what 2 single decodes do)
    and the following frames take theirs from it.
    """

    def __init__(self, num_vertices: int, ahead: int = SHAPES_AHEAD):
        V, B = int(num_vertices), max(2, int(ahead))
        self.ahead = B
        self._ring = np.zeros((B, V, 3), dtype=np.float32)
        self._ring_flat = [r.reshape(-1) for r in self._ring]
        self._slots: dict = {}          # key -> ring slot, for self._source
        self._source = None
        self.velocity = np.zeros((V, 3), dtype=np.float32)
        self.velocity_flat = self.velocity.reshape(-1)
        self.co, self.co_flat = self._ring[0], self._ring_flat[0]

    @property
    def num_vertices(self) -> int:
        return self._ring.shape[1]

    def load(self, source, frame, fps: float) -> None:
        if source.num_vertices != self.num_vertices:
            raise Deep4DError(f"{source.name}: {source.num_vertices:,} vertices per frame, the buffers hold "
                              f"{self.num_vertices:,}")
        slots = self._slots if self._source is source else {}
        i, j = slots.get(frame.key), slots.get(frame.next)
        if i is None or j is None:
            keys = source.upcoming(frame.frame, self.ahead) if frame.ahead else source.upcoming(frame.frame, 2)
            self._source, self._slots = None, {}
            source.shapes(keys, self._ring[:len(keys)])
            slots = self._slots = {k: n for n, k in enumerate(keys)}
            self._source = source
            i, j = slots[frame.key], slots[frame.next]
        self.co, self.co_flat = self._ring[i], self._ring_flat[i]
        if i == j:
            self.velocity.fill(0.0)
        else:
            np.subtract(self._ring[j], self.co, out=self.velocity)
            self.velocity *= np.float32(fps)

    def forget(self) -> None:
        """Drop the shapes decoded ahead (the source's frames changed)."""
        self._source, self._slots = None, {}


# -- textures --------------------------------------------------------------------------------------------
class DecodedTextures:
    """Textures decoded from per-frame latents by the appearance decoder: the main thread's, and one per
    decode-ahead worker (a decoder holds buffers, so each thread has its own)."""

    def __init__(self, latents: np.ndarray, decoder, worker_decoders=()):
        self.latents = latents
        self.decoder = decoder
        self.worker_decoders = list(worker_decoders) or [decoder]
        self.workers = len(self.worker_decoders)
        self.lods = tuple(int(s) for s in decoder.lods)

    def check_lod(self, lod: int) -> None:
        if lod not in self.lods:
            raise Deep4DError(f"{getattr(self.decoder, 'path', 'appearance decoder')}: no {lod}x{lod} level "
                              f"of detail (model has "
                              f"{', '.join(str(v) for v in self.lods)})")

    def decode(self, index: int, lod: int, worker: int | None = None) -> np.ndarray:
        """A new float32 (lod, lod, 4) texture of frame ``index``, by worker ``worker``'s decoder (None: the
        main thread's)."""
        out = np.empty((lod, lod, 4), dtype=np.float32)
        dec = self.decoder if worker is None else self.worker_decoders[worker]
        return dec.decode(self.latents[index], lod=lod, out=out)


class CapturedTextures:
    """A captured sequence's PNG textures, one level of detail (their size)."""

    workers = 1                         # reading and checking a PNG is mostly Python: one thread is enough

    def __init__(self, capture, sequence: str):
        self.capture = capture
        self.sequence = sequence
        w, h = capture.texture_size
        self.lods = (int(max(w, h)),)

    def check_lod(self, lod: int) -> None:
        pass                                # one size: whatever was asked, the PNG is what there is

    def check(self) -> None:
        check_capture_folder(self.capture.root)

    def decode(self, index: int, lod: int, worker: int | None = None) -> np.ndarray:
        from ..io.textures import to_blender_pixels
        return to_blender_pixels(self.capture.texture(self.sequence, index))


# -- sources ---------------------------------------------------------------------------------------------
class ModelDecoders:
    """The decoders a latent track plays through: a shape decoder (``latent_dim``, ``num_vertices``,
    ``decode(latents, out=)``) and, for textures, an appearance decoder (``lods``, ``decode(latent, lod=,
    out=)``) with one copy per decode-ahead worker.

    :meth:`open` opens a model folder's ONNX decoders once; every track played with that model shares them.
    """

    def __init__(self, shape, appearance=None, appearance_workers=(), *, model=None):
        self.model = model
        self.shape = shape
        self.latent_dim = int(shape.latent_dim)
        self.num_vertices = int(shape.num_vertices)
        self.appearance = appearance
        self.appearance_workers = list(appearance_workers)

    @classmethod
    def open(cls, model) -> "ModelDecoders":
        """The onnxruntime decoders of a model folder (a path or a ModelFolder)."""
        from ..model import decoding, modelfile
        if not hasattr(model, "file"):
            model = modelfile.ModelFolder.open(model)
        appearance, workers = None, []
        if model.has_appearance:
            appearance = decoding.AppearanceDecoder(model)
            workers = [decoding.AppearanceDecoder(model, threads=WORKER_THREADS) for _ in range(TEXTURE_WORKERS)]
        return cls(decoding.ShapeDecoder(model), appearance, workers, model=model)

    def textures(self, latents: np.ndarray):
        """The textures of these latents (None: the model has no appearance part)."""
        if self.appearance is None:
            return None
        return DecodedTextures(latents, self.appearance, self.appearance_workers)
