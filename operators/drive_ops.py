"""Drive the active character from an armature's action (issue 11, the Blender side).

* Bake (the default): sample the armature over its action's frame range (:func:`..mocap.sample_armature`),
  retarget and encode it with the engine (:func:`..deep4d_addon.mocap.drive.drive_motion`) and bake the codes on
  the character, so playback *Mocap Drive* plays them (``sources.py``) and a farm renders without evaluating
  the armature again.
* ``live=True``: nothing is baked; the character evaluates the armature at every frame (``mocap.LiveMocap``,
  written by ``handlers.on_frame_change_post``), so edits to the action or the pose show at once.  The same
  checks run first (model, skeleton, joint map).

Baked on the character (plain ID properties, saved with the .blend): ``deep4d_mocap_latents`` (T x code
size), ``deep4d_mocap_root_position`` (T x 3), ``deep4d_mocap_root_rotation`` (T x 4, w x y z),
``deep4d_mocap_distance`` (T: metres from the nearest captured pose), ``deep4d_mocap_nearest`` (T x latent
size: each frame's blend of the nearest captured frames' latents, what *Stay Near Captured* pulls towards),
``deep4d_mocap_stretch`` (T: each frame's surface stretch p99.9, ``drive.surface_stretch``) and
``deep4d_mocap_stretch_captured`` (the training frames' own median and max of it), all flat float32; and in ``obj.deep4d``: ``mocap_armature``, ``mocap_frame_start`` (the scene frame of the
first code), ``mocap_model_digest`` (the model the codes belong to), ``mocap_preset``, ``mocap_in_place``,
``mocap_live`` and ``mocap_version`` (bumped at each drive).  Everything is computed before anything is
stored: a refusal leaves the previous drive as it was.
"""
import os

import bpy
import numpy as np

from .. import character, idprops, sources
from ..deep4d_addon.core.errors import Deep4DError
from ..deep4d_addon.model.modelfile import MODEL_JSON
from ..mocap import (MIN_BONE_LENGTH, PRESET_ITEMS as _PRESET_ITEMS, PRESETS,  # noqa: F401  (public here too)
                     ArmatureRest, action_frames, armature_search, default_armature, find_armature, resolve_preset,
                     sample_armature, scene_fps)
from .common import active_character, refresh, fail as _fail

MAXFRAME = sources.MAXFRAME     # Blender's last scene frame (and -MAXFRAME its first)


def next_mocap_version(obj) -> int:
    return character.next_version(obj, "mocap_version")


def check_drivable(obj) -> str:
    """The character's model folder (absolute), or a Deep4DError saying why it cannot be driven."""
    character.check_local(obj)
    character.check_schema(obj)
    s = obj.deep4d
    model_dir = character.resolve_path(s.model_dir, obj)
    if not s.model_dir or not os.path.isfile(os.path.join(model_dir, MODEL_JSON)):
        raise Deep4DError(f"{obj.name}: no model to drive (model folder not found: {model_dir or '(none)'}); "
                          "train or load one")
    return model_dir


def first_driven_frame(start: int, frame_offset) -> int:
    """The scene frame of a bake's first code: the action's first frame plus the offset, or a Deep4DError when
    that is no frame Blender has (a scene frame lies within +-MAXFRAME), checked before anything is stored."""
    first = int(start) + int(frame_offset)
    if not -MAXFRAME <= first <= MAXFRAME:
        raise Deep4DError(f"frame offset {int(frame_offset)}: the first driven frame {first} is outside Blender's "
                          f"frames ({-MAXFRAME} to {MAXFRAME})")
    return first


