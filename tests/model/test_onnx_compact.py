"""A compacted model folder (issue 26, Table 2): float16 weights and int8 bases give the full-precision
model's vertices and textures within the tolerance training checks (``export.compaction_tolerance``), with the
same inputs and outputs, in fewer bytes; compacting twice changes nothing; a freshly trained model is compact,
loads and decodes."""
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from deep4d_addon import training
from deep4d_addon.model import decoding, onnx_compact
from deep4d_addon.model.modelfile import ModelFolder
from deep4d_addon.training.export import compaction_tolerance
from deep4d_addon.training.networks import pose2appearance as pa
from deep4d_addon.training.networks import pose2shape as ps


def _signature(data: bytes):
    s = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    return ([(i.name, i.shape, i.type) for i in s.get_inputs()], [(o.name, o.shape, o.type) for o in s.get_outputs()])


def _within_tolerance(before: bytes, after: bytes, feeds: dict) -> dict:
    diffs = onnx_compact.output_differences(before, after, feeds)
    for name, (big, rms, extent) in diffs.items():
        t_big, t_rms = compaction_tolerance(name, extent)
        assert big <= t_big and rms <= t_rms, (name, big, rms, extent)
    return diffs


@pytest.fixture(scope="module")
def appearance_bytes(tmp_path_factory):
    """The full-precision export of a random basis-architecture appearance decoder (64^2 texture)."""
    path = tmp_path_factory.mktemp("compact_app") / "appearance_decoder.onnx"
    pa.export_onnx(pa.random_model(pa.make_config("basis", 64)), path)
    return path.read_bytes()


@pytest.fixture(scope="module")
def trained(tiny_capture, tmp_path_factory):
    """A briefly trained shape model with its weights kept (to export them at full precision)."""
    out = tmp_path_factory.mktemp("compact_model") / "model"
    training.train(tiny_capture, out, parts="shape", preset="tiny", epochs=2, keep_checkpoint=True,
                   emit=lambda e: None)
    return out


# -- the int8 step ---------------------------------------------------------------------------------------------

def test_int8_takes_one_scale_per_row_or_per_column_whichever_is_closer():
    rng = np.random.default_rng(0)
    rows = rng.uniform(-1, 1, (8, 300)) * np.logspace(-3, 0, 8)[:, None]      # rows of very different sizes
    q, scale = onnx_compact.quantize_int8(rows)
    assert q.dtype == np.int8 and scale.shape == (8, 1)
    assert np.all(np.abs(q * scale - rows) <= scale / 2 + 1e-9)
    q, scale = onnx_compact.quantize_int8(rows.T)
    assert scale.shape == (1, 8)
    assert np.all(np.abs(q * scale - rows.T) <= scale / 2 + 1e-9)


# -- compacting a decoder --------------------------------------------------------------------------------------

def test_a_compacted_appearance_decoder_gives_the_same_textures_within_tolerance_in_fewer_bytes(appearance_bytes):
    small = onnx_compact.compact_bytes(appearance_bytes)
    assert len(small) < 0.6 * len(appearance_bytes)
    assert _signature(small) == _signature(appearance_bytes)
    z = np.random.default_rng(1).standard_normal((6, 128)).astype(np.float32)
    diffs = _within_tolerance(appearance_bytes, small, {"latent": z})
    assert sorted(diffs) == sorted(f"lod_{s}" for s in pa.lod_sizes(64))
    matrices = {t.data_type for t in onnx.load_from_string(small).graph.initializer if len(t.dims) > 1 and min(t.dims) > 1}
    assert onnx.TensorProto.INT8 in matrices and onnx.TensorProto.FLOAT not in matrices    # scales: (K, 1), (1, M)


def test_a_compacted_shape_decoder_gives_the_same_vertices_within_tolerance(tmp_path):
    cfg = {"variant": "deep4d+", "in_dim": 66, "latent_dim": 32, "num_vertices": 500, "enc_hidden": [64],
           "dec_hidden": [64], "decoder": "pca", "skip": True, "enc_skip": False, "pca_k": 16}
    enc, dec = tmp_path / "enc.onnx", tmp_path / "dec.onnx"
    ps.export_onnx(ps.random_model(cfg), enc, dec)
    for path, feed, rows, shrink in ((dec, "latent", 32, 0.6), (enc, "pose", 66, 0.8)):   # small matrices stay
        before = path.read_bytes()
        after = onnx_compact.compact_bytes(before)
        assert len(after) < shrink * len(before)
        assert _signature(after) == _signature(before)
        x = np.random.default_rng(2).standard_normal((5, rows)).astype(np.float32)
        _within_tolerance(before, after, {feed: x})


def test_compacting_twice_changes_nothing(appearance_bytes, trained, tmp_path):
    small = onnx_compact.compact_bytes(appearance_bytes)
    assert onnx_compact.is_compact(small) and not onnx_compact.is_compact(appearance_bytes)
    assert onnx_compact.compact_bytes(small) == small
    folder = tmp_path / "model"
    shutil.copytree(trained, folder)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    sizes = onnx_compact.compact_folder(folder)       # a trained folder is compact already
    assert sizes and all(a == b for a, b in sizes.values())
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


