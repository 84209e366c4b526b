"""Operators: gather settings, call the engine, report errors.  One ``classes`` tuple for the package."""
import bpy

from . import (drive_ops, export_ops, graph_ops, import_ops, job_ops, jointmap_ops, model_ops, report_ops,
               rig_ops)

classes = (*import_ops.classes, *model_ops.classes, *job_ops.classes, *graph_ops.classes,
           *drive_ops.classes, *jointmap_ops.classes, *rig_ops.classes, *export_ops.classes, *report_ops.classes)


def register():
    for c in classes:
        bpy.utils.register_class(c)
    graph_ops.register_keymap()
    bpy.types.TOPBAR_MT_file_export.append(export_ops.menu_export)


def unregister():
    bpy.types.TOPBAR_MT_file_export.remove(export_ops.menu_export)
    graph_ops.unregister_keymap()
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
