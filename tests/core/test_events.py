"""The JSON-lines events, defined once in ``deep4d_addon/core/events.py``: what commands print follows the schema,
and the one progress text the console, Blender's console and the panel show."""
import io
import json

import pytest

from _support import cli, events as _events
from deep4d_addon.core import events
from deep4d_addon.core.events import check_event, event_problems, progress_fraction, progress_text
from deep4d_addon.core.progress import ConsoleProgress, JsonProgress

SHAPE_EPOCH = {"event": "epoch", "part": "shape", "epoch": 3, "epochs": 200, "loss": 0.01, "recon": 0.009,
               "kl": 210.0, "val_rmse": 0.00425, "best_val_rmse": 0.00425, "best_epoch": 3, "lr": 0.001,
               "eta_s": 31.4, "elapsed_s": 2.3}
APPEARANCE_EPOCH = {"event": "epoch", "part": "appearance", "epoch": 7, "epochs": 15, "stage": "64x64",
                    "fade": 0.5, "loss": 0.002, "recon": 0.002, "val_mse": 6e-5, "val_psnr": 42.18,
                    "best_val_psnr": None, "best_epoch": 0, "lr": 0.001, "eta_s": 12.6, "elapsed_s": 20.0}


@pytest.mark.slow
def test_every_event_of_a_tiny_training_follows_the_schema(tiny_shape_cli):
    _, printed = tiny_shape_cli
    kinds = [check_event(e) for e in printed]
    assert kinds[0] == "start" and kinds[-1] == "result" and kinds.count("epoch") == 3
    assert "stopped" in kinds
    assert [progress_fraction(e) for e in printed if e["event"] == "epoch"] == pytest.approx([1 / 3, 2 / 3, 1])
    for e in printed:
        assert progress_text(e), e


@pytest.mark.slow
def test_every_event_of_a_tiny_two_part_training_follows_the_schema(tiny_capture, tmp_path):
    r = cli("train", tiny_capture, tmp_path / "model", "--preset", "tiny", "--epochs", "3",
            "--appearance-epochs", "9")
    assert r.returncode == 0, r.stderr
    printed = _events(r.stdout)
    kinds = [(check_event(e), e.get("part")) for e in printed]
    for seen in [("start", "appearance"), ("epoch", "appearance"), ("checkpoint", "appearance"),
                 ("progress", "appearance"), ("stopped", "shape"), ("result", None)]:
        assert seen in kinds


def test_every_event_of_synth_follows_the_schema(tmp_path):
    r = cli("synth", tmp_path / "cap", "--preset", "tiny", "--json-progress")
    assert r.returncode == 0, r.stderr
    printed = _events(r.stdout)
    assert {check_event(e) for e in printed} == {"progress", "result"}
    assert printed[-1]["event"] == "result"


def test_progress_text_of_representative_events():
    assert progress_text(SHAPE_EPOCH) == "shape epoch 3/200, validation 4.2 mm, 31 s left"
    assert progress_text(APPEARANCE_EPOCH) == "appearance epoch 7/15 (64x64), validation 42.2 dB, 13 s left"
    assert progress_text({"event": "progress", "stage": "import", "done": 12, "total": 40}) == "import 12/40"
    assert progress_text({"event": "progress", "stage": "import", "done": 12, "total": 40, "eta_s": 5.4}) == \
        "import 12/40, 5 s left"
    assert progress_text({"event": "progress", "stage": "import", "done": 40, "total": 40, "elapsed_s": 1.26}) == \
        "import 40/40 in 1.3 s"
    assert progress_text({"event": "progress", "part": "appearance", "stage": "read textures", "done": 200,
                          "total": 480}) == "appearance read textures 200/480"
    assert progress_text({"event": "progress", "stage": "prepare", "done": 0, "total": 0}) == "prepare"
    assert progress_text({"event": "start", "part": "shape", "epochs": 200, "start_epoch": 0}) == \
        "shape starting, 200 epochs"
    assert progress_text({"event": "start", "part": "shape", "epochs": 200, "start_epoch": 35}) == \
        "shape resuming at epoch 35/200"
    assert progress_text({"event": "checkpoint", "part": "shape", "epoch": 5, "path": "/m/checkpoint.pt"}) == \
        "shape checkpoint saved at epoch 5"
    assert progress_text({"event": "stopped", "part": "shape", "epoch": 88, "reason": "early stopping",
                          "best_epoch": 48}) == "shape stopped at epoch 88 (early stopping), best epoch 48"
    assert progress_text({"event": "cancelled", "part": "shape", "epoch": 4, "signal": "request",
                          "checkpoint": "/m/checkpoint.pt"}) == "shape cancelled at epoch 4, checkpoint saved"
    assert progress_text({"event": "cancelled", "signal": "SIGTERM"}) == "cancelled"
    assert progress_text({"event": "result", "capture": "/c"}) == "done"
    assert progress_text({"event": "something new"}) == ""


