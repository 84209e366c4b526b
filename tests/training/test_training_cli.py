"""``python -m deep4d_addon train``: JSON lines, the model folder it writes, cancelling and resuming, bad input."""
import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow        # every test here trains

from _support import ROOT, cli, cli_until_sigterm, events as _events  # noqa: E402
from deep4d_addon.model import modelfile as mf
from deep4d_addon import synth
from deep4d_addon.io.capture import Capture

EPOCH_KEYS = {"event", "epoch", "epochs", "loss", "recon", "kl", "val_rmse", "best_val_rmse", "eta_s", "elapsed_s"}


@pytest.fixture(scope="session")
def tiny(tiny_capture):
    return tiny_capture


def _cli(*args, env=None, timeout=300):
    return cli(*args, env=env, timeout=timeout)


@pytest.fixture(scope="session")
def trained(tiny, tmp_path_factory):
    """The default parts (shape and appearance: the tiny capture has textures), a short shape budget."""
    out = tmp_path_factory.mktemp("train_cli_model") / "model"
    r = _cli("train", tiny, out, "--preset", "tiny", "--epochs", "6", "--appearance-epochs", "9")
    assert r.returncode == 0, r.stderr
    return out, _events(r.stdout)


def test_train_prints_json_lines_and_writes_the_model_folder(trained, tiny):
    out, events = trained
    kinds = [e["event"] for e in events]
    assert kinds[0] == "start" and kinds[-1] == "result"
    assert events[0]["part"] == "shape" and events[-1]["parts"] == ["shape", "appearance"]
    epochs = [e for e in events if e["event"] == "epoch" and e["part"] == "shape"]
    assert [e["epoch"] for e in epochs] == list(range(1, 7))
    for e in epochs:
        assert EPOCH_KEYS <= set(e) and e["epochs"] == 6
        assert np.isfinite([e["loss"], e["recon"], e["kl"], e["val_rmse"]]).all()
        assert e["best_val_rmse"] <= e["val_rmse"] + 1e-12
    assert "checkpoint" in kinds
    result = events[-1]
    # The best epoch's validation RMSE, or better: a corrective model's gate, chosen on the validation frames after
    # training, may lower it, or give up to 0.2% of it for a gate that falls back to the base sooner
    # (training/gates.py ShapeGates.choose_gate).
    best = min(e["val_rmse"] for e in epochs)
    assert result["model_dir"] == str(out) and 0 < result["val_rmse"] <= best * 1.002 + 1e-9

    names = {p.name for p in out.iterdir()}
    # What playback reads, no training file (those stay only with --keep-checkpoint).
    assert names == {"model.json", "shape_encoder.onnx", "shape_decoder.onnx", "latents.npz",
                     "appearance_decoder.onnx", "appearance_space.npz"}
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]     # no temporary folders left
    m = json.loads((out / "model.json").read_text())
    assert m["format"] == "deep4d-model" and m["version"] == 1 and m["variant"] == "corrective"
    assert m["torch"] and m["deep4d"] and len(m["capture"]["checksum"]) == 64
    assert m["capture"]["joints"] == 22 and m["metrics"]["val_rmse"] == pytest.approx(result["val_rmse"])
    assert len(m["input"]["mean"]) == len(m["input"]["std"]) == m["network"]["in_dim"]
    cap = Capture.open(tiny)
    assert set(m["split"]) == set(cap.sequence_names)
    for s in cap.sequences:
        sp = m["split"][s.name]
        assert sorted(sp["train"] + sp["val"] + sp["test"]) == list(range(s.frames))
        assert abs(len(sp["val"]) - 0.2 * s.frames) <= 1 and abs(len(sp["test"]) - 0.15 * s.frames) <= 1
    assert m["protocol"]["kind"] == "random" and "near_duplicates" in m["split_report"]
    model = mf.ModelFolder.open(out)
    assert model.file("decoder").stat().st_size < 20e6


