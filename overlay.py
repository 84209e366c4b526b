"""Blender glue: the Error Overlay, a character's vertices coloured by decode error against the capture.

With ``Object.deep4d.error_overlay`` on, the frame handler (:mod:`.handlers`) asks :meth:`Overlay.apply`, after
the frame's shape is written, for the colours of the frame: the distance of each decoded vertex from the
captured one of the same frame (:class:`~.deep4d_addon.playback.overlay.ErrorOverlay`, blue at 0 to red at
``error_overlay_mm`` and beyond) goes into the POINT colour attribute :data:`ATTRIBUTE` (float colour, the
mesh's active and render colour attribute).  Only *Decoded Sequence* frames inside the sequence have a
captured counterpart; everywhere else (another playback, a frame before or past the sequence, a track a
script attached, a capture folder that is not there) every vertex is neutral and :attr:`Overlay.reason`
says why in one line, for the panel (nothing is printed, nothing raised).  The captured frame is read from
the character's opened capture, one frame a time into a reused buffer
(:class:`~.deep4d_addon.playback.frames.CapturedSequence`), and only when the frame shown changed.

Turning it on (:func:`turn_on`, the property's update) makes the attribute, mixes it over the base colour of
the character's materials (a *Color Attribute* node whose alpha is the mix factor: neutral vertices show
the texture) for Material Preview and renders, and sets every 3D view's Solid colour to *Attribute*;
turning it off (:func:`turn_off`) removes all of it and puts back what was there (the Solid colour once no
character has the overlay on).  What is remembered to put back is plain Python, never an ID property.
"""
from __future__ import annotations

import time

import bpy
import numpy as np

from .character import resolve_path
from .deep4d_addon.core.errors import Deep4DError
from .deep4d_addon.playback import overlay as engine
from .deep4d_addon.playback.frames import CapturedSequence

ATTRIBUTE = "deep4d_error"
MIX_NODE, ATTRIBUTE_NODE = "Deep4D Error Mix", "Deep4D Error"
SOLID_ATTRIBUTE = 'VERTEX'          # View3DShading.color_type shown as "Attribute"

NO_COUNTERPART = {
    'CAPTURE': "Captured Frames play the capture itself: nothing decoded to compare",
    'GRAPH': "a motion graph performance has no captured frames to compare with",
    'MOCAP': "a mocap drive has no captured frames to compare with",
}

_saved_shading: dict = {}          # View3D space pointer -> its Solid colour type before the overlay
_saved_colours: dict = {}          # mesh session_uid -> (active, render) colour attribute names before


class Overlay:
    """One character's error overlay state, kept by its :class:`.handlers.Player`."""

    def __init__(self):
        self.buffers = None             # ErrorOverlay of the mesh's vertex count
        self.captured = None            # CapturedSequence the captured frames are read from
        self.captured_key = None        # (capture folder, sequence) it was made for
        self.frame = None               # float32 (V, 3): the captured frame read last
        self.shown = None               # what was written last: (source, key, inside, scale, mesh pointer)
        self.reason = ""                # why no error colours are shown ("" while they are)

    def forget(self) -> None:
        """Nothing written is trusted: the next frame writes its colours again."""
        self.shown = None

    def apply(self, obj, source, frame, motion, objsources, stats=None) -> None:
        """Write the error colours of the frame shown (``motion.co``: its decoded vertices), or neutral ones
        and the reason where there is no captured counterpart.  Raises only what writing the attribute raises."""
        mesh = obj.data
        scale = obj.deep4d.error_overlay_mm / 1000.0
        inside = 0 <= frame.frame - source.timing.start < source.frames     # held frames are outside
        shown = (source, frame.key, inside, scale, mesh.as_pointer())
        if shown == self.shown and mesh.color_attributes.get(ATTRIBUTE) is not None:
            return
        t0 = time.perf_counter()
        V = len(mesh.vertices)
        if self.buffers is None or self.buffers.num_vertices != V:
            self.buffers = engine.ErrorOverlay(V)
        self.shown = None
        reason, captured = self.counterpart(obj, source, frame, objsources)
        if captured is None:
            colours = self.buffers.neutral()
        else:
            index = frame.key[1]
            colours = self.buffers.compare(motion.co, source.root(index, index, 0.0), captured, scale)
        self.reason = reason
        write_colours(mesh, colours)
        self.shown = shown
        if stats is not None:
            stats.overlay_ms.add((time.perf_counter() - t0) * 1000.0)

    def counterpart(self, obj, source, frame, objsources):
        """(reason, captured vertices (V, 3) of the frame shown) -- reason "" and the vertices where the
        frame has a captured counterpart, else the reason and None."""
        s = obj.deep4d
        if objsources.attached is source:
            return "a track attached by a script has no captured frames to compare with", None
        if s.playback != 'MODEL':
            return NO_COUNTERPART.get(s.playback, "nothing decoded to compare"), None
        start, frames = source.timing.start, source.frames
        if not 0 <= frame.frame - start < frames:
            return (f"frame {frame.frame} is outside the captured sequence (frames {start}-{start + frames - 1})",
                    None)
        try:
            captured = self.captured_sequence(resolve_path(s.capture_dir, obj), s.sequence, objsources)
            captured.check_due()            # the folder still there: looked at once a second
            if captured.num_vertices != source.num_vertices:
                raise Deep4DError(f"the capture has {captured.num_vertices:,} vertices a frame, the model "
                                  f"{source.num_vertices:,}")
            captured.shape(frame.key, self.frame)
        except (Deep4DError, OSError) as e:
            self.captured = self.captured_key = None       # opened afresh once it is back
            return f"no captured frame to compare with: {e}", None
        return "", self.frame

    def captured_sequence(self, path: str, sequence: str, objsources) -> CapturedSequence:
        """The captured sequence, opened once per capture folder and sequence (through the character's
        opened capture, :meth:`.sources.ObjectSources.open_capture`)."""
        key = (path, sequence)
        if self.captured is None or self.captured_key != key:
            self.captured = self.captured_key = None
            captured = CapturedSequence(objsources.open_capture(path), sequence)
            self.frame = np.empty((captured.num_vertices, 3), dtype=np.float32)
            self.captured, self.captured_key = captured, key
        return self.captured


