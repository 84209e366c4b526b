"""What a finished model folder holds (issue 12, item 5): what playback reads and no training file, unless
``train --keep-checkpoint``; an unfinished training keeps its checkpoint; ``--resume`` on a finished model
without one says what to do; a short capture's model is smaller than the capture; ``--preset auto``."""
import json
import shutil
from types import SimpleNamespace

import pytest

from _support import cli, events as _events
from deep4d_addon.model import modelfile as mf
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.training import config

PLAYBACK = {"model.json", "shape_encoder.onnx", "shape_decoder.onnx", "latents.npz"}
SHAPE = ["--parts", "shape", "--preset", "tiny", "--threads", "1"]


def names(folder):
    return {p.name for p in folder.iterdir()}


def folder_bytes(folder):
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error(r):
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


# -- a finished training ---------------------------------------------------------------------------------------

def test_a_finished_shape_training_leaves_only_what_playback_reads(tiny_shape_cli):
    model_dir, events = tiny_shape_cli
    assert names(model_dir) == PLAYBACK
    manifest = json.loads((model_dir / "model.json").read_text())
    assert manifest["files"] == mf.PLAYBACK_FILES
    assert set(events[-1]["files"]) == PLAYBACK
    mf.ModelFolder.open(model_dir)


def test_a_finished_training_of_both_parts_leaves_only_what_playback_reads(tiny_model):
    # The appearance part of a corrective model whose pose gate falls off keeps the training frames' poses and
    # latents too (appearance_space.npz: what its textures fall back to far from them).
    assert names(tiny_model) == PLAYBACK | {"appearance_decoder.onnx", "appearance_space.npz"}
    files = json.loads((tiny_model / "model.json").read_text())["files"]
    assert files == {**mf.PLAYBACK_FILES, "appearance_decoder": mf.APPEARANCE_ONNX,
                     "appearance_space": mf.APPEARANCE_SPACE}
    assert mf.ModelFolder.open(tiny_model).has_appearance


def test_the_model_of_a_short_capture_is_smaller_than_the_capture(tiny_shape_cli, tiny_capture):
    model_dir, _ = tiny_shape_cli
    # 1.34 MB against 1.63 MB (80 frames, 935 vertices); with shape.pt and checkpoint.pt it was 6.6 MB.
    assert folder_bytes(model_dir) < folder_bytes(tiny_capture)


# -- --keep-checkpoint, and --parts appearance on a model -------------------------------------------------------

@pytest.mark.slow
def test_keep_checkpoint_keeps_the_training_files_and_resume_trains_the_model_on(tiny_capture, tmp_path):
    model_dir = tmp_path / "model"
    r = cli("train", tiny_capture, model_dir, *SHAPE, "--epochs", "2", "--keep-checkpoint")
    assert r.returncode == 0, r.stderr
    assert names(model_dir) == PLAYBACK | {"checkpoint.pt", "shape.pt"}
    assert json.loads((model_dir / "model.json").read_text())["files"] == {**mf.PLAYBACK_FILES,
                                                                           **mf.TRAINING_FILES}
    kept = {n: (model_dir / n).read_bytes() for n in ("checkpoint.pt", "shape.pt")}

    # Adding the appearance part needs only model.json, the decoder and the latents; it leaves the shape
    # part's training files as they were, and without the flag writes none of its own.
    r = cli("train", tiny_capture, model_dir, "--parts", "appearance", "--preset", "tiny", "--threads", "1",
            "--appearance-epochs", "9")
    assert r.returncode == 0, r.stderr
    assert names(model_dir) == PLAYBACK | {"appearance_decoder.onnx", "appearance_space.npz", "checkpoint.pt",
                                           "shape.pt"}
    assert {n: (model_dir / n).read_bytes() for n in kept} == kept
    files = json.loads((model_dir / "model.json").read_text())["files"]
    assert files == {**mf.PLAYBACK_FILES, **mf.TRAINING_FILES, "appearance_decoder": mf.APPEARANCE_ONNX,
                     "appearance_space": mf.APPEARANCE_SPACE}

    # The kept checkpoint trains the finished shape part on; that run, without the flag, keeps nothing.
    r = cli("train", tiny_capture, model_dir, "--resume", "--epochs", "4", "--parts", "shape")
    assert r.returncode == 0, r.stderr
    ev = _events(r.stdout)
    assert ev[0]["start_epoch"] == 2 and [e["epoch"] for e in ev if e["event"] == "epoch"] == [3, 4]
    assert names(model_dir) == PLAYBACK
    assert json.loads((model_dir / "model.json").read_text())["training"]["epochs_run"] == 4


