"""Textures for Pose2Appearance (numpy only): checks, streaming with a bounded cache, layouts.

Pixel layouts
-------------
* captured textures (:meth:`Capture.texture`): uint8 (H, W, 3), row 0 at the TOP;
* training and the decoder: rows from the BOTTOM (Blender's ``Image.pixels`` order), RGB as the 8-bit sRGB
  value / 255 (no colour conversion); the decoder's levels of detail are (s, s, 4) float32 RGBA with alpha 1;
* :func:`to_rgb8` turns a decoded texture back into the captured layout (uint8, top row first) the way
  Blender stores a float written into a byte image (``round(255 v)``, clipped).

Texture requirements for appearance training (:func:`check_textures`, one clear error each): the capture has
textures; they are square, a power of two from 16 to 4096 texels; every frame's file is there and is an 8-bit
RGB PNG of the capture's size (headers only, so a paper-scale capture is checked in a second or two).
"""
from __future__ import annotations

import hashlib
import queue
import threading
from pathlib import Path

import numpy as np

from . import imageio
from .capture import CAPTURE_JSON
from ..model.decoding import to_rgb8
from ..core.errors import Deep4DError

MIN_SIZE = 16
MAX_SIZE = 4096
DEFAULT_CACHE_BYTES = 2 << 30        # decoded full-size textures kept in memory during training
DEFAULT_LOW_RES = 128                # every training frame is also kept at this size (float16)


def texture_size_for_appearance(capture) -> int:
    """The square texture size appearance training works at; Deep4DError when the capture has none usable."""
    where = Path(capture.root) / CAPTURE_JSON
    if not capture.has_textures:
        raise Deep4DError(f"{capture.root}: a shape-only capture (no textures, texture_size [0, 0]); there is no "
                          "appearance to train (use --parts shape)")
    w, h = capture.texture_size
    if w != h:
        raise Deep4DError(f"{where}: textures are {w}x{h}; appearance training needs square textures (a power of "
                          f"two from {MIN_SIZE} to {MAX_SIZE} texels a side)")
    if w < MIN_SIZE or w > MAX_SIZE or w & (w - 1):
        raise Deep4DError(f"{where}: textures are {w}x{h}; appearance training needs a power of two from "
                          f"{MIN_SIZE} to {MAX_SIZE} texels a side")
    return int(w)


def check_textures(capture, progress=None) -> int:
    """Every frame's texture is present, 8-bit RGB and of the capture's size (headers only).  Returns the size."""
    size = texture_size_for_appearance(capture)
    total = capture.total_frames
    done = 0
    for s in capture.sequences:
        for t in range(s.frames):
            path = capture.texture_path(s.name, t)
            if not path.is_file():
                raise Deep4DError(f"{path}: texture missing (sequence {s.name!r}, frame {t}); every frame needs "
                                  "one for appearance training")
            info = imageio.png_info(path)
            if info.bit_depth != 8 and info.color_type != 3:       # palettes decode to 8-bit RGB
                raise Deep4DError(f"{path}: {info.bit_depth}-bit texture (sequence {s.name!r}, frame {t}); "
                                  "textures must be 8-bit RGB")
            if info.color_type in (0, 4):
                raise Deep4DError(f"{path}: greyscale texture (sequence {s.name!r}, frame {t}); textures must be "
                                  "8-bit RGB")
            if info.channels != 3:
                raise Deep4DError(f"{path}: texture has an alpha channel (sequence {s.name!r}, frame {t}); "
                                  "textures must be 8-bit RGB")
            if (info.width, info.height) != (size, size):
                raise Deep4DError(f"{path}: texture is {info.width}x{info.height}, capture.json says "
                                  f"{size}x{size} (sequence {s.name!r}, frame {t})")
            done += 1
            if progress is not None:
                progress("check textures", done, total)
    return size


def texture_digest(capture) -> str:
    """sha256 over every texture's name, size and first and last 4 KiB (identifies the texture set cheaply)."""
    h = hashlib.sha256()
    for s in capture.sequences:
        for t in range(s.frames):
            p = capture.texture_path(s.name, t)
            h.update(f"{s.name}/{p.name}".encode())
            try:
                n = p.stat().st_size
                h.update(str(n).encode())
                with open(p, "rb") as f:
                    h.update(f.read(4096))
                    if n > 8192:
                        f.seek(-4096, 2)
                        h.update(f.read(4096))
            except OSError:
                h.update(b"missing")
    return h.hexdigest()


