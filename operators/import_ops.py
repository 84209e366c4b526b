"""Import operators: a capture folder, a folder of per-frame meshes, a mesh sequence in the scene, and the
synthetic capture generator.  Long ones run the engine's CLI in a child process (see ``jobs.py``) with a
progress bar; in background mode they block and print progress."""
from __future__ import annotations

import os

import bpy

from .. import character, jobs
from ..deep4d_addon.core.errors import Deep4DError
from .common import fail as _fail, float_problem, launch


def _run_job(op, context, label: str, argv: list[str], capture_dir: str, refresh_only: bool = False):
    """Start (or, in background mode, run to the end) an engine job that writes ``capture_dir``, then load
    the capture as the character (or refresh the character of that capture when sequences were appended)."""
    def on_done(job):
        ctx = bpy.context
        if job.error:
            print(f"Deep4D: {job.error}")
            return
        try:
            obj = _character_of(ctx.scene, capture_dir) if refresh_only else None
            if obj is not None:
                _refresh_sequences(obj)
            else:
                character.build_character(ctx, capture_dir)
        except Deep4DError as e:
            job.error = f"{label}: {e}"
            print(f"Deep4D: {job.error}")
            return
        note = character.pose_input_note((job.result or {}).get("pose_input"))
        if note and not bpy.app.background:     # the operator has reported already; the panel says it too
            print(f"Deep4D: {label}: {note}")

    job = jobs.Job(label, argv, on_done=on_done, scene=context.scene)
    return launch(op, job, lambda: _with_note(f"{label}: done ({capture_dir})", job.result))


def _with_note(text: str, summary) -> str:
    """A report, and the note of a capture whose models mocap cannot drive (see deep4d_addon/io/describe.py)."""
    note = character.pose_input_note((summary or {}).get("pose_input"))
    return f"{text}; {note}" if note else text


def _character_of(scene, capture_dir: str):
    want = os.path.normpath(os.path.abspath(capture_dir))
    for obj in scene.objects:
        if obj.deep4d.is_character and character.resolve_path(obj.deep4d.capture_dir, obj) == want:
            return obj
    return None


def _refresh_sequences(obj) -> None:
    from ..deep4d_addon.io.capture import Capture
    cap = Capture.open(character.resolve_path(obj.deep4d.capture_dir, obj))
    s = obj.deep4d
    s.sequences.clear()
    for seq in cap.sequences:
        item = s.sequences.add()
        item.name = seq.name
        item.frames = seq.frames


class DEEP4D_OT_import_capture(bpy.types.Operator):
    """Load a Deep4D capture folder into the scene as the character object"""
    bl_idname = "deep4d.import_capture"
    bl_label = "Import Capture"
    bl_options = {'REGISTER', 'UNDO'}

    directory: bpy.props.StringProperty(name="Capture Folder", description="Folder holding capture.json",
                                        subtype='DIR_PATH')
    filter_folder: bpy.props.BoolProperty(default=True, options={'HIDDEN'})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        if not self.directory:
            return _fail(self, "Choose a capture folder")
        try:
            obj = character.build_character(context, bpy.path.abspath(self.directory))
        except Deep4DError as e:
            return _fail(self, str(e))
        self.report({'INFO'}, _with_note(f"Imported {obj.name}: {len(obj.deep4d.sequences)} sequence(s)",
                                         {"pose_input": character.pose_input(obj)}))
        return {'FINISHED'}


_UP_ITEMS = [('Y', "Y Up", "Source files are Y up (OBJ, PLY and BVH usually are)"),
             ('Z', "Z Up", "Source files are already Z up, like Blender")]


class DEEP4D_OT_import_mesh_folder(bpy.types.Operator):
    """Import a folder of per-frame OBJ/PLY meshes with one texture per frame as a capture sequence"""
    bl_idname = "deep4d.import_mesh_folder"
    bl_label = "Import Mesh Folder"

    directory: bpy.props.StringProperty(name="Mesh Folder", subtype='DIR_PATH',
                                        description="Folder with one mesh file per frame")
    filter_folder: bpy.props.BoolProperty(default=True, options={'HIDDEN'})
    capture_dir: bpy.props.StringProperty(
        name="Capture Folder", subtype='DIR_PATH',
        description="Where the capture is written (empty: beside the mesh folder, named <folder>_capture)")
    skeleton: bpy.props.StringProperty(name="Skeleton", subtype='FILE_PATH',
                                       description="BVH file or joints array (.npy, .csv); empty: landmark vertices of "
                                                   "the mesh, and no mocap can drive its models")
    texture_dir: bpy.props.StringProperty(name="Texture Folder", subtype='DIR_PATH',
                                          description="One image per frame (empty: from the OBJ materials "
                                                      "or images named like the meshes)")
    sequence_name: bpy.props.StringProperty(name="Sequence Name", description="Empty: the folder's name")
    append: bpy.props.BoolProperty(name="Append", description="Add the sequence to an existing capture")
    up_axis: bpy.props.EnumProperty(name="Up Axis", items=_UP_ITEMS, default='Y')
    scale: bpy.props.FloatProperty(name="Scale", description="Source units to metres", default=1.0,
                                   min=1e-6, soft_max=100.0)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        src = bpy.path.abspath(self.directory)
        if not src or not os.path.isdir(src):
            return _fail(self, f"Mesh folder not found: {src or '(none)'}")
        out = bpy.path.abspath(self.capture_dir) if self.capture_dir else \
            os.path.normpath(src) + "_capture"
        why = float_problem(self.scale, "Scale", 0.0, above=True)
        if why:
            return _fail(self, why)
        argv = ["import", src, out, "--up", self.up_axis, "--scale", repr(self.scale)]
        if self.skeleton:
            argv += ["--skeleton", bpy.path.abspath(self.skeleton)]
        if self.texture_dir:
            argv += ["--texture-dir", bpy.path.abspath(self.texture_dir)]
        if self.sequence_name:
            argv += ["--name", self.sequence_name]
        if self.append:
            argv += ["--append"]
        return _run_job(self, context, "Import meshes", argv, out, refresh_only=self.append)


