"""What every Deep4D operator does the same way: report a failure, run a child-process job."""
from __future__ import annotations

import bpy

from .. import jobs


def active_character(context):
    """The active object when it is a Deep4D character, else None."""
    obj = context.active_object
    return obj if obj is not None and obj.type == 'MESH' and obj.deep4d.is_character else None


class OnCharacter:
    """Mixin: the operator runs on the active Deep4D character."""

    @classmethod
    def poll(cls, context):
        return active_character(context) is not None


def refresh(context, obj) -> None:
    """Show what the character plays now (after its settings changed)."""
    from .. import handlers
    handlers.refresh_object(context.scene, obj)


def fail(op, message: str):
    """Report an error the way Blender shows it and cancel (never FINISHED after an error)."""
    op.report({'ERROR'}, message)
    return {'CANCELLED'}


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
