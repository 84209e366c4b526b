"""``train --parts …`` with Pose2Appearance through the command line: JSON lines per growth stage, the model
folder and its atomic replacement, cancelling and resuming, the texture figures of ``eval``, bad input."""
import json
import shutil
import signal

import numpy as np
import pytest

pytestmark = pytest.mark.slow        # every test here trains

from _support import cli as _cli, cli_until_sigterm, events as _events  # noqa: E402
from deep4d_addon.io import textures as appearance, pngio
from deep4d_addon.evaluation import metrics
from deep4d_addon.model import modelfile as mf
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.capture_writer import CaptureWriter
from deep4d_addon.model.decoding import AppearanceDecoder

# The shared model gets the default preset's appearance budget (auto is demo: 52 epochs at most); a shorter one
# where only the mechanics matter (64^2 grows through 9 phases, one epoch each at least).
SHORT_APP_EPOCHS = "10"
SHAPE_EPOCHS = "20"


def _cli_error(r):
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


@pytest.fixture(scope="session")
def both(tiny_capture, tmp_path_factory):
    """Both parts trained by one command (the default for a capture with textures), on the 80/20 split without
    test frames: what is checked here is the appearance pipeline, with as many training frames as the tiny
    capture has (the protocol is tests/model/test_protocol.py's)."""
    out = tmp_path_factory.mktemp("app_cli") / "model"
    r = _cli("train", tiny_capture, out, "--epochs", SHAPE_EPOCHS, "--test-fraction", "0")
    assert r.returncode == 0, r.stderr[-3000:]
    return out, _events(r.stdout)


def test_both_parts_print_json_lines_per_stage_and_write_one_folder(both, tiny_capture):
    out, events = both
    shape_epochs = [e for e in events if e["event"] == "epoch" and e["part"] == "shape"]
    app = [e for e in events if e["event"] == "epoch" and e["part"] == "appearance"]
    assert shape_epochs and [e["epoch"] for e in shape_epochs] == list(range(1, len(shape_epochs) + 1))
    # Shape first, then appearance; epoch/epochs count the current part's whole training.
    assert events.index(shape_epochs[-1]) < events.index(app[0])
    start = next(e for e in events if e["event"] == "start" and e["part"] == "appearance")
    E = start["epochs"]
    assert [e["epoch"] for e in app] == list(range(1, E + 1)) and all(e["epochs"] == E for e in app)
    stages = [e["stage"] for e in app]
    assert stages[0] == "4x4" and stages[-1] == "64x64"
    sizes = [int(s.split("x")[0]) for s in stages]
    assert sizes == sorted(sizes) and set(sizes) == {4, 8, 16, 32, 64}      # one block added at a time
    for e in app:
        assert 0.0 < e["fade"] <= 1.0 and np.isfinite([e["loss"], e["val_mse"], e["val_psnr"], e["eta_s"]]).all()
    # Each new block fades in (weight rising to 1 over its fade epochs), then the stage stabilises at 1.
    for size in (8, 16, 32, 64):
        fades = [e["fade"] for e in app if e["stage"] == f"{size}x{size}"]
        assert fades[0] < 1.0 and fades == sorted(fades) and fades[-1] == 1.0, (size, fades)
    assert app[-1]["eta_s"] == 0 and app[0]["eta_s"] > 0
    assert start["lods"] == [16, 32, 64] and start["texture_size"] == 64 and start["widths"] == "basis"
    result = events[-1]
    assert result["event"] == "result" and result["parts"] == ["shape", "appearance"]
    assert result["appearance"]["val_psnr"] > 30

    names = {p.name for p in out.iterdir()}
    # What playback reads: no checkpoint, no torch weights (those only with --keep-checkpoint).
    assert names == {"model.json", "shape_encoder.onnx", "shape_decoder.onnx", "latents.npz",
                     "appearance_decoder.onnx", "appearance_space.npz"}
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]       # nothing temporary left
    m = json.loads((out / "model.json").read_text())
    assert m["parts"] == ["shape", "appearance"]
    a = m["appearance"]
    assert a["lods"] == [16, 32, 64] and a["texture_size"] == 64 and a["widths"] == "basis"
    assert a["metrics"]["val_psnr"] == pytest.approx(result["appearance"]["val_psnr"])
    assert a["training"]["stages"][0][0] == 4 and a["training"]["optimizer"] == "adam"
    assert m["files"]["appearance_decoder"] == "appearance_decoder.onnx"
    model = mf.ModelFolder.open(out)
    assert model.has_appearance and model.lods == [16, 32, 64]


