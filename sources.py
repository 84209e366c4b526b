"""Blender glue: the frame source a character plays, made from its settings and baked ID properties.

The frame handler asks :meth:`ObjectSources.current` for the character's :class:`~.deep4d_addon.playback.
FrameSource` and copies what it answers into Blender data; this module only reads the object's settings and
properties into plain values and hands them to the engine (:mod:`.deep4d_addon.playback`), which checks
them and builds the source.  Per playback setting:

  * ``MODEL`` (*Decoded Sequence*): a LatentTrack of the sequence's baked latents, decoded by the attached
    model (textures from its appearance part, else the capture's PNGs when the capture is here);
  * ``CAPTURE`` (*Captured Frames*): a CapturedSequence of the capture's meshes and PNGs.

A script can play any other source (a motion-graph performance or a mocap drive built as a LatentTrack of
its own arrays) with :func:`attach`; it plays through the same handler until :func:`detach`.  It is not
saved with the .blend.  Opened captures and model decoders are kept while their paths stay the same (and,
for a capture, while its capture.json is the same file: one that went away, came back or was replaced by a
copy is opened afresh).  A shape-only model whose capture is not here plays its shapes without textures, and
the status says so.
"""
from __future__ import annotations

import os

import bpy
import numpy as np

from .character import LATENT_DIM, LATENTS, ROOT_POSITION, ROOT_ROTATION, check_schema, resolve_path
from .deep4d_addon import playback
from .deep4d_addon.capture import CAPTURE_JSON, Capture
from .deep4d_addon.errors import Deep4DError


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
    size), asked on every frame: deleting or replacing one without a new ``bake_version`` still reloads the
    bake.  (Values changed in place, same lengths, are seen once ``bake_version`` changes.)"""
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
    return playback.baked_tracks(read_id_table(obj, LATENTS), read_id_table(obj, ROOT_POSITION),
                                 read_id_table(obj, ROOT_ROTATION), obj.get(LATENT_DIM),
                                 frames={q.name: q.frames for q in obj.deep4d.sequences})


def capture_stamp(path: str):
    """Which capture.json is at ``path`` now (device, inode, modification time), None where there is none:
    part of the source's signature, so a capture that goes away, comes back or is replaced by a copy is
    opened afresh before the next frame (files opened earlier still read the deleted ones)."""
    try:
        st = os.stat(os.path.join(path, CAPTURE_JSON)) if path else None
    except OSError:
        return None
    return None if st is None else (st.st_dev, st.st_ino, st.st_mtime_ns)


class ObjectSources:
    """One character's frame source, rebuilt when its playback settings change."""

    def __init__(self):
        self.capture = self.capture_path = None
        self.decoders = self.model_path = None
        self.baked = self.baked_key = None
        self.source = None
        self.signature = None
        self.attached = None

    # -- what plays ----------------------------------------------------------------------------------
    def current(self, obj) -> playback.FrameSource:
        """The source the character plays now, its timing following the character's Start Frame."""
        s = obj.deep4d
        source = self.attached
        if source is None:
            signature = (s.playback, s.sequence, s.capture_dir, s.model_dir, s.bake_version, bake_layout(obj),
                         capture_stamp(resolve_path(s.capture_dir, obj)), bpy.data.filepath)
            if self.source is None or signature != self.signature:
                self.drop_source()
                self.source = self.build(obj)
                self.signature = signature
            source = self.source
        if source.timing.start != s.frame_start:
            source.timing = playback.Timing(s.frame_start, source.timing.mode)
        return source

    def build(self, obj) -> playback.FrameSource:
        s = obj.deep4d
        check_schema(obj)
        seq = s.sequences.get(s.sequence)
        if seq is None:
            raise Deep4DError(f"sequence {s.sequence!r} is not one of this character's")
        timing = playback.Timing(s.frame_start)
        if s.playback == 'MODEL':
            decoders = self.open_model(resolve_path(s.model_dir, obj))
            textures, note = None, ""
            if decoders.appearance is None and s.capture_dir:
                try:            # a shape-only model shows the captured textures when the capture is here
                    cap = self.open_capture(resolve_path(s.capture_dir, obj))
                except Deep4DError as e:
                    cap, note = None, f"{e}; the model's shapes play without the capture's textures"
                if cap is not None and cap.has_textures:
                    textures = playback.CapturedTextures(cap, seq.name)
            track = playback.decoded_sequence(self.baked_latents(obj), seq.name, decoders, timing=timing,
                                              textures=textures)
            track.note = note
            return track
        cap = self.open_capture(resolve_path(s.capture_dir, obj))
        return playback.CapturedSequence(cap, seq.name, timing=timing)

    def attach(self, source: playback.FrameSource) -> None:
        if self.attached is not None and self.attached is not source:
            self.attached.close()
        self.attached = source

    def detach(self) -> None:
        if self.attached is not None:
            self.attached.close()
        self.attached = None

    # -- what is opened once -------------------------------------------------------------------------
    def open_capture(self, path: str) -> Capture:
        """The capture at ``path``, opened once; asked again on every build, so one that went away is
        dropped (its files are opened afresh when it is back) and named: ``capture folder not found``."""
        try:
            playback.check_capture_folder(path)
        except Deep4DError:
            self.capture = self.capture_path = None
            raise
        if self.capture is None or self.capture_path != path:
            self.capture = None
            self.capture = Capture.open(path)
            self.capture_path = path
        return self.capture

    def open_model(self, path: str) -> playback.ModelDecoders:
        if not path or not os.path.isfile(os.path.join(path, "model.json")):
            self.decoders = self.model_path = None
            raise Deep4DError(f"model folder not found: {path or '(none)'}")
        if self.decoders is None or self.model_path != path:
            self.decoders = None
            self.decoders = playback.ModelDecoders.open(path)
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
        self.source = self.signature = None

    def after_error(self) -> None:
        """After a frame failed: build the source again on the next frame (an attached one stays), so what
        was fixed in the meantime (a capture folder put back, a property repaired) is read afresh."""
        self.drop_source()

    def close(self) -> None:
        """Stop every decode-ahead worker and drop decoded textures (sources and decoders stay)."""
        for source in (self.source, self.attached):
            if source is not None:
                source.close()


def attach(obj, source: playback.FrameSource) -> None:
    """Play ``source`` on the character (while its playback is not Off) instead of what its settings say,
    from its Start Frame, through the same frame handler; until :func:`detach`.  Not saved with the .blend."""
    from . import handlers
    if source.num_vertices != len(obj.data.vertices):
        raise Deep4DError(f"{source.name}: {source.num_vertices:,} vertices per frame, {obj.name} has "
                          f"{len(obj.data.vertices):,}")
    handlers.player_for(obj).sources.attach(source)
    handlers.refresh_object(bpy.context.scene, obj)


def detach(obj) -> None:
    """Back to what the character's settings say it plays."""
    from . import handlers
    handlers.player_for(obj).sources.detach()
    handlers.refresh_object(bpy.context.scene, obj)
