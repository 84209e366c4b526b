"""Model operators: train (child process), attach a trained model folder, choose what plays."""
from __future__ import annotations

import os

import bpy

from .. import character, jobs
from ..deep4d_addon.core.errors import Deep4DError
from ..preferences import training_python
from .common import CharacterJob, OnCharacter, active_character, capture_of, refresh, fail as _fail, launch


_PRESETS = [('tiny', "Tiny", "A few epochs, small networks: seconds (tests)"),
            ('demo', "Demo", "The default for captures of a few hundred frames (minutes on a CPU)"),
            ('full', "Full", "Paper-scale captures; use a GPU")]


class DEEP4D_OT_train(CharacterJob, bpy.types.Operator):
    """Train the active character's model in a separate Python process with PyTorch, then load it"""
    bl_idname = "deep4d.train"
    bl_label = "Train"

    model_dir: bpy.props.StringProperty(
        name="Model Folder", subtype='DIR_PATH',
        description="Where the trained model is written (empty: beside the capture, named <capture>_model)")
    preset: bpy.props.EnumProperty(name="Preset", items=_PRESETS, default='demo')
    device: bpy.props.EnumProperty(name="Device", default='auto', items=[
        ('auto', "Automatic", "A CUDA GPU when the training Python has one, else the CPU"),
        ('cpu', "CPU", "Train on the CPU"), ('cuda', "CUDA", "Train on a CUDA GPU")])
    parts: bpy.props.EnumProperty(name="Parts", default='AUTO', items=[
        ('AUTO', "Automatic", "Shape and appearance when the capture has textures, else shape"),
        ('shape,appearance', "Shape and Appearance", "Pose2Shape, then Pose2Appearance on its latent codes"),
        ('shape', "Shape", "Pose2Shape only"),
        ('appearance', "Appearance", "Pose2Appearance only, added to the shape model already in the folder")])
    resume: bpy.props.BoolProperty(
        name="Resume", description="Continue a cancelled training from the checkpoint in the folder (or a finished "
                                   "one trained with Keep Checkpoint)")
    keep_checkpoint: bpy.props.BoolProperty(
        name="Keep Checkpoint", default=False,
        description="Keep the training files (checkpoint and torch weights) in the finished model folder, to "
                    "train it on later with Resume; by default it holds only what playback needs")

    def execute(self, context):
        obj = active_character(context)
        if obj is None:
            return _fail(self, "Select a Deep4D character")
        try:
            character.check_local(obj)      # refused before hours of training, not after
            capture = capture_of(obj)
        except Deep4DError as e:
            return _fail(self, str(e))
        python = training_python(context)
        if not python:
            return _fail(self, "No training Python with PyTorch: set one in Preferences > Add-ons > Deep4D")
        model_dir = bpy.path.abspath(self.model_dir) if self.model_dir else os.path.normpath(capture) + "_model"
        argv = ["train", capture, model_dir, "--preset", self.preset, "--device", self.device]
        if self.parts != 'AUTO':
            argv += ["--parts", self.parts]
        if self.resume:
            argv.append("--resume")
        if self.keep_checkpoint:
            argv.append("--keep-checkpoint")
        obj_name = obj.name

        def on_done(job):
            if job.error:
                print(f"Deep4D: {job.error}")
                return
            target = bpy.data.objects.get(obj_name)
            if target is None:
                job.error = f"Train: {obj_name} was deleted while training; the model is in {model_dir}"
                return
            try:
                info = character.bake_model(target, model_dir)
                target.deep4d.playback = 'MODEL'
            except Deep4DError as e:
                job.error = f"Train: {e}"
                print(f"Deep4D: {job.error}")
                return
            print(f"Deep4D: {obj_name}: {info}")

        job = jobs.Job("Train", argv, python=python, on_done=on_done, scene=context.scene, json_flag=None)
        return launch(self, job, lambda: f"Trained {model_dir}: {obj.deep4d.model_info}")


class DEEP4D_OT_load_model(OnCharacter, bpy.types.Operator):
    """Attach a trained model folder to the active character and bake the latent code of every frame"""
    bl_idname = "deep4d.load_model"
    bl_label = "Load Model"
    bl_options = {'REGISTER', 'UNDO'}

    directory: bpy.props.StringProperty(name="Model Folder", subtype='DIR_PATH',
                                        description="Folder holding model.json")
    filter_folder: bpy.props.BoolProperty(default=True, options={'HIDDEN'})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        obj = active_character(context)
        if obj is None:
            return _fail(self, "Select a Deep4D character")
        if not self.directory:
            return _fail(self, "Choose a model folder")
        try:
            info = character.bake_model(obj, bpy.path.abspath(self.directory))
        except Deep4DError as e:
            return _fail(self, str(e))
        obj.deep4d.playback = 'MODEL'
        refresh(context, obj)
        self.report({'INFO'}, f"{obj.name}: {info}")
        return {'FINISHED'}


class DEEP4D_OT_play_sequence(OnCharacter, bpy.types.Operator):
    """Play a captured sequence on the active character from a scene frame (decoded by the model when one is
    attached): scene frame F + k shows captured frame k"""
    bl_idname = "deep4d.play_sequence"
    bl_label = "Play Sequence"
    bl_options = {'REGISTER', 'UNDO'}

    sequence: bpy.props.StringProperty(name="Sequence", description="Name of a captured sequence")
    frame_start: bpy.props.IntProperty(name="Start Frame", default=1,
                                       description="Scene frame that shows the sequence's first frame")

    def execute(self, context):
        obj = active_character(context)
        if obj is None:
            return _fail(self, "Select a Deep4D character")
        if obj.library is not None:         # its settings cannot be saved, and it does not play
            return _fail(self, f"{obj.name}: {character.read_only_reason(obj)}")
        s = obj.deep4d
        names = [q.name for q in s.sequences]
        if self.sequence not in names:
            return _fail(self, f"{obj.name} has no sequence {self.sequence!r} (has {', '.join(names)})")
        s.sequence = self.sequence
        s.frame_start = self.frame_start
        s.playback = 'MODEL' if "deep4d_latents" in obj and s.model_dir else 'CAPTURE'
        refresh(context, obj)
        if s.status:
            return _fail(self, s.status)
        return {'FINISHED'}


classes = (DEEP4D_OT_train, DEEP4D_OT_load_model, DEEP4D_OT_play_sequence)