@pytest.fixture(scope="module")
def cancelled_in_appearance(tiny_capture, tmp_path_factory):
    """A first training of both parts cancelled by request in its first appearance epoch (read-only)."""
    from deep4d_addon import training
    from deep4d_addon.training import loop as training_loop
    model_dir = tmp_path_factory.mktemp("cancel_app") / "model"
    watches = []

    class Watch(training.CancelWatch):
        def __enter__(self):
            watches.append(self)
            return super().__enter__()

    def emit(e):
        if e["event"] == "epoch" and e["part"] == "appearance":
            watches[-1].request()

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(training_loop, "CancelWatch", Watch)
        with pytest.raises(training.Cancelled):
            training.train(tiny_capture, model_dir, preset="tiny", epochs=2, appearance_epochs=9, threads=1,
                           emit=emit)
    return model_dir


@pytest.mark.slow
@pytest.mark.parametrize("keep", [False, True])
def test_a_cancelled_training_keeps_its_checkpoints_until_a_resume_finishes_it(cancelled_in_appearance,
                                                                             tiny_capture, tmp_path, keep):
    from deep4d_addon import training
    model_dir = shutil.copytree(cancelled_in_appearance, tmp_path / "model")
    # Unfinished: the appearance checkpoint, and the finished shape part waiting with its own training files.
    assert names(model_dir) == {"training.json", ".pending-shape", "appearance_checkpoint.pt"}
    assert {"checkpoint.pt", "shape.pt"} <= names(model_dir / ".pending-shape")

    result = training.train(tiny_capture, model_dir, preset="tiny", resume=True, threads=1, emit=lambda e: None,
                            keep_checkpoint=keep)
    assert result["parts"] == ["shape", "appearance"]
    expected = PLAYBACK | {"appearance_decoder.onnx", "appearance_space.npz"} | ({"checkpoint.pt", "shape.pt",
                                                                                "appearance.pt"}
                                                           if keep else set())
    assert names(model_dir) == expected and set(result["files"]) == expected
    files = json.loads((model_dir / "model.json").read_text())["files"]
    assert set(files.values()) == expected - {"model.json"}
    mf.ModelFolder.open(model_dir)


# -- --resume with nothing to resume ------------------------------------------------------------------------

@pytest.mark.parametrize("parts", [["--parts", "shape"], []])
def test_resume_of_a_finished_model_without_a_checkpoint_says_what_to_do(tiny_shape_cli, tiny_capture, tmp_path,
                                                                        parts):
    model_dir = shutil.copytree(tiny_shape_cli[0], tmp_path / "model")
    before = snapshot(model_dir)
    msg = one_error(cli("train", tiny_capture, model_dir, "--resume", *parts))
    assert msg == (f"error: {model_dir / 'checkpoint.pt'}: no checkpoint to resume from: the training of the model "
                   f"in {model_dir} finished, and a finished training removes its checkpoint unless trained with "
                   "--keep-checkpoint; train without --resume to train it again from the start (with "
                   "--keep-checkpoint to be able to continue it later with --resume --epochs N)")
    assert snapshot(model_dir) == before


def test_resume_of_a_finished_appearance_part_says_it_is_finished(tiny_model, tiny_capture, tmp_path):
    model_dir = shutil.copytree(tiny_model, tmp_path / "model")
    before = snapshot(model_dir)
    msg = one_error(cli("train", tiny_capture, model_dir, "--resume", "--parts", "appearance"))
    assert msg == (f"error: {model_dir / 'appearance_checkpoint.pt'}: no unfinished appearance training to resume "
                   f"(the appearance part of {model_dir} is finished, and a finished part is not continued: train "
                   "--parts appearance without --resume to train it again)")
    assert snapshot(model_dir) == before


def test_resume_into_a_new_folder_still_says_train_without_resume(tiny_capture, tmp_path):
    msg = one_error(cli("train", tiny_capture, tmp_path / "new", "--resume", *SHAPE))
    assert msg == f"error: {tmp_path / 'new' / 'checkpoint.pt'}: no checkpoint to resume from (train without --resume)"


# -- --preset auto ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("frames", [2, 80, 180, 299, 300, 600, 1800, 100_000])
def test_auto_preset_is_demo_at_every_capture_size(frames):
    # tiny was no faster than demo below 300 frames, full slower everywhere (measured beside choose_preset).
    assert config.choose_preset(SimpleNamespace(total_frames=frames), "auto") == "demo"


def test_a_named_preset_is_kept_and_an_unknown_one_refused():
    capture = SimpleNamespace(total_frames=80)
    for preset in config.PRESETS:
        assert config.choose_preset(capture, preset) == preset
    with pytest.raises(Deep4DError, match=r"--preset 'huge': choose auto, tiny, demo, full"):
        config.choose_preset(capture, "huge")
