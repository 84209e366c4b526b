"""Sidebar panels of the 3D view's "Deep4D" tab.  One ``classes`` tuple for the package."""
import bpy

from . import main

classes = (*main.classes,)


def register():
    for c in classes:
        bpy.utils.register_class(c)


def unregister():
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
