"""Long engine work in a child process: ``python -m deep4d_addon COMMAND … --json-progress``.

The child prints JSON lines (``{"event": "progress", …}`` and a final ``{"event": "result", …}``); reader
threads put them on a queue and a ``bpy.app.timers`` callback drains it on the main thread, updates
``Scene.deep4d`` for the panel's progress bar and, when the child ends, calls the job's completion callback
there (never touching Blender data from a thread).  Timers do not run in background mode (``blender -b``),
so there :func:`run_blocking` waits for the child and prints its progress instead.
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

ENGINE_ROOT = os.path.dirname(os.path.abspath(__file__))  # the folder that holds deep4d_addon/


class Job:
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
        self._cancel_time = None

    def command(self) -> list[str]:
        return [self.python, "-m", "deep4d_addon", *self.argv]

    def start(self) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = ENGINE_ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env["PYTHONUNBUFFERED"] = "1"
        try:
            self.proc = subprocess.Popen(self.command(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                         text=True, encoding="utf-8", errors="replace", env=env, cwd=ENGINE_ROOT)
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
        kind = event.get("event")
        self.last_event = event
        if kind == "progress":
            total = event.get("total") or 0
            self.progress = event["done"] / total if total else 0.0
            self.message = f"{event.get('stage', '')} {event['done']}/{total}" if total else event.get("stage", "")
        elif kind == "epoch":
            epochs = event.get("epochs") or 0
            self.progress = event["epoch"] / epochs if epochs else 0.0
            part = event.get("part")
            msg = (f"{part} " if part else "") + f"epoch {event['epoch']}/{epochs}"
            if event.get("stage"):
                msg += f" ({event['stage']})"
            if event.get("val_rmse") is not None:
                msg += f", validation {1000 * float(event['val_rmse']):.1f} mm"
            if event.get("val_psnr") is not None:
                msg += f", validation {float(event['val_psnr']):.1f} dB"
            if event.get("eta_s") is not None:
                msg += f", {float(event['eta_s']):.0f} s left"
            self.message = msg
        elif kind == "result":
            self.result = {k: v for k, v in event.items() if k != "event"}

    def poll(self) -> bool:
        """Handle what the child printed; True while it is still running."""
        self._drain(block=False)
        if self.proc.poll() is None:
            # A cancelled child gets time to save its checkpoint, then is killed.
            if self._cancel_time is not None and time.monotonic() - self._cancel_time > 60:
                self.proc.kill()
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
        if self.cancelled:
            self.error = f"{self.label}: cancelled"
        elif rc != 0 or self.result is None:
            last = [l for l in self.tail if l.strip()]
            reason = last[-1] if last else f"exit status {rc}"
            if reason.startswith("error: "):
                reason = reason[len("error: "):]
            self.error = f"{self.label} failed: {reason}"
            if len(last) > 1 and not last[-1].startswith("error: "):
                print(f"Deep4D: {self.label}: last output of the child process:\n" + "\n".join(last))

    def cancel(self) -> None:
        """Ask the child to stop (SIGTERM: it saves what it has and exits); :meth:`poll` sees it end."""
        if self.proc is not None and self.proc.poll() is None:
            self.cancelled = True
            self._cancel_time = time.monotonic()
            self.proc.terminate()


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
