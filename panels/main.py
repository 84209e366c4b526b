"""The Deep4D sidebar: importing captures, the active character's playback, its motion graph, the running
job."""
import bpy
import numpy as np

from .. import character, sources
from ..deep4d_addon.io import describe
from ..deep4d_addon.playback.overlay import stats_lines
from ..deep4d_addon.core.errors import Deep4DError
from ..operators.graph_ops import graph_stats_text


class DEEP4D_PT_main(bpy.types.Panel):
    bl_idname = "DEEP4D_PT_main"
    bl_label = "Deep4D"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Deep4D"

    def draw(self, context):
        layout = self.layout
        col = layout.column(align=True)
        col.operator("deep4d.import_capture", icon='IMPORT')
        col.operator("deep4d.import_mesh_folder", icon='FILE_FOLDER')
        col.operator("deep4d.import_scene_sequence", icon='MESH_DATA')
        col.operator("deep4d.synthesize_capture", icon='ARMATURE_DATA')

        s = context.scene.deep4d
        if s.job_running:
            box = layout.box()
            box.label(text=s.job_label)
            box.progress(factor=s.job_progress, type='BAR', text=s.job_message or "working")
            box.operator("deep4d.cancel_job", icon='CANCEL')
        elif s.job_message and s.job_message != "done":
            layout.label(text=s.job_message, icon='ERROR')


class DEEP4D_PT_character(bpy.types.Panel):
    bl_idname = "DEEP4D_PT_character"
    bl_label = "Character"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Deep4D"
    bl_parent_id = "DEEP4D_PT_main"

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.deep4d.is_character

    def draw(self, context):
        layout = self.layout
        s = context.active_object.deep4d
        layout.prop(s, "capture_dir")
        layout.label(text=f"{len(s.sequences)} sequence(s), {sum(q.frames for q in s.sequences)} frames, "
                          f"{s.num_vertices} vertices")
        pose = character.pose_input(context.active_object)
        if pose is not None:
            lines = describe.panel_lines(pose["kind"], pose["joints"])
            if pose["mocap"]:
                layout.label(text=lines[0])
            else:                   # a landmark capture: what its models cannot do, said beside the character
                col = layout.box().column(align=True)
                for i, line in enumerate(lines):
                    col.label(text=line, icon='INFO' if i == 0 else 'BLANK1')
                col.operator("deep4d.fit_skeleton", icon='ARMATURE_DATA')
        layout.prop(s, "playback")
        layout.operator("deep4d.export_cache", icon='EXPORT')
        if s.playback not in ('NONE', 'MOCAP'):
            layout.prop(s, "sequence")
            layout.prop(s, "frame_start")
        if s.playback == 'MODEL' and s.texture is not None:
            col = layout.column(align=True)
            col.prop(s, "viewport_texture")
            col.prop(s, "render_texture")
        if s.playback != 'NONE':
            draw_overlay_and_stats(layout, context.active_object)
        if s.status:
            layout.label(text=s.status, icon='ERROR')

        box = layout.box()
        box.label(text="Model", icon='NETWORK_DRIVE')
        if s.model_dir:
            box.prop(s, "model_dir", text="")
            for line in s.model_info.split("; "):      # describe_model: one part a line
                box.label(text=line)
        else:
            box.label(text="No model yet: train one or load a model folder")
        row = box.row(align=True)
        row.operator("deep4d.train", icon='PLAY')
        row.operator("deep4d.load_model", icon='FILE_FOLDER')
        if s.model_dir:
            box.operator("deep4d.report", icon='TEXT')
        if s.model_dir:
            draw_motion_graph(layout.box(), context, context.active_object)
            draw_mocap(layout.box(), context, context.active_object)


def draw_overlay_and_stats(layout, obj) -> None:
    """The Error Overlay toggle and scale with what it shows (or why it shows nothing), then the statistics
    line of the frames played last: decode times, texture cache hits, level of detail.  Read from the
    character's Player (plain Python numbers), nothing decoded or measured here."""
    from .. import handlers, overlay
    s = obj.deep4d
    player = handlers.existing_player(obj)
    col = layout.column(align=True)
    row = col.row(align=True)
    row.prop(s, "error_overlay", toggle=True, icon='MOD_VERTEX_WEIGHT')
    sub = row.row(align=True)
    sub.active = s.error_overlay
    sub.prop(s, "error_overlay_mm", text="Red")
    if s.error_overlay:
        text, icon = overlay.panel_line(obj, player)
        col.label(text=text, icon=icon)
    if player is None:
        return
    cache = getattr(player.source, "texture_cache", None)
    hits, lookups = (cache.hits, cache.hits + cache.misses) if cache is not None else (None, None)
    stats = layout.column(align=True)
    stats.scale_y = 0.8
    for line in stats_lines(player.stats, hits, lookups):
        stats.label(text=line)


def _graph_out_of_date(obj) -> bool:
    """True when the stored graph was built for another state of the model (the model's digest is cached
    while its model.json stays the same file: no hashing on redraw)."""
    stored = sources.stored_graph_digest(obj)
    if stored is None:
        return False
    try:
        return stored != sources.model_digest(character.resolve_path(obj.deep4d.model_dir, obj))
    except Exception:                   # no model folder: the Status says so
        return False


