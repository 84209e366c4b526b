"""A character's joint map list (issue 11): which bone of the driving armature drives which joint of the
capture's skeleton, editable in the Mocap Drive box, saved in the .blend (``obj.deep4d.joint_map``, one row
per canonical joint in canonical order) and exchanged with preset files (``deep4d_addon/rig/jointmap.py``).

* ``deep4d.fill_joint_map(armature, preset)`` fills the list from a naming preset and the armature's bones;
* ``deep4d.export_joint_map(filepath, overwrite=False)`` writes it as a preset file (an existing file is kept
  unless ``overwrite``);
* ``deep4d.import_joint_map(filepath)`` fills it from a preset file;
* ``deep4d.drive_from_armature(preset='CUSTOM')`` drives with it (:func:`..mocap.resolve_preset`); a list that
  leaves required joints unmapped is refused, naming them, and nothing is stored.

Reading the list (:func:`..mocap.list_map`, :func:`..mocap.panel_lines`) is not an operator: it is in
``mocap.py``, below the operators and ``sources.py`` (which resolves a live drive's preset).
"""
import os

import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from .. import character
from ..deep4d_addon.rig import jointmap
from ..deep4d_addon.core.errors import Deep4DError
from ..deep4d_addon.rig.retarget import CANONICAL_JOINTS
from ..mocap import (PRESET_ITEMS as _PRESET_ITEMS, PRESETS, armature_bones, armature_search,  # noqa: F401
                     default_armature, list_map, panel_lines, resolve_preset)
from .common import OnCharacter, active_character, fail as _fail


def set_map(obj, joints: dict) -> None:
    """Replace the list by one row per canonical joint, ``joints`` giving the bones (missing: unmapped)."""
    rows = obj.deep4d.joint_map
    rows.clear()
    for c in CANONICAL_JOINTS:
        it = rows.add()
        it.name = it.target = c
        it.source = joints.get(c, "")
    obj.deep4d.joint_map_index = 0


def _pick_armature(context, obj) -> str:
    return default_armature(context, obj.deep4d.joint_map_armature, obj.deep4d.mocap_armature)


_FILL_ITEMS = [it for it in _PRESET_ITEMS if it[0] != 'CUSTOM']


def fill_joint_map(obj, arm_name: str, preset: str = 'AUTO') -> str:
    """Fill the list from ``preset`` and the armature's bones; a one-line report.  Raises Deep4DError,
    changing nothing."""
    if preset not in PRESETS or preset == 'CUSTOM':
        raise Deep4DError(f"joint map preset {preset!r} unknown ({', '.join(p for p in PRESETS if p != 'CUSTOM')})")
    bones = armature_bones(arm_name)
    if bones is None:
        have = [o.name for o in bpy.data.objects if o.type == 'ARMATURE']
        raise Deep4DError(f"no armature named {arm_name!r} (armatures here: {', '.join(have) or 'none'})")
    m = jointmap.resolve(bones, PRESETS[preset], source_name=f"armature {arm_name!r}", require=False)
    set_map(obj, m)
    s = obj.deep4d
    s.joint_map_armature = arm_name
    s.joint_map_name = f"{arm_name} ({preset.lower()})"
    required, _ = jointmap.unmapped(m)
    text = f"{obj.name}: joint map filled from {arm_name} ({preset}): {len(m)} of {len(CANONICAL_JOINTS)} joints"
    if required:
        text += f"; required joints unmapped: {', '.join(required)} (pick their bones in the list)"
    return text


class DEEP4D_OT_fill_joint_map(OnCharacter, bpy.types.Operator):
    """Fill the active character's joint map list from a naming preset and an armature's bones"""
    bl_idname = "deep4d.fill_joint_map"
    bl_label = "Fill Joint Map"
    bl_options = {'REGISTER', 'UNDO'}

    armature: bpy.props.StringProperty(name="Armature", description="Armature whose bones the map names",
                                       search=armature_search)
    preset: bpy.props.EnumProperty(name="Joint Names", description="Naming convention to fill the list from",
                                   items=_FILL_ITEMS, default='AUTO')

    def invoke(self, context, event):
        if not self.armature:
            self.armature = _pick_armature(context, active_character(context))
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        obj = active_character(context)
        try:
            text = fill_joint_map(obj, self.armature, self.preset)
        except Deep4DError as e:
            return _fail(self, str(e))
        self.report({'WARNING'} if "required joints unmapped" in text else {'INFO'}, text)
        return {'FINISHED'}


class DEEP4D_OT_export_joint_map(OnCharacter, bpy.types.Operator, ExportHelper):
    """Write the active character's joint map list as a preset file (JSON) to reuse on other characters"""
    bl_idname = "deep4d.export_joint_map"
    bl_label = "Export Joint Map"
    bl_options = {'REGISTER'}

    filename_ext = ".json"
    filter_glob: bpy.props.StringProperty(default="*.json", options={'HIDDEN'})
    overwrite: bpy.props.BoolProperty(name="Overwrite", description="Replace the file if it exists")

    def execute(self, context):
        obj = active_character(context)
        m = list_map(obj)
        if not m:
            return _fail(self, f"{obj.name}: its joint map list is empty or maps nothing; fill it first")
        path = bpy.path.ensure_ext(bpy.path.abspath(self.filepath), ".json")
        s = obj.deep4d
        note = f"bones of armature {s.joint_map_armature}" if s.joint_map_armature else None
        try:
            read = [character.resolve_path(d, obj) for d in (s.capture_dir, s.model_dir) if d]
            jointmap.write_preset(path, m, name=s.joint_map_name or os.path.splitext(os.path.basename(path))[0],
                                  source=note, overwrite=self.overwrite, input_folders=read)
        except Deep4DError as e:
            return _fail(self, str(e))
        self.report({'INFO'}, f"{obj.name}: joint map ({len(m)} joints) written to {path}")
        return {'FINISHED'}


class DEEP4D_OT_import_joint_map(OnCharacter, bpy.types.Operator, ImportHelper):
    """Fill the active character's joint map list from a preset file (JSON)"""
    bl_idname = "deep4d.import_joint_map"
    bl_label = "Import Joint Map"
    bl_options = {'REGISTER', 'UNDO'}

    filename_ext = ".json"
    filter_glob: bpy.props.StringProperty(default="*.json", options={'HIDDEN'})

    def execute(self, context):
        obj = active_character(context)
        path = bpy.path.abspath(self.filepath)
        try:
            p = jointmap.read_preset(path)
        except Deep4DError as e:
            return _fail(self, str(e))
        set_map(obj, p.joints)
        obj.deep4d.joint_map_name = p.name
        required, _ = jointmap.unmapped(p.joints)
        text = f"{obj.name}: joint map {p.name!r} imported ({len(p.joints)} joints)"
        if required:
            text += f"; required joints unmapped: {', '.join(required)}"
        bones = armature_bones(obj.deep4d.joint_map_armature or obj.deep4d.mocap_armature)
        if bones is not None:
            lookup = {jointmap.normal_name(b) for b in bones}
            wrong = [n for n in p.joints.values() if n not in bones and jointmap.normal_name(n) not in lookup]
            if wrong:
                text += f"; not bones of {obj.deep4d.joint_map_armature or obj.deep4d.mocap_armature}: " \
                        f"{', '.join(wrong)}"
        self.report({'WARNING'} if "required" in text or "not bones" in text else {'INFO'}, text)
        return {'FINISHED'}


classes = (DEEP4D_OT_fill_joint_map, DEEP4D_OT_export_joint_map, DEEP4D_OT_import_joint_map)
