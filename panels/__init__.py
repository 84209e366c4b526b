"""Sidebar panels of the 3D view's "Deep4D" tab.  One ``classes`` tuple for the package."""
import bpy

from . import main

classes = (*main.classes,)

# Blender's own pair: register in order, unregister in reverse.
register, unregister = bpy.utils.register_classes_factory(classes)
