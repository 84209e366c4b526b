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
saved with the .blend.  Opened captures and model decoders are kept while their paths stay the same.
"""
from __future__ import annotations

import os

import bpy
import numpy as np

from .character import LATENT_DIM, LATENTS, ROOT_POSITION, ROOT_ROTATION, check_schema, resolve_path
from .deep4d_addon import playback
from .deep4d_addon.capture import Capture
from .deep4d_addon.errors import Deep4DError


def read_id_table(obj, key: str):
    """An ID property holding {sequence: array} as a dict of numpy arrays; None where it is missing, and the
    value as it is where it is not a group (the engine names what is wrong)."""
    if key not in obj:
        return None
    group = obj[key]
    if not hasattr(group, "keys"):
        return group
    table = {}
    for name in group.keys():
        value = group[name]
        try:
            table[name] = np.array(value, dtype=np.float32)
        except (TypeError, ValueError):
            table[name] = value
    return table


def read_baked(obj) -> dict:
    """{sequence: (mu (T, D), root_position (T, 3), root_rotation (T, 4))} from the character's properties."""
    return playback.baked_tracks(read_id_table(obj, LATENTS), read_id_table(obj, ROOT_POSITION),
                                 read_id_table(obj, ROOT_ROTATION), obj.get(LATENT_DIM),
                                 frames={q.name: q.frames for q in obj.deep4d.sequences})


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
            signature = (s.playback, s.sequence, s.capture_dir, s.model_dir, s.bake_version, bpy.data.filepath)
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
            decoders = self.open_model(resolve_path(s.model_dir))
            textures = None
            if decoders.appearance is None:
                try:            # a shape-only model shows the captured textures when the capture is here
                    cap = self.open_capture(resolve_path(s.capture_dir))
                except Deep4DError:
                    cap = None
                if cap is not None and cap.has_textures:
                    textures = playback.CapturedTextures(cap, seq.name)
            return playback.decoded_sequence(self.baked_latents(obj), seq.name, decoders, timing=timing,
                                             textures=textures)
        cap = self.open_capture(resolve_path(s.capture_dir))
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
        if self.capture is None or self.capture_path != path:
            if not os.path.isfile(os.path.join(path, "capture.json")):
                raise Deep4DError(f"capture folder not found: {path or '(none)'}")
            self.capture = Capture.open(path)
            self.capture_path = path
        return self.capture

    def open_model(self, path: str) -> playback.ModelDecoders:
        if self.decoders is None or self.model_path != path:
            if not os.path.isfile(os.path.join(path, "model.json")):
                raise Deep4DError(f"model folder not found: {path or '(none)'}")
            self.decoders = playback.ModelDecoders.open(path)
            self.model_path = path
        return self.decoders

    def baked_latents(self, obj) -> dict:
        key = (obj.session_uid, obj.deep4d.bake_version)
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
