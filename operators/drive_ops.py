"""Drive the active character from an armature's action (issue 11, the Blender side): sample the armature
over its action's frame range, retarget and encode it with the engine (:func:`..deep4d_addon.drive.
drive_motion`), and bake the codes on the character, so playback *Mocap Drive* plays them (``sources.py``)
and a farm renders without evaluating the armature again.

Sampling: each frame (``scene.frame_set``) the evaluated pose bones' world matrices
(``matrix_world @ pbone.matrix``).  The source skeleton is the armature's rest pose (bone heads, in world
space at the first sampled frame); a joint's world rotation is its bone's world rotation relative to the
bone's rest rotation (so every joint frame is world-aligned at rest, as in a BVH), and its local rotation
``parent^-1 * world``.  Forward kinematics of that skeleton and motion gives back the bones' world heads.

Baked on the character (plain ID properties, saved with the .blend): ``deep4d_mocap_latents`` (T x code
size), ``deep4d_mocap_root_position`` (T x 3), ``deep4d_mocap_root_rotation`` (T x 4, w x y z),
``deep4d_mocap_distance`` (T: metres from the nearest captured pose), all flat float32; and in
``obj.deep4d``: ``mocap_armature``, ``mocap_frame_start`` (the scene frame of the first code),
``mocap_version`` (bumped at each bake).  Everything is computed before anything is stored: a refusal
leaves the previous bake as it was.
"""
import os

import bpy
import numpy as np

from .. import character, sources
from ..deep4d_addon import quat
from ..deep4d_addon.errors import Deep4DError
from ..deep4d_addon.skeleton import Motion, Skeleton
from .common import active_character, refresh, fail as _fail

PRESETS = {'AUTO': "auto", 'CANONICAL': "canonical", 'CMU': "cmu_motionbuilder", 'DAZ': "daz",
           'CC': "reallusion_cc", 'MIXAMO': "mixamo", 'CUSTOM': "custom"}     # CUSTOM: jointmap_ops.resolve_preset
_PRESET_ITEMS = [
    ('AUTO', "Automatic", "Detect the naming convention from the bone names"),
    ('CANONICAL', "Mixamo / Deep4D", "Mixamo names and the project's own synthetic skeleton"),
    ('CMU', "CMU (MotionBuilder)", "The CMU database as converted for MotionBuilder (cgspeed)"),
    ('DAZ', "Daz", "Daz Studio figures"),
    ('CC', "Character Creator", "Reallusion Character Creator / iClone"),
    ('MIXAMO', "Mixamo", "Mixamo rigs (the canonical names behind a namespace prefix such as mixamorig:)"),
    ('CUSTOM', "Custom (Joint Map)", "The character's own joint map list (Joint Map in its Mocap Drive box)"),
]
MIN_BONE_LENGTH = 1e-6          # metres (armature space): a bone shorter than this has no direction

_versions_issued: dict = {}     # session_uid -> the highest mocap_version given out this session


def _armature_search(self, context, edit_text):
    return [o.name for o in bpy.data.objects if o.type == 'ARMATURE' and edit_text.lower() in o.name.lower()]


def next_mocap_version(obj) -> int:
    """A mocap_version this character has never had in this session (an undo may bring back an old one)."""
    n = max(obj.deep4d.mocap_version, _versions_issued.get(obj.session_uid, 0)) + 1
    _versions_issued[obj.session_uid] = n
    return n


def find_armature(name: str):
    """The armature object called ``name`` with an action, or a Deep4DError saying what it is instead."""
    if not name:
        raise Deep4DError("no armature given: name an armature object with an action (a BVH imported with "
                          "File > Import > Motion Capture, or an FBX mocap)")
    arm = bpy.data.objects.get(name)
    if arm is None:
        have = [o.name for o in bpy.data.objects if o.type == 'ARMATURE']
        raise Deep4DError(f"no object named {name!r} (armatures here: {', '.join(have) or 'none'})")
    if arm.type != 'ARMATURE':
        raise Deep4DError(f"{name!r} is a {arm.type.lower()} object, not an armature")
    ad = arm.animation_data
    if ad is None or ad.action is None:
        raise Deep4DError(f"armature {name!r} has no action: nothing to drive the character with (import a BVH "
                          "or FBX mocap, or give it an action)")
    return arm


def action_frames(arm) -> tuple[int, int]:
    """The armature's action's frame range, whole frames."""
    start, end = arm.animation_data.action.frame_range
    start, end = int(round(start)), int(round(end))
    if end <= start:
        raise Deep4DError(f"armature {arm.name!r}: its action {arm.animation_data.action.name!r} spans one frame "
                          f"({start}); mocap needs at least 2")
    return start, end


def _bone_order(arm) -> list:
    """The bones of the armature's largest hierarchy, parents before children."""
    bones = list(arm.data.bones)
    if not bones:
        raise Deep4DError(f"armature {arm.name!r} has no bones")
    trees = []
    for root in (b for b in bones if b.parent is None):
        order, todo = [], [root]
        while todo:
            b = todo.pop(0)
            order.append(b)
            todo.extend(b.children)
        trees.append(order)
    return max(trees, key=len)


