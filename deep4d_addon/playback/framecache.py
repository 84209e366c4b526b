"""A bounded cache of decoded frames with worker threads that decode ahead.

Used by the frame sources (:mod:`.playback`) for textures: while the timeline plays, the next frames are
decoded on worker threads (onnxruntime releases the GIL), so the main thread only copies finished arrays into
Blender.  The workers never see Blender data: they get keys, call a pure ``decode(key) -> np.ndarray`` and
store the result.  Everything here is plain Python + numpy.
"""
from __future__ import annotations

import collections
import threading
import time

IDLE_SECONDS = 1.0              # a worker with nothing to decode for this long ends (the next prefetch starts one)


class FrameCache:
    """LRU of decoded frames, bounded in bytes, with optional decode-ahead on worker threads.

    ``decode(key)`` must return a new array (the cache keeps it) and be safe to call from a worker; the main
    thread's own decoder should be a separate object from the workers' when the decoder holds buffers (pass
    ``worker_decode``: one callable, or a list of them, one per worker thread, each with its own decoder).
    Two workers with a one-thread decoder each get more frames a second out of two cores than one worker
    with a two-thread decoder (a 256^2 texture: 1.8-1.9 instead of 2.3-2.9 ms a frame).
    """

    def __init__(self, decode, *, max_bytes: int = 256 << 20, worker_decode=None):
        self.decode = decode
        if worker_decode is None:
            worker_decode = decode
        self.worker_decodes = list(worker_decode) if isinstance(worker_decode, (list, tuple)) else [worker_decode]
        if not self.worker_decodes:
            raise ValueError("worker_decode: at least one decoder")
        self.worker_decode = self.worker_decodes[0]
        self.max_bytes = int(max_bytes)
        self._items: collections.OrderedDict = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self._wanted: collections.deque = collections.deque()
        self._wake = threading.Condition(self._lock)
        self._threads = [None] * len(self.worker_decodes)
        self._stop = False
        self._inflight: set = set()     # the keys workers are decoding now
        self.hits = 0
        self.misses = 0
        self.errors: list = []

    # -- main thread ---------------------------------------------------------------------------------
    def get(self, key):
        """The decoded frame for ``key``: from the cache, else decoded now (and kept).

        When a worker is decoding that very key, waits for it rather than decoding it twice.
        """
        with self._lock:
            while key in self._inflight:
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
        """Ask the workers to decode these keys (in order), replacing any earlier request."""
        with self._lock:
            self._wanted.clear()
            self._wanted.extend(k for k in keys if k not in self._items and k not in self._inflight)
            if self._wanted:
                self._stop = False
                for i, t in enumerate(self._threads[:len(self._wanted)]):
                    if t is None:
                        t = self._threads[i] = threading.Thread(target=self._work, args=(i,),
                                                                name=f"deep4d-prefetch-{i}", daemon=True)
                        t.start()
            self._wake.notify_all()

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0
            self._wanted.clear()

    def close(self) -> None:
        with self._lock:
            self._stop = True
            self._wanted.clear()
            self._wake.notify_all()
            threads = [t for t in self._threads if t is not None]
        for t in threads:
            t.join(timeout=5)
        self._threads = [None] * len(self.worker_decodes)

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

    # -- workers -------------------------------------------------------------------------------------
    def _work(self, i: int) -> None:
        decode = self.worker_decodes[i]
        me = threading.current_thread()
        while True:
            with self._lock:
                idle_until = time.monotonic() + IDLE_SECONDS
                while not self._wanted and not self._stop:
                    left = idle_until - time.monotonic()
                    if left <= 0:
                        # Idle for a while: end the thread; the next prefetch starts a new one.
                        if self._threads[i] is me:
                            self._threads[i] = None
                        return
                    self._wake.wait(timeout=left)
                if self._stop:
                    return
                key = self._wanted.popleft()
                if key in self._items or key in self._inflight:
                    continue
                self._inflight.add(key)
            try:
                arr = decode(key)
            except Exception as e:  # reported to the main thread, never raised in the worker
                self.errors.append(f"{key}: {e}")
                arr = None
            if arr is not None:
                self._put(key, arr)
            with self._lock:
                self._inflight.discard(key)
                self._wake.notify_all()
