"""Motion-graph operators: build a character's graph (child process), list the motions it must reach (motion
requests: scene frame, motion), and request one live, from the panel or a hotkey (Ctrl+Alt+1..9 in the 3D
View: the graph's 1st..9th motion).

The graph is stored on the character as the ID property ``deep4d_graph`` (the engine's dict form); playback
*Motion Graph* plans a performance through it (see ``sources.py``).  Errors are reported and cancel the
operator; from Python they raise RuntimeError.
"""
import os
import shutil
import tempfile

import bpy

from .. import character, idprops, jobs, sources
from ..deep4d_addon.core.errors import Deep4DError
from ..deep4d_addon.model.modelfile import MODEL_JSON
from ..deep4d_addon.motiongraph import ID_PROPERTY
from ..preferences import training_python
from .common import ModelJob, OnCharacter, active_character, float_problem, refresh, fail as _fail, launch

MAX_SPEED = sources.MAX_SPEED   # m/s: a request's speed above it is no motion


def _editable(obj):
    """A Deep4DError's text where the character's requests cannot be changed here, else ""."""
    if obj is None:
        return "Select a Deep4D character"
    if obj.library is not None:
        return f"{obj.name}: {character.read_only_reason(obj)}"
    return ""


def motions_of(obj) -> list[str]:
    """The motions a request may name: the stored graph's sequences, else (no graph yet) the character's."""
    return sources.graph_motions(obj) or [q.name for q in obj.deep4d.sequences]


def graph_stats_text(obj) -> str:
    """One line about the stored graph ("" without one): nodes, transitions, strongly connected."""
    g = obj.get(ID_PROPERTY)
    stats = g.get("stats") if g is not None and hasattr(g, "get") else None
    if stats is None or not hasattr(stats, "get"):
        return ""
    nodes, transitions = stats.get("nodes"), stats.get("transitions", stats.get("edges"))
    connected = stats.get("strongly_connected")
    text = f"{nodes} nodes, {transitions} transitions"
    if connected is not None:
        text += ", strongly connected" if connected else ", not strongly connected (some motions are dead ends)"
    return text


def _insert_sorted(requests, frame: int, motion: str, speed: float = 0.0) -> int:
    """Add a request and move it where the list stays sorted by frame; its index."""
    from ..properties import quiet_updates
    with quiet_updates():                   # not played half filled; the callers refresh the character after
        item = requests.add()
        item.frame, item.motion, item.speed = frame, motion, speed
    at = sum(1 for r in requests if r.frame < frame) if len(requests) > 1 else 0
    last = len(requests) - 1
    if at != last:
        requests.move(last, at)
    return at


def _describe_requests(obj) -> list[str]:
    return [f"frame {f}: {m}" + (f" at {v:g} m/s" if v else "") for f, m, v in sources.motion_requests(obj)]


def _check_motion(obj, motion: str) -> str:
    """"" when ``motion`` may be requested, else why not (naming the motions there are)."""
    names = motions_of(obj)
    if motion in names:
        return ""
    what = "the motion graph's motions" if sources.graph_motions(obj) else f"{obj.name}'s sequences"
    return f"{motion!r} is not one of {what}: {', '.join(names) or 'none'}"


def _motion_search(self, context, edit_text):
    obj = active_character(context)
    return [m for m in motions_of(obj) if edit_text.lower() in m.lower()] if obj is not None else []


# -- building the graph ------------------------------------------------------------------------------------
def store_graph(obj, path) -> None:
    """Read a graph file the ``graph`` command wrote (every check of ``read_graph``) and store it on ``obj`` as
    the ``deep4d_graph`` ID property, the old one replaced safely (:func:`..idprops.store`)."""
    from ..deep4d_addon.motiongraph import graph as mg_graph
    idprops.store(obj, ID_PROPERTY, mg_graph.read_graph(path).to_dict())


