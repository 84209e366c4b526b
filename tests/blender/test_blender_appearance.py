"""Pose2Appearance inside Blender: the handler decodes each frame's texture into the character's Image,
at the viewport or render level of detail, decodes ahead while playing, and Cycles renders what it wrote."""
import json

import numpy as np
import pytest

from _support import render_blend_in_fresh_process, run_blender_script, image_pixels
from deep4d_addon.io import pngio
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.textures import to_rgb8
from deep4d_addon.model.decoding import AppearanceDecoder
from deep4d_addon.model.modelfile import ModelFolder



def test_the_handler_writes_the_decoded_texture_of_each_frame(character, tiny_model):
    import bpy
    obj, scene = character, bpy.context.scene
    assert "textures 64x64" in obj.deep4d.model_info and "PSNR" in obj.deep4d.model_info
    model = ModelFolder.open(tiny_model)
    mu = model.latents("walk")[0]
    dec = AppearanceDecoder(model)
    seen = {}
    for k in (0, 12, 25):
        scene.frame_set(1 + k)
        assert obj.deep4d.status == ""
        img = obj.deep4d.texture
        assert tuple(img.size) == (64, 64), "background mode decodes the full texture"
        seen[k] = image_pixels(img)
        want = dec.decode(mu[k])
        # A byte Image stores round(255 v): the engine's decode within one step of 8 bits.
        assert np.abs(seen[k] - np.clip(want, 0, 1)).max() <= 0.5 / 255 + 1e-6
    # ... and the texture really changes from frame to frame.
    assert np.abs(seen[0] - seen[25]).mean() > 1.0 / 255
    assert np.abs(seen[0] - seen[12]).max() > 4.0 / 255


def test_viewport_level_of_detail_and_full_size_while_rendering(character, tiny_model, monkeypatch):
    import bpy
    from deep4d import handlers
    obj, scene = character, bpy.context.scene
    dec = AppearanceDecoder(tiny_model)
    mu = ModelFolder.open(tiny_model).latents("walk")[0]
    monkeypatch.setattr(handlers, "_rendering", False)
    monkeypatch.setattr(handlers, "final_render", lambda: handlers._rendering)   # as in the interface
    obj.deep4d.viewport_texture = '32'
    scene.frame_set(5)
    img = obj.deep4d.texture
    assert tuple(img.size) == (32, 32)
    assert np.abs(image_pixels(img) - np.clip(dec.decode(mu[4], lod=32), 0, 1)).max() <= 0.5 / 255 + 1e-6
    # A setting between levels takes the largest level no larger; one below every level takes the smallest.
    assert handlers.pick_lod([16, 32, 64], '512') == 64
    assert handlers.pick_lod([16, 32, 64], '32') == 32
    assert handlers.pick_lod([32, 64], '16') == 32
    assert handlers.pick_lod([16, 32, 64], 'FULL') == 64
    # Rendering switches to the render setting (full) and back.
    handlers.on_render_init(scene)
    assert tuple(img.size) == (64, 64)
    assert np.abs(image_pixels(img) - np.clip(dec.decode(mu[4]), 0, 1)).max() <= 0.5 / 255 + 1e-6
    handlers.on_render_end(scene)
    assert tuple(img.size) == (32, 32)


def test_playing_forward_decodes_the_next_frames_ahead(character):
    import bpy
    from deep4d import handlers
    obj, scene = character, bpy.context.scene
    for f in (1, 2, 3):
        scene.frame_set(f)
    source = handlers.player_for(obj).source
    cache = source.texture_cache
    want = [("walk", k) for k in range(3, 3 + source.prefetch)]
    for _ in range(200):                    # the worker finishes within moments
        if all(key in cache for key in want):
            break
        import time
        time.sleep(0.02)
    assert all(key in cache for key in want), "the next frames were not decoded ahead"
    hits = cache.hits
    scene.frame_set(4)
    assert cache.hits == hits + 1, "frame 4 was decoded again instead of taken from the cache"


def test_without_an_appearance_part_the_captured_texture_plays(blender, tiny_capture, tiny_model, tmp_path):
    """A shape-only model folder: MODEL playback decodes the mesh and shows the captured textures."""
    import shutil
    import bpy
    shape_only = tmp_path / "shape_only"
    shutil.copytree(tiny_model, shape_only)
    m = json.loads((shape_only / "model.json").read_text())
    m.pop("appearance")
    m["parts"] = ["shape"]
    for key in ("appearance_decoder", "appearance_weights"):     # the weights only with --keep-checkpoint
        name = m["files"].pop(key, None)
        if name:
            (shape_only / name).unlink()
    (shape_only / "model.json").write_text(json.dumps(m))
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    assert bpy.ops.deep4d.load_model(directory=str(shape_only)) == {'FINISHED'}
    assert "textures" not in obj.deep4d.model_info
    bpy.ops.deep4d.play_sequence(sequence="wave", frame_start=1)
    bpy.context.scene.frame_set(8)
    got = image_pixels(obj.deep4d.texture)
    want = Capture.open(tiny_capture).texture("wave", 7)[::-1] / 255.0
    assert obj.deep4d.status == ""
    assert np.abs(got[..., :3] - want).max() <= 0.5 / 255 + 1e-6


