"""Pose2Appearance pieces: the networks and their ONNX export (one output per level of detail, Blender's
layout), pruning a graph to the levels wanted, the decoder, texture checks and streaming, the texture
figures (SSIM, PSNR) and the growth schedule."""
import json
import shutil

import numpy as np
import pytest

import torch
import onnxruntime as ort

from deep4d_addon.io import textures as appearance, pngio
from deep4d_addon.evaluation import metrics
from deep4d_addon.model import onnx_prune
from deep4d_addon import training
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.capture_writer import CaptureWriter
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.training.networks import pose2appearance as pa

SMALL_CONV = [32, 32, 16, 16, 8]          # the paper's structure at 64^2 with narrow widths (fast)


def _session(data):
    return ort.InferenceSession(data, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module", params=["plain", "residual"])
def basis_model(request):
    widths = pa.RESIDUAL_WIDTHS if request.param == "residual" else None
    return pa.random_model(pa.make_config("basis", 64, conv_widths=widths), seed=1)


@pytest.fixture(scope="module")
def conv_model():
    return pa.random_model(pa.make_config("conv", 64, conv_widths=SMALL_CONV), seed=2)


# -- networks and export -----------------------------------------------------------------------------------

def test_configurations():
    assert pa.lod_sizes(256) == [16, 32, 64, 128, 256] and pa.lod_sizes(16) == [16]
    paper = pa.make_config("conv", 1024)
    assert paper["conv_widths"] == [512, 512, 512, 512, 256, 128, 64, 32, 16]
    # The paper's generator at 1024^2 has PGGAN's widths: 18.9 M parameters in the 3x3 convolutions and toRGB
    # layers, plus the four FC layers and the dense layer to 4x4x512: 23.9 M in all, 96 MB as float32 (the
    # paper's decoder is 94 MB).
    m = pa.Pose2Appearance(paper)
    n_conv = sum(p.numel() for name, p in m.named_parameters() if name.startswith(("blocks", "heads")))
    assert 18.5e6 < n_conv < 19.5e6
    assert 23.5e6 < pa.count_parameters(m) < 24.5e6
    basis = pa.make_config("basis", 1024)
    assert basis["map_res"] == 64 and basis["conv_widths"] == [] and basis["lods"][-1] == 1024
    assert pa.make_config("basis", 64)["map_res"] == 16
    res = pa.make_config("basis", 64, conv_widths=pa.RESIDUAL_WIDTHS)["conv_widths"]
    assert res == [128, 128, 64]                                                # never above the maps
    with pytest.raises(ValueError):
        pa.make_config("conv", 64, conv_widths=[8, 8])


@pytest.mark.parametrize("which", ["basis", "conv"])
def test_onnx_levels_match_torch_in_blenders_layout(which, basis_model, conv_model, tmp_path):
    model = basis_model if which == "basis" else conv_model
    path = tmp_path / "a.onnx"
    pa.export_onnx(model, path)
    sess = _session(str(path))
    assert [o.name for o in sess.get_outputs()] == ["lod_16", "lod_32", "lod_64"]
    z = np.random.default_rng(0).normal(size=(3, 128)).astype(np.float32)
    outs = sess.run(None, {"latent": z})
    with torch.no_grad():
        ref = model(torch.as_tensor(z))
    for s, o in zip((16, 32, 64), outs):
        assert o.shape == (3, s, s, 4) and o.dtype == np.float32
        assert np.all(o[..., 3] == 1.0) and o.min() >= 0.0 and o.max() <= 1.0
        # torch's (N, 3, s, s) row 0 is the bottom row already: the ONNX output is it, channels last.
        t = ref[s].clamp(0, 1).permute(0, 2, 3, 1).numpy()
        tol = 2e-3 if which == "basis" else 1e-4          # float16 patterns and basis
        assert np.abs(o[..., :3] - t).max() < tol
    # Some texels hit the clip: the clipping is real, not a no-op of a tame random model.
    assert (outs[-1][..., :3] == 0).any() or (outs[-1][..., :3] == 1).any() or which == "conv"


def test_growth_fades_the_new_block_in(conv_model):
    z = torch.randn(2, 128)
    with torch.no_grad():
        old = conv_model.images(z, 16, 1.0)[16]
        start = conv_model.images(z, 32, 0.0)[32]
        half = conv_model.images(z, 32, 0.5)[32]
        new = conv_model.images(z, 32, 1.0)[32]
    up = torch.nn.functional.interpolate(old, scale_factor=2, mode="nearest")
    torch.testing.assert_close(start, up)                     # alpha 0: the previous level, upsampled
    torch.testing.assert_close(half, 0.5 * up + 0.5 * new)
    assert (new - up).abs().max() > 1e-3


def test_equalised_learning_rate_and_pixel_norm():
    lin = pa.EqLinear(400, 10)
    assert abs(float(lin.weight.detach().std()) - 1.0) < 0.05            # stored at unit scale ...
    w, _ = lin.effective()
    assert abs(float(w.std()) - np.sqrt(2.0 / 400)) < 0.01       # ... applied with He's constant
    x = torch.randn(4, 7, 5, 5) * 30
    n = pa.pixel_norm(x)
    torch.testing.assert_close(n.pow(2).mean(dim=1), torch.ones(4, 5, 5), rtol=1e-4, atol=1e-4)


# -- pruning and the decoder -------------------------------------------------------------------------------

def test_pruned_graph_computes_one_level_and_nothing_else(conv_model, tmp_path):
    path = tmp_path / "a.onnx"
    pa.export_onnx(conv_model, path)
    data = path.read_bytes()
    z = np.random.default_rng(1).normal(size=(2, 128)).astype(np.float32)
    full = dict(zip(["lod_16", "lod_32", "lod_64"], _session(data).run(None, {"latent": z})))
    sizes = {}
    for name in full:
        small = onnx_prune.prune_outputs(data, [name])
        sess = _session(small)
        assert [o.name for o in sess.get_outputs()] == [name]
        np.testing.assert_array_equal(sess.run(None, {"latent": z})[0], full[name])
        sizes[name] = len(small)
    # The 16x16 graph leaves out the weights of the 32 and 64 blocks.
    assert sizes["lod_16"] < sizes["lod_32"] < sizes["lod_64"] <= len(data)
    import onnx
    m16 = onnx.load_from_string(onnx_prune.prune_outputs(data, ["lod_16"]))
    assert len(m16.graph.node) < len(onnx.load(str(path)).graph.node)
    assert not any("b64" in i.name for i in m16.graph.initializer)
    with pytest.raises(Deep4DError, match="no output named 'lod_128'"):
        onnx_prune.prune_outputs(data, ["lod_128"], where="a.onnx")
    with pytest.raises(Deep4DError, match="corrupted"):
        onnx_prune.prune_outputs(data[: len(data) // 3], ["lod_16"], where="a.onnx")


class _FakeModel:
    def __init__(self, path, lods):
        self.path = path.parent
        self.latent_dim = 128
        self.lods = lods
        self.has_appearance = True
        self._p = path

    def file(self, key):
        return self._p


def test_decoder_levels_buffers_and_errors(basis_model, tmp_path):
    from deep4d_addon.model.decoding import AppearanceDecoder
    path = tmp_path / "appearance_decoder.onnx"
    pa.export_onnx(basis_model, path)
    dec = AppearanceDecoder(_FakeModel(path, [16, 32, 64]))
    assert dec.lods == [16, 32, 64] and dec.texture_size == 64
    z = np.random.default_rng(2).normal(size=(3, 128)).astype(np.float32)
    ref = dict(zip([16, 32, 64], _session(str(path)).run(None, {"latent": z})))
    a = dec.decode(z[0])
    assert a.shape == (64, 64, 4)
    np.testing.assert_allclose(a, ref[64][0], atol=1e-6)
    b = dec.decode(z[1])
    assert np.shares_memory(a, b)                                   # the reused buffer, overwritten
    np.testing.assert_allclose(dec.decode(z, lod=32), ref[32], atol=1e-6)
    mine = np.empty(16 * 16 * 4, dtype=np.float32)                  # what Image.pixels.foreach_set takes
    assert dec.decode(z[2], lod=16, out=mine) is mine
    np.testing.assert_allclose(mine.reshape(16, 16, 4), ref[16][2], atol=1e-6)
    assert set(dec._runs) == {16, 32, 64}
    with pytest.raises(Deep4DError) as e:
        dec.decode(z[0], lod=512)
    assert str(e.value) == f"{path}: no 512x512 level of detail (model has 16, 32, 64)"
    with pytest.raises(Deep4DError, match="latent has shape"):
        dec.decode(np.zeros(5, np.float32))
    with pytest.raises(Deep4DError, match=r"levels of detail \[16, 32, 64\] in the file, model.json says"):
        AppearanceDecoder(_FakeModel(path, [16, 32, 64, 128]))
    path.write_bytes(b"garbage" * 100)
    with pytest.raises(Deep4DError, match="corrupted"):
        AppearanceDecoder(_FakeModel(path, [16, 32, 64]))


def test_to_rgb8_and_blender_layout_round_trip():
    rng = np.random.default_rng(3)
    tex = rng.integers(0, 256, size=(8, 8, 3), dtype=np.uint8)
    px = appearance.to_blender_pixels(tex)
    assert px.shape == (8, 8, 4) and np.all(px[..., 3] == 1.0)
    np.testing.assert_allclose(px[0, :, :3], tex[-1] / 255.0, atol=1e-7)        # row 0 = the bottom row
    np.testing.assert_array_equal(appearance.to_rgb8(px), tex)
    assert appearance.to_rgb8(np.array([[[0.4 / 255, 0.6 / 255, 2.0, -1.0]]], np.float32)).tolist() == \
        [[[0, 1, 255]]]


# -- texture figures ---------------------------------------------------------------------------------------

def _ssim_bruteforce(a, b):
    w = metrics.gaussian_window()
    W = np.outer(w, w)
    vals = []
    for c in range(a.shape[2]):
        for i in range(a.shape[0] - 10):
            for j in range(a.shape[1] - 10):
                x, y = a[i:i + 11, j:j + 11, c], b[i:i + 11, j:j + 11, c]
                mx, my = (W * x).sum(), (W * y).sum()
                vx, vy = (W * x * x).sum() - mx * mx, (W * y * y).sum() - my * my
                cxy = (W * x * y).sum() - mx * my
                vals.append(((2 * mx * my + 1e-4) * (2 * cxy + 9e-4)) / ((mx * mx + my * my + 1e-4) * (vx + vy + 9e-4)))
    return float(np.mean(vals))


def test_ssim_is_the_standard_gaussian_ssim():
    rng = np.random.default_rng(4)
    a = rng.random((24, 21, 3))
    b = np.clip(a + 0.1 * rng.normal(size=a.shape), 0, 1)
    assert metrics.ssim(a, b) == pytest.approx(_ssim_bruteforce(a, b), abs=1e-5)
    assert metrics.ssim(a, a) == pytest.approx(1.0, abs=1e-6)
    assert metrics.gaussian_window().shape == (11,)
    st = metrics.TextureStats()
    ta = (a * 255).round().astype(np.uint8)
    st.add(ta, ta)
    st.add(np.zeros_like(ta), ta)
    r = st.result()
    mse = ((ta / 255.0) ** 2).mean() / 2
    assert r["tex_mse"] == pytest.approx(mse) and r["tex_psnr"] == pytest.approx(10 * np.log10(1 / mse))
    assert 0.4 < r["tex_ssim"] < 0.6
    assert metrics.TextureStats().result() == {"tex_mse": None, "tex_psnr": None, "tex_ssim": None}


# -- texture checks and streaming --------------------------------------------------------------------------

def _textured_capture(path, size=(16, 16), frames=3, writer=None):
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    uv = np.random.default_rng(0).random((2, 3, 2)).astype(np.float32)
    with CaptureWriter(path, fps=30, joints=["a", "b"], parents=[-1, 0], faces=faces, uv=uv,
                       texture_size=size) as w:
        s = w.add_sequence("walk", frames)
        rng = np.random.default_rng(1)
        for t in range(frames):
            s.write_frame(t, vertices=rng.normal(size=(4, 3)), joints=rng.normal(size=(2, 3)),
                          texture=rng.integers(0, 256, size=(size[1], size[0], 3), dtype=np.uint8))
    return Capture.open(path)


def test_texture_checks_name_the_file_and_the_problem(tmp_path):
    cap = _textured_capture(tmp_path / "ok")
    assert appearance.check_textures(cap) == 16
    tex1 = cap.texture_path("walk", 1)
    cases = {
        "greyscale texture (sequence 'walk', frame 1)": np.zeros((16, 16), np.uint8),
        "16-bit texture (sequence 'walk', frame 1)": np.zeros((16, 16, 3), np.uint16),
        "texture has an alpha channel": np.zeros((16, 16, 4), np.uint8),
        "texture is 32x32, capture.json says 16x16 (sequence 'walk', frame 1)": np.zeros((32, 32, 3), np.uint8),
    }
    for message, pixels in cases.items():
        pngio.write_png(tex1, pixels)
        with pytest.raises(Deep4DError) as e:
            appearance.check_textures(cap)
        assert str(e.value).startswith(f"{tex1}: ") and message in str(e.value), str(e.value)
    tex1.unlink()
    with pytest.raises(Deep4DError) as e:
        appearance.check_textures(cap)
    assert str(e.value).startswith(f"{tex1}: texture missing (sequence 'walk', frame 1)")

    wide = _textured_capture(tmp_path / "wide", size=(32, 16))
    with pytest.raises(Deep4DError, match="textures are 32x16; appearance training needs square textures"):
        appearance.check_textures(wide)
    odd = _textured_capture(tmp_path / "odd", size=(24, 24))
    with pytest.raises(Deep4DError, match="textures are 24x24; appearance training needs a power of two"):
        appearance.check_textures(odd)


def test_texture_store_streams_with_a_bounded_cache(tmp_path):
    cap = _textured_capture(tmp_path / "c", size=(32, 32), frames=6)
    frames = [("walk", t) for t in range(6)]
    one = 32 * 32 * 3
    store = appearance.TextureStore(cap, frames, 32, low_res=8, cache_bytes=2 * one)
    mask = np.array([True, True, True, False, False, True])
    store.scan(mask)
    assert store.reads == 6 and len(store._cache) == 2                 # two frames fit, the rest is streamed
    truth = [cap.texture("walk", t)[::-1].astype(np.float64) / 255 for t in range(6)]
    np.testing.assert_allclose(store.mean, np.mean([truth[i] for i in np.flatnonzero(mask)], axis=0), atol=1e-6)
    np.testing.assert_allclose(store.low_at([3], 8)[0], appearance.box_down(truth[3], 4).transpose(2, 0, 1),
                               atol=2e-3)                              # float16
    np.testing.assert_allclose(store.low_at([3], 4)[0], appearance.box_down(truth[3], 8).transpose(2, 0, 1),
                               atol=2e-3)
    batch = store.full([0, 4, 5])
    assert batch.dtype == np.uint8 and batch.shape == (3, 32, 32, 3)
    np.testing.assert_array_equal(batch[1], cap.texture("walk", 4)[::-1])
    assert store.reads == 8                                            # 0 from the cache; 4 and 5 from disk
    loader = appearance.Prefetcher(store, [[0, 1], [2, 3], [4, 5]])
    got = list(loader)
    loader.close()
    assert len(got) == 3 and np.array_equal(got[2][1], cap.texture("walk", 5)[::-1])


def test_growth_schedule():
    cfg = {**training.APPEARANCE_PRESETS["basis"], **training.APPEARANCE_BUDGETS["demo"]}
    sched = training.appearance_schedule(256, cfg)
    assert sched[0] == (4, "stable", 1) and sched[-1] == (256, "final", 40) and sched[-2] == (256, "fade", 2)
    assert [r for r, p, _ in sched if p == "fade"] == [8, 16, 32, 64, 128, 256]
    scaled = training._scale_schedule(sched, 30)
    assert sum(n for _, _, n in scaled) == 30 and all(n >= 1 for _, _, n in scaled)
    assert [(r, p) for r, p, _ in scaled] == [(r, p) for r, p, _ in sched]
    with pytest.raises(Deep4DError, match="takes 13 phases"):
        training._scale_schedule(sched, 5)
