"""The one training loop: each check it shares runs for BOTH parts (shape and appearance), so the two cannot
drift apart again.  Cancel (a request, as the Blender side sends it), the checkpoint and the untouched previous
model, resume from it, checkpoints refused (unreadable, other format or version, other capture), ``--device
cuda`` without CUDA; and no function in deep4d_addon/training/ over 150 lines."""
import ast
import shutil
import signal

import pytest

from _support import ROOT

import torch

from deep4d_addon.model import modelfile as mf
from deep4d_addon import training
from deep4d_addon.io.capture import Capture
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.training import loop as training_loop  # noqa: E402

PARTS = ["shape", "appearance"]
SHAPE_EPOCHS = 3
APP_EPOCHS = 10            # 64^2 grows through 9 phases, one epoch each at least
CKPT = {"shape": mf.CHECKPOINT, "appearance": mf.APPEARANCE_CHECKPOINT}
FORMAT = {"shape": training.CHECKPOINT_FORMAT, "appearance": training.APPEARANCE_CHECKPOINT_FORMAT}


def _quiet(e):
    pass


def run_part(part, capture, model_dir, **kw):
    """One part through ``training.train``, with short budgets and one thread (torch was imported before
    ``training.import_torch`` could set OMP_WAIT_POLICY, and spinning threads crawl on a busy machine)."""
    kw.setdefault("emit", _quiet)
    kw.setdefault("threads", 1)
    if part == "shape":
        kw.setdefault("epochs", SHAPE_EPOCHS)
    else:
        kw.setdefault("appearance_epochs", APP_EPOCHS)
    return training.train(capture, model_dir, parts=part, preset="tiny", **kw)


def resume_part(part, capture, model_dir):
    """The part's own training function resuming from MODEL_DIR's checkpoint (where the shared checks are)."""
    if part == "shape":
        return training.train_shape(capture, model_dir, resume=True, emit=_quiet, threads=1)
    return training.train_appearance(Capture.open(capture), model_dir, model_dir, resume=True, emit=_quiet,
                                     threads=1)


