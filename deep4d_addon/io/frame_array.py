"""A capture's (T, ...) ``.npy`` arrays read a frame, or a run of frames, at a time with ordinary reads.

No file is memory-mapped: a memory map of a file that shrinks under it (truncated, or a full disk while
writing) kills the process with SIGBUS, unsaved Blender work with it.  Each read checks the file's size
against its header instead and raises a Deep4DError naming the file ("changed on disk since the capture was
opened").
"""
from __future__ import annotations

import math
import os
import threading
from pathlib import Path

import numpy as np

from ..core.fileio import _reason
from ..core.errors import Deep4DError


class FrameArray:
    """A (T, ...) array in a ``.npy`` file, read with ordinary reads, a frame or a run of frames at a time.

    It stands where a read-only memory map stood and answers what callers ask of one: ``a[i]`` (a new array
    holding frame ``i``), ``a[i:j]`` and ``a[i:j:k]``, ``a[index_array]`` or ``a[bool_mask]`` (frames in that
    order), a tuple ``a[frames, rest...]`` (the first index picks the frames, the rest applies to them),
    ``len(a)``, ``a.shape``, ``a.dtype``, ``a.ndim``, iteration, and ``np.asarray(a)``, which reads every frame
    (as do numpy functions given ``a`` itself).

    The file is opened once and its header read and checked against its size.  Every read then checks the
    file's size again: a file truncated (or grown) since it was opened raises a Deep4DError naming it, where a
    memory map would have killed the process with SIGBUS.
    """

    def __init__(self, path):
        self.path = Path(path)
        try:
            f = open(path, "rb", buffering=0)
        except OSError as e:
            raise Deep4DError(f"{path}: unreadable ({_reason(e)})") from None
        try:
            try:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                else:
                    raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]}")
                offset = f.tell()
                size = os.fstat(f.fileno()).st_size
            except OSError as e:
                raise Deep4DError(f"{path}: unreadable ({_reason(e)})") from None
            except (ValueError, SyntaxError, EOFError) as e:
                raise Deep4DError(f"{path}: unreadable ({e})") from None
            if dtype.hasobject:
                raise Deep4DError(f"{path}: holds Python objects, not numbers")
            if not shape:
                raise Deep4DError(f"{path}: holds a single value, not an array of frames")
            if fortran and len(shape) > 1:
                raise Deep4DError(f"{path}: stored in Fortran order; a capture's arrays are in C order")
            self.shape = tuple(int(n) for n in shape)
            self.dtype = dtype
            self._offset = offset
            self._frame_bytes = math.prod(self.shape[1:]) * dtype.itemsize
            expected = offset + self.shape[0] * self._frame_bytes
            if size != expected:
                raise Deep4DError(f"{path}: {size:,} bytes, its header describes {expected:,} (shape {self.shape} "
                                  f"{dtype}); the file is truncated or damaged")
        except BaseException:
            f.close()
            raise
        self._file = f
        self._size = size
        self._lock = threading.Lock()

    # -- what an ndarray answers ------------------------------------------------------------------------
    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    @property
    def nbytes(self) -> int:
        return self.shape[0] * self._frame_bytes

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"FrameArray({str(self.path)!r}, shape={self.shape}, dtype={self.dtype})"

    def __iter__(self):
        for t in range(self.shape[0]):
            yield self[t]

    def __array__(self, dtype=None, copy=None):
        out = self._run(0, self.shape[0])
        return out if dtype is None else out.astype(dtype, copy=False)

    def __getitem__(self, key):
        if isinstance(key, tuple):
            if not key:
                return self[:]
            first, rest = key[0], key[1:]
            if first is Ellipsis or first is None:
                return np.asarray(self)[key]
            block = self[first]
            if not rest:
                return block
            return block[rest] if _is_int(first) else block[(slice(None),) + rest]
        T = self.shape[0]
        if _is_int(key):
            t = int(key)
            if not -T <= t < T:
                raise IndexError(f"index {t} is out of bounds for axis 0 with size {T}")
            return self._run(t % T, 1)[0]
        if isinstance(key, slice):
            start, stop, step = key.indices(T)
            if step == 1:
                return self._run(start, max(stop - start, 0))
            return self._frames(np.arange(start, stop, step))
        if key is Ellipsis:
            return self[:]
        if key is None:
            return np.asarray(self)[None]
        idx = np.asarray(key)
        if idx.dtype == bool:
            if idx.shape != (T,):
                raise IndexError(f"boolean index did not match axis 0 of size {T}")
            return self._frames(np.flatnonzero(idx))
        if idx.size == 0:
            idx = idx.astype(np.int64)
        if idx.dtype.kind not in "iu":
            raise IndexError("only integers, slices, ellipsis and integer or boolean arrays are valid indices")
        flat = idx.reshape(-1).astype(np.int64)
        bad = (flat < -T) | (flat >= T)
        if bad.any():
            raise IndexError(f"index {int(flat[np.argmax(bad)])} is out of bounds for axis 0 with size {T}")
        return self._frames(flat % max(T, 1)).reshape(idx.shape + self.shape[1:])

    # -- reading --------------------------------------------------------------------------------------------
    def read_into(self, t: int, out: np.ndarray) -> np.ndarray:
        """Frame ``t`` read straight into ``out`` (C-contiguous, the frame's shape and dtype): no new array."""
        if not (_is_int(t) and 0 <= int(t) < self.shape[0]):
            raise IndexError(f"index {t} is out of bounds for axis 0 with size {self.shape[0]}")
        if out.shape != self.shape[1:] or out.dtype != self.dtype or not out.flags.c_contiguous:
            raise ValueError(f"read_into: out must be C-contiguous {self.shape[1:]} {self.dtype}")
        self._read_into(int(t), out)
        return out

    def close(self) -> None:
        self._file.close()

    def _frames(self, indices: np.ndarray) -> np.ndarray:
        """Frames ``indices`` (in range, in that order): one read per run of consecutive frames."""
        out = np.empty((len(indices),) + self.shape[1:], dtype=self.dtype)
        if len(indices):
            breaks = np.flatnonzero(np.diff(indices) != 1) + 1
            for a, b in zip(np.concatenate([[0], breaks]), np.concatenate([breaks, [len(indices)]])):
                self._read_into(int(indices[a]), out[a:b])
        return out

    def _run(self, start: int, count: int) -> np.ndarray:
        out = np.empty((count,) + self.shape[1:], dtype=self.dtype)
        if count:
            self._read_into(start, out)
        return out

    def _changed(self, now: int) -> Deep4DError:
        return Deep4DError(f"{self.path}: changed on disk since the capture was opened ({self._size:,} bytes then, "
                           f"{now:,} now); open the capture again")

    def _read_into(self, start: int, out: np.ndarray) -> None:
        view = memoryview(out.reshape(-1).view(np.uint8))
        pos = self._offset + start * self._frame_bytes
        with self._lock:
            try:
                fd = self._file.fileno()
                now = os.fstat(fd).st_size
                if now != self._size:
                    raise self._changed(now)
                done = 0
                while done < len(view):
                    if hasattr(os, "preadv"):
                        n = os.preadv(fd, [view[done:]], pos + done)
                    else:
                        self._file.seek(pos + done)
                        n = self._file.readinto(view[done:])
                    if not n:                       # shorter since the check above
                        raise self._changed(os.fstat(fd).st_size)
                    done += n
            except OSError as e:
                raise Deep4DError(f"{self.path}: unreadable ({_reason(e)})") from None
            except ValueError:                      # closed
                raise Deep4DError(f"{self.path}: the capture was closed") from None


def _is_int(key) -> bool:
    return (isinstance(key, (int, np.integer)) and not isinstance(key, (bool, np.bool_))) or (
        isinstance(key, np.ndarray) and key.ndim == 0 and key.dtype.kind in "iu")