def colour_attribute(mesh):
    """The mesh's :data:`ATTRIBUTE` (made where missing or of another kind), its active and render colour."""
    attrs = mesh.color_attributes
    attr = attrs.get(ATTRIBUTE)
    if attr is not None and (attr.domain != 'POINT' or attr.data_type != 'FLOAT_COLOR'):
        attrs.remove(attr)
        attr = None
    if attr is None:
        remember_colours(mesh)
        attr = attrs.new(ATTRIBUTE, 'FLOAT_COLOR', 'POINT')
    if attrs.active_color_name != ATTRIBUTE:
        attrs.active_color = attr
    index = next((i for i, a in enumerate(attrs) if a.name == ATTRIBUTE), None)
    if index is not None and attrs.render_color_index != index:
        attrs.render_color_index = index
    return attr


def write_colours(mesh, colours) -> None:
    """float32 (V, 4) linear RGBA into the mesh's :data:`ATTRIBUTE`; the mesh is tagged to be drawn again."""
    colour_attribute(mesh).data.foreach_set("color", colours.reshape(-1))
    mesh.update_tag()


def remember_colours(mesh) -> None:
    """The mesh's active and render colour attributes before the overlay's (put back by :func:`turn_off`)."""
    key = mesh.session_uid
    if key in _saved_colours:
        return
    attrs = mesh.color_attributes
    render = attrs.render_color_index
    _saved_colours[key] = (attrs.active_color_name or "",
                           attrs[render].name if 0 <= render < len(attrs) else "")


# -- turning it on and off (the property's update) ------------------------------------------------------
def turn_on(obj) -> None:
    """Show the overlay: neutral colours until the handler writes the frame's, mixed into the character's
    materials, and the 3D views' Solid colour set to *Attribute*."""
    mesh = obj.data
    if mesh is None or obj.type != 'MESH':
        return
    write_colours(mesh, engine.ErrorOverlay(len(mesh.vertices)).neutral())
    for mat in character_materials(obj):
        add_mix(mat)
    solid_attribute(True)


def turn_off(obj) -> None:
    """Remove what :func:`turn_on` added and put back what was there."""
    mesh = obj.data
    if mesh is not None and obj.type == 'MESH':
        attr = mesh.color_attributes.get(ATTRIBUTE)
        if attr is not None:
            mesh.color_attributes.remove(attr)
        active, render = _saved_colours.pop(mesh.session_uid, ("", ""))
        attrs = mesh.color_attributes
        if active and attrs.get(active) is not None:
            attrs.active_color = attrs[active]
        index = next((i for i, a in enumerate(attrs) if a.name == render), None) if render else None
        if index is not None:
            attrs.render_color_index = index
        mesh.update_tag()
    for mat in character_materials(obj):
        if not any(o is not obj and o.deep4d.error_overlay and mat in character_materials(o)
                   for o in bpy.data.objects if o.type == 'MESH'):
            remove_mix(mat)
    if not any(o is not obj and o.type == 'MESH' and o.deep4d.is_character and o.deep4d.error_overlay
               for o in bpy.data.objects):
        solid_attribute(False)


