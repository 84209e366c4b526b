"""Blender as a child process, for the work that needs it outside Blender (the report's renders, exports).

The engine never imports bpy.  When a command needs Blender it runs one of the scripts in the extension's
``blender_child/`` folder in a child process, with either

* a Blender binary the user names (``--blender PATH`` on the command line, else ``$DEEP4D_BLENDER``), run as
  ``PATH -b --factory-startup --python-exit-code 1 --python SCRIPT -- ARGS``; or
* the bpy module, when this Python has it (the training Python does: ``pip install bpy``), run as
  ``python SCRIPT -- ARGS``.

Where neither exists, :func:`blender_command` raises one line saying so.  Every script reads its own arguments
after ``--`` (:func:`script_args` is what they call), so both ways pass the same list.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

from .errors import Deep4DError

ENV = "DEEP4D_BLENDER"
# The extension's root: deep4d_addon/core/blender.py -> the folder holding deep4d_addon/ and blender_child/.
EXTENSION_ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = EXTENSION_ROOT / "blender_child"


class NoBlender(Deep4DError):
    """Neither a Blender binary nor the bpy module is there to run a script with."""


def has_bpy() -> bool:
    """Whether this Python can ``import bpy`` (looked up, not imported: importing it takes seconds)."""
    try:
        return importlib.util.find_spec("bpy") is not None
    except (ImportError, ValueError):
        return False


def script_path(name: str) -> Path:
    path = SCRIPTS / name
    if not path.is_file():
        raise Deep4DError(f"{path}: the extension's Blender script is missing (a broken install?)")
    return path


def blender_command(script: str, args=(), blender: str | None = None) -> list[str]:
    """The command line that runs ``blender_child/<script>`` with ``args`` in Blender (see the module)."""
    path = script_path(script)
    binary = blender or os.environ.get(ENV) or None
    if binary:
        exe = Path(binary).expanduser()
        if not exe.is_file() or not os.access(exe, os.X_OK):
            where = "--blender" if blender else f"${ENV}"
            raise NoBlender(f"{exe}: not an executable Blender binary (given by {where})")
        return [str(exe), "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(path), "--",
                *map(str, args)]
    if has_bpy():
        return [sys.executable, str(path), "--", *map(str, args)]
    raise NoBlender("no Blender to run: this Python has no bpy module (pip install bpy==5.0.1) and no Blender "
                    f"binary was named (--blender PATH or ${ENV})")


def script_args(argv=None) -> list[str]:
    """A child script's own arguments: those after ``--`` (what :func:`blender_command` passes)."""
    argv = list(sys.argv if argv is None else argv)
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in (text or "").splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def run_script(script: str, args=(), *, blender: str | None = None, timeout: float | None = None,
               cancel=None, poll: float = 0.2) -> str:
    """Run ``blender_child/<script>`` with ``args``; its stdout.  ``cancel``: a callable polled while it
    runs (e.g. :meth:`CancelWatch.check`), which may raise to stop it (the child is terminated first).  A
    failure raises one line: the script's last line on stderr (or stdout), with its exit status."""
    cmd = blender_command(script, args, blender)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("DEEP4D_CANCEL_ON_STDIN", None)
    t0 = time.monotonic()
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                          text=True, env=env, cwd=str(EXTENSION_ROOT)) as proc:
        try:
            while True:
                try:
                    out, err = proc.communicate(timeout=poll)
                    break
                except subprocess.TimeoutExpired:
                    if cancel is not None:
                        cancel()
                    if timeout is not None and time.monotonic() - t0 > timeout:
                        raise Deep4DError(f"Blender ({script}) ran past {timeout:.0f} s and was stopped")
        except BaseException:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
            raise
    if proc.returncode != 0:
        why = _last_line(err) or _last_line(out) or "no message"
        raise Deep4DError(f"Blender ({script}) failed with exit status {proc.returncode}: {why}")
    return out
