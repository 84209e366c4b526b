"""A bounded cache of decoded frames with a worker thread that decodes ahead.

Used by the Blender frame handler for textures: while the timeline plays, the next frames are decoded on a
worker thread (onnxruntime releases the GIL), so the main thread only copies finished arrays into Blender.
The worker never sees Blender data: it gets keys, calls a pure ``decode(key) -> np.ndarray`` and stores the
result.  Everything here is plain Python + numpy.
"""
from __future__ import annotations

import collections
import threading


class FrameCache:
    """LRU of decoded frames, bounded in bytes, with optional decode-ahead on one worker thread.

    ``decode(key)`` must return a new array (the cache keeps it) and be safe to call from the worker;
    the main thread's own decoder should be a separate object from the worker's when the decoder holds
    buffers (pass ``worker_decode``).
    """

    def __init__(self, decode, *, max_bytes: int = 256 << 20, worker_decode=None):
        self.decode = decode
        self.worker_decode = worker_decode or decode
        self.max_bytes = int(max_bytes)
        self._items: collections.OrderedDict = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self._wanted: collections.deque = collections.deque()
        self._wake = threading.Condition(self._lock)
        self._thread = None
        self._stop = False
        self._inflight = None           # the key the worker is decoding now
        self.hits = 0
        self.misses = 0
        self.errors: list = []

    # -- main thread ---------------------------------------------------------------------------------
    def get(self, key):
        """The decoded frame for ``key``: from the cache, else decoded now (and kept).

        When the worker is decoding that very key, waits for it rather than decoding it twice.
        """
        with self._lock:
            while self._inflight == key:
                self._wake.wait(timeout=1.0)
            arr = self._items.get(key)
            if arr is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return arr
            self.misses += 1
        arr = self.decode(key)
        self._put(key, arr)
        return arr

    def prefetch(self, keys) -> None:
        """Ask the worker to decode these keys (in order), replacing any earlier request."""
        with self._lock:
            self._wanted.clear()
            self._wanted.extend(k for k in keys if k not in self._items)
            if self._wanted and self._thread is None:
                self._stop = False
                self._thread = threading.Thread(target=self._work, name="deep4d-prefetch", daemon=True)
                self._thread.start()
            self._wake.notify()

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0
            self._wanted.clear()

    def close(self) -> None:
        with self._lock:
            self._stop = True
            self._wanted.clear()
            self._wake.notify()
            t = self._thread
        if t is not None:
            t.join(timeout=5)
        self._thread = None

    def __contains__(self, key) -> bool:
        with self._lock:
            return key in self._items

    @property
    def nbytes(self) -> int:
        return self._bytes

    # -- both ----------------------------------------------------------------------------------------
    def _put(self, key, arr) -> None:
        with self._lock:
            if key in self._items:
                return
            self._items[key] = arr
            self._bytes += arr.nbytes
            while self._bytes > self.max_bytes and len(self._items) > 1:
                _, old = self._items.popitem(last=False)
                self._bytes -= old.nbytes

    # -- worker --------------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._lock:
                while not self._wanted and not self._stop:
                    self._wake.wait(timeout=1.0)
                    if not self._wanted and not self._stop:
                        # Idle for a while: end the thread; the next prefetch starts a new one.
                        self._thread = None
                        return
                if self._stop:
                    return
                key = self._wanted.popleft()
                if key in self._items:
                    continue
                self._inflight = key
            try:
                arr = self.worker_decode(key)
            except Exception as e:  # reported to the main thread, never raised in the worker
                self.errors.append(f"{key}: {e}")
                arr = None
            if arr is not None:
                self._put(key, arr)
            with self._lock:
                self._inflight = None
                self._wake.notify_all()