# -- a trained model -------------------------------------------------------------------------------------------

def _full_precision_export(model: ModelFolder, folder):
    """The model's shape part exported again from its kept weights, uncompacted: (encoder, decoder) paths."""
    import torch
    ck = torch.load(model.file("weights"), map_location="cpu", weights_only=True)
    net = ps.Pose2Shape(ck["config"])
    net.load_state_dict(ck["state_dict"])
    ps.export_onnx(net.eval(), folder / "enc.onnx", folder / "dec.onnx")
    return folder / "enc.onnx", folder / "dec.onnx"


def test_a_trained_shape_model_is_compact_and_close_to_its_full_precision_export(trained, tmp_path):
    for name in ("shape_encoder.onnx", "shape_decoder.onnx"):
        assert onnx_compact.is_compact((trained / name).read_bytes()), name
    model = ModelFolder.open(trained)
    seq = model.manifest["capture"]["sequences"][0]["name"]
    code = np.ascontiguousarray(model.latents(seq)[0][:12], np.float32)
    _full_precision_export(model, tmp_path)
    _within_tolerance((tmp_path / "dec.onnx").read_bytes(), (trained / "shape_decoder.onnx").read_bytes(),
                      {"latent": code})
    assert (trained / "shape_decoder.onnx").stat().st_size < (tmp_path / "dec.onnx").stat().st_size


def _older_folder(trained, capture, folder):
    """The trained folder as trainings before compaction wrote it: full-precision ONNX files, the latents
    baked through the full-precision encoder."""
    shutil.copytree(trained, folder)
    enc, dec = _full_precision_export(ModelFolder.open(folder), folder.parent)
    shutil.copy(enc, folder / "shape_encoder.onnx")
    shutil.copy(dec, folder / "shape_decoder.onnx")
    model = ModelFolder.open(folder)
    with np.load(folder / "latents.npz") as z:
        arrays = {k: z[k] for k in z.files}
    for s in capture.sequences:
        arrays[f"{s.name}.mu"] = _encoded(model, capture, s.name)
    np.savez(folder / "latents.npz", **arrays)


def _encoded(model, capture, name):
    mu = decoding.ShapeEncoder(model).encode_motion(np.asarray(capture.joints(name)),
                                                    np.asarray(capture.rotations(name)))[0]
    return np.ascontiguousarray(mu[:, :model.latent_dim])


def test_an_older_folder_compacted_with_its_capture_bakes_what_its_encoder_gives(trained, tiny_capture, tmp_path):
    from deep4d_addon.io.capture import Capture
    capture = Capture.open(tiny_capture)
    worst = {}
    for rebake in (False, True):
        old = tmp_path / f"rebake_{rebake}" / "model"
        old.parent.mkdir()
        _older_folder(trained, capture, old)
        sizes = onnx_compact.compact_folder(old, capture if rebake else None)
        assert sizes["shape_encoder.onnx"][1] < sizes["shape_encoder.onnx"][0]
        model = ModelFolder.open(old)
        worst[rebake] = max(float(np.abs(_encoded(model, capture, s.name) - model.mu(s.name)).max())
                            for s in capture.sequences)
    assert worst[True] <= 1e-5 < worst[False], worst        # float16 weights move mu; baking again follows them


def test_the_tiny_model_is_compact_loads_and_decodes_shape_and_texture(tiny_model):
    for name in onnx_compact.ONNX_FILES:
        assert onnx_compact.is_compact((tiny_model / name).read_bytes()), name
    model = ModelFolder.open(tiny_model)
    seq = model.manifest["capture"]["sequences"][0]["name"]
    code = np.ascontiguousarray(model.latents(seq)[0][:12], np.float32)
    verts = decoding.ShapeDecoder(model).decode(code)
    tex = decoding.AppearanceDecoder(model).decode(code[:4])
    assert verts.shape == (12, model.num_vertices, 3) and np.isfinite(verts).all()
    s = model.lods[-1]
    assert tex.shape == (4, s, s, 4) and tex.dtype == np.float32 and np.isfinite(tex).all()
    assert tex[..., :3].min() >= 0.0 and tex[..., :3].max() <= 1.0 and np.all(tex[..., 3] == 1.0)


def test_int8_may_take_every_weight_matrix_and_still_keeps_the_signature(appearance_bytes):
    every = onnx_compact.compact_bytes(appearance_bytes, int8=("",))
    assert len(every) < len(onnx_compact.compact_bytes(appearance_bytes))
    assert _signature(every) == _signature(appearance_bytes)
    matrices = {t.data_type for t in onnx.load_from_string(every).graph.initializer if len(t.dims) == 2
                and min(t.dims) > 1}
    assert matrices == {onnx.TensorProto.INT8}
    z = np.random.default_rng(3).standard_normal((2, 128)).astype(np.float32)
    diffs = onnx_compact.output_differences(appearance_bytes, every, {"latent": z})
    assert all(big < 0.1 for big, _rms, _extent in diffs.values())      # close, not within the training tolerance
