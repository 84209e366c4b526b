"""What every Deep4D operator does the same way: report a failure, run a child-process job."""
from __future__ import annotations

import bpy

from .. import jobs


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
