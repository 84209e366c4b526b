"""Deep4D for Blender: captured 4D volumetric video as a compact, re-animatable character.

Registration only; the engine is ``deep4d_addon`` (no bpy), the Blender side lives in ``operators``,
``panels``, ``properties``, ``preferences`` and ``handlers``.

The submodules are imported when Blender registers the add-on, not when this file is imported: the
repository root is the extension, so pytest imports this file as a package ``__init__`` of the checkout's
folder, whose name (``mktemp -d`` gives ``tmp.XXXXXXXXXX``) need not be a valid package name.
"""


def _modules():
    from . import handlers, jobs, operators, panels, preferences, properties
    return (preferences, properties, operators, panels, handlers, jobs)   # unregistered in reverse: jobs first


def register():
    for m in _modules():
        m.register()


def unregister():
    for m in reversed(_modules()):
        m.unregister()
