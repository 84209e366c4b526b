"""Deep4D for Blender: captured 4D volumetric video as a compact, re-animatable character.

Registration only; the engine is ``deep4d_addon`` (no bpy), the Blender side lives in ``operators``,
``panels``, ``properties``, ``preferences`` and ``handlers``.
"""
from . import handlers, operators, panels, preferences, properties

_modules = (preferences, properties, operators, panels, handlers)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
