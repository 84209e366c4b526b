"""Cancel: SIGTERM, SIGINT, a ``cancel`` line on stdin and the end of stdin all stop a command the same way,
at its next progress point (training: after the current step, with a checkpoint), leaving no temporary
folder and the previous capture or model exactly as it was."""
import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from _support import cli, cli_start, events as _events, tree_digest
from deep4d_addon.core import cancel
from deep4d_addon import cli as engine_cli
from deep4d_addon.io import pngio, importers
from deep4d_addon.core.cancel import Cancelled, CancelWatch
from deep4d_addon.core.events import check_event
from deep4d_addon.core.progress import JsonProgress

FRAMES = 1000       # an import of this many frames takes seconds; a cancel is handled within a frame or two


def write_mesh_folder(folder: Path, frames: int, n: int = 6, tex: int = 128) -> Path:
    """``frames`` OBJ files of a small UV-mapped grid, each with a same-named texture (one PNG, hard links)."""
    folder.mkdir(parents=True)
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    verts = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    vt = "".join(f"vt {x:.4f} {y:.4f}\n" for x, y, _ in verts)
    faces = "".join(f"f {a + 1}/{a + 1} {a + 2}/{a + 2} {a + n + 2}/{a + n + 2}\n"
                    f"f {a + 1}/{a + 1} {a + n + 2}/{a + n + 2} {a + n + 1}/{a + n + 1}\n"
                    for a in (r * n + c for r in range(n - 1) for c in range(n - 1)))
    png = folder.parent / f"{folder.name}-texture.png"
    pngio.write_png(png, np.random.default_rng(0).integers(0, 255, (tex, tex, 3), dtype=np.uint8))
    for t in range(frames):
        v = verts + 0.01 * np.sin(verts * (t + 1))
        (folder / f"frame_{t:04d}.obj").write_text("".join(f"v {x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in v) +
                                                   vt + faces)
        os.link(png, folder / f"frame_{t:04d}.png")
    return folder


def leftovers(folder: Path) -> list:
    """Temporary folders of a capture writer beside or inside ``folder``."""
    found = [p.name for p in folder.parent.iterdir() if p.name.startswith(".")]
    if folder.is_dir():
        found += [p.name for p in folder.iterdir() if p.name.startswith(".")]
    return found


def popen(args, *, stdin_cancel: bool):
    env = dict(os.environ)
    env.pop(cancel.STDIN_ENV, None)
    if stdin_cancel:
        env[cancel.STDIN_ENV] = "1"
    return cli_start(args, env=env, stdin=subprocess.PIPE)


def ask_to_stop(p, how: str) -> None:
    if how == "SIGTERM":
        p.send_signal(signal.SIGTERM)
    elif how == "SIGINT":
        p.send_signal(signal.SIGINT)
    elif how == "message":
        p.stdin.write("cancel\n")
        p.stdin.flush()
    elif how == "stdin closed":
        p.stdin.close()
    else:
        raise ValueError(how)


def run_until(p, stop, how: str, timeout: int = 300):
    """Read JSON lines until ``stop(seen)``, ask the child to stop ``how``, wait for its end.
    Returns (exit status, every JSON line, stderr)."""
    seen = []
    try:
        for line in p.stdout:
            seen.append(json.loads(line))
            if stop(seen):
                ask_to_stop(p, how)
                break
        rest = p.stdout.read()
        err = p.stderr.read()
        p.wait(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
        for s in (p.stdin, p.stdout, p.stderr):
            if s is not None and not s.closed:
                try:
                    s.close()
                except OSError:
                    pass
    return p.returncode, seen + _events(rest), err


# -- the watch -------------------------------------------------------------------------------------------------

def test_a_nested_watch_shares_the_outer_request():
    assert cancel.active() is None
    with CancelWatch(stdin=False, label="import") as outer:
        assert cancel.active() is outer
        with CancelWatch(stdin=False) as inner:       # the training loop's, inside the CLI's
            assert cancel.active() is outer and inner.requested is None
            outer.request("SIGINT", int(signal.SIGINT))
            assert inner.requested == "SIGINT" and inner.signum == signal.SIGINT
            outer.request()                              # the first request wins
            assert inner.requested == "SIGINT"
        assert cancel.active() is outer
        with pytest.raises(Cancelled) as e:
            cancel.check_active(at="import 3/10")
        assert str(e.value) == "import cancelled by SIGINT (at import 3/10)" and e.value.exit_status == 130
    assert cancel.active() is None
    cancel.check_active()                                # outside a watch: nothing to check


def test_a_request_by_message_counts_as_sigterm():
    with CancelWatch(stdin=False, label="eval") as w:
        w.request()
        assert w.requested == cancel.REQUEST
        with pytest.raises(Cancelled) as e:
            w.check()
    assert str(e.value) == "eval cancelled by request" and e.value.exit_status == 143


def test_progress_reporters_are_cancel_points(capfd):
    import io
    out = io.StringIO()
    rep = JsonProgress(out)
    with CancelWatch(stdin=False, label="validate") as w:
        rep("validate", 1, 10)
        w.request("SIGTERM", int(signal.SIGTERM))
        with pytest.raises(Cancelled, match=r"validate cancelled by SIGTERM \(at validate 2/10\)"):
            rep("validate", 2, 10)
    assert [e["done"] for e in _events(out.getvalue())] == [1]
    assert capfd.readouterr().err == "deep4d: cancel requested by SIGTERM; stopping at the next step\n"
    rep("validate", 10, 10)          # no watch: no cancel point
    assert [e["done"] for e in _events(out.getvalue())] == [1, 10]


def test_import_cancelled_between_frames_in_process_leaves_the_previous_capture(tmp_path, monkeypatch, capsys):
    """The CLI's path without a child process: a request at frame 5 of 20 (deterministic)."""
    monkeypatch.delenv(cancel.STDIN_ENV, raising=False)
    src, small = write_mesh_folder(tmp_path / "src", 20, tex=8), write_mesh_folder(tmp_path / "small", 3, tex=8)
    cap = tmp_path / "out" / "capture"
    assert engine_cli.main(["import", str(small), str(cap)]) == 0
    before = tree_digest(cap)
    read_mesh, calls = importers.meshio.read_mesh, []

    def read_and_request(path):
        calls.append(path)
        if len(calls) == 5:
            cancel.active().request()
        return read_mesh(path)

    monkeypatch.setattr(importers.meshio, "read_mesh", read_and_request)
    capsys.readouterr()
    assert engine_cli.main(["import", str(src), str(cap), "--overwrite", "--json-progress"]) == 143
    out, err = capsys.readouterr()
    printed = _events(out)
    for e in printed:
        check_event(e)
    assert printed[-1] == {"event": "cancelled", "signal": "request"}
    assert err.strip().splitlines()[-1] == "error: import cancelled by request (at import 5/20)"
    assert len(calls) == 5 and tree_digest(cap) == before and leftovers(cap) == []
    assert cancel.active() is None


# -- a child process ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def big_source(tmp_path_factory):
    base = tmp_path_factory.mktemp("cancel_import")
    return write_mesh_folder(base / "big", FRAMES), write_mesh_folder(base / "small", 3)


def _first_progress(seen):
    return seen[-1]["event"] == "progress"


@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT", "message", "stdin closed"])
def test_import_over_a_capture_cancelled_leaves_it_and_no_temporary_folder(big_source, tmp_path, how):
    big, small = big_source
    cap = tmp_path / "capture"
    r = cli("import", small, cap)
    assert r.returncode == 0, r.stderr
    before = tree_digest(cap)
    p = popen(["import", big, cap, "--overwrite", "--json-progress"], stdin_cancel=how in ("message", "stdin closed"))
    rc, seen, err = run_until(p, _first_progress, how)
    signum = signal.SIGINT if how == "SIGINT" else signal.SIGTERM
    assert rc == 128 + signum, err
    for e in seen:
        check_event(e)
    assert seen[-1] == {"event": "cancelled", "signal": "request" if how in ("message", "stdin closed") else how}
    assert not any(e["event"] == "result" for e in seen)
    lines = err.strip().splitlines()
    assert lines[-1].startswith("error: import cancelled by ") and " (at import " in lines[-1], err
    assert sum(line.startswith("error:") for line in lines) == 1
    assert any(line.startswith("deep4d: cancel requested") for line in lines), err
    assert tree_digest(cap) == before and leftovers(cap) == []


@pytest.mark.parametrize("how", ["SIGTERM", "message"])
def test_append_cancelled_leaves_the_capture_as_it_was(big_source, tmp_path, how):
    big, small = big_source
    cap = tmp_path / "capture"
    assert cli("import", small, cap).returncode == 0
    before = tree_digest(cap)
    p = popen(["import", big, cap, "--append", "--name", "more", "--json-progress"],
              stdin_cancel=how == "message")
    rc, seen, err = run_until(p, _first_progress, how)
    assert rc == 143, err
    assert tree_digest(cap) == before and leftovers(cap) == []


def test_a_new_capture_cancelled_leaves_nothing(big_source, tmp_path):
    big, _ = big_source
    cap = tmp_path / "new"
    rc, seen, err = run_until(popen(["import", big, cap, "--json-progress"], stdin_cancel=True),
                              _first_progress, "message")
    assert rc == 143, err
    assert not cap.exists() and list(tmp_path.iterdir()) == []


# -- training --------------------------------------------------------------------------------------------------

def _trained_copy(tiny_shape_cli, tmp_path):
    previous, _ = tiny_shape_cli
    model_dir = shutil.copytree(previous, tmp_path / "model")
    return model_dir, {p.name: p.read_bytes() for p in model_dir.iterdir() if p.name != "checkpoint.pt"}


@pytest.mark.slow
@pytest.mark.parametrize("how", ["message", "stdin closed"])
def test_training_cancelled_by_message_saves_a_checkpoint_then_resume_finishes(tiny_capture, tiny_shape_cli,
                                                                               tmp_path, how):
    model_dir, before = _trained_copy(tiny_shape_cli, tmp_path)
    p = popen(["train", tiny_capture, model_dir, "--preset", "tiny", "--epochs", "5000", "--seed", "7",
               "--parts", "shape"], stdin_cancel=True)
    rc, seen, err = run_until(p, lambda seen: seen[-1]["event"] == "epoch", how)
    assert rc == 143, err
    for e in seen:
        check_event(e)
    last = seen[-1]
    assert last["event"] == "cancelled" and last["signal"] == "request" and last["part"] == "shape"
    assert err.strip().splitlines()[-1].startswith("error: training cancelled by request; checkpoint saved")
    ckpt = model_dir / "checkpoint.pt"
    assert last["checkpoint"] == str(ckpt) and ckpt.is_file()
    assert {p.name: p.read_bytes() for p in model_dir.iterdir() if p.name != "checkpoint.pt"} == before
    assert leftovers(model_dir) == []
    import torch
    stopped_at = torch.load(ckpt, weights_only=True)["epoch"]
    assert stopped_at >= 1

    r = cli("train", tiny_capture, model_dir, "--resume", "--epochs", str(stopped_at + 2), "--parts", "shape")
    assert r.returncode == 0, r.stderr
    resumed = _events(r.stdout)
    for e in resumed:
        check_event(e)
    assert resumed[0]["start_epoch"] == stopped_at
    assert [e["epoch"] for e in resumed if e["event"] == "epoch"] == [stopped_at + 1, stopped_at + 2]
    assert json.loads((model_dir / "model.json").read_text())["training"]["epochs_run"] == stopped_at + 2
    assert not ckpt.exists()            # kept while unfinished only: the finished training removed it


# -- killed outright: no clean-up can run, so the next run removes what was left ------------------------------

def test_a_killed_import_leaves_a_folder_that_the_next_run_removes(tmp_path):
    """SIGKILL (or a power cut) runs no handler: the half-built folder stays until the next write beside the
    same target, which removes it because its owner (named in the folder's name) is gone."""
    src = write_mesh_folder(tmp_path / "src", frames=1000)
    out = tmp_path / "cap"
    p = cli_start(["import", src, out, "--json-progress"])
    for line in p.stdout:
        if json.loads(line).get("event") == "progress":
            break
    p.kill()
    p.wait()
    left = [q.name for q in tmp_path.iterdir() if q.name.startswith(".cap.")]
    assert len(left) == 1 and f"-p{p.pid}-" in left[0], left
    r = cli("import", write_mesh_folder(tmp_path / "src2", frames=3), out)
    assert r.returncode == 0, r.stderr
    assert not [q.name for q in tmp_path.iterdir() if q.name.startswith(".")]
    assert (out / "capture.json").is_file()


def test_the_sweep_keeps_running_processes_and_other_hosts_folders(tmp_path):
    from deep4d_addon.core import fileio
    target = tmp_path / "cap"
    host = fileio._host_tag()
    dead = subprocess.Popen(["true"])
    dead.wait()
    names = {f".cap.deep4d-{host}-p{dead.pid}-0123abcd": False,         # ours, its process gone: removed
             f".cap.deep4d-{host}-p{os.getpid()}-0123abcd": True,       # this running process's own
             f".cap.deep4d-{host}-p{os.getppid()}-0123abcd": True,      # a running process's
             f".cap.deep4d-elsewhere-p{dead.pid}-0123abcd": True,       # another host's: never judged here
             ".cap.deep4d-0123abcd": True,                              # an older name without an owner
             f".other.deep4d-{host}-p{dead.pid}-0123abcd": True}        # beside another target
    for n in names:
        (tmp_path / n).mkdir()
    fileio.sweep_leftovers(target)
    assert {n for n in names if (tmp_path / n).exists()} == {n for n, keep in names.items() if keep}


@pytest.mark.slow
def test_a_managed_training_whose_stdout_reader_is_gone_stops_with_its_checkpoint(tiny_capture, tmp_path):
    """Blender closed: the child's stdout and stdin pipes close together. When the next JSON line finds nobody
    reading (before the stdin reader has seen the end), the child still stops at its next step with its
    checkpoint, instead of dying of the broken pipe with nothing saved. Stdin stays open here, so only the
    stdout path can stop it."""
    model_dir = tmp_path / "model"
    p = popen(["train", tiny_capture, model_dir, "--preset", "tiny", "--epochs", "5000", "--parts", "shape"],
              stdin_cancel=True)
    try:
        for line in p.stdout:
            if json.loads(line)["event"] == "epoch":
                break
        p.stdout.close()                                    # the reader is gone; the writer's next line breaks
        err = p.stderr.read()
        p.wait(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
        p.stdin.close()
    assert p.returncode == 143, err
    assert "cancel requested by the end of stdout (the parent process is gone)" in err
    assert "Traceback" not in err
    assert (model_dir / "checkpoint.pt").is_file() and (model_dir / "training.json").is_file()
    assert not (model_dir / "model.json").exists()