def _rotation(m: np.ndarray) -> np.ndarray:
    """The rotation of 3 x 3 matrices (..., 3, 3) whose columns may be scaled."""
    return m / np.linalg.norm(m, axis=-2, keepdims=True)


def sample_armature(arm, scene, frames: tuple[int, int] | None = None) -> tuple[Skeleton, Motion]:
    """The armature's rest skeleton and its action's motion (module docstring), Blender space; the scene's
    frame is set back afterwards."""
    order = _bone_order(arm)
    short = [b.name for b in order if b.length < MIN_BONE_LENGTH]
    if short:
        raise Deep4DError(f"armature {arm.name!r}: zero-length bone(s) {', '.join(short[:8])}: they have no "
                          "direction to retarget; remove or lengthen them")
    names = [b.name for b in order]
    index = {n: j for j, n in enumerate(names)}
    parents = [index[b.parent.name] if b.parent is not None else -1 for b in order]
    start, end = frames if frames is not None else action_frames(arm)
    fps = scene.render.fps / scene.render.fps_base
    rest_local = np.array([np.array(b.matrix_local) for b in order])            # (J, 4, 4) armature space
    heads = np.array([tuple(b.head_local) for b in order])
    T, J = end - start + 1, len(order)
    world = np.empty((T, J, 4, 4))
    frame, subframe = scene.frame_current, scene.frame_subframe
    depsgraph = bpy.context.evaluated_depsgraph_get()
    # The characters are not played while the armature is sampled (10x faster: no decode each frame); the
    # scene's frame is set back with the handler in place, so they show that frame again.
    from .. import handlers
    pre = bpy.app.handlers.frame_change_pre
    player = handlers.on_frame_change_pre
    had = player in pre
    if had:
        pre.remove(player)
    try:
        for t, f in enumerate(range(start, end + 1)):
            scene.frame_set(f)
            ev = arm.evaluated_get(depsgraph)
            w = np.array(ev.matrix_world)
            if t == 0:
                w0 = w
            pose = ev.pose.bones
            for j, n in enumerate(names):
                world[t, j] = w @ np.array(pose[n].matrix)
    finally:
        if had and player not in pre:
            pre.append(player)
        scene.frame_set(frame, subframe=subframe)
    rest_rot = _rotation(w0[:3, :3] @ rest_local[:, :3, :3])                     # (J, 3, 3) world, at rest
    offsets = np.zeros((J, 3))
    for j, p in enumerate(parents):
        offsets[j] = (w0[:3, :3] @ heads[j] + w0[:3, 3]) if p < 0 else w0[:3, :3] @ (heads[j] - heads[p])
    joint_world = _rotation(world[..., :3, :3]) @ np.swapaxes(rest_rot, -1, -2)[None]   # (T, J, 3, 3)
    q = quat.normalize(quat.from_matrix(joint_world))
    local = np.empty_like(q)
    for j, p in enumerate(parents):
        local[:, j] = q[:, j] if p < 0 else quat.multiply(quat.conjugate(q[:, p]), q[:, j])
    flips = np.where((local[1:] * local[:-1]).sum(-1) < 0, -1.0, 1.0)        # one hemisphere frame to frame
    local[1:] *= np.cumprod(flips, axis=0)[..., None]
    root = world[:, parents.index(-1), :3, 3]
    if not (np.isfinite(local).all() and np.isfinite(root).all() and np.isfinite(offsets).all()):
        raise Deep4DError(f"armature {arm.name!r}: its pose holds NaN or infinite values")
    return (Skeleton(names, parents, offsets), Motion(root, quat.normalize(local), fps))


def to_rate(result: dict, fps: float) -> dict:
    """The engine's codes, root and distance (at the capture's frame rate) at ``fps``: one a scene frame
    (linear codes, root positions and distances; normalised linear root rotations)."""
    src = float(result["fps"])
    codes = np.asarray(result["codes"], np.float64)
    T = len(codes)
    if abs(src - fps) < 1e-6 or T < 2:
        return result
    n = int(np.floor((T - 1) / src * fps + 1e-6)) + 1
    at = np.arange(n) * (src / fps)
    i0 = np.clip(np.floor(at).astype(int), 0, T - 1)
    i1 = np.clip(i0 + 1, 0, T - 1)
    w = (at - i0)[:, None]

    def lerp(a):
        a = np.asarray(a, np.float64).reshape(T, -1)
        return (1 - w) * a[i0] + w * a[i1]
    rot = np.asarray(result["root_rotation"], np.float64)
    r1 = rot[i1] * np.where((rot[i0] * rot[i1]).sum(-1, keepdims=True) < 0, -1.0, 1.0)
    out = dict(result, codes=lerp(codes), root_position=lerp(result["root_position"]),
               root_rotation=quat.normalize((1 - w) * rot[i0] + w * r1), fps=fps, frames=n)
    if result.get("distance") is not None:
        out["distance"] = lerp(result["distance"])[:, 0]
    return out