class DEEP4D_OT_synthesize_capture(bpy.types.Operator):
    """Generate a synthetic capture (a person in loose clothes walking, running, jumping and waving)"""
    bl_idname = "deep4d.synthesize_capture"
    bl_label = "Synthetic Capture"

    directory: bpy.props.StringProperty(name="Output Folder", subtype='DIR_PATH',
                                        description="Folder the capture is written to")
    preset: bpy.props.EnumProperty(name="Preset", default='demo', items=[
        ('tiny', "Tiny", "Under 1k vertices, 2 short sequences, 64² textures (seconds)"),
        ('demo', "Demo", "About 4k vertices, 4 sequences, 256² textures (a few minutes)"),
        ('full', "Full", "Paper scale: about 3.5k vertices, 1,800 frames, 1024² textures")])
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0)
    bvh_files: bpy.props.StringProperty(name="BVH Files",
                                        description="Optional BVH files (separated by ';') driving the character "
                                                    "instead of the built-in motions")
    overwrite: bpy.props.BoolProperty(name="Overwrite", description="Replace the output folder if it exists")

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        if not self.directory:
            return _fail(self, "Choose an output folder")
        out = bpy.path.abspath(self.directory)
        argv = ["synth", out, "--preset", self.preset, "--seed", str(self.seed)]
        bvhs = [bpy.path.abspath(p.strip()) for p in self.bvh_files.split(";") if p.strip()]
        for p in bvhs:
            if not os.path.isfile(p):
                return _fail(self, f"BVH file not found: {p}")
        if bvhs:
            argv += ["--bvh", *bvhs]
        if self.overwrite:
            argv += ["--overwrite"]
        return _run_job(self, context, "Synthetic capture", argv, out)


class DEEP4D_OT_import_scene_sequence(bpy.types.Operator):
    """Turn the active mesh-sequence object (Alembic, USD, Mesh Cache…) into a capture sequence, evaluating
    it frame by frame over the scene's frame range"""
    bl_idname = "deep4d.import_scene_sequence"
    bl_label = "Capture From Object"

    capture_dir: bpy.props.StringProperty(name="Capture Folder", subtype='DIR_PATH',
                                          description="Where the capture is written")
    sequence_name: bpy.props.StringProperty(name="Sequence Name", description="Empty: the object's name")
    texture_dir: bpy.props.StringProperty(
        name="Texture Folder", subtype='DIR_PATH',
        description="Image sequence, one image per frame (empty: the object's image-sequence texture, if any)")
    skeleton: bpy.props.StringProperty(name="Skeleton", subtype='FILE_PATH',
                                       description="BVH or joints array in the object's space; empty: landmark "
                                                   "vertices of the mesh, and no mocap can drive its models")
    frame_start: bpy.props.IntProperty(name="Start", default=1)
    frame_end: bpy.props.IntProperty(name="End", default=250)
    append: bpy.props.BoolProperty(name="Append", description="Add the sequence to an existing capture")
    load: bpy.props.BoolProperty(name="Load Character", default=True,
                                 description="Load the capture as a character when done")

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == 'MESH'

    def invoke(self, context, event):
        self.frame_start = context.scene.frame_start
        self.frame_end = context.scene.frame_end
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        from .. import scene_import
        obj = context.active_object
        if not self.capture_dir:
            return _fail(self, "Choose a capture folder to write")
        out = bpy.path.abspath(self.capture_dir)
        try:
            summary = scene_import.capture_from_object(
                context, obj, out, frame_start=self.frame_start, frame_end=self.frame_end,
                name=self.sequence_name or None, texture_dir=bpy.path.abspath(self.texture_dir) or None,
                skeleton=bpy.path.abspath(self.skeleton) or None, append=self.append)
            if self.load:
                existing = _character_of(context.scene, out) if self.append else None
                if existing is not None:
                    _refresh_sequences(existing)
                else:
                    character.build_character(context, out)
        except Deep4DError as e:
            return _fail(self, str(e))
        self.report({'INFO'}, _with_note(f"Captured {summary['frames']} frames of {obj.name} into {out}", summary))
        return {'FINISHED'}


classes = (DEEP4D_OT_import_capture, DEEP4D_OT_import_mesh_folder, DEEP4D_OT_synthesize_capture,
           DEEP4D_OT_import_scene_sequence)
