"""Fault corpus of ``train`` and ``eval`` (issue 9 items 2, 3, 7, 8 and 12).

Each case damages a copy of the tiny capture (or of a trained model, or the place a model goes), runs the
command line and checks the exact one-line error (stderr's only line), exit status 2, and that the inputs
and any model saved before are byte-identical afterwards (and that no temporary file or lock is left).

* 2: a model folder is recognised by its manifest only (``model.json``, or ``training.json`` while a first
  training is unfinished): a folder holding a file named ``checkpoint.pt`` among the user's files is refused,
  and a first training cancelled before its model was written still resumes.
* 3: one training at a time per model folder (a lock file beside it, naming its holder; stale locks taken
  over).
* 7: a place that cannot be written fails before training; a write failing later (disk full) is one line too.
  Tests run as root, so ``chmod`` stops nothing: writes are made to fail by ``tests/fault_writes.py`` (in the
  child process, every write under a folder fails with ENOSPC, EROFS or EACCES) or by a path under a regular
  file (ENOTDIR).
* 8: captures that open but hold non-finite or absurd numbers, and models whose own numbers are not finite.
* 12: ``eval`` on a capture other than the model's: another character refused; the same character with other
  frames evaluated in full, under ``novel``, and said so (``capture_match``).
"""
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _support import ROOT, cli, cli_until_sigterm, events, tree_digest


SHAPE = ["--parts", "shape", "--preset", "tiny", "--threads", "1"]
RULE = "every value must be a finite number within +-10000 (metres for positions)"


def one_error(r) -> str:
    """The only line on stderr of a command that failed with status 2."""
    assert r.returncode == 2, f"exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def fault_cli(code, place, *args, globs=()):
    """The command line in a child process where writes under ``place`` fail with ``code`` (fault_writes.py)."""
    return subprocess.run([sys.executable, str(ROOT / "tests" / "fault_writes.py"), code, str(place), *globs, "--",
                           *map(str, args)], capture_output=True, text=True, cwd=ROOT, timeout=600)


def epochs_printed(stdout: str) -> int:
    return sum(e.get("event") == "epoch" for e in events(stdout))


@pytest.fixture
def cap(tiny_capture, tmp_path):
    """A copy of the tiny capture to damage."""
    return Path(shutil.copytree(tiny_capture, tmp_path / "cap"))


@pytest.fixture
def saved_model(tiny_shape_cli, tmp_path):
    """A copy of a trained model (shape part): the previous result a failed training must keep."""
    return Path(shutil.copytree(tiny_shape_cli[0], tmp_path / "place" / "model"))


@pytest.fixture
def unchanged(tiny_capture, tmp_path):
    """Call with no argument before the command, and again after it: the shared capture and everything under
    tmp_path are as they were (no temporary folder or lock left either)."""
    state = {}

    def check():
        now = (tree_digest(tiny_capture), tree_digest(tmp_path))
        if "before" not in state:
            state["before"] = now
        else:
            assert now[0] == state["before"][0], "the shared capture changed"
            assert now[1] == state["before"][1], sorted(set(now[1].items()) ^ set(state["before"][1].items()))
    return check


# -- 2: a model folder is recognised by its manifest only ------------------------------------------------------

def test_a_folder_of_the_users_files_with_a_checkpoint_pt_is_refused(tiny_capture, tmp_path, unchanged):
    user = tmp_path / "user"
    (user / "data").mkdir(parents=True)
    (user / "notes.txt").write_text("the user's notes\n")
    (user / "data" / "x.bin").write_bytes(b"\x00keep")
    (user / "checkpoint.pt").write_bytes(b"not a Deep4D checkpoint")
    unchanged()
    r = cli("train", tiny_capture, user, *SHAPE, "--epochs", "1")
    assert one_error(r) == (f"error: {user}: not a Deep4D model folder (no model.json or training.json); it would "
                            "be replaced (move its files away or choose another folder)")
    assert r.stdout == ""
    unchanged()


