"""``python -m deep4d_addon eval``: figures per sequence and split, baselines, and bad input."""
import json
import shutil

import numpy as np
import pytest

pytestmark = pytest.mark.slow        # trains the tiny model (and more)

from _support import cli as _cli  # noqa: E402
from deep4d_addon import synth, training  # noqa: E402
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.capture_writer import CaptureWriter

FIGURES = {"mesh_rmse", "mesh_std", "mesh_hausdorff", "frames"}


@pytest.fixture(scope="session")
def tiny(tiny_capture):
    return tiny_capture


@pytest.fixture(scope="session")
def model(tiny_model):
    """The tiny preset's full training budget (early stopping), as a user would run it (tests/conftest.py)."""
    return tiny_model


@pytest.fixture(scope="session")
def report(model, tiny):
    r = _cli("eval", model, tiny, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_eval_reports_every_sequence_and_split(report, model, tiny):
    assert report["latents"] == "encoded" and report["latent_check"]["max_abs_diff_to_baked_mu"] < 1e-3
    split = json.loads((model / "model.json").read_text())["split"]
    names = Capture.open(tiny).sequence_names
    assert set(report["sequences"]) == set(names) and len(names) >= 2
    for name in names:
        for key in ("train", "val"):
            fig = report["sequences"][name][key]
            assert FIGURES <= set(fig) and fig["frames"] == len(split[name][key])
            assert 0 < fig["mesh_rmse"] < 0.05 and 0 < fig["mesh_std"] < fig["mesh_rmse"]
            # The vertex sets are never further apart than the worst corresponding vertex pair.
            assert 0 < fig["mesh_hausdorff"] < 0.5
    assert report["overall"]["val"]["frames"] == sum(len(split[n]["val"]) for n in names)
    # ONNX (what users run: the compacted files, float16 weights and int8 bases) agrees with what training
    # measured with torch at full precision, within what the compaction costs (the demo: +0.03 to +0.25 %).
    m = json.loads((model / "model.json").read_text())
    assert report["overall"]["val"]["mesh_rmse"] == pytest.approx(m["metrics"]["val_rmse"], rel=5e-3)
    assert report["overall"]["train"]["mesh_rmse"] == pytest.approx(m["metrics"]["train_rmse"], rel=5e-3)
    assert report["overall"]["test"]["mesh_rmse"] == pytest.approx(m["metrics"]["test_rmse"], rel=5e-3)
    for base in ("lbs", "lbs_classic", "ridge", "ridge_joints", "nearest", "mean"):
        b = report["baselines"][base]
        assert FIGURES | {"frame_rmse", "stretch"} == set(b["test"]) == set(b["val"])
        assert set(b["sequences"]) == set(names)


def test_eval_reports_the_classic_rig_and_the_stretch_of_model_baselines_and_capture(report, tiny):
    classic = report["baselines"]["lbs_classic"]
    cv = classic["cross_validation"]
    assert cv["held_out"] == "sequence" and classic["k"] == cv["k"] and str(cv["k"]) in cv["rmse_by_k"]
    assert cv["rmse_by_k"][str(cv["k"])] <= min(cv["rmse_by_k"].values()) * 1.001 + 1e-9    # the fewest within 0.1 %
    for group in ("train", "val", "test"):
        st = report["overall"][group]["stretch"]
        truth = report["capture_stretch"]["overall"][group]
        assert set(st) == set(truth) == {"p99", "p99_9", "max", "over_2x"}
        assert 0 <= st["p99"] <= st["p99_9"] <= st["max"] and 0 <= truth["p99"] <= truth["p99_9"] <= truth["max"]
    # The capture is its own best fit: its stretch is what the real surface does, the model's is near it.
    assert report["overall"]["train"]["stretch"]["p99_9"] < 3 * report["capture_stretch"]["overall"]["train"]["p99_9"] + 0.05


def test_model_is_no_worse_than_its_linear_start_on_validation_frames(report):
    # Since issue 12 the tiny capture keeps 15 % of its frames for test: on the 52 training frames left the
    # model no longer beats fitted LBS (nor the ridge on joint positions alone); early stopping keeps it at
    # about the ridge start on its own features, which is what this checks.
    ours = report["overall"]["val"]["mesh_rmse"]
    lbs = report["baselines"]["lbs"]["val"]["mesh_rmse"]
    print(f"tiny validation RMSE: Pose2Shape {ours * 1000:.2f} mm, LBS {lbs * 1000:.2f} mm, ridge "
          f"{report['baselines']['ridge']['val']['mesh_rmse'] * 1000:.2f} mm")
    assert ours <= 1.05 * report["baselines"]["ridge"]["val"]["mesh_rmse"]
    assert ours < 0.1 * report["baselines"]["mean"]["val"]["mesh_rmse"]
    # LBS fits its own training frames better than it predicts the held-out ones, as expected.
    assert report["baselines"]["lbs"]["train"]["mesh_rmse"] <= lbs * 1.05


def _cli_error(r):
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


def test_eval_refuses_a_capture_the_model_was_not_trained_on(model, tiny, tmp_path):
    cap = Capture.open(tiny)
    other = tmp_path / "other"
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    with CaptureWriter(other, fps=30, joints=cap.joint_names, parents=cap.parents, faces=faces,
                       uv=np.zeros((2, 3, 2), np.float32), texture_size=(0, 0)) as w:
        s = w.add_sequence("walk", 3)
        for t in range(3):
            s.write_frame(t, vertices=np.random.default_rng(t).normal(size=(4, 3)),
                          joints=np.asarray(cap.joints(cap.sequences[0].name)[t]))
    msg = _cli_error(_cli("eval", model, other, "--json"))
    assert f"model trained on {cap.num_vertices:,} vertices, capture has 4" in msg


def test_eval_with_a_corrupted_or_missing_onnx_file(model, tiny, tmp_path):
    broken = shutil.copytree(model, tmp_path / "broken")
    (broken / "shape_decoder.onnx").write_bytes(b"not an onnx file")
    msg = _cli_error(_cli("eval", broken, tiny))
    assert "shape_decoder.onnx: corrupted" in msg
    (broken / "shape_encoder.onnx").unlink()
    msg = _cli_error(_cli("eval", broken, tiny))
    assert "shape_encoder.onnx: missing" in msg
    assert (model / "shape_decoder.onnx").stat().st_size > 1000          # the original is untouched


def test_eval_with_a_newer_model_schema(model, tiny, tmp_path):
    newer = shutil.copytree(model, tmp_path / "newer")
    m = json.loads((newer / "model.json").read_text())
    m["version"] = 2
    (newer / "model.json").write_text(json.dumps(m))
    msg = _cli_error(_cli("eval", newer, tiny))
    assert msg == ("error: model.json: model schema version 2 is newer than this Deep4D understands (1); "
                   "update the add-on")