class DEEP4D_OT_build_motion_graph(ModelJob, bpy.types.Operator):
    """Build the active character's motion graph from its model (which frames can follow which) in a separate
    process, store it on the character and play the planned performance"""
    bl_idname = "deep4d.build_motion_graph"
    bl_label = "Build Motion Graph"

    force: bpy.props.BoolProperty(
        name="Force", description="Build it again even when the stored graph is of the model as it is now")

    def execute(self, context):
        obj = active_character(context)
        if obj is None:
            return _fail(self, "Select a Deep4D character")
        try:
            character.check_local(obj)          # a graph stored on library data would not be saved
        except Deep4DError as e:
            return _fail(self, str(e))
        s = obj.deep4d
        model_dir = character.resolve_path(s.model_dir, obj)
        if not s.model_dir or not os.path.isfile(os.path.join(model_dir, MODEL_JSON)):
            return _fail(self, f"{obj.name}: no model to build a motion graph of (model folder not found: "
                               f"{model_dir or '(none)'}); train or load one")
        try:
            digest = sources.model_digest(model_dir)
        except Deep4DError as e:
            return _fail(self, f"{obj.name}: {e}")
        if not self.force and ID_PROPERTY in obj and sources.stored_graph_digest(obj) == digest:
            s.playback = 'GRAPH'
            refresh(context, obj)
            self.report({'INFO'}, f"{obj.name}: the motion graph is up to date ({graph_stats_text(obj)}); "
                                  "Force builds it again")
            return {'FINISHED'}
        for why in (float_problem(s.graph_theta, "Shape vs Appearance", 0.0, 1.0),
                    float_problem(s.graph_alpha, "Duration Weight", 0.0, above=True),
                    float_problem(s.graph_b_min, "Blend Min (seconds)", 0.0, above=True),
                    float_problem(s.graph_b_max, "Blend Max (seconds)", 0.0, above=True)):
            if why:
                return _fail(self, f"{obj.name}: {why}")
        work = tempfile.mkdtemp(prefix="deep4d_graph_")
        out = os.path.join(work, "graph.json")
        argv = ["graph", model_dir, out]
        for flag, value in (("--theta", s.graph_theta), ("--alpha", s.graph_alpha), ("--b-min", s.graph_b_min),
                            ("--b-max", s.graph_b_max)):
            argv += [flag, repr(round(float(value), 6))]      # float32 settings: 0.333333, not 0.3333333432
        obj_name = obj.name

        def on_done(job):
            try:
                if job.error:
                    print(f"Deep4D: {job.error}")
                    return
                target = bpy.data.objects.get(obj_name)
                if target is None:
                    job.error = f"Build Motion Graph: {obj_name} was deleted while the graph was built"
                    print(f"Deep4D: {job.error}")
                    return
                try:
                    store_graph(target, out)
                except (Deep4DError, OSError, TypeError, ValueError) as e:
                    job.error = f"Build Motion Graph: {e}"
                    print(f"Deep4D: {job.error}")
                    return
                t = target.deep4d
                t.graph_version += 1
                t.playback = 'GRAPH'
                from .. import handlers
                handlers.refresh_object(bpy.context.scene, target)
                print(f"Deep4D: {obj_name}: motion graph: {graph_stats_text(target)}")
            finally:
                shutil.rmtree(work, ignore_errors=True)

        python = training_python(context) or None
        job = jobs.Job("Build Motion Graph", argv, python=python, on_done=on_done, scene=context.scene)
        result = launch(self, job, lambda: f"{obj_name}: motion graph built: {graph_stats_text(obj)}")
        if job.proc is None:                # it never started: nothing will clean the folder up
            shutil.rmtree(work, ignore_errors=True)
        return result