@pytest.mark.parametrize("where", ["a capture", "the capture itself", "inside the capture"])
def test_a_model_folder_that_is_a_capture_or_overlaps_it_is_refused(cap, tmp_path, where, unchanged):
    if where == "a capture":
        target = Path(shutil.copytree(cap, tmp_path / "other_capture"))
        expected = f"{target}: a Deep4D capture folder, not a model folder; it would be replaced (choose another " \
                   "folder)"
    elif where == "the capture itself":
        target = cap
        expected = f"{cap}: is the input {cap} (the same folder); choose another output folder"
    else:
        target = cap / "model"
        expected = f"{target}: is inside the input folder {cap}; choose an output folder outside it"
    unchanged()
    assert one_error(cli("train", cap, target, *SHAPE, "--epochs", "1")) == f"error: {expected}"
    unchanged()


@pytest.mark.slow
@pytest.mark.parametrize("part", ["shape", "appearance"])
def test_a_first_training_cancelled_leaves_a_marked_folder_that_resume_finishes(tiny_capture, tmp_path, part):
    model_dir = tmp_path / "model"
    args = ["train", tiny_capture, model_dir, "--preset", "tiny", "--threads", "1", "--epochs", "5000" if part ==
            "shape" else "2", "--appearance-epochs", "9"]
    if part == "shape":
        args += ["--parts", "shape"]
    rc, seen, err = cli_until_sigterm(args, lambda seen: seen[-1]["event"] == "epoch" and seen[-1]["part"] == part,
                                      timeout=300)
    assert rc == 128 + signal.SIGTERM, err
    assert seen[-1]["event"] == "cancelled" and seen[-1]["part"] == part
    names = sorted(p.name for p in model_dir.iterdir())
    assert names == (["checkpoint.pt", "training.json"] if part == "shape" else
                     [".pending-shape", "appearance_checkpoint.pt", "training.json"])
    marker = json.loads((model_dir / "training.json").read_text())
    assert marker["format"] == "deep4d-training" and marker["version"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["model"]           # no lock or temporary folder left

    r = cli("train", tiny_capture, model_dir, "--resume", "--preset", "tiny", "--threads", "1", "--epochs",
            str(seen[-1]["epoch"] + 1) if part == "shape" else "2", "--appearance-epochs", "9",
            *(["--parts", "shape"] if part == "shape" else []))
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in model_dir.iterdir())
    assert "model.json" in names and "training.json" not in names and ".pending-shape" not in names
    assert not {"checkpoint.pt", "appearance_checkpoint.pt", "shape.pt", "appearance.pt"} & set(names)
    assert json.loads((model_dir / "model.json").read_text())["format"] == "deep4d-model"


# -- 3: one training at a time per model folder ----------------------------------------------------------------

def _lock(model_dir: Path) -> Path:
    return model_dir.parent / f".{model_dir.name}.train.lock"


def test_a_training_into_a_locked_folder_is_refused_and_names_the_holder(tiny_capture, tmp_path, unchanged):
    model_dir = tmp_path / "model"
    holder = {"pid": os.getpid(), "host": platform.node(), "started": "2030-01-02T03:04:05Z", "command": "train"}
    _lock(model_dir).write_text(json.dumps(holder))               # a live process (this one) on this host
    unchanged()
    r = cli("train", tiny_capture, model_dir, *SHAPE, "--epochs", "1")
    assert one_error(r) == (f"error: {model_dir}: another training (pid {os.getpid()} on {platform.node()}, since "
                            f"2030-01-02T03:04:05Z) is writing this model folder; wait for it to finish or cancel "
                            f"it (its lock: {_lock(model_dir)})")
    unchanged()