def snapshot(folder):
    """{relative path: bytes} of every file under ``folder`` ({} if it does not exist)."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def shape_model(tiny_capture, tmp_path_factory):
    """A short shape training: the previous model the tests keep, and what the appearance part builds on."""
    out = tmp_path_factory.mktemp("loop_shape") / "model"
    run_part("shape", tiny_capture, out)
    return out


@pytest.fixture(scope="module")
def cancelled(tiny_capture, shape_model, tmp_path_factory):
    """part -> a training of that part cancelled by request after its first epoch, in a copy of ``shape_model``
    (made once per part; treat as read-only): {"model_dir", "before" (its files before), "events", "error"}."""
    runs = {}

    def get(part):
        if part not in runs:
            model_dir = shutil.copytree(shape_model, tmp_path_factory.mktemp(f"loop_cancel_{part}") / "model")
            before = snapshot(model_dir)
            events, watches = [], []

            class Watch(training.CancelWatch):
                def __enter__(self):
                    watches.append(self)
                    return super().__enter__()

            def emit(e):
                events.append(e)
                if e["event"] == "epoch" and e["part"] == part and e["epoch"] == 1:
                    watches[-1].request()          # what a "cancel" line on stdin does

            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(training_loop, "CancelWatch", Watch)
                with pytest.raises(training.Cancelled) as error:
                    run_part(part, tiny_capture, model_dir, emit=emit, **({"epochs": 50} if part == "shape" else {}))
            runs[part] = {"model_dir": model_dir, "before": before, "events": events, "error": error.value}
        return runs[part]
    return get


@pytest.mark.slow
@pytest.mark.parametrize("part", PARTS)
def test_cancel_writes_the_checkpoint_and_keeps_the_previous_model(part, cancelled):
    run = cancelled(part)
    model_dir, ckpt = run["model_dir"], run["model_dir"] / CKPT[part]
    assert run["events"][-1] == {"event": "cancelled", "epoch": 1, "signal": "request", "checkpoint": str(ckpt),
                                 "part": part}
    assert [e["epoch"] for e in run["events"] if e["event"] == "epoch"] == [1]
    err = run["error"]
    assert err.signum == signal.SIGTERM and err.exit_status == 143
    assert str(err) == (f"training cancelled by request; checkpoint saved at {ckpt} (run train again with --resume "
                        "to continue)")
    state = torch.load(ckpt, weights_only=True)
    assert state["format"] == FORMAT[part] and state["version"] == 1 and state["epoch"] == 1
    assert state["stopped"] is None and len(state["history"]) == 1
    # Every file of the previous model is as it was (the shape part's checkpoint.pt is the new checkpoint).
    after = snapshot(model_dir)
    assert {n: b for n, b in after.items() if n != CKPT[part]} == \
           {n: b for n, b in run["before"].items() if n != CKPT[part]}
    assert not [p for p in model_dir.parent.iterdir() if p.name.startswith(".")]      # nothing temporary left
    mf.ModelFolder.open(model_dir)


@pytest.mark.slow
@pytest.mark.parametrize("part", PARTS)
def test_resume_finishes_from_the_checkpoint(part, cancelled, tiny_capture, tmp_path):
    model_dir = shutil.copytree(cancelled(part)["model_dir"], tmp_path / "model")
    events = []
    result = run_part(part, tiny_capture, model_dir, resume=True, emit=events.append)
    start = next(e for e in events if e["event"] == "start")
    assert start["part"] == part and start["start_epoch"] == 1
    E = SHAPE_EPOCHS if part == "shape" else APP_EPOCHS
    assert [e["epoch"] for e in events if e["event"] == "epoch"] == list(range(2, E + 1))
    assert {e["part"] for e in events} == {part}
    assert events[-1] == {"event": "stopped", "epoch": E, "reason": "epochs", "best_epoch": events[-1]["best_epoch"],
                          "part": part}
    m = mf.ModelFolder.open(model_dir)
    if part == "shape":
        assert result["epochs_run"] == E and m.manifest["training"]["epochs_run"] == E
        assert not (model_dir / mf.CHECKPOINT).exists()          # finished: the checkpoint goes
    else:
        assert result["parts"] == ["appearance"] and result["appearance"]["epochs_run"] == E
        assert m.has_appearance and not (model_dir / mf.APPEARANCE_CHECKPOINT).exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def _spoil(path, case):
    """Make the checkpoint at ``path`` one that must be refused; returns what the message says."""
    if case == "unreadable":
        path.write_bytes(b"not a checkpoint")
        return "unreadable checkpoint"
    ck = torch.load(path, weights_only=True)
    if case == "format":
        ck["format"] = "someone-else's-checkpoint"
        expected = "not a Deep4D"
    elif case == "version":
        ck["version"] = 99
        expected = "of version 99; this Deep4D reads version 1"
    else:
        ck["capture_checksum"] = "0" * 64
        expected = "the checkpoint was trained on a different capture"
    torch.save(ck, path)
    return expected


@pytest.mark.slow
@pytest.mark.parametrize("case", ["unreadable", "format", "version", "capture"])
@pytest.mark.parametrize("part", PARTS)
def test_a_checkpoint_that_does_not_fit_is_refused(part, case, cancelled, tiny_capture, tmp_path):
    model_dir = shutil.copytree(cancelled(part)["model_dir"], tmp_path / "model")
    path = model_dir / CKPT[part]
    expected = _spoil(path, case)
    before = snapshot(model_dir)
    with pytest.raises(Deep4DError) as e:
        resume_part(part, tiny_capture, model_dir)
    assert str(e.value).startswith(f"{path}: ") and expected in str(e.value), str(e.value)
    # Through ``train`` too (an appearance checkpoint that is not one is no unfinished training to resume).
    with pytest.raises(Deep4DError) as e:
        run_part(part, tiny_capture, model_dir, resume=True)
    assert str(e.value).startswith(f"{path}: "), str(e.value)
    assert snapshot(model_dir) == before


@pytest.mark.slow
@pytest.mark.parametrize("part, key, value, expected", [
    ("shape", "variant", "paper", "the checkpoint is of the 'corrective' variant, not 'paper'"),
    ("appearance", "widths", "paper", "the checkpoint is of the 'basis' widths, not 'paper'"),
    ("appearance", "texture_digest", None, "the checkpoint was trained on a different capture"),
])
def test_a_checkpoint_of_another_variant_or_texture_set_is_refused(part, key, value, expected, cancelled,
                                                                   tiny_capture, tmp_path):
    model_dir = shutil.copytree(cancelled(part)["model_dir"], tmp_path / "model")
    path = model_dir / CKPT[part]
    if value is None:                           # the checkpoint's, spoilt: the textures changed since
        ck = torch.load(path, weights_only=True)
        ck[key] = "0" * 64
        torch.save(ck, path)
        kw = {}
    else:                                       # asked for on the command line
        kw = {"variant" if part == "shape" else "appearance_widths": value}
    before = snapshot(model_dir)
    with pytest.raises(Deep4DError) as e:
        run_part(part, tiny_capture, model_dir, resume=True, **kw)
    assert str(e.value).startswith(f"{path}: ") and expected in str(e.value), str(e.value)
    assert snapshot(model_dir) == before


@pytest.mark.parametrize("part", PARTS)
def test_device_cuda_without_cuda_is_refused(part, shape_model, tiny_capture, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    model_dir = shutil.copytree(shape_model, tmp_path / "model") if part == "appearance" else tmp_path / "model"
    before = snapshot(model_dir)
    events = []
    with pytest.raises(Deep4DError) as e:
        run_part(part, tiny_capture, model_dir, device="cuda", emit=events.append)
    assert str(e.value).startswith("--device cuda: no CUDA device is available to the torch in ")
    assert events == [] and snapshot(model_dir) == before
    assert model_dir.exists() == (part == "appearance")


def test_device_must_be_auto_cpu_or_cuda(tiny_capture, shape_model, tmp_path):
    for part in PARTS:
        model_dir = shutil.copytree(shape_model, tmp_path / part)
        with pytest.raises(Deep4DError, match=r"--device 'tpu': choose auto, cpu or cuda"):
            run_part(part, tiny_capture, model_dir, device="tpu")


def test_no_function_in_the_training_package_is_over_150_lines():
    files = sorted((ROOT / "deep4d_addon" / "training").glob("*.py"))
    assert len(files) >= 8
    long = []
    for f in files:
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"), str(f))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 150:
                    long.append(f"{f.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert not long, "\n".join(long)
