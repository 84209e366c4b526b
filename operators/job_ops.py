"""Operators about the running background job."""
import bpy

from .. import jobs


class DEEP4D_OT_cancel_job(bpy.types.Operator):
    bl_idname = "deep4d.cancel_job"
    bl_label = "Cancel"
    bl_description = "Stop the running Deep4D job; what it already finished is kept"

    @classmethod
    def poll(cls, context):
        return jobs.current() is not None

    def execute(self, context):
        job = jobs.current()
        jobs.cancel_current()
        label = job.label if job is not None else "Deep4D job"
        self.report({'INFO'}, f"{label}: cancelling; it stops after its current step (a training keeps a "
                              "checkpoint to resume from)")
        return {'FINISHED'}


classes = (DEEP4D_OT_cancel_job,)
