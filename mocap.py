"""An armature as a mocap source (issue 11), the Blender glue shared by the bake (``operators/drive_ops.py``)
and the live drive (``sources.py`` plays it, ``handlers.py`` evaluates it each frame).

* :class:`ArmatureRest`: the armature's largest bone hierarchy as a source :class:`Skeleton` (bone heads in
  world space at rest, as the armature's object transform stands when it is read), and each evaluated pose
  as local joint rotations and a root position: a joint's world rotation is its bone's world rotation
  relative to the bone's rest rotation (so every joint frame is world-aligned at rest, as in a BVH), its
  local rotation ``parent^-1 * world``.  Forward kinematics of that skeleton and motion gives back the bones'
  world heads.
* :func:`sample_armature`: the poses of an action's frame range (the bake), with the characters paused.
* the drive's joint names: :data:`PRESETS` (the presets the operators offer, :data:`PRESET_ITEMS`) and the
  character's joint map list (:func:`list_map`, :func:`resolve_preset`, :func:`panel_lines`; the operators of
  ``operators/jointmap_ops.py`` fill, import and export it);
* :class:`LiveMocap`: a frame source that evaluates the armature at the scene's frame (through the
  depsgraph, after it was evaluated for that frame: ``frame_change_post``), retargets and encodes that pose
  with the engine's :class:`..deep4d_addon.mocap.drive.LiveDrive` and shows its code.
"""
from __future__ import annotations

import bpy
import numpy as np

from . import playstate
from .deep4d_addon.rig import jointmap, quat
from .deep4d_addon.core.errors import Deep4DError
from .deep4d_addon.playback.frames import LiveTrack
from .deep4d_addon.rig.skeleton import Motion, Skeleton

MIN_BONE_LENGTH = 1e-6          # metres (armature space): a bone shorter than this has no direction

# The drive's joint-name presets: operator enum id -> the engine's name (:data:`..deep4d_addon.rig.jointmap.
# PRESETS`); CUSTOM is the character's own joint map list (:func:`resolve_preset`).
PRESETS = {'AUTO': "auto", 'CANONICAL': "canonical", 'CMU': "cmu_motionbuilder", 'DAZ': "daz",
           'CC': "reallusion_cc", 'MIXAMO': "mixamo", 'CUSTOM': "custom"}
PRESET_ITEMS = [
    ('AUTO', "Automatic", "Detect the naming convention from the bone names"),
    ('CANONICAL', "Mixamo / Deep4D", "Mixamo names and the project's own synthetic skeleton"),
    ('CMU', "CMU (MotionBuilder)", "The CMU database as converted for MotionBuilder (cgspeed)"),
    ('DAZ', "Daz", "Daz Studio figures"),
    ('CC', "Character Creator", "Reallusion Character Creator / iClone"),
    ('MIXAMO', "Mixamo", "Mixamo rigs (the canonical names behind a namespace prefix such as mixamorig:)"),
    ('CUSTOM', "Custom (Joint Map)", "The character's own joint map list (Joint Map in its Mocap Drive box)"),
]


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


def armature_search(self, context, edit_text):
    """The armatures of the file whose names hold ``edit_text`` (a StringProperty's ``search=``)."""
    return [o.name for o in bpy.data.objects if o.type == 'ARMATURE' and edit_text.lower() in o.name.lower()]


def default_armature(context, *known: str) -> str:
    """The armature an operator's dialog starts with: the first of ``known`` that exists, else a selected
    armature, else the scene's first, else ""."""
    for name in known:
        if armature_bones(name) is not None:
            return name
    picked = [o for o in context.selected_objects if o.type == 'ARMATURE']
    if picked:
        return picked[0].name
    return next((o.name for o in context.scene.objects if o.type == 'ARMATURE'), "")


def armature_template(arm, obj, depsgraph) -> dict:
    """The armature as posed now, as a skeleton template for the engine's ``rig`` (``--template FILE.json``):
    its largest bone hierarchy's names and parents, each bone's head as a joint and each leaf bone's tail as
    its end, in the character ``obj``'s own space (where its captured meshes are)."""
    ev = arm.evaluated_get(depsgraph)
    to_local = np.array(obj.matrix_world.inverted(), dtype=np.float64) @ np.array(ev.matrix_world, dtype=np.float64)

    def local(v) -> list:
        return [float(x) for x in (to_local @ np.array([v[0], v[1], v[2], 1.0]))[:3]]

    order = _bone_order(arm)
    index = {b.name: i for i, b in enumerate(order)}
    pose = ev.pose.bones
    return {"format": "deep4d-skeleton-template", "version": 1, "names": [b.name for b in order],
            "parents": [index[b.parent.name] if b.parent is not None else -1 for b in order],
            "joints": [local(pose[b.name].head) for b in order],
            "ends": {b.name: local(pose[b.name].tail) for b in order if not b.children}}


def _rotation(m: np.ndarray) -> np.ndarray:
    """The rotation of 3 x 3 matrices (..., 3, 3) whose columns may be scaled."""
    return m / np.linalg.norm(m, axis=-2, keepdims=True)