def drive_character(obj, arm_name: str, *, preset: str = 'AUTO', frame_offset: int = 0,
                    in_place: bool = False, scene=None) -> str:
    """Sample, drive and bake (module docstring); a one-line report.  Raises Deep4DError, storing nothing."""
    from ..deep4d_addon import drive, modelfile
    scene = scene or bpy.context.scene
    character.check_local(obj)
    character.check_schema(obj)
    s = obj.deep4d
    model_dir = character.resolve_path(s.model_dir, obj)
    if not s.model_dir or not os.path.isfile(os.path.join(model_dir, "model.json")):
        raise Deep4DError(f"{obj.name}: no model to drive (model folder not found: {model_dir or '(none)'}); "
                          "train or load one")
    if preset not in PRESETS:
        raise Deep4DError(f"joint map preset {preset!r} unknown ({', '.join(PRESETS)})")
    from .jointmap_ops import resolve_preset
    joint_map = resolve_preset(obj, preset)          # CUSTOM: the list, refused here when it lacks joints
    arm = find_armature(arm_name)
    start, end = action_frames(arm)
    skel, motion = sample_armature(arm, scene, (start, end))
    model = modelfile.ModelFolder.open(model_dir)
    res = drive.drive_motion(model, skel, motion, joint_map=joint_map, in_place=in_place,
                             name=f"armature {arm.name!r}")
    res = to_rate(res, motion.fps)
    codes = np.ascontiguousarray(res["codes"], np.float32)
    pos = np.ascontiguousarray(res["root_position"], np.float32)
    rot = np.ascontiguousarray(res["root_rotation"], np.float32)
    dist = res.get("distance")
    for label, a in (("codes", codes), ("root positions", pos), ("root rotations", rot)):
        if not np.isfinite(a).all():
            raise Deep4DError(f"armature {arm.name!r}: the drive's {label} hold NaN or infinite values")
    # Everything is known: store it.
    obj[sources.MOCAP_LATENTS] = codes.ravel()
    obj[sources.MOCAP_ROOT_POSITION] = pos.ravel()
    obj[sources.MOCAP_ROOT_ROTATION] = rot.ravel()
    if dist is not None:
        obj[sources.MOCAP_DISTANCE] = np.ascontiguousarray(dist, np.float32).ravel()
    elif sources.MOCAP_DISTANCE in obj:
        del obj[sources.MOCAP_DISTANCE]
    s.mocap_armature = arm.name
    s.mocap_frame_start = start + int(frame_offset)
    s.mocap_version = next_mocap_version(obj)
    s.playback = 'MOCAP'
    text = f"{obj.name}: driven by {arm.name} ({len(codes)} frames from frame {s.mocap_frame_start})"
    if dist is not None:
        text += f"; distance from the captured poses mean {float(np.mean(dist)) * 1000:.0f} mm, max " \
                f"{float(np.max(dist)) * 1000:.0f} mm"
    return text


class DEEP4D_OT_drive_from_armature(bpy.types.Operator):
    """Drive the active character with an armature's action (a BVH or FBX mocap): retarget it onto the
    capture's skeleton, encode it with the model and bake the codes, so the character plays it (Mocap Drive)"""
    bl_idname = "deep4d.drive_from_armature"
    bl_label = "Drive from Armature"
    bl_options = {'REGISTER', 'UNDO'}

    armature: bpy.props.StringProperty(name="Armature", description="Armature object whose action drives the "
                                       "character", search=_armature_search)
    preset: bpy.props.EnumProperty(name="Joint Names", description="Naming convention of the armature's bones",
                                   items=_PRESET_ITEMS, default='AUTO')
    frame_offset: bpy.props.IntProperty(name="Frame Offset", description="Scene frames between the action's "
                                        "first frame and the character's first driven frame", default=0)
    in_place: bpy.props.BoolProperty(name="In Place", description="Keep the root on its spot (remove its motion "
                                     "over the ground)")

    @classmethod
    def poll(cls, context):
        obj = active_character(context)
        return obj is not None and bool(obj.deep4d.model_dir)

    def invoke(self, context, event):
        if not self.armature:
            obj = active_character(context)
            picked = [o for o in context.selected_objects if o.type == 'ARMATURE']
            known = obj.deep4d.mocap_armature if obj is not None else ""
            if known and bpy.data.objects.get(known) is not None:
                self.armature = known
            elif picked:
                self.armature = picked[0].name
            else:
                self.armature = next((o.name for o in context.scene.objects if o.type == 'ARMATURE'), "")
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        obj = active_character(context)
        if obj is None:
            return _fail(self, "Select a Deep4D character")
        try:
            text = drive_character(obj, self.armature, preset=self.preset, frame_offset=self.frame_offset,
                                   in_place=self.in_place, scene=context.scene)
        except Deep4DError as e:
            return _fail(self, str(e))
        refresh(context, obj)
        self.report({'INFO'}, text)
        return {'FINISHED'}


classes = (DEEP4D_OT_drive_from_armature,)
