"""The decoded-frame cache: bounded, LRU, decodes ahead on a worker, never raises there."""
import threading
import time

import numpy as np

from deep4d_addon.playback.framecache import FrameCache


def test_bounded_lru_and_hits():
    calls = []
    cache = FrameCache(lambda k: calls.append(k) or np.full(1000, k, np.float32), max_bytes=3 * 4000)
    for k in (1, 2, 3, 1, 4):
        assert cache.get(k)[0] == k
    assert calls == [1, 2, 3, 4]          # 1 came from the cache
    assert 2 not in cache and 1 in cache  # 2 was the least recently used when 4 arrived
    assert cache.nbytes <= 3 * 4000 and cache.hits == 1 and cache.misses == 4


def test_prefetch_decodes_ahead_on_another_thread():
    main = threading.get_ident()
    threads = set()

    def worker(k):
        threads.add(threading.get_ident())
        time.sleep(0.01)
        return np.full(10, k, np.float32)

    cache = FrameCache(lambda k: np.full(10, -1, np.float32), worker_decode=worker)
    cache.prefetch([5, 6, 7])
    t0 = time.monotonic()
    while not all(k in cache for k in (5, 6, 7)):
        assert time.monotonic() - t0 < 5, "prefetch did not finish"
        time.sleep(0.01)
    assert cache.get(6)[0] == 6 and threads and main not in threads
    cache.close()


def test_worker_errors_are_collected_not_raised():
    def bad(k):
        raise ValueError("decoder exploded")
    cache = FrameCache(lambda k: np.zeros(1), worker_decode=bad)
    cache.prefetch([1])
    t0 = time.monotonic()
    while not cache.errors and time.monotonic() - t0 < 5:
        time.sleep(0.01)
    assert cache.errors and "decoder exploded" in cache.errors[0]
    assert cache.get(1).shape == (1,)     # the main thread still decodes
    cache.close()


def test_asking_for_the_frame_the_worker_is_decoding_waits_for_it():
    started, release = threading.Event(), threading.Event()
    main_calls = []

    def worker(k):
        started.set()
        release.wait(5)
        return np.full(10, k, np.float32)

    cache = FrameCache(lambda k: main_calls.append(k) or np.full(10, -1, np.float32), worker_decode=worker)
    cache.prefetch([3])
    assert started.wait(5)
    threading.Timer(0.1, release.set).start()
    assert cache.get(3)[0] == 3, "the main thread decoded the frame again instead of waiting for the worker"
    assert main_calls == []
    cache.close()


def test_two_workers_with_their_own_decoders_share_the_frames_wanted():
    seen = [[], []]
    both_busy = threading.Barrier(2, timeout=5)

    def worker(i):
        def decode(k):
            if not seen[i]:
                both_busy.wait()            # each worker's first frame: both run at once
            seen[i].append((k, threading.get_ident()))
            return np.full(10, k, np.float32)
        return decode

    cache = FrameCache(lambda k: np.full(10, -1, np.float32), worker_decode=[worker(0), worker(1)])
    cache.prefetch(list(range(8)))
    t0 = time.monotonic()
    while not all(k in cache for k in range(8)):
        assert time.monotonic() - t0 < 5, "prefetch did not finish"
        time.sleep(0.01)
    keys = [k for s in seen for k, _ in s]
    assert sorted(keys) == list(range(8)), "every frame decoded once"
    assert seen[0] and seen[1] and {t for _, t in seen[0]}.isdisjoint({t for _, t in seen[1]})
    cache.close()