def draw_motion_graph(box, context, obj) -> None:
    s = obj.deep4d
    box.label(text="Motion Graph", icon='GRAPH')
    stats = graph_stats_text(obj)
    row = box.row(align=True)
    if stats:
        col = box.column(align=True)
        col.label(text=stats)
        if _graph_out_of_date(obj):
            col.label(text="Out of date: the model changed; build it again", icon='ERROR')
            row.operator("deep4d.build_motion_graph", text="Build Again", icon='FILE_REFRESH')
        else:
            op = row.operator("deep4d.build_motion_graph", text="Rebuild", icon='FILE_REFRESH')
            op.force = True
    else:
        row.operator("deep4d.build_motion_graph", icon='GRAPH')
    col = box.column(align=True)
    col.use_property_split = True
    col.prop(s, "graph_theta")
    col.prop(s, "graph_alpha")
    col.prop(s, "graph_b_min")
    col.prop(s, "graph_b_max")
    if not stats:
        return
    box.label(text="Motion Requests")
    row = box.row()
    row.template_list("DEEP4D_UL_motion_requests", "", s, "motion_requests", s, "motion_requests_index", rows=3)
    side = row.column(align=True)
    side.operator("deep4d.add_motion_request", text="", icon='ADD')
    side.operator("deep4d.remove_motion_request", text="", icon='REMOVE')
    side.separator()
    side.operator("deep4d.clear_motion_requests", text="", icon='X')
    motions = sources.graph_motions(obj)
    if motions:
        box.label(text="Request Now (Ctrl+Alt+1..9)")
        grid = box.grid_flow(columns=3, even_columns=True, align=True)
        for i, name in enumerate(motions, start=1):
            op = grid.operator("deep4d.request_motion_now", text=f"{i}: {name}" if i <= 9 else name)
            op.motion = name
    if s.playback != 'GRAPH':
        box.label(text="Playback is not Motion Graph: the requests play once it is", icon='INFO')


def current_distance(context, obj):
    """How far the pose the character shows now is from the nearest captured pose (metres), None unknown."""
    from .. import handlers
    s = obj.deep4d
    if s.mocap_live:
        player = handlers.existing_player(obj)
        return getattr(player.source, "distance", None) if player is not None else None
    d = sources.mocap_distance(obj)
    if d is None:
        return None
    return float(d[min(max(context.scene.frame_current - s.mocap_frame_start, 0), len(d) - 1)])


def captured_spacing(obj):
    """The largest distance between a training pose and its nearest other one (metres; model.json of the
    model playing), None where the model does not record it: farther than that is outside what was captured."""
    from .. import handlers
    player = handlers.existing_player(obj)
    decoders = player.sources.decoders if player is not None else None
    model = getattr(decoders, "model", None)
    try:
        return float(model.manifest["corrective"]["gate"]["training_pose_spacing_m"]["max"])
    except (AttributeError, KeyError, TypeError, ValueError):
        return None


def draw_mocap(box, context, obj) -> None:
    """The mocap drive: live or baked, what from, its frames and how far it is from the captured poses."""
    s = obj.deep4d
    box.label(text="Mocap Drive", icon='ARMATURE_DATA')
    row = box.row(align=True)
    op = row.operator("deep4d.drive_from_armature", icon='ARMATURE_DATA')
    known = s.mocap_armature and bpy.data.objects.get(s.mocap_armature) is not None
    if known:
        op.armature = s.mocap_armature
    if known and s.mocap_live:
        bake = row.operator("deep4d.drive_from_armature", text="Bake", icon='REC')
        bake.armature, bake.live, bake.in_place = s.mocap_armature, False, s.mocap_in_place
        if s.mocap_preset:
            bake.preset = s.mocap_preset
    draw_joint_map(box, context, obj)
    if sources.MOCAP_LATENTS not in obj and not s.mocap_live:
        box.label(text="Nothing driven yet: drive the character from an armature with an action")
        return
    col = box.column(align=True)
    gone = "" if known else " (not in this file: plays the bake)"
    col.label(text=f"Armature: {s.mocap_armature or '?'}{gone}")
    if s.mocap_dropped:
        col.label(text=f"Placed as if missing (a zero-length bone): {s.mocap_dropped}", icon='INFO')
    row = col.row(align=True)
    row.prop(s, "mocap_live")
    row.prop(s, "mocap_learnt_space", slider=True)
    if s.mocap_live:
        col.label(text="Live: the armature is evaluated each frame; bake it for a farm render", icon='INFO')
    else:
        try:
            frames = len(obj[sources.MOCAP_ROOT_POSITION]) // 3
            col.label(text=f"Frames {s.mocap_frame_start}-{s.mocap_frame_start + frames - 1} ({frames})")
        except (KeyError, TypeError):
            pass
        col.prop(s, "mocap_frame_start")
    d = sources.mocap_distance(obj)
    if d is not None and not s.mocap_live:
        col.label(text=f"From the captured poses: mean {d.mean() * 1000:.0f} mm, max {d.max() * 1000:.0f} mm")
    now = current_distance(context, obj)
    if now is not None:
        spacing = captured_spacing(obj)
        far = spacing is not None and now > spacing
        col.label(text=f"This frame: {now * 1000:.0f} mm from the nearest captured pose"
                  f"{' (farther than captured poses are apart)' if far else ''}", icon='ERROR' if far else 'NONE')
    stretch, captured = current_stretch(context, obj)
    if stretch is not None:
        far = captured is not None and stretch > captured[1]
        text = f"This frame's surface stretch: {stretch:.2f}"
        if captured is not None:
            text += f" (captured frames {captured[0]:.2f}, at most {captured[1]:.2f})"
        col.label(text=text + (": out of the model's depth" if far else ""), icon='ERROR' if far else 'NONE')
    if s.playback != 'MOCAP':
        box.label(text="Playback is not Mocap Drive: the drive plays once it is", icon='INFO')