def drive_character(obj, arm_name: str, *, preset: str = 'AUTO', frame_offset: int = 0,
                    in_place: bool = False, live: bool = False, scene=None) -> str:
    """Bake (module docstring), or with ``live`` set the character to evaluate the armature each frame; a
    one-line report.  Raises Deep4DError, storing nothing."""
    from ..deep4d_addon.mocap import drive
    from ..deep4d_addon.model import modelfile
    scene = scene or bpy.context.scene
    model_dir = check_drivable(obj)
    s = obj.deep4d
    if preset not in PRESETS:
        raise Deep4DError(f"joint map preset {preset!r} unknown ({', '.join(PRESETS)})")
    joint_map = resolve_preset(obj, preset)          # CUSTOM: the list, refused here when it lacks joints
    arm = find_armature(arm_name)
    start, end = action_frames(arm)
    first = first_driven_frame(start, frame_offset)
    model = modelfile.ModelFolder.open(model_dir)
    drive.capture_skeleton(model)                   # a model mocap cannot drive is refused before sampling
    if live:
        if frame_offset:
            raise Deep4DError("a live drive shows the armature's pose at the same scene frame: no frame offset "
                              "(move the action in the NLA editor, or bake the drive with an offset)")
        # Everything a frame needs is checked now (the skeleton, the joint map, the model's capture), and an
        # in-place drive's spot found (the root at the action's first frame, as the bake keeps it).
        origin = None
        if in_place:
            _skel, first = sample_armature(arm, scene, (start, start))
            origin = (first.root_positions[0], first.local_rotations[0])
        live_drive = drive.LiveDrive(model, ArmatureRest(arm).skeleton, scene_fps(scene),
                                     joint_map=joint_map, in_place_origin=origin, name=f"armature {arm.name!r}",
                                     learnt_space=False)
    else:
        skel, motion = sample_armature(arm, scene, (start, end))
        res = drive.drive_motion(model, skel, motion, joint_map=joint_map, in_place=in_place,
                                 name=f"armature {arm.name!r}", learnt_space=0.0, fps=motion.fps)
        arrays = {key: np.ascontiguousarray(res[name], np.float32) for key, name in (
            (sources.MOCAP_LATENTS, "codes"), (sources.MOCAP_ROOT_POSITION, "root_position"),
            (sources.MOCAP_ROOT_ROTATION, "root_rotation"), (sources.MOCAP_NEAREST, "nearest"))}
        for key, a in arrays.items():
            if not np.isfinite(a).all():
                raise Deep4DError(f"armature {arm.name!r}: the drive's {key} hold NaN or infinite values")
        dist = res.get("distance")
        digest = sources.model_digest(model_dir)
        # Everything is known and checked: store it.
        for key, a in arrays.items():
            idprops.store(obj, key, a.ravel())
        captured = res.get("capture_stretch")
        for key, value in ((sources.MOCAP_DISTANCE, dist), (sources.MOCAP_STRETCH, res.get("stretch")),
                           (sources.MOCAP_STRETCH_CAPTURED,
                            None if captured is None else [captured["median"], captured["max"]])):
            if value is not None:
                idprops.store(obj, key, np.ascontiguousarray(value, np.float32).ravel())
            elif key in obj:
                del obj[key]
        s.mocap_model_digest = digest
        s.mocap_frame_start = first
    if live:
        s.mocap_origin = live_drive.origin or (0.0, 0.0)
    dropped = list(live_drive.retargeter.dropped if live else res["dropped_joints"])
    s.mocap_dropped = ", ".join(dropped)
    s.mocap_armature = arm.name
    s.mocap_preset = preset
    s.mocap_in_place = bool(in_place)
    s.mocap_live = bool(live)
    s.mocap_version = next_mocap_version(obj)
    s.playback = 'MOCAP'
    placed = f"; {', '.join(dropped)} placed as if missing (a zero-length bone)" if dropped else ""
    if live:
        return f"{obj.name}: driven live by {arm.name} (evaluated each frame; bake it for a farm render){placed}"
    frames = len(arrays[sources.MOCAP_LATENTS])
    text = f"{obj.name}: driven by {arm.name} ({frames} frames from frame {s.mocap_frame_start})"
    if dist is not None:
        text += f"; distance from the captured poses mean {float(np.mean(dist)) * 1000:.0f} mm, max " \
                f"{float(np.max(dist)) * 1000:.0f} mm"
    return text + placed


class DEEP4D_OT_drive_from_armature(bpy.types.Operator):
    """Drive the active character with an armature's action (a BVH or FBX mocap): retarget it onto the
    capture's skeleton, encode it with the model and bake the codes, so the character plays it (Mocap Drive)"""
    bl_idname = "deep4d.drive_from_armature"
    bl_label = "Drive from Armature"
    bl_options = {'REGISTER', 'UNDO'}

    armature: bpy.props.StringProperty(name="Armature", description="Armature object whose action drives the "
                                       "character", search=armature_search)
    preset: bpy.props.EnumProperty(name="Joint Names", description="Naming convention of the armature's bones",
                                   items=_PRESET_ITEMS, default='AUTO')
    frame_offset: bpy.props.IntProperty(name="Frame Offset", description="Scene frames between the action's "
                                        "first frame and the character's first driven frame", default=0)
    in_place: bpy.props.BoolProperty(name="In Place", description="Keep the root on its spot (remove its motion "
                                     "over the ground)")
    live: bpy.props.BoolProperty(name="Live", description="Evaluate the armature at every frame instead of baking "
                                 "its action (edits to the action or the pose show at once; bake for a farm)")

    @classmethod
    def poll(cls, context):
        obj = active_character(context)
        return obj is not None and bool(obj.deep4d.model_dir)

    def invoke(self, context, event):
        if not self.armature:
            obj = active_character(context)
            self.armature = default_armature(context, obj.deep4d.mocap_armature if obj is not None else "")
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        obj = active_character(context)
        if obj is None:
            return _fail(self, "Select a Deep4D character")
        try:
            text = drive_character(obj, self.armature, preset=self.preset, frame_offset=self.frame_offset,
                                   in_place=self.in_place, live=self.live, scene=context.scene)
        except Deep4DError as e:
            return _fail(self, str(e))
        refresh(context, obj)
        self.report({'INFO'}, text)
        return {'FINISHED'}


classes = (DEEP4D_OT_drive_from_armature,)
