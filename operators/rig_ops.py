"""Fit Skeleton: a mesh-only capture becomes a skeleton capture that mocap can drive.

The fit runs the engine's ``rig`` command in a child process (``jobs.py``: progress in the panel, *Cancel*
leaves nothing half written), in Blender's own Python (the fit needs numpy only).  The fitted capture is a
new folder; the character of the mesh-only capture is kept as it is, and the fitted capture comes in as a new
character beside it, ready to train.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile

import bpy

from .. import character, jobs
from ..deep4d_addon.core.errors import Deep4DError
from .common import CharacterJob, active_character, capture_of, fail as _fail, launch

RIGGED_SUFFIX = "_rigged"


def rig_argv(capture: str, out: str, *, template: str = "", rest_frame: str = "") -> list[str]:
    """The ``rig`` command line for a capture folder (``python -m deep4d_addon rig --help``)."""
    argv = ["rig", capture, out]
    if template:
        argv += ["--template", template]
    if rest_frame.strip():
        argv += ["--rest-frame", rest_frame.strip()]
    return argv


def default_out(capture: str) -> str:
    return os.path.normpath(capture) + RIGGED_SUFFIX


def fit_job(context, label: str, argv: list[str], out: str, scratch: str | None = None) -> jobs.Job:
    """The job that fits and, when it is done, brings the fitted capture in as a character; ``scratch``: a
    folder of the job's own (the armature's template) removed when it ends."""
    def on_done(job):
        if scratch:
            shutil.rmtree(scratch, ignore_errors=True)
        if job.error:
            print(f"Deep4D: {job.error}")
            return
        try:
            obj = character.build_character(bpy.context, out)
        except Deep4DError as e:
            job.error = f"{label}: {e}"
            print(f"Deep4D: {job.error}")
            return
        print(f"Deep4D: {label}: {obj.name} is the fitted capture ({out})")

    return jobs.Job(label, argv, on_done=on_done, scene=context.scene)


def armature_template_file(context, obj, name: str, rest_frame: str) -> tuple[str, str, str]:
    """(template file, rest frame, scratch folder): the armature ``name`` as posed at the current frame, written
    as a template in a folder of its own; the rest frame is the captured frame the character shows now (unless
    ``rest_frame`` names one)."""
    from ..mocap import armature_template
    arm = bpy.data.objects.get(name)
    if arm is None or arm.type != 'ARMATURE':
        raise Deep4DError(f"{name!r} is not an armature in this file")
    s = obj.deep4d
    if not rest_frame.strip():
        k = context.scene.frame_current - s.frame_start
        frames = {q.name: q.frames for q in s.sequences}
        if s.sequence not in frames or not 0 <= k < frames[s.sequence]:
            raise Deep4DError(f"{obj.name}: frame {context.scene.frame_current} shows no captured frame of "
                              f"{s.sequence!r}; go to the frame the armature is posed on, or give the Rest Frame")
        rest_frame = f"{s.sequence}:{k}"
    data = armature_template(arm, obj, context.evaluated_depsgraph_get())
    scratch = tempfile.mkdtemp(prefix="deep4d_template_")
    path = os.path.join(scratch, "template.json")
    with open(path, "w", encoding="utf-8") as f:
        json.dump(data, f)
    return path, rest_frame, scratch


class DEEP4D_OT_fit_skeleton(CharacterJob, bpy.types.Operator):
    """Fit an articulated skeleton and skinning weights to the active character's meshes (a capture without a
    skeleton), written as a new capture that mocap can drive once trained"""
    bl_idname = "deep4d.fit_skeleton"
    bl_label = "Fit Skeleton"

    out_dir: bpy.props.StringProperty(
        name="Fitted Capture", subtype='DIR_PATH',
        description="Where the fitted capture is written (empty: beside the capture, named <capture>_rigged); "
                    "the capture itself is never changed")
    template: bpy.props.StringProperty(
        name="Template", subtype='FILE_PATH',
        description="A BVH skeleton whose first frame stands as the person does on the rest frame (needed for "
                    "an animal; empty: the humanoid template, placed automatically)")
    rest_frame: bpy.props.StringProperty(
        name="Rest Frame", description="The frame the template is placed on, N or SEQUENCE:N (empty: detected "
                                       "for the humanoid, the first frame with a template)")
    armature: bpy.props.StringProperty(
        name="Armature", description="An armature of any convention posed on the character as it stands at "
                                     "the current frame: the template (its bone names are kept); empty: the "
                                     "humanoid template, or the Template file")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "out_dir")
        layout.prop_search(self, "armature", context.scene, "objects")
        layout.prop(self, "template")
        layout.prop(self, "rest_frame")

    def execute(self, context):
        obj = active_character(context)
        if obj is None:
            return _fail(self, "Select a Deep4D character")
        try:
            capture = capture_of(obj)
        except Deep4DError as e:
            return _fail(self, str(e))
        out = bpy.path.abspath(self.out_dir) if self.out_dir else default_out(capture)
        template = bpy.path.abspath(self.template) if self.template else ""
        rest_frame, scratch = self.rest_frame, None
        if self.armature:
            try:
                template, rest_frame, scratch = armature_template_file(context, obj, self.armature, rest_frame)
            except Deep4DError as e:
                return _fail(self, str(e))
        argv = rig_argv(capture, out, template=template, rest_frame=rest_frame)
        job = fit_job(context, "Fit Skeleton", argv, out, scratch)
        result = launch(self, job, lambda: f"Fit Skeleton: done; the fitted capture is {out}")
        if job.proc is None and scratch:        # the job never started (another one runs): no on_done
            shutil.rmtree(scratch, ignore_errors=True)
        return result


classes = (DEEP4D_OT_fit_skeleton,)
