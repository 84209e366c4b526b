"""Deep4D engine: everything that does not need Blender.

This package never imports ``bpy``, ``mathutils``, ``bmesh`` or ``gpu`` (tests/test_engine_is_bpy_free.py
enforces it), so the same code runs inside Blender, in the training subprocess (``python -m deep4d_addon``)
and on a render farm.
"""

__version__ = "0.1.0"