def test_decoded_textures_match_the_capture_in_blenders_layout(both, tiny_capture):
    out, _ = both
    model = mf.ModelFolder.open(out)
    cap = Capture.open(tiny_capture)
    dec = AppearanceDecoder(model)
    name = cap.sequences[0].name
    val = model.split[name]["val"]
    mu = model.latents(name)[0]
    mean = np.mean([cap.texture(name, t).astype(np.float64) for t in model.split[name]["train"]], axis=0) / 255
    errs, base, flipped = [], [], []
    for t in val[:4]:
        truth = cap.texture(name, t)
        px = dec.decode(mu[t])
        # The full level is what the handler writes into Image.pixels: compare in that layout directly ...
        np.testing.assert_array_equal(px[..., 3], 1.0)
        d = px - appearance.to_blender_pixels(truth)
        errs.append(float((d[..., :3] ** 2).mean()))
        base.append(float(((mean - truth / 255.0) ** 2).mean()))
        flipped.append(float(((px[..., :3] - truth / 255.0) ** 2).mean()))     # rows taken top-down instead
        # ... and flipped back to the capture's top-down layout.
        assert metrics.psnr(float(((appearance.to_rgb8(px) / 255.0 - truth / 255.0) ** 2).mean())) > 30
        # A lower level is the texture at that size (the box-filtered capture).
        small = dec.decode(mu[t], lod=32)
        ref = appearance.box_down(truth[::-1], 2) / 255.0
        assert metrics.psnr(float(((small[..., :3] - ref) ** 2).mean())) > 30
    # Better than the mean texture on these frames (the margin over it on every frame is the eval test's), and
    # far closer to the capture in Blender's bottom-up layout than to the rows taken the other way round.
    assert np.mean(errs) < np.mean(base)
    assert np.mean(errs) < 0.2 * np.mean(flipped)


def test_eval_reports_texture_figures_and_the_mean_texture_baseline(both, tiny_capture):
    out, _ = both
    r = _cli("eval", out, tiny_capture, "--json", "--no-hausdorff")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    keys = {"tex_mse", "tex_psnr", "tex_ssim"}
    for name, splits in rep["sequences"].items():
        for split in ("train", "val"):
            fig = splits[split]
            assert keys <= set(fig) and "mesh_rmse" in fig
            assert fig["tex_psnr"] == pytest.approx(10 * np.log10(1 / fig["tex_mse"]))
            assert 0 < fig["tex_ssim"] <= 1
    base = rep["baselines"]["mean_texture"]
    for split in ("train", "val"):
        assert keys <= set(rep["overall"][split]) and keys <= set(base[split])
        assert rep["overall"][split]["tex_psnr"] > base[split]["tex_psnr"] + 3
        assert rep["overall"][split]["tex_ssim"] > base[split]["tex_ssim"]
    assert set(base["sequences"]) == set(rep["sequences"])
    near = rep["baselines"]["nearest_texture"]
    assert keys <= set(near["val"]) and set(near["sequences"]) == set(rep["sequences"])
    assert near["train"]["tex_mse"] <= 1e-4         # a training frame's nearest training pose is its own
    assert 0 < near["val"]["tex_ssim"] <= 1
    assert rep["textures"]["size"] == 64
    # What training measured with torch (before 8-bit rounding) is close to what users get.
    m = json.loads((out / "model.json").read_text())
    assert rep["overall"]["val"]["tex_psnr"] == pytest.approx(m["appearance"]["metrics"]["val_psnr"], abs=1.0)
    r = _cli("eval", out, tiny_capture, "--json", "--no-hausdorff", "--no-textures", "--no-baselines")
    assert "tex_mse" not in json.loads(r.stdout)["overall"]["val"]


