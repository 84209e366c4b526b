"""Blender glue: the frame source a character plays, made from its settings and baked ID properties.

The frame handler asks :meth:`ObjectSources.current` for the character's :class:`~.deep4d_addon.playback.frames.
FrameSource` and copies what it answers into Blender data; this module only reads the object's settings and
properties into plain values and hands them to the engine (:mod:`.deep4d_addon.playback.frames`), which checks
them and builds the source.  Per playback setting:

  * ``MODEL`` (*Decoded Sequence*): a LatentTrack of the sequence's baked latents, decoded by the attached
    model (textures from its appearance part, else the capture's PNGs when the capture is here);
  * ``CAPTURE`` (*Captured Frames*): a CapturedSequence of the capture's meshes and PNGs;
  * ``GRAPH`` (*Motion Graph*): a LatentTrack of the performance the engine plans (:func:`.deep4d_addon.
    motiongraph.plan.performance`) through the character's stored graph (the ID property ``deep4d_graph``)
    from its sequence to each of its motion requests (scene frame, motion), decoded by the attached model.
    It lasts to the scene's end frame, or :data:`AFTER_LAST_REQUEST_S` past the last request, and holds its
    last frame after that.  Planned again when the requests, the graph, the Start Frame, the scene's range
    or the bake change; a missing graph, one built for another state of the model (its ``model_digest``)
    or a bad request is a Deep4DError (the character's Status), and nothing stored is touched.

  * ``MOCAP`` (*Mocap Drive*): a LatentTrack of the codes baked from an armature's action (``Drive from
    Armature``, :mod:`.operators.drive_ops`: the ID properties ``deep4d_mocap_latents``, ``_root_position``,
    ``_root_rotation``), decoded by the attached model, from the scene frame ``mocap_frame_start`` on (its
    first and last frames held outside), its latent pulled towards ``deep4d_mocap_nearest`` by *Stay Near
    Captured* (``mocap_learnt_space``).  Read again when ``mocap_version`` or the bake's layout changes; the
    armature itself is not evaluated, so a farm renders the bake alone, and a bake whose
    ``mocap_model_digest`` is not the model's is refused.  With ``mocap_live``: a :class:`.mocap.LiveMocap`
    that evaluates the armature at each frame (``handlers.on_frame_change_post``).

A script can play any other source (a motion-graph performance or a mocap drive built as a LatentTrack of
its own arrays) with :func:`attach`; it plays through the same handler until :func:`detach`.  It is not
saved with the .blend.  A script that replaces a character's baked ID properties without a new version
number calls :func:`changed` (else it is seen within a second: :class:`ObjectSources`).  Opened captures
and model decoders are kept while their paths stay the same (and, for a capture, while its capture.json is
the same file: one that went away, came back or was replaced by a copy is opened afresh).  A shape-only
model whose capture is not here plays its shapes without textures, and the status says so.
"""
from __future__ import annotations

import os

import bpy
import numpy as np

from . import playstate
from .character import LATENT_DIM, LATENTS, ROOT_POSITION, ROOT_ROTATION, check_schema, resolve_path
from .deep4d_addon.playback import frames as playback
from .deep4d_addon.playback.baked import baked_numbers, baked_tracks, describe_value
from .deep4d_addon.playback.decoders import CapturedTextures, ModelDecoders, check_capture_folder
from .deep4d_addon.io.capture import Capture
from .deep4d_addon.io.capture_format import CAPTURE_JSON
from .deep4d_addon.core.errors import Deep4DError
from .deep4d_addon.motiongraph import ID_PROPERTY as GRAPH

AFTER_LAST_REQUEST_S = 5.0      # a performance lasts at least this long after its last request
MAXFRAME = 1048574             # Blender's last scene frame (and -MAXFRAME its first)
MAX_SPEED = 100.0               # m/s: a request's speed above this is no motion (Blender stores inf as 3.4e38)

# The mocap drive's bake (operators/drive_ops.py writes it): flat float32 arrays, T frames each.
MOCAP_LATENTS, MOCAP_ROOT_POSITION, MOCAP_ROOT_ROTATION, MOCAP_DISTANCE, MOCAP_NEAREST = (
    "deep4d_mocap_latents", "deep4d_mocap_root_position", "deep4d_mocap_root_rotation", "deep4d_mocap_distance",
    "deep4d_mocap_nearest")