_STRETCH_REFERENCES = {}        # model folder -> (edges, reference lengths, captured, vertices) or None


def _stretch_reference(model):
    """(edges, reference lengths, the captured frames' stretch, vertices) of ``model``, None where its training
    capture cannot give them."""
    from ..deep4d_addon.mocap import drive
    try:
        cap = drive.training_capture(model)
        ref = drive.stretch_reference(model, cap)
    except (Deep4DError, OSError):
        return None
    return None if ref is None else (*ref, drive.captured_stretch(model, cap, ref), cap.num_vertices)


def current_stretch(context, obj):
    """(this frame's stretch p99.9, the training frames' [median, max] or None), (None, None) unknown.  A bake
    reads it from ``deep4d_mocap_stretch``; a live drive measures the mesh shown now, only while the panel
    draws (the reference edge lengths are read from the training capture once per model)."""
    s = obj.deep4d
    if not s.mocap_live:
        st = sources.baked_series(obj, sources.MOCAP_STRETCH)
        cap = sources.baked_series(obj, sources.MOCAP_STRETCH_CAPTURED)
        if st is None:
            return None, None
        i = min(max(context.scene.frame_current - s.mocap_frame_start, 0), len(st) - 1)
        return float(st[i]), (None if cap is None or len(cap) != 2 else (float(cap[0]), float(cap[1])))
    from .. import handlers
    from ..deep4d_addon.geometry import surface
    player = handlers.existing_player(obj)
    model = getattr(getattr(player, "sources", None), "decoders", None)
    model = getattr(model, "model", None)
    if model is None or obj.type != 'MESH':
        return None, None
    key = str(model.path)
    if key not in _STRETCH_REFERENCES:
        _STRETCH_REFERENCES.update({key: _stretch_reference(model)})
    entry = _STRETCH_REFERENCES[key]
    mesh = obj.data
    if entry is None or len(mesh.vertices) != entry[3]:
        return None, None
    co = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    value = float(surface.frame_stretch(co.reshape(1, -1, 3), entry[0], entry[1])[0])
    cap = entry[2]
    return value, (None if cap is None else (cap["median"], cap["max"]))


def draw_joint_map(box, context, obj) -> None:
    """The character's joint map list (Joint Names: Custom drives with it) and what it leaves unmapped."""
    from ..mocap import panel_lines
    s = obj.deep4d
    row = box.row(align=True)
    row.label(text=f"Joint Map{': ' + s.joint_map_name if s.joint_map_name else ''}", icon='BONE_DATA')
    row.operator("deep4d.fill_joint_map", text="", icon='FILE_REFRESH')
    row.operator("deep4d.import_joint_map", text="", icon='IMPORT')
    row.operator("deep4d.export_joint_map", text="", icon='EXPORT')
    if not len(s.joint_map):
        box.label(text="No joint map: fill it from a preset, or import a preset file")
        return
    box.prop(s, "joint_map_armature")
    box.template_list("DEEP4D_UL_joint_map", "", s, "joint_map", s, "joint_map_index", rows=4)
    col = box.column(align=True)
    for icon, text in panel_lines(obj):
        col.label(text=text, icon=icon)


class DEEP4D_UL_joint_map(bpy.types.UIList):
    """A character's joint map: capture joint and the armature bone that drives it (required ones marked)."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        from ..deep4d_addon.rig.retarget import ESSENTIAL_JOINTS
        row = layout.row(align=True)
        missing = not item.source.strip()
        row.alert = missing and item.target in ESSENTIAL_JOINTS
        row.label(text=item.target, icon='ERROR' if row.alert else ('BLANK1' if missing else 'BONE_DATA'))
        row.prop(item, "source", text="")


class DEEP4D_UL_motion_requests(bpy.types.UIList):
    """A character's motion requests: scene frame and motion."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.prop(item, "frame", text="", emboss=False)
        row.prop(item, "motion", text="", emboss=False, icon='ARMATURE_DATA')
        row.prop(item, "speed", text="", emboss=False)


classes = (DEEP4D_PT_main, DEEP4D_PT_character, DEEP4D_UL_motion_requests, DEEP4D_UL_joint_map)