def test_appearance_alone_adds_the_part_to_a_shape_model_atomically(tiny_capture, tmp_path):
    model_dir = tmp_path / "model"
    r = _cli("train", tiny_capture, model_dir, "--parts", "shape", "--epochs", "5")
    assert r.returncode == 0, r.stderr
    assert [e for e in _events(r.stdout) if e["event"] == "epoch"][0]["part"] == "shape"
    assert not (model_dir / "appearance_decoder.onnx").exists()
    shape_files = {p.name: p.read_bytes() for p in model_dir.iterdir() if p.name != "model.json"}
    before = json.loads((model_dir / "model.json").read_text())
    assert "appearance" not in before

    # SIGTERM during the appearance training: a checkpoint, and the shape model as it was.
    returncode, seen, err = cli_until_sigterm(
        ["train", tiny_capture, model_dir, "--parts", "appearance", "--appearance-epochs", SHORT_APP_EPOCHS],
        lambda seen: sum(e["event"] == "epoch" for e in seen) == 3)
    assert returncode == 128 + signal.SIGTERM, err
    assert seen[-1]["event"] == "cancelled" and seen[-1]["part"] == "appearance"
    assert (model_dir / "appearance_checkpoint.pt").is_file()
    assert json.loads((model_dir / "model.json").read_text()) == before
    assert {n: (model_dir / n).read_bytes() for n in shape_files} == shape_files
    mf.ModelFolder.open(model_dir)                                   # still a working shape model

    r = _cli("train", tiny_capture, model_dir, "--parts", "appearance", "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    events = _events(r.stdout)
    app = [e for e in events if e["event"] == "epoch"]
    start = next(e for e in events if e["event"] == "start")
    assert start["start_epoch"] >= 3 and app[0]["epoch"] == start["start_epoch"] + 1
    assert app[-1]["epoch"] == int(SHORT_APP_EPOCHS) and events[-1]["parts"] == ["appearance"]
    after = json.loads((model_dir / "model.json").read_text())
    assert after["parts"] == ["shape", "appearance"] and after["split"] == before["split"]
    assert {n: (model_dir / n).read_bytes() for n in shape_files} == shape_files     # the same shape part
    assert mf.ModelFolder.open(model_dir).has_appearance
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".")]

    # Retraining the shape alone drops the appearance part (it decoded the old latents).
    r = _cli("train", tiny_capture, model_dir, "--parts", "shape", "--epochs", "3", "--seed", "3")
    assert r.returncode == 0, r.stderr
    assert not mf.ModelFolder.open(model_dir).has_appearance
    assert not (model_dir / "appearance_decoder.onnx").exists()