# Each baked frame's surface stretch p99.9 (T,) and the training frames' own [median, max] beside it.
MOCAP_STRETCH, MOCAP_STRETCH_CAPTURED = "deep4d_mocap_stretch", "deep4d_mocap_stretch_captured"
MOCAP_AGAIN = "; drive it again (Drive from Armature, in the Character panel)"


def read_id_table(obj, key: str):
    """An ID property holding {sequence: array} as {sequence: numpy array}; None where it is missing.  What
    is not a group, and a value that is no array, is passed on as it is: the engine describes what is wrong
    (text, a number, a table) in a message that names the property and the sequence."""
    if key not in obj:
        return None
    group = obj[key]
    if not hasattr(group, "keys"):
        return group
    table = {}
    for name in group.keys():
        value = group[name]
        if hasattr(value, "keys") or isinstance(value, (str, bytes, int, float)):
            table[name] = value
            continue
        try:
            table[name] = np.asarray(value)
        except (TypeError, ValueError):
            table[name] = value
    return table


def bake_layout(obj) -> tuple:
    """A cheap fingerprint of the baked properties (which there are, their sequences and lengths, the latent
    size), asked whenever the source is looked at (:class:`ObjectSources`): deleting or replacing one without a
    new ``bake_version`` still reloads the bake.  (Values changed in place, same lengths, are seen once
    ``bake_version`` changes.)"""
    out = []
    for key in (LATENTS, ROOT_POSITION, ROOT_ROTATION):
        value = obj.get(key)
        if value is None or not hasattr(value, "keys"):
            out.append(type(value).__name__)
            continue
        rows = []
        for name in value.keys():
            item = value[name]
            try:
                rows.append((name, len(item)))
            except TypeError:
                rows.append((name, type(item).__name__))
        out.append(tuple(rows))
    dim = obj.get(LATENT_DIM)
    out.append(dim if isinstance(dim, (int, float, str)) else type(dim).__name__)
    return tuple(out)


def read_baked(obj) -> dict:
    """{sequence: (mu (T, D), root_position (T, 3), root_rotation (T, 4))} from the character's properties."""
    return baked_tracks(read_id_table(obj, LATENTS), read_id_table(obj, ROOT_POSITION),
                                 read_id_table(obj, ROOT_ROTATION), obj.get(LATENT_DIM),
                                 frames={q.name: q.frames for q in obj.deep4d.sequences})


# -- the mocap drive ----------------------------------------------------------------------------------
def mocap_layout(obj) -> tuple:
    """A cheap fingerprint of the mocap bake (each property's length or type), asked whenever the source is
    looked at: a bake replaced or deleted by a script without a new ``mocap_version`` is read again."""
    out = []
    for key in (MOCAP_LATENTS, MOCAP_ROOT_POSITION, MOCAP_ROOT_ROTATION, MOCAP_NEAREST):
        value = obj.get(key)
        try:
            out.append(len(value) if not isinstance(value, (str, bytes)) and not hasattr(value, "keys")
                       else type(value).__name__)
        except TypeError:
            out.append(type(value).__name__)
    return tuple(out)


def read_mocap(obj, latent_dim: int) -> tuple:
    """The mocap bake as float32 (codes (T, D), root positions (T, 3), root rotations (T, 4)), checked."""
    if MOCAP_LATENTS not in obj:
        raise Deep4DError(f"{obj.name} has no mocap drive baked ({MOCAP_LATENTS}); drive it from an armature "
                          "(Drive from Armature, in the Character panel)")
    arrays = [baked_numbers(obj.get(key), key, width, None, unit, MOCAP_AGAIN) for key, width, unit in (
        (MOCAP_LATENTS, latent_dim, " (the model's code size)"), (MOCAP_ROOT_POSITION, 3, ""),
        (MOCAP_ROOT_ROTATION, 4, ""))]
    if len({len(a) for a in arrays}) != 1:
        raise Deep4DError(f"the mocap bake's arrays differ in frames ({', '.join(str(len(a)) for a in arrays)} in "
                          f"{MOCAP_LATENTS}, {MOCAP_ROOT_POSITION}, {MOCAP_ROOT_ROTATION}){MOCAP_AGAIN}")
    return tuple(arrays)


def mocap_distance(obj):
    """The baked distances from the captured poses (T,) in metres, None where there are none."""
    return baked_series(obj, MOCAP_DISTANCE)