class ArmatureRest:
    """An armature's rest skeleton and how to read its poses (module docstring)."""

    def __init__(self, arm, world=None):
        order = _bone_order(arm)
        short = [b.name for b in order if b.length < MIN_BONE_LENGTH]
        if short:
            raise Deep4DError(f"armature {arm.name!r}: zero-length bone(s) {', '.join(short[:8])}: they have no "
                              "direction to retarget; remove or lengthen them")
        self.name = arm.name
        self.names = [b.name for b in order]
        index = {n: j for j, n in enumerate(self.names)}
        self.parents = [index[b.parent.name] if b.parent is not None else -1 for b in order]
        self.root = self.parents.index(-1)
        self._child = np.array([j for j, p in enumerate(self.parents) if p >= 0], dtype=np.intp)
        self._parent = np.array([p for p in self.parents if p >= 0], dtype=np.intp)
        w0 = np.array(world if world is not None else arm.matrix_world, dtype=np.float64)
        rest_local = np.array([np.array(b.matrix_local) for b in order])        # (J, 4, 4) armature space
        heads = np.array([tuple(b.head_local) for b in order])
        self.rest_rot_t = np.swapaxes(_rotation(w0[:3, :3] @ rest_local[:, :3, :3]), -1, -2)   # world, at rest
        offsets = np.zeros((len(order), 3))
        for j, p in enumerate(self.parents):
            offsets[j] = (w0[:3, :3] @ heads[j] + w0[:3, 3]) if p < 0 else w0[:3, :3] @ (heads[j] - heads[p])
        if not np.isfinite(offsets).all():
            raise Deep4DError(f"armature {arm.name!r}: its rest pose holds NaN or infinite values")
        self.skeleton = Skeleton(self.names, self.parents, offsets)
        self._pose_index = None
        self._buf = None

    def world_matrices(self, evaluated) -> np.ndarray:
        """(J, 4, 4) world matrices of the bones of an evaluated armature object, in skeleton order."""
        bones = evaluated.pose.bones
        if self._pose_index is None or len(self._buf) != len(bones) * 16:
            found = [bones.find(n) for n in self.names]
            if min(found) < 0:
                gone = [n for n, i in zip(self.names, found) if i < 0]
                raise Deep4DError(f"armature {self.name!r}: bone(s) {', '.join(gone[:8])} are gone; drive it again")
            self._pose_index = np.array(found)
            self._buf = np.empty(len(bones) * 16, np.float32)
        bones.foreach_get("matrix", self._buf)
        mats = np.swapaxes(self._buf.reshape(-1, 4, 4), -1, -2)[self._pose_index].astype(np.float64)
        return np.array(evaluated.matrix_world, dtype=np.float64) @ mats

    def pose(self, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World matrices (..., J, 4, 4) -> (local rotations (..., J, 4) w x y z, root positions (..., 3))."""
        rot = _rotation(world[..., :3, :3]) @ self.rest_rot_t            # (..., J, 3, 3) world, rest removed
        # Local: parent^T * own, for every joint in one product (not one quaternion product per joint: the
        # live drive reads one pose at each scene frame, where a per-joint loop was most of the read).
        rel = rot.copy()
        rel[..., self._child, :, :] = np.swapaxes(rot[..., self._parent, :, :], -1, -2) @ rot[..., self._child, :, :]
        local = quat.from_matrix(rel)
        root = world[..., self.root, :3, 3]
        if not (np.isfinite(local).all() and np.isfinite(root).all()):
            raise Deep4DError(f"armature {self.name!r}: its pose holds NaN or infinite values")
        return quat.normalize(local), root


# -- the character's joint map list ----------------------------------------------------------------------
def list_map(obj) -> dict:
    """The character's joint map list as canonical joint -> bone name (unmapped rows left out)."""
    return {it.target: it.source for it in obj.deep4d.joint_map if it.target and it.source.strip()}


def resolve_preset(obj, preset: str):
    """What ``drive_motion(joint_map=)`` takes for a drive preset of :data:`PRESETS`: its engine name, or for
    'CUSTOM' the character's list (a Deep4DError naming the required joints it leaves unmapped)."""
    if preset != 'CUSTOM':
        return PRESETS[preset]
    if not len(obj.deep4d.joint_map):
        raise Deep4DError(f"{obj.name}: its joint map list is empty: fill it from a preset (Fill Joint Map) or "
                          "import a preset file, or pick a naming preset")
    m = list_map(obj)
    jointmap.check_required(m, source_name=obj.name, what="joint map list")
    return m


def armature_bones(name: str) -> list | None:
    """The bone names of the armature object called ``name``; None where there is no such armature."""
    arm = bpy.data.objects.get(name) if name else None
    return [b.name for b in arm.data.bones] if arm is not None and arm.type == 'ARMATURE' else None


def panel_lines(obj) -> list:
    """(icon, text) lines for the panel: required joints the list leaves unmapped, optional ones and what they
    get, bones the armature lacks, and the capture's joints outside the canonical set."""
    s = obj.deep4d
    m = list_map(obj)
    capture = [n for n in str(obj.get("deep4d_joint_names", "")).split(",") if n]
    d = jointmap.describe(m, capture)
    out = []
    if d["required"]:
        out.append(('ERROR', f"Required, unmapped: {', '.join(d['required'])}"))
    for c, what in d["optional"].items():
        out.append(('INFO', f"{c} unmapped: {what}"))
    bones = armature_bones(s.joint_map_armature or s.mocap_armature)
    if bones is not None:
        lookup = {jointmap.normal_name(b) for b in bones}
        wrong = [f"{c} -> {n}" for c, n in m.items() if n not in bones and jointmap.normal_name(n) not in lookup]
        if wrong:
            out.append(('ERROR', f"Not bones of {s.joint_map_armature or s.mocap_armature}: {', '.join(wrong)}"))
    if d["capture_extra"]:
        out.append(('INFO', f"Capture joints outside the map (follow their parent): "
                    f"{', '.join(d['capture_extra'])}"))
    return out


# -- the armature, frame by frame ----------------------------------------------------------------------
def scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def sample_armature(arm, scene, frames: tuple[int, int] | None = None) -> tuple[Skeleton, Motion]:
    """The armature's rest skeleton (its transform at the first frame) and its action's motion, Blender
    space; the characters are not played meanwhile (``playstate.paused``: 10x faster, no decode each frame)
    and the scene's frame is set back afterwards, which shows them that frame again."""
    start, end = frames if frames is not None else action_frames(arm)
    frame, subframe = scene.frame_current, scene.frame_subframe
    depsgraph = bpy.context.evaluated_depsgraph_get()
    rest, world = None, []
    try:
        with playstate.paused():
            for f in range(start, end + 1):
                scene.frame_set(f)
                ev = arm.evaluated_get(depsgraph)
                if rest is None:
                    rest = ArmatureRest(arm, ev.matrix_world)
                world.append(rest.world_matrices(ev))
    finally:
        scene.frame_set(frame, subframe=subframe)
    local, root = rest.pose(np.array(world))
    flips = np.where((local[1:] * local[:-1]).sum(-1) < 0, -1.0, 1.0)        # one hemisphere frame to frame
    local[1:] *= np.cumprod(flips, axis=0)[..., None]
    return rest.skeleton, Motion(root, local, scene_fps(scene))


class LiveMocap(LiveTrack):
    """The armature evaluated at each scene frame, retargeted and encoded (module docstring).

    ``evaluate`` is called before each frame is shown, with the depsgraph evaluated for that frame; the
    armature's poses are kept per frame (the velocity features look back), dropped by ``forget`` when the
    armature or its action was edited.  ``distance``: this frame's distance from the nearest captured pose
    (metres; None where the model does not measure it)."""

    def __init__(self, obj, decoders, model, arm_name: str, joint_map, *, in_place_xy=None, strength: float):
        from .deep4d_addon.mocap.drive import LiveDrive
        super().__init__(decoders, name=f"live mocap drive ({arm_name})")
        arm = find_armature(arm_name)
        self.arm_name = arm.name
        self.rest = ArmatureRest(arm)
        scene = bpy.context.scene
        self.fps = scene_fps(scene)
        # In place: the spot was found when the drive was set up (the root at the action's first frame, as the
        # bake keeps it; finding it here would step the scene's frame from inside a frame change).
        self.drive = LiveDrive(model, self.rest.skeleton, self.fps, joint_map=joint_map, in_place_xy=in_place_xy,
                               name=f"armature {arm.name!r}")
        self.strength = float(strength)
        self.distance = None
        self.frame = None
        self.history = 0
        if decoders.latent_dim != model.code_dim:
            raise Deep4DError(f"{obj.name}: the model's decoder takes {decoders.latent_dim} floats, its encoder "
                              f"gives {model.code_dim}")

    def armature(self):
        arm = bpy.data.objects.get(self.arm_name)
        if arm is None or arm.type != 'ARMATURE':
            raise Deep4DError(f"the live mocap drive's armature {self.arm_name!r} is not in this file; drive the "
                              "character again, or play its bake")
        return arm

    def watches(self, ids) -> bool:
        """Whether an update of these (original) IDs changes the armature's poses."""
        arm = self.armature()
        ad = arm.animation_data
        mine = {arm, arm.data} | ({ad.action} if ad is not None and ad.action is not None else set())
        return any(i in mine for i in ids)

    def forget(self) -> None:
        self.drive.forget()
        self.frame = None

    def evaluate(self, scene, depsgraph=None) -> None:
        """Evaluate the armature at the scene's frame (``depsgraph`` evaluated for it; None: the context's)."""
        frame = scene.frame_current
        if self.frame == frame and self.is_set:
            return
        depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
        world = self.rest.world_matrices(self.armature().evaluated_get(depsgraph))
        local, root = self.rest.pose(world)
        self.drive.pose(frame, local, root)
        res = self.drive.code(frame, self.strength)
        self.set(res["code"], res["root_position"], res["root_rotation"])
        self.distance, self.history, self.frame = res["distance"], res["history"], frame
