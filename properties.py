"""Deep4D state stored in the .blend: one PropertyGroup pointer per ID type.

``Object.deep4d`` marks a Deep4D character and says what it plays; ``Scene.deep4d`` holds the progress of
the running background job (import, synthesis, later training) for the panel.

A character's motion graph is the ID property ``deep4d_graph`` (the engine's dict form, see
``deep4d_addon/motiongraph``); ``Object.deep4d.motion_requests`` lists what the planned performance must
reach (scene frame, target motion) and the graph build settings live beside them.

What a character plays (playback, sequence, start frame, texture sizes) can be overridden: a library override
of a character linked from another .blend keeps its own choice, saved with the file that holds the override.
Everything else (the capture, the model, the bake) is the library's.
"""
from __future__ import annotations

import contextlib

import bpy

from . import playstate
from .mocap import armature_search

# Blender 4.5+ wants path properties that may hold "//" paths to say so; 4.2-4.4 lack the option.
PATH_OPTIONS = {'PATH_SUPPORTS_BLEND_RELATIVE'} if bpy.app.version >= (4, 5, 0) else set()
OVERRIDABLE = {'LIBRARY_OVERRIDABLE'}


class Deep4DSequence(bpy.types.PropertyGroup):
    # ``name`` (the sequence name) comes from PropertyGroup.
    frames: bpy.props.IntProperty(name="Frames", min=0)


def _sequence_search(self, context, edit_text):
    return [s.name for s in self.sequences if edit_text.lower() in s.name.lower()]


_quiet = 0          # > 0 while an operator fills a new entry field by field (see quiet_updates)


@contextlib.contextmanager
def quiet_updates():
    """Property updates inside this block write no frame: an entry filled one field at a time (a motion
    request's frame, then its motion) is not played half filled ("motion request at frame 1 (no motion): not
    a motion of the graph" was printed before a valid request).  The caller refreshes the character after."""
    global _quiet
    _quiet += 1
    try:
        yield
    finally:
        _quiet -= 1


def _tag_redraw(self, context):
    """What the character plays changed: it is marked stale and shown now (outside :func:`quiet_updates`)."""
    if _quiet:
        playstate.mark_stale(self.id_data)
        return
    playstate.refresh_object(context.scene, self.id_data)


def _stale(self, context):
    """A setting the source is made from changed (a path, a version bumped by an operator): the character's
    source is looked at again before its next frame; the operator that set it shows the frame."""
    playstate.mark_stale(self.id_data)


def _error_overlay(self, context):
    """The Error Overlay turned on or off: its attribute, material mix and Solid colour added or removed, then
    the frame shown again (its colours written by the handler)."""
    from . import overlay
    obj = self.id_data
    try:
        (overlay.turn_on if self.error_overlay else overlay.turn_off)(obj)
    except Exception as e:          # an update must not raise into Blender: the console says what failed
        print(f"Deep4D: {obj.name}: the error overlay could not be turned {'on' if self.error_overlay else 'off'}: "
              f"{type(e).__name__}: {e}")
    _tag_redraw(self, context)


def _roster_stale(self, context):
    """An object became (or stopped being) a character: the handler lists the characters again."""
    playstate.mark_all_stale()


def _request_motion_search(self, context, edit_text):
    """The character's sequences (the graph's motions are the model's sequences, which are the capture's)."""
    return [s.name for s in self.id_data.deep4d.sequences if edit_text.lower() in s.name.lower()]


class Deep4DMotionRequest(bpy.types.PropertyGroup):
    """One entry of a character's motion requests: from scene frame ``frame`` on, the performance goes to
    ``motion`` (through the motion graph, at its next planned transition)."""
    frame: bpy.props.IntProperty(name="Frame", description="Scene frame from which the character heads for the "
                                 "motion", update=_tag_redraw)
    motion: bpy.props.StringProperty(name="Motion", description="Captured sequence to go to",
                                     search=_request_motion_search, update=_tag_redraw)
    speed: bpy.props.FloatProperty(
        name="Speed", description="0: the motion as captured; else its speed in m/s, blended with the motion the "
        "graph pairs it with (a walk with a run)", min=0.0, soft_max=10.0, unit='VELOCITY', update=_tag_redraw)


def _joint_map_bone_search(self, context, edit_text):
    """The bones of the armature the character's joint map is for (else of every armature in the file)."""
    s = self.id_data.deep4d
    arm = bpy.data.objects.get(s.joint_map_armature or s.mocap_armature)
    arms = [arm] if arm is not None and arm.type == 'ARMATURE' else [
        o for o in bpy.data.objects if o.type == 'ARMATURE']
    names = dict.fromkeys(b.name for a in arms for b in a.data.bones)
    return [n for n in names if edit_text.lower() in n.lower()]


