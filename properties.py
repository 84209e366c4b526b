"""Deep4D state stored in the .blend: one PropertyGroup pointer per ID type.

``Object.deep4d`` marks a Deep4D character and says what it plays; ``Scene.deep4d`` holds the progress of
the running background job (import, synthesis, later training) for the panel.

What a character plays (playback, sequence, start frame, texture sizes) can be overridden: a library override
of a character linked from another .blend keeps its own choice, saved with the file that holds the override.
Everything else (the capture, the model, the bake) is the library's.
"""
from __future__ import annotations

import bpy

# Blender 4.5+ wants path properties that may hold "//" paths to say so; 4.2-4.4 lack the option.
PATH_OPTIONS = {'PATH_SUPPORTS_BLEND_RELATIVE'} if bpy.app.version >= (4, 5, 0) else set()
OVERRIDABLE = {'LIBRARY_OVERRIDABLE'}


class Deep4DSequence(bpy.types.PropertyGroup):
    # ``name`` (the sequence name) comes from PropertyGroup.
    frames: bpy.props.IntProperty(name="Frames", min=0)


def _sequence_search(self, context, edit_text):
    return [s.name for s in self.sequences if edit_text.lower() in s.name.lower()]


def _tag_redraw(self, context):
    from . import handlers
    handlers.refresh_object(context.scene, self.id_data)


_texture_items = [('FULL', "Full", "The model's full texture size", 0)] + [
    (v, f"{v} px", f"At most {v} x {v} texels", i) for i, v in enumerate(
        ('4096', '2048', '1024', '512', '256', '128', '64', '32', '16'), start=1)]


class Deep4DObjectSettings(bpy.types.PropertyGroup):
    is_character: bpy.props.BoolProperty(name="Deep4D Character", default=False)
    capture_dir: bpy.props.StringProperty(
        name="Capture", description="Capture folder of this character (relative to the .blend when saved)",
        subtype='DIR_PATH', options=PATH_OPTIONS)
    sequences: bpy.props.CollectionProperty(type=Deep4DSequence)
    num_vertices: bpy.props.IntProperty(name="Vertices", min=0)
    playback: bpy.props.EnumProperty(
        name="Playback", description="Where the shape of each frame comes from",
        items=[('MODEL', "Decoded Sequence",
                "Decode each frame of a captured sequence from its baked latent code with the model"),
               ('CAPTURE', "Captured Frames", "Play the captured meshes and textures of a sequence as they are"),
               ('NONE', "Off", "Keep the current mesh")],
        default='CAPTURE', update=_tag_redraw, override=OVERRIDABLE)
    model_dir: bpy.props.StringProperty(
        name="Model", description="Trained model folder (relative to the .blend when saved)",
        subtype='DIR_PATH', options=PATH_OPTIONS)
    model_info: bpy.props.StringProperty(name="Model Info", description="What the attached model is")
    bake_version: bpy.props.IntProperty(
        name="Bake Version", description="Changes whenever latents are baked, so playback reloads them", min=0)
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
    status: bpy.props.StringProperty(name="Status", description="Why playback is not updating (or what it "
                                     "cannot show, such as a shape-only model's textures), if anything")


class Deep4DSceneSettings(bpy.types.PropertyGroup):
    job_running: bpy.props.BoolProperty(default=False)
    job_label: bpy.props.StringProperty(default="")
    job_progress: bpy.props.FloatProperty(default=0.0, min=0.0, max=1.0, subtype='FACTOR')
    job_message: bpy.props.StringProperty(default="")


classes = (Deep4DSequence, Deep4DObjectSettings, Deep4DSceneSettings)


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