def baked_series(obj, key: str):
    """A baked per-frame float array (T,) of the character (e.g. ``deep4d_mocap_distance``,
    ``deep4d_mocap_stretch``), None where it is missing, not numbers or not finite."""
    value = obj.get(key)
    if value is None or isinstance(value, (str, bytes, int, float)) or hasattr(value, "keys"):
        return None
    try:
        d = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return d if d.size and np.isfinite(d).all() else None


# -- the motion graph ---------------------------------------------------------------------------------
def motion_requests(obj) -> tuple:
    """The character's motion requests as ((scene frame, motion, speed or 0), ...), sorted by frame: part of
    the performance's signature, asked whenever the source is looked at."""
    return tuple(sorted((int(r.frame), str(r.motion), round(float(r.speed), 6))
                        for r in obj.deep4d.motion_requests))


def graph_layout(obj) -> tuple | None:
    """A cheap fingerprint of the stored graph (its model digest, transition count and build time), asked
    whenever the source is looked at: a graph replaced or deleted by a script, without a new
    ``graph_version``, is read again."""
    g = obj.get(GRAPH)
    if g is None:
        return None
    if not hasattr(g, "keys"):
        return (type(g).__name__,)
    out = []
    for path in (("model", "digest"), ("stats", "build_seconds"), ("stats", "transitions")):
        v = g
        for key in path:
            v = v.get(key) if hasattr(v, "get") else None
        out.append(v if isinstance(v, (str, int, float)) else type(v).__name__)
    try:
        out.append(len(g["transitions"]["cost"]))
    except (KeyError, TypeError):
        out.append(None)
    return tuple(out)


def stored_graph_dict(obj) -> dict:
    """The stored graph as a plain dict, or a Deep4DError saying how to get one."""
    g = obj.get(GRAPH)
    if g is None:
        raise Deep4DError(f"{obj.name} has no motion graph ({GRAPH}); build it (Build Motion Graph, in the "
                          "Character panel)")
    if not hasattr(g, "to_dict"):
        raise Deep4DError(f"{GRAPH} is {describe_value(g)}, expected the motion graph's properties; "
                          "build it again")
    return g.to_dict()


def read_graph(obj):
    """The character's stored motion graph (:class:`MotionGraph`), checked by the engine."""
    from .deep4d_addon.motiongraph import graph as mg_graph
    return mg_graph.MotionGraph.from_dict(stored_graph_dict(obj), where=GRAPH)


def graph_motions(obj) -> list[str]:
    """The stored graph's motions (its sequence names) without parsing all of it; [] without a graph."""
    try:
        return [str(q["name"]) for q in obj[GRAPH]["sequences"]]
    except (KeyError, TypeError, ValueError):
        return []


_digests: dict = {}          # model folder -> (stamp of its model.json, digest of its playback files)


def model_digest(path: str) -> str:
    """:func:`motiongraph.graph.model_digest` of a model folder, hashed again only when its model.json is
    another file (a model folder is replaced whole when it is trained again) or was changed."""
    from .deep4d_addon.motiongraph import graph as mg_graph
    try:
        st = os.stat(os.path.join(path, "model.json"))
    except OSError:
        raise Deep4DError(f"model folder not found: {path or '(none)'}") from None
    stamp = (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)
    hit = _digests.get(path)
    if hit is not None and hit[0] == stamp:
        return hit[1]
    digest = mg_graph.model_digest(path)
    _digests[path] = (stamp, digest)
    return digest


def stored_graph_digest(obj):
    """The model digest the stored graph was built for (None without a graph)."""
    try:
        return str(obj[GRAPH]["model"]["digest"])
    except (KeyError, TypeError):
        return None


def capture_stamp(path: str):
    """Which capture.json is at ``path`` now (device, inode, modification time), None where there is none:
    part of the source's signature, so a capture that goes away, comes back or is replaced by a copy is
    opened afresh (files opened earlier still read the deleted ones) once it is looked at again: within
    :data:`~.deep4d_addon.playback.frames.CHECK_EVERY` seconds, or at once after a read failed."""
    try:
        st = os.stat(os.path.join(path, CAPTURE_JSON)) if path else None
    except OSError:
        return None
    return None if st is None else (st.st_dev, st.st_ino, st.st_mtime_ns)