def character_materials(obj) -> list:
    """The object's local node materials that have a Principled BSDF (the character's own, made at import;
    a linked material is left as it is)."""
    out = []
    for slot in obj.material_slots:
        mat = slot.material
        if (mat is not None and mat.library is None and mat.node_tree is not None and mat not in out
                and principled(mat) is not None):
            out.append(mat)
    return out


def principled(mat):
    return next((n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED'), None)


def _socket(sockets, identifier):
    return next(s for s in sockets if s.identifier == identifier)


def add_mix(mat) -> None:
    """Mix :data:`ATTRIBUTE` over the Base Color of the material's Principled BSDF by the attribute's alpha
    (what fed the Base Color, or its colour, is the mix's first input)."""
    tree = mat.node_tree
    if tree.nodes.get(MIX_NODE) is not None:
        return
    bsdf = principled(mat)
    base = bsdf.inputs["Base Color"]
    attr = tree.nodes.new("ShaderNodeVertexColor")
    attr.name = attr.label = ATTRIBUTE_NODE
    attr.layer_name = ATTRIBUTE
    mix = tree.nodes.new("ShaderNodeMix")
    mix.name = mix.label = MIX_NODE
    mix.data_type = 'RGBA'
    mix.blend_type = 'MIX'
    mix.location = (bsdf.location.x - 220, bsdf.location.y - 260)
    attr.location = (mix.location.x - 220, mix.location.y - 120)
    a = _socket(mix.inputs, "A_Color")
    if base.is_linked:
        tree.links.new(base.links[0].from_socket, a)
    else:
        a.default_value = tuple(base.default_value)
    tree.links.new(attr.outputs["Color"], _socket(mix.inputs, "B_Color"))
    tree.links.new(attr.outputs["Alpha"], _socket(mix.inputs, "Factor_Float"))
    tree.links.new(_socket(mix.outputs, "Result_Color"), base)


def remove_mix(mat) -> None:
    """Undo :func:`add_mix`: what fed the mix feeds the Base Color again (or its colour comes back)."""
    tree = mat.node_tree
    mix = tree.nodes.get(MIX_NODE)
    if mix is not None:
        a = _socket(mix.inputs, "A_Color")
        bsdf = principled(mat)
        if bsdf is not None:
            base = bsdf.inputs["Base Color"]
            if a.is_linked:
                tree.links.new(a.links[0].from_socket, base)
            else:
                for link in list(base.links):
                    tree.links.remove(link)
                base.default_value = tuple(a.default_value)
        tree.nodes.remove(mix)
    node = tree.nodes.get(ATTRIBUTE_NODE)
    if node is not None:
        tree.nodes.remove(node)


def view3d_shadings():
    """(pointer, shading) of every 3D view of every screen in the file."""
    for screen in bpy.data.screens:
        for area in screen.areas:
            for space in area.spaces:
                if space.type == 'VIEW_3D':
                    yield space.as_pointer(), space.shading


def solid_attribute(on: bool) -> None:
    """Solid mode's colour: *Attribute* in every 3D view (on), or what each had before (off; a view changed
    by hand in the meantime is left as it is, and one not seen before goes back to *Material*)."""
    for ptr, shading in view3d_shadings():
        if on:
            _saved_shading.setdefault(ptr, shading.color_type)
            if shading.color_type != SOLID_ATTRIBUTE:
                shading.color_type = SOLID_ATTRIBUTE
        else:
            before = _saved_shading.pop(ptr, 'MATERIAL')
            if shading.color_type == SOLID_ATTRIBUTE:
                shading.color_type = before
    if not on:
        _saved_shading.clear()


def sync_shading() -> None:
    """After an undo or redo (which gives back the property, the attribute and the material, not the 3D
    views): Solid colour *Attribute* while some character has the overlay on, what was there before once
    none has."""
    on = any(o.type == 'MESH' and o.deep4d.is_character and o.deep4d.error_overlay for o in bpy.data.objects)
    if on != bool(_saved_shading):
        solid_attribute(on)


def panel_line(obj, player) -> tuple:
    """(text, icon) of the overlay's line in the panel, for a character with the overlay on."""
    state = getattr(player, "overlay", None)
    if obj.deep4d.playback == 'NONE':
        return "Playback is Off: no frame to compare", 'INFO'
    if state is None or state.shown is None:
        return "Error overlay: shown from the next frame", 'INFO'
    if state.reason:
        return state.reason, 'INFO'
    b = state.buffers
    return (f"Error: mean {b.mean * 1000:.1f} mm, max {b.max * 1000:.1f} mm "
            f"(red: {obj.deep4d.error_overlay_mm:g} mm)"), 'NONE'