def test_a_missing_captured_texture_is_named_and_playback_goes_on(blender, tiny_capture, tmp_path):
    import shutil
    import bpy
    cap_dir = shutil.copytree(tiny_capture, tmp_path / "tiny")
    missing = Capture.open(cap_dir).texture_path("walk", 10)
    missing.unlink()
    bpy.ops.deep4d.import_capture(directory=str(cap_dir))
    obj, scene = bpy.context.active_object, bpy.context.scene
    for f in range(1, 11):                  # playing forward: frame 10 is asked for ahead, and fails there
        scene.frame_set(f)
        assert obj.deep4d.status == ""
    scene.frame_set(11)
    assert str(missing) in obj.deep4d.status
    scene.frame_set(12)
    assert obj.deep4d.status == ""


def test_a_corrupted_appearance_decoder_is_refused_and_the_bake_kept(character, tiny_model, tmp_path):
    import shutil
    import bpy
    obj = character
    before = (obj.deep4d.model_dir, obj.deep4d.bake_version)
    bad = tmp_path / "bad"
    shutil.copytree(tiny_model, bad)
    (bad / "appearance_decoder.onnx").write_bytes(b"not an onnx file")
    with pytest.raises(RuntimeError, match="appearance_decoder.onnx"):
        bpy.ops.deep4d.load_model(directory=str(bad))
    assert (obj.deep4d.model_dir, obj.deep4d.bake_version) == before


def test_cycles_renders_the_decoded_texture_of_each_frame(tiny_capture, tiny_model, tmp_path):
    """Headless farm path: a saved .blend, reopened in a new process, rendered with ``render(animation=True)``.

    A card filling an orthographic camera carries the character's own material (emission of the Image, closest
    texel, pixel = texel), so the rendered frames must be the textures the model decodes for those frames.
    """
    run_blender_script(f"""
        import bpy, addon_utils
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(tiny_capture)!r})
        obj = bpy.context.active_object
        bpy.ops.deep4d.load_model(directory={str(tiny_model)!r})
        bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1)
        scene = bpy.context.scene
        scene.frame_start, scene.frame_end, scene.frame_step = 1, 26, 25
        mat = obj.data.materials[0]
        nodes, links = mat.node_tree.nodes, mat.node_tree.links
        tex = nodes["Deep4D Texture"]
        tex.interpolation = 'Closest'
        emit = nodes.new("ShaderNodeEmission")
        links.new(tex.outputs["Color"], emit.inputs["Color"])
        out = next(n for n in nodes if n.type == 'OUTPUT_MATERIAL')
        links.new(emit.outputs["Emission"], out.inputs["Surface"])
        mesh = bpy.data.meshes.new("Card")
        mesh.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
        uv = mesh.uv_layers.new(name="UVMap")
        for loop, co in zip(uv.data, [(0, 0), (1, 0), (1, 1), (0, 1)]):
            loop.uv = co
        mesh.materials.append(mat)
        card = bpy.data.objects.new("Card", mesh)
        scene.collection.objects.link(card)
        card.location = (0, 0, 50)
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
        cam.data.type = 'ORTHO'; cam.data.ortho_scale = 2.0
        cam.location = (0, 0, 52)
        scene.collection.objects.link(cam); scene.camera = cam
        scene.render.engine = 'CYCLES'; scene.cycles.samples = 1; scene.cycles.use_denoising = False
        scene.cycles.pixel_filter_type = 'BOX'; scene.cycles.filter_width = 1.0
        scene.view_settings.view_transform = 'Standard'; scene.render.dither_intensity = 0.0
        scene.render.resolution_x = scene.render.resolution_y = 64
        scene.render.resolution_percentage = 100
        scene.render.image_settings.color_mode = 'RGB'
        scene.render.filepath = {str(tmp_path / 'f_')!r}
        bpy.ops.wm.save_as_mainfile(filepath={str(tmp_path / 'shot.blend')!r})
    """, tmp=tmp_path)
    out = render_blend_in_fresh_process(tmp_path / "shot.blend", tmp=tmp_path)
    assert "STATUS ''" in out
    model = ModelFolder.open(tiny_model)
    mu = model.latents("walk")[0]
    want = {k: to_rgb8(AppearanceDecoder(model).decode(mu[k])).astype(int) for k in (0, 25)}
    got = {k: pngio.read_png(tmp_path / f"f_{k + 1:04d}.png")[..., :3].astype(int) for k in (0, 25)}
    for k in (0, 25):
        err = np.abs(got[k] - want[k])
        assert np.percentile(err, 99) <= 3 and err.mean() < 1.0, f"frame {k + 1}: render differs from the decode"
    # The two rendered frames differ exactly where and as the decoded textures do.
    d_render, d_tex = got[25] - got[0], want[25] - want[0]
    assert np.abs(d_tex).mean() > 1.0
    assert np.corrcoef(d_render.ravel(), d_tex.ravel())[0, 1] > 0.95