class ObjectSources:
    """One character's frame source, rebuilt when its playback settings change.

    What it plays is looked at again (its settings' signature, the capture's stamp, the bake's layout) only
    when the handler was told of a change (:mod:`.playstate`: a property's update, an operator, a load or
    undo) or at most once every :data:`~.deep4d_addon.playback.frames.CHECK_EVERY` seconds (files on disk and ID
    properties replaced by a script tell nothing); other frames ask :meth:`current` for the source it has."""

    def __init__(self):
        self.capture = self.capture_path = None
        self.decoders = self.model_path = None
        self.baked = self.baked_key = None
        self.graph_cache = None
        self.source = None
        self.signature = None
        self.uid = None                 # the character's session_uid (its attached source is kept by it)
        self.told = None                # playstate.stamp of the character when its source was looked at
        self.looked = None              # playback.clock() then

    @property
    def attached(self):
        """The source a script attached (:func:`attach`), None when the settings say what plays."""
        return _attached.get(self.uid) if self.uid is not None else None

    # -- what plays ----------------------------------------------------------------------------------
    def current(self, obj) -> playback.FrameSource:
        """The source the character plays now, its timing following the character's Start Frame."""
        uid = obj.session_uid
        told, now = playstate.stamp(obj), playback.clock()
        looked = self.looked
        if (uid == self.uid and told == self.told and looked is not None
                and 0.0 <= now - looked < playback.CHECK_EVERY):
            source = _attached.get(uid) or self.source
            if source is not None:
                return source           # nothing told, and checked less than a second ago
        self.uid = uid
        source = self.look(obj)
        self.told, self.looked = told, now
        return source

    def look(self, obj) -> playback.FrameSource:
        """:meth:`current` in full: the settings' signature, the source built again where it changed."""
        s = obj.deep4d
        source = self.attached
        if source is None:
            signature = (s.playback, s.sequence, s.capture_dir, s.model_dir, s.bake_version, bake_layout(obj),
                         capture_stamp(resolve_path(s.capture_dir, obj)), bpy.data.filepath)
            if s.playback == 'GRAPH':
                scene = bpy.context.scene
                signature += (s.graph_version, graph_layout(obj), motion_requests(obj), s.frame_start,
                              scene.frame_end if scene is not None else None)
            elif s.playback == 'MOCAP':
                signature += (s.mocap_version, s.mocap_live, s.mocap_armature, s.mocap_preset, s.mocap_in_place,
                              tuple(s.mocap_origin), None if s.mocap_live else s.mocap_learnt_space,
                              mocap_layout(obj))
                if s.mocap_live:                    # a live drive reads the armature at the scene's rate
                    scene = bpy.context.scene
                    signature += ((scene.render.fps, scene.render.fps_base) if scene is not None else None,)
            if self.source is None or signature != self.signature:
                self.drop_source()
                self.source = self.build(obj)
                self.signature = signature
            source = self.source
            if getattr(source, "strength", None) not in (None, s.mocap_learnt_space):   # a live drive
                source.strength = s.mocap_learnt_space
                source.frame = None                 # the same frame, pulled otherwise: evaluated again
        start = s.mocap_frame_start if s.playback == 'MOCAP' and source is self.source else s.frame_start
        if source.timing.start != start:
            source.timing = playback.Timing(start, source.timing.mode)
        return source

    def build(self, obj) -> playback.FrameSource:
        s = obj.deep4d
        check_schema(obj)
        if s.playback == 'MOCAP':
            return self.build_mocap(obj, playback.Timing(s.mocap_frame_start))
        seq = s.sequences.get(s.sequence)
        if seq is None:
            raise Deep4DError(f"sequence {s.sequence!r} is not one of this character's")
        timing = playback.Timing(s.frame_start)
        if s.playback == 'GRAPH':
            return self.build_performance(obj, timing)
        if s.playback == 'MODEL':
            decoders = self.open_model(resolve_path(s.model_dir, obj))
            textures, note = None, ""
            if decoders.appearance is None and s.capture_dir:
                try:            # a shape-only model shows the captured textures when the capture is here
                    cap = self.open_capture(resolve_path(s.capture_dir, obj))
                except Deep4DError as e:
                    cap, note = None, f"{e}; the model's shapes play without the capture's textures"
                if cap is not None and cap.has_textures:
                    textures = CapturedTextures(cap, seq.name)
            track = playback.decoded_sequence(self.baked_latents(obj), seq.name, decoders, timing=timing,
                                              textures=textures)
            track.note = note
            return track
        cap = self.open_capture(resolve_path(s.capture_dir, obj))
        return playback.CapturedSequence(cap, seq.name, timing=timing)

    def build_performance(self, obj, timing: playback.Timing) -> playback.LatentTrack:
        """The performance planned through the stored graph from the character's sequence to its requests."""
        from .deep4d_addon.motiongraph import plan as mg_plan
        s = obj.deep4d
        model_path = resolve_path(s.model_dir, obj)
        decoders = self.open_model(model_path)
        graph = self.graph(obj)
        if graph.model_digest != model_digest(model_path):
            raise Deep4DError("the motion graph is out of date: the model changed since it was built; build it "
                              "again (Build Motion Graph, in the Character panel)")
        names = list(graph.sequence_names)
        if s.sequence not in names:
            raise Deep4DError(f"sequence {s.sequence!r} is not in the motion graph (it has {', '.join(names)}); "
                              "build it again")
        requests = []
        for frame, motion, speed in motion_requests(obj):
            where = f"motion request at frame {frame} ({motion or 'no motion'})"
            if motion not in names:
                raise Deep4DError(f"{where}: not a motion of the graph (it has {', '.join(names)})")
            if frame < s.frame_start:
                raise Deep4DError(f"{where} is before the character's Start Frame {s.frame_start}")
            if frame > MAXFRAME:
                raise Deep4DError(f"{where} is past Blender's last frame {MAXFRAME}; remove it")
            if requests and requests[-1].frame == frame - s.frame_start:
                raise Deep4DError(f"two motion requests at frame {frame}; remove one")
            if not (np.isfinite(speed) and 0 <= speed <= MAX_SPEED):
                raise Deep4DError(f"{where}: the speed must be a finite number from 0 to {MAX_SPEED:g} (m/s; 0: "
                                  f"as captured), got {speed!r}")
            requests.append(mg_plan.Request(frame - s.frame_start, motion, speed or None))
        scene = bpy.context.scene
        frames = scene.frame_end - s.frame_start + 1 if scene is not None else 1
        if requests:        # a frame of the performance a scene frame: the graph's own rate says how many
            frames = max(frames, requests[-1].frame + int(np.ceil(AFTER_LAST_REQUEST_S * graph.fps)))
        frames = mg_plan.check_frames(max(frames, 1), "the motion graph performance")
        requests = mg_plan.check_requests(graph, requests, frames, shown_offset=s.frame_start)
        perf = mg_plan.performance(graph, self.baked_latents(obj), requests, frames, start_motion=s.sequence)
        track = playback.LatentTrack(perf.codes, perf.root_position, perf.root_rotation, decoders,
                                     name="motion graph performance", timing=timing)
        track.segments = perf.segments
        notes = list(perf.warnings)     # e.g. a request that came before the last one was reached
        if decoders.appearance is None:
            notes.append("the model has no appearance part: the performance plays without textures")
        track.note = "; ".join(notes)
        return track

    def build_mocap(self, obj, timing: playback.Timing) -> playback.FrameSource:
        """The mocap drive: the armature evaluated each frame (Live), else the codes baked from its action,
        pulled towards the captured latents by Stay Near Captured; played through the attached model."""
        s = obj.deep4d
        model_path = resolve_path(s.model_dir, obj)
        decoders = self.open_model(model_path)
        note = "" if decoders.appearance is not None else \
            "the model has no appearance part: the mocap drive plays without textures"
        strength = float(s.mocap_learnt_space)
        if not (np.isfinite(strength) and 0.0 <= strength <= 1.0):
            raise Deep4DError(f"Stay Near Captured must be a finite number from 0 to 1, got {strength!r}")
        if s.mocap_live:
            from . import mocap
            track = mocap.LiveMocap(obj, decoders, decoders.model, s.mocap_armature,
                                    mocap.resolve_preset(obj, s.mocap_preset or 'AUTO'),
                                    in_place_xy=tuple(s.mocap_origin) if s.mocap_in_place else None,
                                    strength=s.mocap_learnt_space)
            track.note = note
            return track
        codes, pos, rot = read_mocap(obj, decoders.latent_dim)
        if s.mocap_model_digest and s.mocap_model_digest != model_digest(model_path):
            raise Deep4DError("the mocap bake was encoded with another model (the model changed since); drive "
                              "it again (Drive from Armature, in the Character panel)")
        if s.mocap_learnt_space > 0.0 and MOCAP_NEAREST in obj:
            from .deep4d_addon.mocap.drive import pull
            nearest = baked_numbers(obj.get(MOCAP_NEAREST), MOCAP_NEAREST, decoders.model.latent_dim,
                                             len(codes), " (the model's latent size)", MOCAP_AGAIN)
            codes = pull(codes, nearest, s.mocap_learnt_space)
        name = f"mocap drive ({s.mocap_armature or 'armature'})"
        track = playback.LatentTrack(codes, pos, rot, decoders, name=name, timing=timing)
        track.note = note
        return track

    def graph(self, obj):
        """The stored motion graph, parsed once while its ``graph_version`` and layout stay the same."""
        key = (obj.session_uid, obj.deep4d.graph_version, graph_layout(obj))
        if self.graph_cache is None or self.graph_cache[0] != key:
            self.graph_cache = None
            self.graph_cache = (key, read_graph(obj))
        return self.graph_cache[1]

    # -- what is opened once -------------------------------------------------------------------------
    def open_capture(self, path: str) -> Capture:
        """The capture at ``path``, opened once; asked again on every build, so one that went away is
        dropped (its files are opened afresh when it is back) and named: ``capture folder not found``."""
        try:
            check_capture_folder(path)
        except Deep4DError:
            self.capture = self.capture_path = None
            raise
        if self.capture is None or self.capture_path != path:
            self.capture = None
            self.capture = Capture.open(path)
            self.capture_path = path
        return self.capture

    def open_model(self, path: str) -> ModelDecoders:
        if not path or not os.path.isfile(os.path.join(path, "model.json")):
            self.decoders = self.model_path = None
            raise Deep4DError(f"model folder not found: {path or '(none)'}")
        if self.decoders is None or self.model_path != path:
            self.decoders = None
            self.decoders = ModelDecoders.open(path)
            self.model_path = path
        return self.decoders

    def baked_latents(self, obj) -> dict:
        key = (obj.session_uid, obj.deep4d.bake_version, bake_layout(obj))
        if self.baked is None or self.baked_key != key:
            self.baked = None
            self.baked = read_baked(obj)
            self.baked_key = key
        return self.baked

    # -- closing -------------------------------------------------------------------------------------
    def drop_source(self) -> None:
        if self.source is not None:
            self.source.close()
        self.source = self.signature = self.looked = None

    def after_error(self) -> None:
        """After a frame failed: build the source again on the next frame (an attached one stays), so what
        was fixed in the meantime (a capture folder put back, a property repaired) is read afresh."""
        self.drop_source()

    def close(self) -> None:
        """Stop every decode-ahead worker and drop decoded textures (sources and decoders stay)."""
        for source in (self.source, self.attached):
            if source is not None:
                source.close()


