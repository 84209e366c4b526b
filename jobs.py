"""Long engine work in a child process: ``python -m deep4d_addon COMMAND … --json-progress``.

The child prints JSON lines (``{"event": "progress", …}`` and a final ``{"event": "result", …}``); reader
threads put them on a queue and a ``bpy.app.timers`` callback drains it on the main thread, updates
``Scene.deep4d`` for the panel's progress bar and, when the child ends, calls the job's completion callback
there (never touching Blender data from a thread).  Timers do not run in background mode (``blender -b``),
so there :func:`run_blocking` waits for the child and prints its progress instead.  The panel's text and
the console's lines are the engine's ``events.progress_text`` of the last event.

Cancel is a message, so it works the same on Windows (where ``Popen.terminate()`` is TerminateProcess and the
child could not save anything): the child runs with ``DEEP4D_CANCEL_ON_STDIN=1`` and its stdin a pipe;
:meth:`Job.cancel` writes ``cancel`` on it, the child stops at its next step (training saves a checkpoint)
and exits.  Only a child still running ``cancel_grace_s`` later is terminated, and killed
``terminate_grace_s`` after that.  Closing Blender closes the pipe, which the child takes as a cancel too.

Disabling the add-on (or Blender unregistering it) while a job runs leaves no orphan child:
:func:`unregister` sends the same cancel message, waits ``unregister_grace_s`` for the child to save and
exit, then terminates it (and kills it ``terminate_grace_s`` later); the job's completion callback does not run
(the add-on is gone), its timer is removed, and the console says what became of the work.
"""
from __future__ import annotations

import collections
import json
import os
import queue
import subprocess
import sys
import threading
import time

import bpy

from .deep4d_addon.core import events
from .deep4d_addon.core.cancel import CANCEL_LINE, STDIN_ENV

ENGINE_ROOT = os.path.dirname(os.path.abspath(__file__))  # the folder that holds deep4d_addon/


class Job:
    cancel_grace_s = 60.0      # after the cancel message: time to finish the step and save a checkpoint
    terminate_grace_s = 10.0   # after terminate(): then kill()
    unregister_grace_s = 5.0   # add-on disabled: the UI waits this long for the child to stop on the message

    def __init__(self, label: str, argv: list[str], *, python: str | None = None, on_done=None, scene=None,
                 json_flag: str | None = "--json-progress"):
        self.label = label
        self.argv = list(argv) + ([json_flag] if json_flag else [])   # `train` prints JSON lines anyway
        self.python = python or sys.executable
        self.on_done = on_done            # called on the main thread with (job) when the child ends
        self.scene_name = scene.name if scene is not None else None
        self.proc = None
        self.lines = queue.Queue()
        self.tail = collections.deque(maxlen=20)   # last lines of stderr, shown when the child fails
        self.result = None
        self.error = None
        self.cancelled = False
        self.progress = 0.0
        self.message = ""
        self._open_streams = 2
        self.last_event = None
        self.cancelled_event = None       # the child's own ``cancelled`` event, if it printed one
        self._cancel_time = None
        self._terminate_time = None

    def command(self) -> list[str]:
        return [self.python, "-m", "deep4d_addon", *self.argv]

    def start(self) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = ENGINE_ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env["PYTHONUNBUFFERED"] = "1"
        env[STDIN_ENV] = "1"          # cancel by a line on stdin (see cancel())
        try:
            self.proc = subprocess.Popen(self.command(), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, text=True, encoding="utf-8", errors="replace",
                                         env=env, cwd=ENGINE_ROOT)
        except OSError as e:
            raise RuntimeError(f"could not start {self.python}: {e}") from None
        threading.Thread(target=self._read, args=(self.proc.stdout, "out"), daemon=True).start()
        threading.Thread(target=self._read, args=(self.proc.stderr, "err"), daemon=True).start()

    def _read(self, stream, kind):
        for line in stream:
            self.lines.put((kind, line.rstrip("\n")))
        self.lines.put((kind, None))

    def _handle(self, kind, line) -> None:
        if kind == "err":
            self.tail.append(line)
            return
        try:
            event = json.loads(line)
        except ValueError:
            self.tail.append(line)
            return
        if not isinstance(event, dict):
            self.tail.append(line)
            return
        kind = event.get("event")
        self.last_event = event
        fraction = events.progress_fraction(event)
        if fraction is not None:
            self.progress = fraction
        if kind == "result":
            self.result = {k: v for k, v in event.items() if k != "event"}
            return
        if kind == "cancelled":
            self.cancelled_event = event
        if kind != "checkpoint":          # it would hide the epoch line until the next epoch
            text = events.progress_text(event)
            if text:
                self.message = text

    def poll(self) -> bool:
        """Handle what the child printed; True while it is still running."""
        self._drain(block=False)
        if self.proc.poll() is None:
            self._escalate()
            return True
        self._drain(block=True)   # what the readers still hold after the exit
        self._finish()
        return False

    def _drain(self, block: bool) -> None:
        while self._open_streams:
            try:
                kind, line = self.lines.get(timeout=2.0) if block else self.lines.get_nowait()
            except queue.Empty:
                return
            if line is None:
                self._open_streams -= 1
            else:
                self._handle(kind, line)

    def _finish(self) -> None:
        rc = self.proc.returncode
        self._close_stdin()
        if self.cancelled and rc == 0 and self.result is not None:
            self.cancelled = False        # it finished before it read the cancel: the result is complete
        if self.cancelled:
            ev = self.cancelled_event
            self.error = f"{self.label}: {events.progress_text(ev)}" if ev else f"{self.label}: cancelled"
        elif rc != 0 or self.result is None:
            last = [l for l in self.tail if l.strip()]
            reason = last[-1] if last else f"exit status {rc}"
            if reason.startswith("error: "):
                reason = reason[len("error: "):]
            self.error = f"{self.label} failed: {reason}"
            if len(last) > 1 and not last[-1].startswith("error: "):
                print(f"Deep4D: {self.label}: last output of the child process:\n" + "\n".join(last))

    def cancel(self) -> None:
        """Ask the child to stop: a ``cancel`` line on its stdin (it saves what it has and exits); :meth:`poll`
        sees it end, and terminates it only if it is still running ``cancel_grace_s`` later."""
        if self.proc is not None and self.proc.poll() is None and self._cancel_time is None:
            self.cancelled = True
            self._cancel_time = time.monotonic()
            self._send_cancel()

    def _send_cancel(self) -> None:
        stdin = self.proc.stdin
        if stdin is None:
            return
        try:
            stdin.write(CANCEL_LINE + "\n")
            stdin.flush()
        except (BrokenPipeError, OSError, ValueError):     # the child already ended (or closed its stdin)
            pass

    def _escalate(self) -> None:
        """The fallback for a child that does not stop on the message: terminate(), then kill()."""
        if self._cancel_time is None:
            return
        now = time.monotonic()
        if self._terminate_time is None:
            if now - self._cancel_time >= self.cancel_grace_s:
                self._terminate_time = now
                self.proc.terminate()
        elif now - self._terminate_time >= self.terminate_grace_s:
            self.proc.kill()

    def stop_now(self) -> int | None:
        """End the child before returning (the add-on is being disabled): the cancel message, up to
        ``unregister_grace_s`` for it to save and exit, then terminate() and, ``terminate_grace_s`` later,
        kill().  Returns its exit status (None: it could not be reaped)."""
        proc = self.proc
        if proc is None:
            return None
        if proc.poll() is None:
            self.cancel()
            for grace, escalate in ((self.unregister_grace_s, proc.terminate), (self.terminate_grace_s, proc.kill),
                                    (self.terminate_grace_s, None)):
                try:
                    proc.wait(timeout=grace)
                    break
                except subprocess.TimeoutExpired:
                    if escalate is None:
                        break
                    try:
                        escalate()
                    except OSError:
                        pass
        self._close_stdin()
        return proc.poll()

    def _close_stdin(self) -> None:
        stdin = self.proc.stdin if self.proc is not None else None
        if stdin is not None and not stdin.closed:
            try:
                stdin.close()
            except (BrokenPipeError, OSError, ValueError):
                pass


