"""Report: the paper's Tables 1 and 2 with pictures for the active character's model, as an HTML page.

The engine's ``report`` command runs in a child process of the training Python (it needs matplotlib for the
plots), with progress in the panel and *Cancel* leaving any earlier report as it was.  Its renders come from
Blender: this Blender's own binary is named (``--blender``) unless the training Python has the bpy module.
The finished page opens in the web browser.
"""
from __future__ import annotations

import os

import bpy

from .. import character, jobs
from ..deep4d_addon.core.errors import Deep4DError
from ..preferences import training_python
from .common import CharacterJob, ModelJob, active_character, capture_of, fail as _fail, launch

REPORT_SUFFIX = "_report"


def report_argv(model_dir: str, capture: str, out: str, *, blender: str = "", frames: int = 3) -> list[str]:
    """The ``report`` command line (``python -m deep4d_addon report --help``); ``--overwrite`` only ever
    replaces an earlier report (the engine refuses any other folder)."""
    argv = ["report", model_dir, capture, out, "--frames", str(int(frames)), "--overwrite"]
    if blender:
        argv += ["--blender", blender]
    return argv


def blender_binary() -> str:
    """This Blender's executable, when it is one (the bpy module has none to name)."""
    path = bpy.app.binary_path or ""
    return path if os.path.isfile(path) and "python" not in os.path.basename(path).lower() else ""


class DEEP4D_OT_report(ModelJob, CharacterJob, bpy.types.Operator):
    """Write a report of the active character's model: quality against every baseline (Table 1), size against
    OBJ, Alembic and Draco (Table 2), and pictures (captured | decoded | error, interpolation, motion graph,
    training curves), as one HTML page"""
    bl_idname = "deep4d.report"
    bl_label = "Report"

    out_dir: bpy.props.StringProperty(
        name="Report Folder", subtype='DIR_PATH',
        description="Where report.html, report.json and images/ are written (empty: beside the model, named "
                    "<model>_report); only an earlier report is ever replaced")
    frames: bpy.props.IntProperty(name="Frames per Sequence", default=3, min=1, max=8,
                                  description="Frames shown per sequence in captured | decoded | error")
    open_page: bpy.props.BoolProperty(name="Open When Done", default=True,
                                      description="Open the page in the web browser when it is written")

    def execute(self, context):
        obj = active_character(context)
        if obj is None or not obj.deep4d.model_dir:
            return _fail(self, "Select a Deep4D character with a model")
        try:
            capture = capture_of(obj)
        except Deep4DError as e:
            return _fail(self, str(e))
        python = training_python(context)
        if not python:
            return _fail(self, "No training Python: set one in Preferences > Add-ons > Deep4D (the report "
                               "needs its matplotlib)")
        model_dir = os.path.normpath(character.resolve_path(obj.deep4d.model_dir, obj))
        out = bpy.path.abspath(self.out_dir) if self.out_dir else model_dir + REPORT_SUFFIX
        argv = report_argv(model_dir, capture, out, blender=blender_binary(), frames=self.frames)
        page = os.path.join(out, "report.html")
        open_page = self.open_page and not bpy.app.background

        def on_done(job):
            if job.error:
                print(f"Deep4D: {job.error}")
                return
            print(f"Deep4D: Report: {page}")
            if open_page:
                import webbrowser
                webbrowser.open("file://" + page)

        job = jobs.Job("Report", argv, python=python, on_done=on_done, scene=context.scene)
        return launch(self, job, lambda: f"Report: {page}")


classes = (DEEP4D_OT_report,)
