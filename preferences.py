"""Add-on preferences: the Python interpreter used for training (torch lives only there)."""
from __future__ import annotations

import importlib.util
import sys

import bpy

from .deep4d_addon import __version__


def _default_training_python() -> str:
    """The running Python when it can import torch (e.g. Blender as a module in a venv), else empty."""
    return sys.executable if importlib.util.find_spec("torch") is not None else ""


class DEEP4D_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    training_python: bpy.props.StringProperty(
        name="Training Python",
        description="Python interpreter with PyTorch used to train models in a separate process "
                    "(empty: the running Python if it has torch)",
        subtype='FILE_PATH',
        default="",
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "training_python")
        resolved = training_python(context)
        if resolved:
            layout.label(text=f"Training runs with: {resolved}", icon='CHECKMARK')
        else:
            layout.label(text="No Python with PyTorch found: set one to train models", icon='ERROR')
        layout.label(text=f"Deep4D {__version__}")


def get_preferences(context=None) -> DEEP4D_AP_preferences | None:
    context = context or bpy.context
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None


def training_python(context=None) -> str:
    prefs = get_preferences(context)
    path = bpy.path.abspath(prefs.training_python) if prefs is not None and prefs.training_python else ""
    return path or _default_training_python()


classes = (DEEP4D_AP_preferences,)

# Blender's own pair: register in order, unregister in reverse.
register, unregister = bpy.utils.register_classes_factory(classes)