_current: Job | None = None


def current() -> Job | None:
    return _current


def _scene_settings(job: Job):
    scene = bpy.data.scenes.get(job.scene_name) if job.scene_name else None
    return scene.deep4d if scene is not None else None


def _redraw():
    wm = bpy.context.window_manager
    for win in wm.windows if wm else ():
        for area in win.screen.areas:
            if area.type == 'VIEW_3D':
                area.tag_redraw()


def _timer():
    global _current
    job = _current
    if job is None:
        return None
    if bpy.context.window_manager is not None and getattr(bpy.context.window_manager, "is_interface_locked", False):
        return 0.5
    running = job.poll()
    s = _scene_settings(job)
    if s is not None:
        s.job_progress = min(max(job.progress, 0.0), 1.0)
        s.job_message = job.message
    if running:
        _redraw()
        return 0.25
    _current = None
    if s is not None:
        s.job_running = False
        s.job_message = job.error or "done"
    if job.on_done is not None:
        job.on_done(job)
    _redraw()
    return None


def start(job: Job) -> None:
    """Run a job in the background of the UI (one at a time)."""
    global _current
    if _current is not None:
        raise RuntimeError(f"{_current.label} is still running; wait or cancel it")
    job.start()
    _current = job
    s = _scene_settings(job)
    if s is not None:
        s.job_running = True
        s.job_label = job.label
        s.job_progress = 0.0
        s.job_message = "starting"
    bpy.app.timers.register(_timer, first_interval=0.2)


def run_blocking(job: Job) -> Job:
    """Run a job to the end, printing progress (for background mode and scripts)."""
    job.start()
    last = None
    while job.poll():
        if job.message and job.message != last:
            print(f"Deep4D: {job.label}: {job.message}", flush=True)
            last = job.message
        try:
            job.proc.wait(timeout=0.2)
        except subprocess.TimeoutExpired:
            pass
    if job.on_done is not None:
        job.on_done(job)
    return job


def cancel_current() -> bool:
    job = _current
    if job is None:
        return False
    job.cancel()
    return True


def register():
    pass                    # jobs start from operators; nothing to set up


def unregister():
    """The add-on is being disabled: stop the running job's child (message, short wait, terminate) so none
    is left running, and forget the job (its completion callback belongs to the add-on being removed)."""
    global _current
    job, _current = _current, None
    if bpy.app.timers.is_registered(_timer):
        bpy.app.timers.unregister(_timer)
    if job is None:
        return
    rc = job.stop_now()
    job._drain(block=True)              # the child's last lines: its ``cancelled`` event, if it printed one
    kept = f": {events.progress_text(job.cancelled_event)}" if job.cancelled_event else ""
    print(f"Deep4D: {job.label}: stopped because the add-on was disabled{kept} (exit status {rc})")
    try:
        s = _scene_settings(job)
        if s is not None:
            s.job_running = False
            s.job_message = f"{job.label}: stopped because the add-on was disabled"
    except (AttributeError, ReferenceError):    # Blender is quitting: no scene to tell
        pass
