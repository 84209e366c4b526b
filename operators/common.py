"""What every Deep4D operator does the same way: report a failure, run a child-process job."""
from __future__ import annotations

import os

import bpy

from .. import character, jobs, playstate
from ..deep4d_addon.core.errors import Deep4DError
from ..deep4d_addon.io.capture_format import CAPTURE_JSON


def active_character(context):
    """The active object when it is a Deep4D character, else None."""
    obj = context.active_object
    return obj if obj is not None and obj.type == 'MESH' and obj.deep4d.is_character else None


class OnCharacter:
    """Mixin: the operator runs on the active Deep4D character."""

    @classmethod
    def poll(cls, context):
        return active_character(context) is not None


class CharacterJob:
    """Mixin: a dialog of the operator's settings, then a child-process job on the active character (one job
    at a time)."""

    @classmethod
    def poll(cls, context):
        return active_character(context) is not None and jobs.current() is None

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)


class ModelJob:
    """Mixin: the operator starts a child-process job on the active character's model (one job at a time)."""

    @classmethod
    def poll(cls, context):
        obj = active_character(context)
        return obj is not None and bool(obj.deep4d.model_dir) and jobs.current() is None


def capture_of(obj) -> str:
    """The character's capture folder; a Deep4DError naming it when it holds no capture."""
    capture = character.resolve_path(obj.deep4d.capture_dir, obj)
    if not os.path.isfile(os.path.join(capture, CAPTURE_JSON)):
        raise Deep4DError(f"{obj.name}: capture folder not found: {capture}")
    return capture


def refresh(context, obj) -> None:
    """Show what the character plays now (after its settings changed)."""
    playstate.refresh_object(context.scene, obj)


def fail(op, message: str):
    """Report an error the way Blender shows it and cancel (never FINISHED after an error)."""
    op.report({'ERROR'}, message)
    return {'CANCELLED'}


def float_problem(value, what: str, lo: float | None = None, hi: float | None = None, *,
                  above: bool = False) -> str:
    """Why a float property or argument is unusable ("" when it is fine): it must be finite and in range,
    never checked with a bare comparison (``nan > 0`` is false, so a NaN slipped past ``if x > 0``).
    ``above``: strictly greater than ``lo``."""
    import math
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    ok = math.isfinite(x) and (lo is None or (x > lo if above else x >= lo)) and (hi is None or x <= hi)
    if ok:
        return ""
    if lo is not None and hi is not None:
        want = f"a finite number from {lo:g} to {hi:g}"
    elif lo is not None:
        want = f"a finite number above {lo:g}" if above else f"a finite number of at least {lo:g}"
    else:
        want = "a finite number"
    return f"{what} must be {want}, got {value!r}"


def launch(op, job: jobs.Job, done_message):
    """Run ``job``: to the end in background mode (``done_message()`` is reported), else in the UI's
    background with the panel's progress bar."""
    try:
        if bpy.app.background:
            jobs.run_blocking(job)
            if job.error:
                return fail(op, job.error)
            op.report({'INFO'}, done_message())
            return {'FINISHED'}
        jobs.start(job)
    except RuntimeError as e:
        return fail(op, str(e))
    op.report({'INFO'}, f"{job.label} started; progress is in the Deep4D panel")
    return {'FINISHED'}
