"""Progress reporting shared by the CLI, the training subprocess and Blender.

Engine functions take an optional ``progress(stage, done, total)`` callable.  The CLI passes one of the
reporters below: :class:`ConsoleProgress` for people (a line every few percent on stderr) or
:class:`JsonProgress` for programs (one JSON object a line on stdout, what the Blender operators read).
"""
from __future__ import annotations

import json
import sys
import time


class ConsoleProgress:
    """Human-readable progress on stderr, throttled so logs stay short on farms and in CI."""

    def __init__(self, stream=None, min_interval: float = 1.0):
        self.stream = stream or sys.stderr
        self.min_interval = min_interval
        self._last = {}
        self._start = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = time.monotonic()
        self._start.setdefault(stage, now)
        last = self._last.get(stage)
        finished = total and done >= total
        if not finished and last is not None and now - last < self.min_interval:
            return
        self._last[stage] = now
        elapsed = now - self._start[stage]
        if total:
            pct = 100.0 * done / total
            eta = elapsed / done * (total - done) if done else 0.0
            msg = f"{stage}: {done}/{total} ({pct:.0f}%)"
            if not finished and done:
                msg += f", about {eta:.0f} s left"
            elif finished:
                msg += f" in {elapsed:.1f} s"
        else:
            msg = f"{stage}: {done}"
        print(msg, file=self.stream, flush=True)


class JsonProgress:
    """``{"event": "progress", "stage": ..., "done": ..., "total": ...}`` lines on stdout."""

    def __init__(self, stream=None, min_interval: float = 0.2):
        self.stream = stream or sys.stdout
        self.min_interval = min_interval
        self._last = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = time.monotonic()
        last = self._last.get(stage)
        if not (total and done >= total) and last is not None and now - last < self.min_interval:
            return
        self._last[stage] = now
        self.emit({"event": "progress", "stage": stage, "done": int(done), "total": int(total)})

    def emit(self, obj: dict) -> None:
        self.stream.write(json.dumps(obj) + "\n")
        self.stream.flush()


def null_progress(stage: str, done: int, total: int) -> None:
    pass