def test_progress_fraction():
    assert progress_fraction({"event": "progress", "stage": "s", "done": 3, "total": 12}) == 0.25
    assert progress_fraction({"event": "progress", "stage": "s", "done": 3, "total": 0}) == 0.0
    assert progress_fraction(SHAPE_EPOCH) == pytest.approx(3 / 200)
    assert progress_fraction({"event": "checkpoint", "part": "shape", "epoch": 5, "path": "p"}) is None


def test_check_event_names_what_is_wrong():
    for good in (SHAPE_EPOCH, APPEARANCE_EPOCH, {"event": "cancelled", "signal": "request"},
                 {"event": "result", "anything": [1, 2]}, {"event": "progress", "stage": "eval", "done": 1,
                                                          "total": 2, "eta_s": 3.0}):
        assert check_event(good) == good["event"]
    cases = [
        ({k: v for k, v in SHAPE_EPOCH.items() if k != "val_rmse"}, "epoch: missing 'val_rmse'"),
        ({**SHAPE_EPOCH, "epoch": "3"}, "epoch: 'epoch' should be a int"),
        ({**SHAPE_EPOCH, "epoch": True}, "epoch: 'epoch' should be a int"),
        ({**SHAPE_EPOCH, "surprise": 1}, "keys not in the schema: 'surprise'"),
        ({**SHAPE_EPOCH, "part": "hair"}, "part 'hair' is not one of"),
        ({"event": "cancelled", "signal": "SIGKILL"}, "signal 'SIGKILL' is not one of"),
        ({"event": "stopped", "part": "shape", "epoch": 3, "reason": "bored", "best_epoch": 1}, "reason 'bored'"),
        ({"event": "progres", "stage": "s"}, "unknown event 'progres'"),
        ([1, 2], "not a JSON object"),
    ]
    for obj, message in cases:
        with pytest.raises(ValueError, match=message.replace("(", r"\(")):
            check_event(obj)
    assert len(event_problems({"event": "checkpoint"})) == 3


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_console_and_json_reporters_show_the_same_text():
    """The CLI's human lines are progress_text of the very events JsonProgress prints; both throttle."""
    out, err = io.StringIO(), io.StringIO()
    clock = FakeClock()
    js, console = JsonProgress(out, min_interval=1.0), ConsoleProgress(err, min_interval=1.0)
    js.clock = console.clock = clock
    for done in range(11):
        js("import", done, 10)
        console("import", done, 10)
        clock.now += 0.4
    printed = [json.loads(line) for line in out.getvalue().splitlines()]
    for e in printed:
        check_event(e)
    assert [e["done"] for e in printed] == [0, 3, 6, 9, 10]        # every second, and the last
    assert err.getvalue().splitlines() == [progress_text(e) for e in printed]
    assert err.getvalue().splitlines()[1] == "import 3/10, 3 s left"
    assert err.getvalue().splitlines()[-1] == "import 10/10 in 4.0 s"


def test_emit_prints_one_flushed_line():
    class Stream(io.StringIO):
        flushed = 0

        def flush(self):
            self.flushed += 1
            super().flush()

    s = Stream()
    events.emit({"event": "cancelled", "signal": "request"}, s)
    assert s.getvalue() == '{"event": "cancelled", "signal": "request"}\n' and s.flushed == 1
