"""Progress reporting shared by the CLI, the training subprocess and Blender.

Engine functions take an optional ``progress(stage, done, total)`` callable.  The CLI passes one of the
reporters below: :class:`ConsoleProgress` for people (a line every second or so on stderr) or
:class:`JsonProgress` for programs (one ``progress`` event a line on stdout, what the Blender operators
read).  Both build the same event (``deep4d_addon.core.events``) and show it through ``events.progress_text`` or
``events.emit``.

Every call is also a cancel point: inside the CLI's :class:`~deep4d_addon.core.cancel.CancelWatch`, a requested
cancel (SIGTERM, SIGINT, a ``cancel`` line on stdin) raises :class:`~deep4d_addon.core.cancel.Cancelled` from the
reporter, so the work stops between two frames and its ``with`` blocks clean up (a capture being written
leaves nothing behind).
"""
from __future__ import annotations

import sys
import time

from . import cancel, events


class _Reporter:
    """Throttling (at most a line per ``min_interval`` seconds and stage, and always the last) and the
    cancel check; subclasses say how an event is shown."""

    def __init__(self, min_interval: float):
        self.min_interval = min_interval
        self.clock = time.monotonic        # seconds; tests put a fake clock here
        self._last = {}
        self._start = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        watch = cancel.active()
        if watch is not None and watch.requested is not None:
            watch.check(at=f"{stage} {done}/{total}" if total else stage)
        now = self.clock()
        self._start.setdefault(stage, now)
        last = self._last.get(stage)
        finished = bool(total) and done >= total
        if not finished and last is not None and now - last < self.min_interval:
            return
        self._last[stage] = now
        event = {"event": "progress", "stage": stage, "done": int(done), "total": int(total)}
        elapsed = now - self._start[stage]
        if finished:
            event["elapsed_s"] = round(elapsed, 2)
        elif total and done:
            event["eta_s"] = round(elapsed / done * (total - done), 1)
        self.show(event)

    def show(self, event: dict) -> None:
        raise NotImplementedError


class ConsoleProgress(_Reporter):
    """Human-readable progress on stderr, throttled so logs stay short on farms and in CI."""

    def __init__(self, stream=None, min_interval: float = 1.0):
        super().__init__(min_interval)
        self.stream = stream or sys.stderr

    def show(self, event: dict) -> None:
        print(events.progress_text(event), file=self.stream, flush=True)


class JsonProgress(_Reporter):
    """``{"event": "progress", "stage": ..., "done": ..., "total": ...}`` lines on stdout."""

    def __init__(self, stream=None, min_interval: float = 0.2):
        super().__init__(min_interval)
        self.stream = stream or sys.stdout

    def show(self, event: dict) -> None:
        self.emit(event)

    def emit(self, obj: dict) -> None:
        events.emit(obj, self.stream)


def null_progress(stage: str, done: int, total: int) -> None:
    pass