_attached: dict = {}        # session_uid -> the source a script attached to that character


def attach(obj, source: playback.FrameSource) -> None:
    """Play ``source`` on the character (while its playback is not Off) instead of what its settings say,
    from its Start Frame, through the same frame handler; until :func:`detach`.  Not saved with the .blend."""
    if source.num_vertices != len(obj.data.vertices):
        raise Deep4DError(f"{source.name}: {source.num_vertices:,} vertices per frame, {obj.name} has "
                          f"{len(obj.data.vertices):,}")
    old = _attached.get(obj.session_uid)
    if old is not None and old is not source:
        old.close()
    _attached[obj.session_uid] = source
    playstate.refresh_object(bpy.context.scene, obj)


def detach(obj) -> None:
    """Back to what the character's settings say it plays."""
    old = _attached.pop(obj.session_uid, None)
    if old is not None:
        old.close()
    playstate.refresh_object(bpy.context.scene, obj)


def detach_all() -> None:
    """Every attached source closed and forgotten (a file opened afresh: they are not saved with a .blend)."""
    for source in _attached.values():
        source.close()
    _attached.clear()


def changed(obj) -> None:
    """Tell the frame handler that a script changed the character's baked ID properties (``deep4d_latents``,
    ``deep4d_graph``, the mocap bake ...) without a new ``bake_version`` / ``graph_version`` /
    ``mocap_version``: its source is looked at again before the next frame (untold, within a second)."""
    playstate.mark_stale(obj)
