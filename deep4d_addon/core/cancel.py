"""Cancelling long work: one request flag, set by a signal or by a message from the parent process.

Four ways to ask a child (``python -m deep4d_addon …``) to stop, all handled by the same path (the work
checks :attr:`CancelWatch.requested` between steps, saves what it has and exits):

* SIGTERM or SIGINT (shells, farms, ``kill``); on Windows, where ``Popen.terminate()`` is TerminateProcess and
  no handler runs, this path does not exist, hence:
* a line ``cancel`` on the child's stdin, when the child was started with ``DEEP4D_CANCEL_ON_STDIN=1`` in its
  environment (the Blender add-on's jobs do this);
* the end of that stdin (the parent closed the pipe or died: Blender was closed), treated as a cancel request
  so no orphan child keeps training; so is, for such a child, a write to stdout that finds nobody reading
  (:func:`parent_gone`, from ``events.emit``), which can come first.

A cancelled command exits with status 128 + the signal number; a request by message (or the end of stdin)
counts as SIGTERM (143).  The first request wins; a second SIGINT (Ctrl-C twice) raises KeyboardInterrupt at
once, for work that has no cancel point for a while.  The child says on stderr, once, that it got the request
(``deep4d: cancel requested …``), before it reaches the next cancel point.

The CLI runs every command inside one watch (``cli.main``).  A watch entered while another is active (the
training loop's) shares the outer one's flag, so a request reaches whichever loop runs; :func:`active` is the
outermost watch, :func:`check_active` what progress reporters call between frames.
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

_lock = threading.Lock()
_outermost: "CancelWatch | None" = None
_stdin_reader: threading.Thread | None = None
_stdin_note: str | None = None   # what the stdin reader saw ("cancel" line, end of stdin) while no watch was active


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
    handler (but for a second SIGINT): the work polls the flag between steps (:meth:`check` raises
    :class:`Cancelled` for it).  ``label`` names the work in the message of :class:`Cancelled`."""

    def __init__(self, stdin: bool | None = None, label: str = "work"):
        self.stdin = os.environ.get(STDIN_ENV) == "1" if stdin is None else bool(stdin)
        self.label = label
        self._requested: str | None = None
        self._signum: int | None = None
        self._outer: CancelWatch | None = None
        self._old = {}

    @property
    def requested(self) -> str | None:
        return (self._outer or self)._requested

    @property
    def signum(self) -> int | None:
        return (self._outer or self)._signum

    def __enter__(self):
        global _outermost
        with _lock:
            if _outermost is not None and _outermost is not self:
                self._outer = _outermost          # nested: share the outer watch's flag and handlers
                return self
            _outermost = self
        for s in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except (ValueError, OSError):     # not the main thread
                pass
        if self.stdin:
            _start_stdin_reader()
            with _lock:
                note = _stdin_note
            if note is not None:
                self.request(note=note)
        return self

    def __exit__(self, *exc):
        global _outermost
        if self._outer is not None:
            return False
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()
        with _lock:
            if _outermost is self:
                _outermost = None
        return False

    def _handle(self, signum, frame):
        if signum == signal.SIGINT and self.requested is not None:
            raise KeyboardInterrupt          # Ctrl-C twice: stop now
        self.request(signal.Signals(signum).name, int(signum))

    def request(self, why: str = REQUEST, signum: int = int(signal.SIGTERM), note: str | None = None) -> None:
        """Ask the work to stop (the first request wins); says so once on stderr."""
        target = self._outer or self
        if target._requested is not None:
            return
        target._requested, target._signum = why, int(signum)
        text = note or f"by {why}"
        hint = " (Ctrl-C again to stop at once)" if why == "SIGINT" else ""
        try:
            # os.write: safe from a signal handler (no buffered stream whose lock the main thread may hold).
            os.write(2, f"deep4d: cancel requested {text}; stopping at the next step{hint}\n".encode())
        except OSError:
            pass

    def check(self, what: str | None = None, at: str | None = None) -> None:
        """Raise :class:`Cancelled` if a stop was requested (``at``: where the work was, for the message)."""
        if self.requested is not None:
            where = f" (at {at})" if at else ""
            raise Cancelled(f"{what or self.label} cancelled {self.describe()}{where}",
                            self.signum or int(signal.SIGTERM))

    def describe(self) -> str:
        return "by request" if self.requested == REQUEST else f"by {self.requested}"


def active() -> CancelWatch | None:
    """The outermost active watch (the CLI's), or None outside one."""
    return _outermost


def check_active(at: str | None = None) -> None:
    """Raise :class:`Cancelled` if the active watch has a request; nothing outside a watch."""
    w = _outermost
    if w is not None and w.requested is not None:
        w.check(at=at)


def _deliver(note: str) -> None:
    global _stdin_note
    with _lock:
        if _stdin_note is None:
            _stdin_note = note
        w = _outermost
    if w is not None:
        w.request(note=note)


def parent_gone(note: str) -> None:
    """The parent stopped reading our output (``events.emit`` saw the pipe break): for a child the parent
    manages (``STDIN_ENV`` set), the same request as the end of stdin; otherwise nothing (a shell pipe into
    ``head`` does not stop a training)."""
    if os.environ.get(STDIN_ENV) == "1":
        _deliver(note)


def _read_stdin() -> None:
    try:
        for line in sys.stdin:
            if line.strip().lower() == CANCEL_LINE:
                _deliver("by a 'cancel' line on stdin")
                return
    except (OSError, ValueError, AttributeError, TypeError):     # no stdin (None) or a closed one
        pass
    _deliver("by the end of stdin (the parent process is gone)")


def _start_stdin_reader() -> None:
    """One reader per process, whatever the number of watches: a line must not be read by a stale one."""
    global _stdin_reader
    with _lock:
        if _stdin_reader is not None:
            return
        _stdin_reader = threading.Thread(target=_read_stdin, name="deep4d-cancel", daemon=True)
    _stdin_reader.start()
