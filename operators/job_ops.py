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
        jobs.cancel_current()
        self.report({'INFO'}, "Deep4D job cancelled")
        return {'FINISHED'}


classes = (DEEP4D_OT_cancel_job,)