def box_down(img: np.ndarray, factor: int) -> np.ndarray:
    """(H, W, C) -> (H/f, W/f, C) float32 by averaging f x f blocks (H, W multiples of f)."""
    x = np.asarray(img, dtype=np.float32)
    if factor == 1:
        return x
    H, W, C = x.shape
    return x.reshape(H // factor, factor, W // factor, factor, C).mean(axis=(1, 3))


def to_bottom_up(texture: np.ndarray) -> np.ndarray:
    """Captured uint8 (H, W, 3), top row first -> the same pixels with the bottom row first (a view)."""
    return texture[::-1]


def to_blender_pixels(texture: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Captured uint8 (H, W, 3) top-down -> float32 (H, W, 4) bottom-up RGBA in [0, 1] (the decoder's layout)."""
    h, w = texture.shape[:2]
    if out is None:
        out = np.empty((h, w, 4), dtype=np.float32)
    np.multiply(texture[::-1, :, :3], np.float32(1.0 / 255.0), out=out[:, :, :3], casting="unsafe")
    out[:, :, 3] = 1.0
    return out


class TextureStore:
    """The training frames' textures: all of them at ``low_res`` in memory, full size read per batch.

    * :meth:`scan` reads every frame once (in order, one at a time): it keeps a ``low_res`` box-filtered copy
      (float16, (N, 3, r, r), rows bottom-up) and sums the full-size mean over the frames listed as training.
    * :meth:`full` gives uint8 (n, S, S, 3) bottom-up textures for a batch, from a cache of decoded textures
      bounded by ``cache_bytes`` (the first frames read stay; the rest are read from disk each time), so a
      1,788-frame 1024^2 capture trains within a few GiB.
    """

    def __init__(self, capture, frames: list, size: int, *, low_res: int = DEFAULT_LOW_RES,
                 cache_bytes: int = DEFAULT_CACHE_BYTES):
        self.capture = capture
        self.frames = list(frames)           # [(sequence, frame index)]
        self.size = int(size)
        self.low_res = int(min(low_res, size))
        self.cache_bytes = int(cache_bytes)
        self._cache: dict[int, np.ndarray] = {}
        self._cached_bytes = 0
        self._lock = threading.Lock()
        self.low = None
        self.mean = None
        self.reads = 0

    def read(self, i: int) -> np.ndarray:
        """Frame i's texture, uint8 (S, S, 3), bottom row first (C-contiguous)."""
        with self._lock:
            hit = self._cache.get(i)
        if hit is not None:
            return hit
        name, t = self.frames[i]
        tex = np.ascontiguousarray(to_bottom_up(self.capture.texture(name, t)))
        self.reads += 1
        with self._lock:
            if self._cached_bytes + tex.nbytes <= self.cache_bytes and i not in self._cache:
                self._cache[i] = tex
                self._cached_bytes += tex.nbytes
        return tex

    def scan(self, train_mask: np.ndarray, progress=None) -> None:
        n, r = len(self.frames), self.low_res
        self.low = np.empty((n, 3, r, r), dtype=np.float16)
        acc = np.zeros((self.size, self.size, 3), dtype=np.float64)
        n_train = 0
        f = self.size // r
        for i in range(n):
            tex = self.read(i)
            self.low[i] = box_down(tex, f).transpose(2, 0, 1) * np.float32(1.0 / 255.0)
            if train_mask[i]:
                acc += tex
                n_train += 1
            if progress is not None:
                progress("read textures", i + 1, n)
        self.mean = (acc / (255.0 * max(n_train, 1))).astype(np.float32)      # (S, S, 3) bottom-up

    def low_at(self, idx, r: int) -> np.ndarray:
        """float32 (n, 3, r, r) for r <= low_res."""
        x = self.low[np.asarray(idx)].astype(np.float32)
        f = self.low_res // r
        if f > 1:
            n = x.shape[0]
            x = x.reshape(n, 3, r, f, r, f).mean(axis=(3, 5))
        return x

    def full(self, idx) -> np.ndarray:
        idx = list(idx)
        out = np.empty((len(idx), self.size, self.size, 3), dtype=np.uint8)
        for k, i in enumerate(idx):
            out[k] = self.read(int(i))
        return out


class Prefetcher:
    """Reads the full-size batches of an epoch in a background thread, two batches ahead."""

    def __init__(self, store: TextureStore, batches: list, depth: int = 2):
        self.store = store
        self.batches = batches
        self.q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        try:
            for b in self.batches:
                if self._stop.is_set():
                    return
                self.q.put(("ok", self.store.full(b)))
        except BaseException as e:       # handed to the consumer, re-raised there
            self.q.put(("error", e))

    def __iter__(self):
        for _ in self.batches:
            kind, value = self.q.get()
            if kind == "error":
                raise value
            yield value

    def close(self):
        self._stop.set()
        while self.thread.is_alive():
            try:
                self.q.get_nowait()
            except queue.Empty:
                self.thread.join(timeout=0.05)