# -- the requests list --------------------------------------------------------------------------------------
class DEEP4D_OT_add_motion_request(OnCharacter, bpy.types.Operator):
    """Ask the active character's performance to go to a motion from a scene frame on (through the motion
    graph, at its next planned transition)"""
    bl_idname = "deep4d.add_motion_request"
    bl_label = "Add Motion Request"
    bl_options = {'REGISTER', 'UNDO'}

    frame: bpy.props.IntProperty(name="Frame", description="Scene frame from which the character heads for "
                                 "the motion")
    motion: bpy.props.StringProperty(
        name="Motion", description="A motion of the graph (a captured sequence)",
        search=_motion_search)
    speed: bpy.props.FloatProperty(
        name="Speed", description="0: the motion as captured; else its speed in m/s, blended with the motion the "
        "graph pairs it with (a walk with a run)", min=0.0, soft_max=10.0, unit='VELOCITY')

    def invoke(self, context, event):
        obj = active_character(context)
        if not self.properties.is_property_set("frame"):
            self.frame = context.scene.frame_current
        if not self.motion and obj is not None:
            motions = motions_of(obj)
            self.motion = motions[0] if motions else ""
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        obj = active_character(context)
        why = _editable(obj)
        if why:
            return _fail(self, why)
        s = obj.deep4d
        why = _check_motion(obj, self.motion)
        if why:
            return _fail(self, f"{obj.name}: {why}")
        if self.frame < s.frame_start:
            return _fail(self, f"{obj.name}: frame {self.frame} is before the character's Start Frame "
                               f"{s.frame_start}")
        if self.frame > sources.MAXFRAME:
            return _fail(self, f"{obj.name}: frame {self.frame} is past Blender's last frame {sources.MAXFRAME}")
        why = float_problem(self.speed, "the speed (m/s; 0: as captured)", 0.0, MAX_SPEED)
        if why:
            return _fail(self, f"{obj.name}: frame {self.frame}: {why}")
        same = next((r for r in s.motion_requests if r.frame == self.frame), None)
        if same is not None:
            return _fail(self, f"{obj.name} already has a request at frame {self.frame} ({same.motion}); remove "
                               "it first")
        if self.speed > 0 and ID_PROPERTY in obj:    # a speed the motion's blend cannot reach: say so now
            from ..deep4d_addon.motiongraph import plan as mg_plan
            try:
                mg_plan.check_requests(sources.read_graph(obj), [(0, self.motion, self.speed)])
            except Deep4DError as e:
                return _fail(self, f"{obj.name}: frame {self.frame}: {self.motion} at {self.speed:g} m/s: "
                                   f"{str(e).split('): ', 1)[-1]}")
        s.motion_requests_index = _insert_sorted(s.motion_requests, self.frame, self.motion, self.speed)
        refresh(context, obj)
        self.report({'INFO'}, f"{obj.name}: frame {self.frame}: {self.motion}" +
                    (f" at {self.speed:g} m/s" if self.speed else ""))
        return {'FINISHED'}


class DEEP4D_OT_remove_motion_request(bpy.types.Operator):
    """Remove a motion request of the active character: the one at Frame, else the one at Index, else the
    selected one"""
    bl_idname = "deep4d.remove_motion_request"
    bl_label = "Remove Motion Request"
    bl_options = {'REGISTER', 'UNDO'}

    frame: bpy.props.IntProperty(name="Frame", description="Scene frame of the request to remove")
    index: bpy.props.IntProperty(name="Index", description="Position of the request in the list", default=-1)

    @classmethod
    def poll(cls, context):
        obj = active_character(context)
        return obj is not None and len(obj.deep4d.motion_requests) > 0

    def execute(self, context):
        obj = active_character(context)
        why = _editable(obj)
        if why:
            return _fail(self, why)
        s = obj.deep4d
        requests = s.motion_requests
        if self.properties.is_property_set("frame"):
            i = next((k for k, r in enumerate(requests) if r.frame == self.frame), None)
            if i is None:
                have = ", ".join(str(r.frame) for r in requests) or "none"
                return _fail(self, f"{obj.name} has no motion request at frame {self.frame} (requests at: {have})")
        else:
            i = self.index if self.properties.is_property_set("index") else s.motion_requests_index
            if not 0 <= i < len(requests):
                return _fail(self, f"{obj.name}: no motion request {i} (it has {len(requests)})")
        gone = f"frame {requests[i].frame}: {requests[i].motion}"
        requests.remove(i)
        s.motion_requests_index = min(s.motion_requests_index, max(len(requests) - 1, 0))
        refresh(context, obj)
        self.report({'INFO'}, f"{obj.name}: removed {gone}")
        return {'FINISHED'}


class DEEP4D_OT_clear_motion_requests(OnCharacter, bpy.types.Operator):
    """Remove every motion request of the active character (the performance plays its sequence)"""
    bl_idname = "deep4d.clear_motion_requests"
    bl_label = "Clear Motion Requests"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        obj = active_character(context)
        why = _editable(obj)
        if why:
            return _fail(self, why)
        n = len(obj.deep4d.motion_requests)
        obj.deep4d.motion_requests.clear()
        obj.deep4d.motion_requests_index = 0
        refresh(context, obj)
        self.report({'INFO'}, f"{obj.name}: {n} motion request(s) removed")
        return {'FINISHED'}