@pytest.mark.slow
def test_two_trainings_into_one_folder_the_second_is_refused_while_the_first_runs(tiny_capture, saved_model):
    first = subprocess.Popen([sys.executable, "-m", "deep4d_addon", "train", str(tiny_capture), str(saved_model),
                              *SHAPE, "--epochs", "5000", "--seed", "1"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        for line in first.stdout:
            if json.loads(line)["event"] == "epoch":
                break
        first.send_signal(signal.SIGSTOP)          # alive and holding the lock, but it cannot finish meanwhile
        holder = json.loads(_lock(saved_model).read_text())
        assert holder["pid"] == first.pid and holder["host"] == platform.node()
        before = tree_digest(saved_model)
        r = cli("train", tiny_capture, saved_model, *SHAPE, "--epochs", "1", "--seed", "2")
        assert one_error(r) == (f"error: {saved_model}: another training (pid {first.pid} on {platform.node()}, "
                                f"since {holder['started']}) is writing this model folder; wait for it to finish "
                                f"or cancel it (its lock: {_lock(saved_model)})")
        assert r.stdout == ""
        first.send_signal(signal.SIGTERM)
        first.send_signal(signal.SIGCONT)
        first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 128 + signal.SIGTERM
    assert not _lock(saved_model).exists()                           # released on the cancel path
    assert {k: v for k, v in tree_digest(saved_model).items() if k != "checkpoint.pt"} == \
           {k: v for k, v in before.items() if k != "checkpoint.pt"}


@pytest.mark.slow
def test_a_stale_lock_is_taken_over(tiny_capture, tmp_path):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    model_dir = tmp_path / "model"
    _lock(model_dir).write_text(json.dumps({"pid": gone.pid, "host": platform.node(), "started": "x"}))
    r = cli("train", tiny_capture, model_dir, *SHAPE, "--epochs", "1")
    assert r.returncode == 0, r.stderr
    assert (model_dir / "model.json").is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["model"]


# -- 7: places that cannot be written --------------------------------------------------------------------------

def test_a_model_folder_under_a_regular_file_fails_before_training(tiny_capture, tmp_path, unchanged):
    (tmp_path / "afile").write_text("a file\n")
    target = tmp_path / "afile" / "model"
    unchanged()
    r = cli("train", tiny_capture, target, *SHAPE, "--epochs", "6")
    assert one_error(r) == (f"error: {target}: cannot write here ({tmp_path / 'afile'} is a file, not a folder); "
                            "choose a model folder in a place you can write to")
    assert r.stdout == ""
    unchanged()


@pytest.mark.parametrize("code, reason", [("EROFS", "Read-only file system"), ("EACCES", "Permission denied"),
                                          ("ENOSPC", "No space left on device")])
def test_a_place_that_cannot_be_written_fails_before_training(tiny_capture, tmp_path, code, reason, unchanged):
    place = tmp_path / "place"
    place.mkdir()
    unchanged()
    r = fault_cli(code, place, "train", tiny_capture, place / "model", *SHAPE, "--epochs", "6")
    assert one_error(r) == (f"error: {place / 'model'}: cannot write here ({reason}); choose a model folder in a "
                            "place you can write to")
    assert r.stdout == ""                                               # not one epoch trained first
    unchanged()


def test_a_read_only_model_folder_fails_before_training(tiny_capture, saved_model, unchanged):
    unchanged()
    r = fault_cli("EROFS", saved_model, "train", tiny_capture, saved_model, *SHAPE, "--epochs", "6")
    assert one_error(r) == (f"error: {saved_model}: cannot write here (Read-only file system); choose a model "
                            "folder in a place you can write to")
    assert r.stdout == ""
    unchanged()


@pytest.mark.slow
def test_disk_full_when_the_model_is_written(tiny_capture, saved_model, unchanged):
    unchanged()
    r = fault_cli("ENOSPC", saved_model.parent, "train", tiny_capture, saved_model, *SHAPE, "--epochs", "1",
                  globs=["*.onnx"])
    assert one_error(r) == (f"error: {saved_model}: cannot write the model folder (No space left on device); the "
                            "previous model, if any, is unchanged")
    assert epochs_printed(r.stdout) == 1
    unchanged()                                                         # the previous model, byte for byte


@pytest.mark.slow
def test_disk_full_when_a_checkpoint_is_written(tiny_capture, saved_model, unchanged):
    unchanged()
    r = fault_cli("ENOSPC", saved_model, "train", tiny_capture, saved_model, *SHAPE, "--epochs", "6",
                  globs=[".checkpoint.pt.*"])
    assert one_error(r) == f"error: {saved_model / 'checkpoint.pt'}: cannot write (No space left on device)"
    assert epochs_printed(r.stdout) == 5                                # the first checkpoint is at epoch 5
    unchanged()


# -- 8: numbers that are not finite, or absurd -----------------------------------------------------------------

def _damage(cap: Path, case: str) -> str:
    """Damage the capture copy; returns the expected message (without "error: ")."""
    from deep4d_addon.io.capture import Capture
    names = Capture.open(cap).joint_names
    if case == "fps 1e999":
        meta = (cap / "capture.json").read_text()
        (cap / "capture.json").write_text(meta.replace('"fps": 30.0', '"fps": 1e999'))
        return f"{cap / 'capture.json'}: field 'fps' is not a finite number"
    seq, kind, frame, item, axis, value = {
        "NaN joint": ("walk", "joints", 7, 3, 1, np.nan),
        "joint at 3e38": ("wave", "joints", 3, 5, 2, 3e38),
        "infinite vertex": ("wave", "vertices", 12, 100, 0, np.inf),
        "vertex at 2e4 m": ("walk", "vertices", 0, 7, 2, -2e4),
        "NaN rotation": ("walk", "rotations", 30, 2, 0, np.nan),
    }[case]
    path = cap / seq / f"{kind}.npy"
    a = np.load(path)
    a[frame, item, axis] = value
    np.save(path, a)
    what = f"vertex {item}" if kind == "vertices" else \
        f"{'joint' if kind == 'joints' else 'the rotation of joint'} {item} ({names[item]})"
    ax = ("wxyz" if kind == "rotations" else "xyz")[axis]
    return f"{path}: sequence {seq!r}, frame {frame}: {what} has {ax} = {value:g}; {RULE}"


DAMAGES = ["NaN joint", "joint at 3e38", "infinite vertex", "vertex at 2e4 m", "NaN rotation", "fps 1e999"]


@pytest.mark.parametrize("case", DAMAGES)
def test_train_refuses_numbers_that_are_not_finite(cap, tmp_path, case, unchanged):
    expected = _damage(cap, case)
    unchanged()
    r = cli("train", cap, tmp_path / "model", *SHAPE, "--epochs", "2")
    assert one_error(r) == f"error: {expected}"
    assert r.stdout == ""
    unchanged()


@pytest.mark.slow
@pytest.mark.parametrize("case", DAMAGES)
def test_eval_refuses_numbers_that_are_not_finite(cap, saved_model, case, unchanged):
    expected = _damage(cap, case)
    unchanged()
    r = cli("eval", saved_model, cap, "--json")
    assert one_error(r) == f"error: {expected}"
    assert r.stdout == ""                                               # no JSON, so no NaN in it
    unchanged()


@pytest.mark.parametrize("flag, value, expected", [
    ("--kl-weight", "nan", "--kl-weight nan: give a finite number, 0 or more"),
    ("--kl-weight", "-1", "--kl-weight -1.0: give a finite number, 0 or more"),
    ("--threads", "0", "--threads 0: give at least 1")])
def test_train_refuses_number_flags_that_would_train_nonsense(tiny_capture, tmp_path, flag, value, expected,
                                                              unchanged):
    unchanged()
    args = [a for a in SHAPE if a not in ("--threads", "1")] if flag == "--threads" else SHAPE
    r = cli("train", tiny_capture, tmp_path / "model", *args, "--epochs", "1", flag, value)
    assert one_error(r) == f"error: {expected}"
    unchanged()


def test_the_capture_manifest_refuses_an_infinite_fps_itself(tmp_path):
    from deep4d_addon.io.capture_format import check_meta
    from deep4d_addon.core.errors import Deep4DError
    meta = {"format": "deep4d-capture", "version": 1, "fps": float("inf"), "joints": ["a"], "parents": [-1],
            "texture_size": [0, 0], "sequences": [{"name": "s", "frames": 1}]}
    for fps in (float("inf"), float("nan"), 0.0, -30.0):
        with pytest.raises(Deep4DError) as e:
            check_meta({**meta, "fps": fps}, tmp_path / "capture.json")
        assert str(e.value) == f"{tmp_path / 'capture.json'}: field 'fps' must be a finite positive number"


@pytest.mark.slow
def test_eval_refuses_a_model_with_an_infinite_number_in_its_manifest(tiny_capture, saved_model, unchanged):
    m = json.loads((saved_model / "model.json").read_text())
    m["input"]["std"][0] = 1e300
    (saved_model / "model.json").write_text(json.dumps(m).replace("1e+300", "1e999"))
    unchanged()
    r = cli("eval", saved_model, tiny_capture, "--json")
    assert one_error(r) == f"error: {saved_model / 'model.json'}: field 'input.std[0]' is not a finite number"
    unchanged()


@pytest.mark.slow
@pytest.mark.parametrize("part", ["shape_encoder.onnx", "shape_decoder.onnx"])
def test_eval_refuses_a_model_whose_weights_are_not_finite(tiny_capture, saved_model, part, unchanged):
    import onnx
    from onnx import numpy_helper
    proto = onnx.load(saved_model / part)
    init = next(i for i in proto.graph.initializer
                if numpy_helper.to_array(i).dtype == np.float32 and numpy_helper.to_array(i).ndim == 2)
    w = numpy_helper.to_array(init).copy()
    w[0, 0] = np.nan
    init.CopyFrom(numpy_helper.from_array(w, init.name))
    onnx.save(proto, saved_model / part)
    split = json.loads((saved_model / "model.json").read_text())["split"]
    frame = 0 if part == "shape_encoder.onnx" else split["walk"]["train"][0]
    unchanged()
    r = cli("eval", saved_model, tiny_capture, "--json", "--no-baselines")
    assert one_error(r) == (f"error: {saved_model / part}: gives values that are not finite (sequence 'walk', "
                            f"frame {frame}); the model's numbers are not finite: train it again")
    assert r.stdout == ""
    unchanged()


@pytest.mark.slow
def test_no_figure_of_eval_is_ever_nan(tiny_capture, tiny_shape_cli, monkeypatch):
    from deep4d_addon.evaluation import evaluate, metrics
    from deep4d_addon.core.errors import Deep4DError
    real = metrics.ErrorStats.result
    monkeypatch.setattr(metrics.ErrorStats, "result", lambda self: {**real(self), "mesh_std": float("nan")})
    with pytest.raises(Deep4DError) as e:
        evaluate.evaluate(tiny_shape_cli[0], tiny_capture, hausdorff=False, baselines=False)
    assert str(e.value) == (f"{tiny_shape_cli[0]}: the figure 'sequences.walk.train.mesh_std' is not a finite "
                            "number; nothing is reported (please report this)")


# -- 12: eval on a capture other than the model's --------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("case", ["skeleton", "triangles", "fps"])
def test_eval_refuses_another_character(cap, saved_model, case, unchanged):
    meta = json.loads((cap / "capture.json").read_text())
    if case == "skeleton":
        meta["parents"][5] = 0
        expected = f"{cap}: the capture's skeleton differs from the model's (the same joint names, another hierarchy " \
                   "of parents)"
    elif case == "fps":
        meta["fps"] = 60.0
        expected = f"{cap}: the capture is 60 fps, the model's pose input (joint velocities) was trained at 30 fps"
    else:
        with np.load(cap / "topology.npz") as z:
            faces, uv = z["faces"][::-1].copy(), z["uv"][::-1].copy()
        np.savez(cap / "topology.npz", faces=faces, uv=uv)
        expected = f"{cap}: the capture's triangles differ from the model's ({len(faces):,} faces trained on, " \
                   f"capture has {len(faces):,} or a different face list)"
    (cap / "capture.json").write_text(json.dumps(meta))
    unchanged()
    assert one_error(cli("eval", saved_model, cap, "--json")) == f"error: {expected}"
    unchanged()


def _eval_json(model_dir, capture):
    r = cli("eval", model_dir, capture, "--json", "--no-hausdorff", "--no-baselines")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.slow
def test_eval_on_another_capture_of_the_same_character_says_so(tiny_shape_cli, tmp_path):
    from deep4d_addon import synth
    other = tmp_path / "tiny_seed1"
    synth.generate(other, "tiny", seed=1)
    model_dir = tiny_shape_cli[0]
    report = _eval_json(model_dir, other)
    trained_on = json.loads((model_dir / "model.json").read_text())["capture"]["path"]
    reason = "other frames than the sequence of this name the model was trained on"
    assert report["capture_match"] == {
        "same_capture": False, "trained_on": trained_on, "missing": [],
        "sequences": {n: {"frames": 40, "trained_frames": 40, "evaluated_as": "novel", "reason": reason}
                      for n in ("walk", "wave")},
        "warnings": [f"the capture is not the one the model was trained on ({trained_on}; the checksums differ): "
                     "only sequences holding exactly the frames it was trained on are grouped by its split",
                     f"sequence 'walk': {reason}; all 40 frames are evaluated as novel motion ('novel')",
                     f"sequence 'wave': {reason}; all 40 frames are evaluated as novel motion ('novel')"]}
    assert set(report["overall"]) == {"novel"} and report["overall"]["novel"]["frames"] == 80


@pytest.mark.slow
def test_eval_of_a_model_trained_on_fewer_frames_evaluates_every_frame_and_says_so(tiny_capture, tmp_path):
    from deep4d_addon import training
    short = Path(shutil.copytree(tiny_capture, tmp_path / "short"))
    for kind in ("vertices", "joints", "rotations"):
        np.save(short / "walk" / f"{kind}.npy", np.load(short / "walk" / f"{kind}.npy")[:20])
    for t in range(20, 40):
        (short / "walk" / "textures" / f"{t:06d}.png").unlink()
    meta = json.loads((short / "capture.json").read_text())
    meta["sequences"][0]["frames"] = 20
    (short / "capture.json").write_text(json.dumps(meta))
    training.train(short, tmp_path / "model", parts="shape", preset="tiny", epochs=2, threads=1, emit=lambda e: None)

    report = _eval_json(tmp_path / "model", tiny_capture)
    match = report["capture_match"]
    assert match["same_capture"] is False
    assert match["sequences"] == {
        "walk": {"frames": 40, "trained_frames": 20, "evaluated_as": "novel",
                 "reason": "40 frames; the model was trained on 20 frames of a sequence of this name"},
        "wave": {"frames": 40, "trained_frames": 40, "evaluated_as": "split"}}
    assert match["warnings"][1:] == ["sequence 'walk': 40 frames; the model was trained on 20 frames of a sequence "
                                     "of this name; all 40 frames are evaluated as novel motion ('novel')"]
    assert {k: v["frames"] for k, v in report["sequences"]["walk"].items()} == {"novel": 40}
    assert sum(v["frames"] for v in report["overall"].values()) == 80       # every frame, none left out


@pytest.mark.slow
def test_eval_on_the_models_own_capture_has_no_warning(tiny_capture, tiny_shape_cli):
    report = _eval_json(tiny_shape_cli[0], tiny_capture)
    assert report["capture_match"]["same_capture"] is True and report["capture_match"]["warnings"] == []
    assert {v["evaluated_as"] for v in report["capture_match"]["sequences"].values()} == {"split"}


# -- 15: a checkpoint that is a pickle of code is refused in our words, and never run ------------------------

class _Runs:
    """Pickled, this asks the unpickler to call ``open(marker, "w")``: proof of running if the marker appears."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_checkpoint_holding_code_is_refused_without_running_it(tiny_capture, tmp_path, unchanged):
    import torch
    from deep4d_addon.model import modelfile as mf
    from deep4d_addon.core.fileio import write_json_atomic
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    write_json_atomic(model_dir / mf.TRAINING_JSON, {"format": mf.TRAINING_FORMAT, "version": 1})
    marker = tmp_path / "ran"
    torch.save({"format": "deep4d-train-checkpoint", "payload": _Runs(marker)}, model_dir / "checkpoint.pt")
    unchanged()
    r = cli("train", tiny_capture, model_dir, "--resume", *SHAPE)
    assert one_error(r) == (f"error: {model_dir / 'checkpoint.pt'}: refused: the file holds Python objects "
                            "(io.open), not only tensors and plain values; Deep4D never loads code from a "
                            "checkpoint (train without --resume)")
    assert not marker.exists()
    unchanged()


def test_a_checkpoint_that_is_no_pickle_is_named_without_torchs_advice(tiny_capture, tmp_path, unchanged):
    from deep4d_addon.model import modelfile as mf
    from deep4d_addon.core.fileio import write_json_atomic
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    write_json_atomic(model_dir / mf.TRAINING_JSON, {"format": mf.TRAINING_FORMAT, "version": 1})
    (model_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")
    unchanged()
    r = cli("train", tiny_capture, model_dir, "--resume", *SHAPE)
    assert one_error(r) == (f"error: {model_dir / 'checkpoint.pt'}: unreadable checkpoint (not a PyTorch checkpoint: "
                            "Unsupported operand 110)")
    unchanged()


# -- issue 23 item 13: one landmark ----------------------------------------------------------------------------
def test_import_refuses_fewer_than_3_landmarks(tmp_path):
    """Before: ``import --landmarks 1`` was accepted, and ``train`` then failed naming a temporary folder and a
    NaN metric (one landmark always sits at the landmarks' centroid, the root: the pose input is all zeros)."""
    from test_faults_data_loss import mesh_folder
    src = mesh_folder(tmp_path / "src")
    r = cli("import", src, tmp_path / "cap", "--landmarks", "1")
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == ["error: argument --landmarks: must be a whole number of at least 3 (landmarks "
                                     "are placed around their centroid), got '1' (see python -m deep4d_addon import "
                                     "--help)"], r.stderr
    assert not (tmp_path / "cap").exists()


def test_train_refuses_a_capture_of_one_landmark_before_writing_anything(tmp_path):
    """A capture imported before the limit (made here with the limit lowered in the importing process):
    ``train`` says why in one line, and neither checkpoint.pt nor training.json (nor any folder) is left."""
    from test_faults_data_loss import mesh_folder
    src, cap, model = mesh_folder(tmp_path / "src"), tmp_path / "cap", tmp_path / "model"
    code = ("import sys\nfrom deep4d_addon import cli\nfrom deep4d_addon.io import importers\nimporters.MIN_LANDMARKS = 1\n"
            "cli.at_least_three = cli.at_least_one\nsys.exit(cli.main(sys.argv[1:]))\n")
    r = subprocess.run([sys.executable, "-c", code, "import", str(src), str(cap), "--landmarks", "1"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert len(json.loads((cap / "capture.json").read_text())["landmarks"]) == 1
    before = tree_digest(tmp_path)
    r = cli("train", cap, model, "--preset", "tiny", "--epochs", "2", timeout=300)
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == [
        f"error: {cap}: its pose input is 1 landmark vertex; training needs at least 3 (their positions around "
        "their centroid are the pose: one is always at it); import it again with --landmarks 3 or more, or with "
        "--skeleton FILE"], r.stderr
    assert tree_digest(tmp_path) == before, "nothing written: no model folder, checkpoint.pt or training.json"
