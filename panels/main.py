"""The Deep4D sidebar: importing captures, the active character's playback, the running job."""
import bpy

from .. import character, jobs
from ..deep4d_addon import describe


class DEEP4D_PT_main(bpy.types.Panel):
    bl_idname = "DEEP4D_PT_main"
    bl_label = "Deep4D"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Deep4D"

    def draw(self, context):
        layout = self.layout
        col = layout.column(align=True)
        col.operator("deep4d.import_capture", icon='IMPORT')
        col.operator("deep4d.import_mesh_folder", icon='FILE_FOLDER')
        col.operator("deep4d.import_scene_sequence", icon='MESH_DATA')
        col.operator("deep4d.synthesize_capture", icon='ARMATURE_DATA')

        s = context.scene.deep4d
        if s.job_running:
            box = layout.box()
            box.label(text=s.job_label)
            box.progress(factor=s.job_progress, type='BAR', text=s.job_message or "working")
            box.operator("deep4d.cancel_job", icon='CANCEL')
        elif s.job_message and s.job_message != "done":
            layout.label(text=s.job_message, icon='ERROR')


class DEEP4D_PT_character(bpy.types.Panel):
    bl_idname = "DEEP4D_PT_character"
    bl_label = "Character"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Deep4D"
    bl_parent_id = "DEEP4D_PT_main"

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.deep4d.is_character

    def draw(self, context):
        layout = self.layout
        s = context.active_object.deep4d
        layout.prop(s, "capture_dir")
        layout.label(text=f"{len(s.sequences)} sequence(s), {sum(q.frames for q in s.sequences)} frames, "
                          f"{s.num_vertices} vertices")
        pose = character.pose_input(context.active_object)
        if pose is not None:
            lines = describe.panel_lines(pose["kind"], pose["joints"])
            if pose["mocap"]:
                layout.label(text=lines[0])
            else:                   # a landmark capture: what its models cannot do, said beside the character
                col = layout.box().column(align=True)
                for i, line in enumerate(lines):
                    col.label(text=line, icon='INFO' if i == 0 else 'BLANK1')
        layout.prop(s, "playback")
        if s.playback != 'NONE':
            layout.prop(s, "sequence")
            layout.prop(s, "frame_start")
        if s.playback == 'MODEL' and s.texture is not None:
            col = layout.column(align=True)
            col.prop(s, "viewport_texture")
            col.prop(s, "render_texture")
        if s.status:
            layout.label(text=s.status, icon='ERROR')

        box = layout.box()
        box.label(text="Model", icon='NETWORK_DRIVE')
        if s.model_dir:
            box.prop(s, "model_dir", text="")
            for line in s.model_info.split("; "):      # describe_model: one part a line
                box.label(text=line)
        else:
            box.label(text="No model yet: train one or load a model folder")
        row = box.row(align=True)
        row.operator("deep4d.train", icon='PLAY')
        row.operator("deep4d.load_model", icon='FILE_FOLDER')


classes = (DEEP4D_PT_main, DEEP4D_PT_character)