class DEEP4D_OT_list_motion_requests(OnCharacter, bpy.types.Operator):
    """Print the active character's motion requests, one a line ("frame F: motion"), and report them"""
    bl_idname = "deep4d.list_motion_requests"
    bl_label = "List Motion Requests"

    def execute(self, context):
        obj = active_character(context)
        if obj is None:
            return _fail(self, "Select a Deep4D character")
        lines = _describe_requests(obj)
        for line in lines:
            print(line)
        self.report({'INFO'}, f"{obj.name}: {len(lines)} motion request(s): {'; '.join(lines)}" if lines
                    else f"{obj.name}: no motion requests")
        return {'FINISHED'}


# -- live control ---------------------------------------------------------------------------------------------
class DEEP4D_OT_request_motion_now(OnCharacter, bpy.types.Operator):
    """Send the active character to a motion now: a request at the next scene frame (kept in the list, so the
    live performance plays the same way again and renders as it was played)"""
    bl_idname = "deep4d.request_motion_now"
    bl_label = "Request Motion Now"
    bl_options = {'REGISTER', 'UNDO'}

    motion: bpy.props.StringProperty(name="Motion", description="A motion of the graph")
    slot: bpy.props.IntProperty(name="Slot", description="Else the graph's motion at this place (1: its first)",
                                default=0, min=0)

    def execute(self, context):
        obj = active_character(context)
        why = _editable(obj)
        if why:
            return _fail(self, why)
        s = obj.deep4d
        if ID_PROPERTY not in obj:
            return _fail(self, f"{obj.name} has no motion graph yet: build it first (Build Motion Graph, in "
                               "the Character panel)")
        motion = self.motion
        if not motion and self.slot:
            motions = sources.graph_motions(obj)
            if self.slot > len(motions):
                return _fail(self, f"{obj.name}: the motion graph has {len(motions)} motion(s), no motion "
                                   f"{self.slot}")
            motion = motions[self.slot - 1]
        why = _check_motion(obj, motion)
        if why:
            return _fail(self, f"{obj.name}: {why}")
        frame = max(context.scene.frame_current + 1, s.frame_start)
        same = next((k for k, r in enumerate(s.motion_requests) if r.frame == frame), None)
        if same is not None:                # pressed twice within a frame: the last one counts
            s.motion_requests[same].motion = motion
            s.motion_requests_index = same
        else:
            s.motion_requests_index = _insert_sorted(s.motion_requests, frame, motion)
        if s.playback != 'GRAPH':
            s.playback = 'GRAPH'
        refresh(context, obj)
        self.report({'INFO'}, f"{obj.name}: frame {frame}: {motion}")
        return {'FINISHED'}


classes = (DEEP4D_OT_build_motion_graph, DEEP4D_OT_add_motion_request, DEEP4D_OT_remove_motion_request,
           DEEP4D_OT_clear_motion_requests, DEEP4D_OT_list_motion_requests, DEEP4D_OT_request_motion_now)

# -- hotkeys ----------------------------------------------------------------------------------------------
_KEYS = ('ONE', 'TWO', 'THREE', 'FOUR', 'FIVE', 'SIX', 'SEVEN', 'EIGHT', 'NINE')
_keymap_items: list = []


def register_keymap() -> None:
    """Ctrl+Alt+1..9 in the 3D View request the graph's 1st..9th motion (none without an add-on key
    configuration, as in background mode)."""
    wm = bpy.context.window_manager
    kc = wm.keyconfigs.addon if wm is not None else None
    if kc is None:
        return
    km = kc.keymaps.new(name="3D View", space_type='VIEW_3D')
    for slot, key in enumerate(_KEYS, start=1):
        kmi = km.keymap_items.new(DEEP4D_OT_request_motion_now.bl_idname, type=key, value='PRESS', ctrl=True,
                                  alt=True)
        kmi.properties.slot = slot
        _keymap_items.append((km, kmi))


def unregister_keymap() -> None:
    while _keymap_items:
        km, kmi = _keymap_items.pop()
        try:
            km.keymap_items.remove(kmi)
        except (ReferenceError, RuntimeError):      # Blender is quitting: the key configuration is gone
            pass