def test_sigterm_keeps_a_checkpoint_and_the_previous_model_then_resume_finishes(trained, tiny, tmp_path):
    previous, _ = trained
    model_dir = shutil.copytree(previous, tmp_path / "model")
    before = {p.name: p.read_bytes() for p in model_dir.iterdir() if p.name != "checkpoint.pt"}
    returncode, seen, err = cli_until_sigterm(
        ["train", tiny, model_dir, "--preset", "tiny", "--epochs", "5000", "--seed", "7", "--parts", "shape"],
        lambda seen: sum(e["event"] == "epoch" for e in seen) == 2, timeout=120)
    assert returncode == 128 + signal.SIGTERM, err
    assert seen[-1]["event"] == "cancelled" and seen[-1]["signal"] == "SIGTERM"
    assert err.strip().splitlines()[-1].startswith("error: training cancelled by SIGTERM")
    ckpt = model_dir / "checkpoint.pt"
    assert str(ckpt) == seen[-1]["checkpoint"] and ckpt.is_file()
    # The model that was there is untouched.
    assert {p.name: p.read_bytes() for p in model_dir.iterdir() if p.name != "checkpoint.pt"} == before
    import torch
    state = torch.load(ckpt, weights_only=True)
    stopped_at = state["epoch"]
    assert stopped_at >= 2 and state["seed"] == 7

    r = _cli("train", tiny, model_dir, "--resume", "--epochs", str(stopped_at + 3), "--parts", "shape")
    assert r.returncode == 0, r.stderr
    events = _events(r.stdout)
    assert events[0]["start_epoch"] == stopped_at
    assert [e["epoch"] for e in events if e["event"] == "epoch"] == list(range(stopped_at + 1, stopped_at + 4))
    m = json.loads((model_dir / "model.json").read_text())
    assert m["training"]["seed"] == 7 and m["training"]["epochs_run"] == stopped_at + 3
    mf.ModelFolder.open(model_dir)


def test_without_torch_the_command_says_which_python(tiny, tmp_path):
    shadow = tmp_path / "shadow"
    shadow.mkdir()
    (shadow / "torch.py").write_text("raise ImportError('No module named torch')\n")
    env = dict(os.environ, PYTHONPATH=f"{shadow}{os.pathsep}{ROOT}")
    r = _cli("train", tiny, tmp_path / "model", env=env)
    assert r.returncode == 2
    assert r.stderr.strip() == (f"error: PyTorch is not installed in {sys.executable}; choose a training Python "
                                "with torch in the add-on preferences")
    assert not (tmp_path / "model").exists()


def test_bad_train_input(tiny, tmp_path):
    r = _cli("train", tiny, tmp_path / "fresh", "--resume")
    assert r.returncode == 2 and "no checkpoint to resume from" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    other = tmp_path / "photos"
    other.mkdir()
    (other / "holiday.jpg").write_bytes(b"keep me")
    r = _cli("train", tiny, other)
    assert r.returncode == 2 and "not a Deep4D model folder" in r.stderr
    assert (other / "holiday.jpg").read_bytes() == b"keep me"
    r = _cli("train", tmp_path / "no_capture", tmp_path / "m")
    assert r.returncode == 2 and "capture folder not found" in r.stderr


def test_resume_refuses_another_capture(tiny, tmp_path):
    model_dir = tmp_path / "model"          # a finished model that kept its checkpoint
    r = _cli("train", tiny, model_dir, "--parts", "shape", "--preset", "tiny", "--epochs", "1", "--threads", "1",
             "--keep-checkpoint")
    assert r.returncode == 0, r.stderr
    other = tmp_path / "tiny1"
    synth.generate(other, "tiny", seed=1)
    r = _cli("train", other, model_dir, "--resume")
    assert r.returncode == 2 and "different capture" in r.stderr


def test_torchrun_trains_with_two_processes(tiny, tmp_path):
    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    if torchrun is None:
        pytest.skip("torchrun not found beside the interpreter")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([torchrun, "--standalone", "--nproc_per_node", "2", "-m", "deep4d_addon", "train", str(tiny),
                        str(tmp_path / "model"), "--epochs", "3", "--parts", "shape"], capture_output=True, text=True, cwd=ROOT,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    events = _events(r.stdout)
    assert events[0]["world_size"] == 2
    assert sum(e["event"] == "result" for e in events) == 1          # only rank 0 reports
    assert [e["epoch"] for e in events if e["event"] == "epoch"] == [1, 2, 3]
    mf.ModelFolder.open(tmp_path / "model")