class Deep4DJointMapItem(bpy.types.PropertyGroup):
    """One row of a character's joint map: the capture's canonical joint ``target`` (also the item's ``name``)
    is driven by the armature bone ``source`` (empty: unmapped)."""
    target: bpy.props.StringProperty(name="Joint", description="Canonical joint of the capture's skeleton")
    source: bpy.props.StringProperty(name="Bone", description="Bone of the driving armature that drives the "
                                     "joint (empty: unmapped)", search=_joint_map_bone_search)


_texture_items = [('FULL', "Full", "The model's full texture size", 0)] + [
    (v, f"{v} px", f"At most {v} x {v} texels", i) for i, v in enumerate(
        ('4096', '2048', '1024', '512', '256', '128', '64', '32', '16'), start=1)]


class Deep4DObjectSettings(bpy.types.PropertyGroup):
    is_character: bpy.props.BoolProperty(name="Deep4D Character", default=False, update=_roster_stale)
    capture_dir: bpy.props.StringProperty(
        name="Capture", description="Capture folder of this character (relative to the .blend when saved)",
        subtype='DIR_PATH', options=PATH_OPTIONS, update=_stale)
    sequences: bpy.props.CollectionProperty(type=Deep4DSequence)
    num_vertices: bpy.props.IntProperty(name="Vertices", min=0)
    playback: bpy.props.EnumProperty(
        name="Playback", description="Where the shape of each frame comes from",
        items=[('MODEL', "Decoded Sequence",
                "Decode each frame of a captured sequence from its baked latent code with the model"),
               ('CAPTURE', "Captured Frames", "Play the captured meshes and textures of a sequence as they are"),
               ('NONE', "Off", "Keep the current mesh"),
               ('GRAPH', "Motion Graph", "Play a performance planned through the character's motion graph: it "
                "starts in the chosen sequence and goes to each requested motion from its frame on"),
               ('MOCAP', "Mocap Drive", "Play the codes baked from an armature's action (Drive from Armature): "
                "the mocap retargeted onto the capture's skeleton and decoded by the model")],
        default='CAPTURE', update=_tag_redraw, override=OVERRIDABLE)
    model_dir: bpy.props.StringProperty(
        name="Model", description="Trained model folder (relative to the .blend when saved)",
        subtype='DIR_PATH', options=PATH_OPTIONS, update=_stale)
    model_info: bpy.props.StringProperty(name="Model Info", description="What the attached model is")
    bake_version: bpy.props.IntProperty(
        name="Bake Version", description="Changes whenever latents are baked, so playback reloads them", min=0,
        update=_stale)
    sequence: bpy.props.StringProperty(
        name="Sequence", description="Captured sequence to play", search=_sequence_search,
        update=_tag_redraw, override=OVERRIDABLE)
    frame_start: bpy.props.IntProperty(
        name="Start Frame", description="Scene frame that shows the sequence's first frame", default=1,
        update=_tag_redraw, override=OVERRIDABLE)
    texture: bpy.props.PointerProperty(type=bpy.types.Image, name="Texture",
                                       description="Image the frame handler writes each frame's texture into")
    viewport_texture: bpy.props.EnumProperty(
        name="Viewport Texture", description="Texture size decoded for the viewport (the largest level of detail "
        "the model has that is no larger)", items=_texture_items, default='512', update=_tag_redraw,
        override=OVERRIDABLE)
    render_texture: bpy.props.EnumProperty(
        name="Render Texture", description="Texture size decoded while rendering and in background mode",
        items=_texture_items, default='FULL', update=_tag_redraw, override=OVERRIDABLE)
    # -- motion graph ------------------------------------------------------------------------------------
    motion_requests: bpy.props.CollectionProperty(type=Deep4DMotionRequest, name="Motion Requests")
    motion_requests_index: bpy.props.IntProperty(name="Active Motion Request", min=0)
    graph_version: bpy.props.IntProperty(
        name="Graph Version", description="Changes whenever the motion graph is stored, so playback plans again",
        min=0, update=_stale)
    graph_theta: bpy.props.FloatProperty(
        name="Shape vs Appearance", description="Weight of the shape against the appearance in the frame "
        "dissimilarity (1: shape only, 0: appearance only)", default=0.5, min=0.0, max=1.0, subtype='FACTOR')
    graph_alpha: bpy.props.FloatProperty(
        name="Duration Weight", description="Cost of each second a path through the graph lasts, against "
        "the dissimilarity of its blends (higher: shorter transitions)", default=0.5, min=0.001, soft_max=10.0)
    graph_b_min: bpy.props.FloatProperty(
        name="Blend Min", description="Shortest blend of a transition", default=1.0 / 3.0, min=0.01, soft_max=2.0,
        subtype='TIME_ABSOLUTE', unit='TIME_ABSOLUTE')
    graph_b_max: bpy.props.FloatProperty(
        name="Blend Max", description="Longest blend of a transition", default=2.0, min=0.01, soft_max=5.0,
        subtype='TIME_ABSOLUTE', unit='TIME_ABSOLUTE')
    # -- joint map (operators/jointmap_ops.py fills, imports and exports it; drive preset 'CUSTOM' uses it) ---
    joint_map: bpy.props.CollectionProperty(type=Deep4DJointMapItem, name="Joint Map")
    joint_map_index: bpy.props.IntProperty(name="Active Joint", min=0)
    joint_map_armature: bpy.props.StringProperty(
        name="Bones Of", description="Armature whose bones the joint map names", search=armature_search)
    joint_map_name: bpy.props.StringProperty(name="Preset Name", description="Name of the joint map (kept in "
                                             "its preset file)")
    # -- mocap drive (operators/drive_ops.py bakes it: the deep4d_mocap_* ID properties) ---------------------
    mocap_armature: bpy.props.StringProperty(
        name="Mocap Armature", description="Armature whose action the mocap drive was baked from",
        update=_stale)
    mocap_frame_start: bpy.props.IntProperty(
        name="Mocap Start Frame", description="Scene frame that shows the mocap drive's first frame", default=1,
        update=_tag_redraw)
    mocap_version: bpy.props.IntProperty(
        name="Mocap Version", description="Changes whenever a mocap drive is baked, so playback reloads it",
        min=0, update=_stale)
    mocap_live: bpy.props.BoolProperty(
        name="Live", description="Evaluate the armature at every frame (its action or pose edits show at once) "
        "instead of playing the bake; a farm render plays the bake", update=_tag_redraw,
        override=OVERRIDABLE)
    mocap_learnt_space: bpy.props.FloatProperty(
        name="Stay Near Captured", description="Pull the driven latent towards those of the captured frames "
        "nearest each pose (0: as encoded; 1: their blend). The skeleton still follows the mocap; what is pulled "
        "is the learnt detail (cloth, hair)", default=0.0, min=0.0, max=1.0, subtype='FACTOR',
        update=_tag_redraw, override=OVERRIDABLE)
    mocap_preset: bpy.props.StringProperty(
        name="Mocap Joint Names", description="Joint-name preset the drive was set up with (drive_from_armature)",
        update=_stale)
    mocap_in_place: bpy.props.BoolProperty(name="Mocap In Place", description="The drive keeps the root on its "
                                           "spot", update=_stale)
    mocap_origin: bpy.props.FloatVectorProperty(
        name="Mocap Spot", description="Where an in-place live drive keeps the root (x, y; the retargeted root at "
        "the action's first frame)", size=2, subtype='TRANSLATION', unit='LENGTH', update=_stale)
    mocap_dropped: bpy.props.StringProperty(
        name="Mocap Joints Placed", description="Capture joints the drive placed as if the armature lacked them, "
        "for a zero-length bone (two bone heads at one place); comma-separated, empty when none")
    mocap_model_digest: bpy.props.StringProperty(
        name="Mocap Model", description="Digest of the model the mocap bake was encoded with (another model "
        "cannot play its codes)", update=_stale)
    # -- error overlay (overlay.py; the handler writes the colour attribute deep4d_error) --------------------
    error_overlay: bpy.props.BoolProperty(
        name="Error Overlay", description="Colour the vertices by their distance from the captured frame "
        "(blue: none, red: the Error Scale or more), in Solid (Attribute colour) and Material Preview; "
        "Decoded Sequence frames only (other frames are grey)", update=_error_overlay)
    error_overlay_mm: bpy.props.FloatProperty(
        name="Error Scale", description="Error shown red (millimetres); smaller errors run from blue through "
        "green and yellow", default=20.0, min=0.1, soft_min=1.0, soft_max=100.0, precision=1,
        update=_tag_redraw)
    status: bpy.props.StringProperty(name="Status", description="Why playback is not updating (or what it "
                                     "cannot show, such as a shape-only model's textures), if anything")


class Deep4DSceneSettings(bpy.types.PropertyGroup):
    job_running: bpy.props.BoolProperty(default=False)
    job_label: bpy.props.StringProperty(default="")
    job_progress: bpy.props.FloatProperty(default=0.0, min=0.0, max=1.0, subtype='FACTOR')
    job_message: bpy.props.StringProperty(default="")


classes = (Deep4DSequence, Deep4DMotionRequest, Deep4DJointMapItem, Deep4DObjectSettings, Deep4DSceneSettings)


def register():
    for c in classes:
        bpy.utils.register_class(c)
    bpy.types.Object.deep4d = bpy.props.PointerProperty(type=Deep4DObjectSettings, override=OVERRIDABLE)
    bpy.types.Scene.deep4d = bpy.props.PointerProperty(type=Deep4DSceneSettings)


def unregister():
    del bpy.types.Scene.deep4d
    del bpy.types.Object.deep4d
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
