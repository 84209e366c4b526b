"""Cancelling long work: one request flag, set by a signal or by a message from the parent process.

Three ways to ask a child (``python -m deep4d_addon …``) to stop, all handled by the same path (the work
checks :attr:`CancelWatch.requested` between steps, saves what it has and exits):

* SIGTERM or SIGINT (shells, farms, ``kill``); on Windows, where ``Popen.terminate()`` is TerminateProcess and
  no handler runs, this path does not exist, hence:
* a line ``cancel`` on the child's stdin, when the child was started with ``DEEP4D_CANCEL_ON_STDIN=1`` in its
  environment (the Blender add-on's jobs do this);
* the end of that stdin (the parent closed the pipe or died: Blender was closed), treated as a cancel request
  so no orphan child keeps training.

A cancelled command exits with status 128 + the signal number; a request by message counts as SIGTERM (143).
"""
from __future__ import annotations

import os
import signal
import sys
import threading

from .errors import Deep4DError

STDIN_ENV = "DEEP4D_CANCEL_ON_STDIN"
CANCEL_LINE = "cancel"
REQUEST = "request"             # what :attr:`CancelWatch.requested` says for a cancel by message


class Cancelled(Deep4DError):
    """Work stopped on request after saving what it could; ``exit_status`` is what the CLI exits with."""

    def __init__(self, message: str, signum: int = int(signal.SIGTERM)):
        super().__init__(message)
        self.signum = int(signum)

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


class CancelWatch:
    """Context manager: while active, SIGTERM/SIGINT (main thread only) and, when enabled, a ``cancel`` line
    or the end of stdin set :attr:`requested` ("SIGTERM", "SIGINT" or "request").  Nothing is raised from a
    handler: the work polls the flag between steps (:meth:`check` raises :class:`Cancelled` for it)."""

    def __init__(self, stdin: bool | None = None):
        self.stdin = os.environ.get(STDIN_ENV) == "1" if stdin is None else bool(stdin)
        self.requested: str | None = None
        self.signum: int | None = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except (ValueError, OSError):     # not the main thread
                pass
        if self.stdin:
            threading.Thread(target=self._read_stdin, name="deep4d-cancel", daemon=True).start()
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()
        return False

    def _handle(self, signum, frame):
        self.request(signal.Signals(signum).name, int(signum))

    def request(self, why: str = REQUEST, signum: int = int(signal.SIGTERM)) -> None:
        """Ask the work to stop (the first request wins)."""
        if self.requested is None:
            self.requested, self.signum = why, int(signum)

    def _read_stdin(self) -> None:
        stream = sys.stdin
        try:
            for line in stream:
                if line.strip().lower() == CANCEL_LINE:
                    self.request()
                    return
        except (OSError, ValueError):
            pass
        self.request()            # end of stdin: the parent is gone

    def check(self, what: str = "work") -> None:
        """Raise :class:`Cancelled` if a stop was requested."""
        if self.requested is not None:
            raise Cancelled(f"{what} cancelled ({self.describe()})", self.signum or int(signal.SIGTERM))

    def describe(self) -> str:
        return "by request" if self.requested == REQUEST else f"by {self.requested}"