def _copy_capture(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_bad_appearance_input(tiny_capture, both, tmp_path):
    cap = Capture.open(tiny_capture)
    name = cap.sequences[0].name
    # No shape model to build on.
    msg = _cli_error(_cli("train", tiny_capture, tmp_path / "none", "--parts", "appearance"))
    assert "no trained shape model to build the appearance part on" in msg
    assert not (tmp_path / "none").exists()
    # A shape model of another capture.
    other = _copy_capture(tiny_capture, tmp_path / "other")
    v = np.load(other / name / "vertices.npy")
    np.save(other / name / "vertices.npy", v + np.float32(0.01))
    model = shutil.copytree(both[0], tmp_path / "model")
    msg = _cli_error(_cli("train", other, model, "--parts", "appearance"))
    assert "the shape model was trained on another capture" in msg
    msg = _cli_error(_cli("train", tiny_capture, tmp_path / "m2", "--parts", "colour"))
    assert "--parts colour: choose shape, appearance or shape,appearance" in msg
    msg = _cli_error(_cli("train", tiny_capture, tmp_path / "m2", "--parts", "appearance", "--resume"))
    assert "no unfinished appearance training to resume" in msg

    # Textures: each problem is named before any training starts, and nothing is written.
    bad = _copy_capture(tiny_capture, tmp_path / "bad")
    tex = bad / name / "textures" / "000007.png"
    good = tex.read_bytes()
    cases = [(lambda: tex.unlink(), f"{tex}: texture missing (sequence '{name}', frame 7)"),
             (lambda: pngio.write_png(tex, np.zeros((32, 32, 3), np.uint8)), "texture is 32x32, capture.json says 64x64"),
             (lambda: pngio.write_png(tex, np.zeros((64, 64), np.uint8)), "greyscale texture"),
             (lambda: pngio.write_png(tex, np.zeros((64, 64, 3), np.uint16)), "16-bit texture")]
    for damage, expected in cases:
        damage()
        out = tmp_path / "bad_model"
        msg = _cli_error(_cli("train", bad, out))
        assert expected in msg and str(tex) in msg, msg
        assert not out.exists()
        tex.write_bytes(good)

    meta = json.loads((bad / "capture.json").read_text())
    meta["texture_size"] = [64, 32]
    (bad / "capture.json").write_text(json.dumps(meta))
    msg = _cli_error(_cli("train", bad, tmp_path / "bad_model", "--parts", "shape,appearance"))
    assert "textures are 64x32; appearance training needs square textures" in msg


def test_shape_only_capture_trains_shape_by_default_and_refuses_appearance(tiny_capture, tmp_path):
    cap = Capture.open(tiny_capture)
    bare = tmp_path / "bare"
    with CaptureWriter(bare, fps=cap.fps, joints=cap.joint_names, parents=cap.parents, faces=cap.faces, uv=cap.uv,
                       texture_size=(0, 0)) as w:
        for s in cap.sequences:
            seq = w.add_sequence(s.name, s.frames, with_rotations=True)
            for t in range(s.frames):
                seq.write_frame(t, vertices=cap.vertices(s.name)[t], joints=cap.joints(s.name)[t],
                                rotations=cap.rotations(s.name)[t])
    msg = _cli_error(_cli("train", bare, tmp_path / "m", "--parts", "appearance"))
    assert msg == (f"error: {bare}: a shape-only capture (no textures, texture_size [0, 0]); there is no "
                   "appearance to train (use --parts shape)")
    r = _cli("train", bare, tmp_path / "m", "--epochs", "3")
    assert r.returncode == 0, r.stderr
    events = _events(r.stdout)
    assert {e.get("part") for e in events if e["event"] == "epoch"} == {"shape"}
    assert events[-1]["parts"] == ["shape"]
    assert not mf.ModelFolder.open(tmp_path / "m").has_appearance


def test_both_parts_cancelled_in_the_appearance_keep_the_previous_model_then_resume(both, tiny_capture, tmp_path):
    model_dir = shutil.copytree(both[0], tmp_path / "model")
    before = {p.name: p.read_bytes() for p in model_dir.iterdir() if p.name != "checkpoint.pt"}
    returncode, _, err = cli_until_sigterm(
        ["train", tiny_capture, model_dir, "--epochs", "4", "--seed", "5", "--appearance-epochs", SHORT_APP_EPOCHS],
        lambda seen: sum(e["event"] == "epoch" and e["part"] == "appearance" for e in seen) == 2)
    assert returncode == 128 + signal.SIGTERM, err
    # The new shape part waits inside the folder; the previous model (both parts) is untouched and opens.
    assert (model_dir / ".pending-shape" / "model.json").is_file()
    assert {n: (model_dir / n).read_bytes() for n in before} == before
    assert mf.ModelFolder.open(model_dir).has_appearance

    r = _cli("train", tiny_capture, model_dir, "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    events = _events(r.stdout)
    assert {e["part"] for e in events if e["event"] == "epoch"} == {"appearance"}     # the shape is not redone
    assert events[-1]["parts"] == ["shape", "appearance"]
    names = {q.name for q in model_dir.iterdir()}
    assert ".pending-shape" not in names and "appearance_checkpoint.pt" not in names
    m = json.loads((model_dir / "model.json").read_text())
    assert m["training"]["seed"] == 5 and m["parts"] == ["shape", "appearance"]     # the new shape part
    assert (model_dir / "latents.npz").read_bytes() != before["latents.npz"]
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".")]
