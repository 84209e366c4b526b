"""Fault corpus, issue 23 items 14 and 15: platform cases simulated on Linux.

* 14: the liveness probe (``fileio.pid_alive``, the one place) never signals the process it asks about.
  Before, ``os.kill(pid, 0)`` was called on every platform; on Windows signal 0 is CTRL_C_EVENT (Ctrl+C to a
  console process group, perhaps the caller's own) and any other number terminates the process.  On Windows
  it is now OpenProcess + GetExitCodeProcess; the tests mock kernel32 and fail on any ``os.kill``.
* 15: sequence names that differ only in case (``walk`` and ``WALK``: one folder on Windows and macOS) are
  refused wherever they meet, by a name check that never asks the disk.  Before, ``--append --name WALK``
  beside ``walk`` was accepted.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from _support import cli, tree_digest
from deep4d_addon.core import fileio
from deep4d_addon.io.capture import Capture
from deep4d_addon.core.errors import Deep4DError
from test_faults_data_loss import capture, mesh_folder

STILL_ACTIVE, ACCESS_DENIED, INVALID_PARAMETER = 259, 5, 87


class FakeKernel32:
    """OpenProcess / GetExitCodeProcess / CloseHandle of a made-up process table: {pid: exit code, or
    "denied" (someone else's process), or "query fails"}."""

    def __init__(self, table):
        self.table, self.error, self.calls, self.open = table, 0, [], set()

    def OpenProcess(self, access, inherit, pid):
        self.calls.append(("OpenProcess", access, inherit, pid))
        state = self.table.get(pid)
        if state is None or state == "denied":
            self.error = INVALID_PARAMETER if state is None else ACCESS_DENIED
            return 0
        handle = 1000 + pid
        self.open.add(handle)
        return handle

    def GetExitCodeProcess(self, handle, code_ptr):
        self.calls.append(("GetExitCodeProcess", handle))
        state = self.table[handle - 1000]
        if state == "query fails":
            return 0
        code_ptr.contents.value = state
        return 1

    def CloseHandle(self, handle):
        self.calls.append(("CloseHandle", handle))
        self.open.discard(handle)
        return 1


@pytest.fixture
def windows(monkeypatch):
    """The Windows branch with kernel32 mocked; any os.kill fails the test."""
    k32 = FakeKernel32({11: STILL_ACTIVE, 12: 0, 13: "denied", 14: "query fails", os.getpid(): STILL_ACTIVE})

    def no_kill(*a):
        raise AssertionError(f"os.kill{a} called: on Windows that sends Ctrl+C or terminates the process")
    monkeypatch.setattr(fileio, "_ON_WINDOWS", True)
    monkeypatch.setattr(fileio, "_kernel32", lambda: (k32, lambda: k32.error))
    monkeypatch.setattr(os, "kill", no_kill)
    return k32


@pytest.mark.parametrize("pid, alive", [(11, True), (12, False), (13, True), (14, True), (99, False)],
                         ids=["running", "exited", "someone else's", "exit code unreadable", "no such process"])
def test_the_windows_probe_queries_and_never_signals(windows, pid, alive):
    assert fileio.pid_alive(pid) is alive
    assert windows.calls[0] == ("OpenProcess", 0x1000, False, pid)      # PROCESS_QUERY_LIMITED_INFORMATION
    assert windows.open == set(), "every handle opened is closed"


@pytest.mark.parametrize("pid", [0, -1, True, "12"])
def test_no_process_for_pids_that_are_no_pids(windows, pid):
    assert fileio.pid_alive(pid) is False
    assert windows.calls == []


def test_the_leftover_sweep_on_windows_removes_a_dead_pids_folder_and_keeps_a_live_ones(windows, tmp_path):
    target = tmp_path / "cap"
    dead = fileio.build_dir_beside(target, "deep4d")
    live = Path(str(dead).replace(str(os.getpid()), "11"))
    gone = Path(str(dead).replace(str(os.getpid()), "12"))
    dead.rename(gone)
    live.mkdir()
    removed = fileio.sweep_leftovers(target)
    assert [Path(p).name for p in removed] == [gone.name], removed
    assert live.is_dir() and not gone.exists()
    assert ("OpenProcess", 0x1000, False, 12) in windows.calls


def test_the_posix_probe_on_this_machine():
    assert fileio.pid_alive(os.getpid()) is True
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    assert fileio.pid_alive(p.pid) is False


def test_off_windows_kernel32_is_never_asked(monkeypatch):
    def no_kernel32():
        raise AssertionError("kernel32 asked for off Windows")
    monkeypatch.setattr(fileio, "_kernel32", no_kernel32)
    assert fileio.pid_alive(os.getpid()) is True


def test_the_training_lock_uses_the_one_probe_on_windows(windows, tmp_path):
    """training/lock took over or refused a lock through its own ``os.kill(pid, 0)`` (on Windows: Ctrl+C to
    the training it asked about); it now asks ``fileio.pid_alive``, so the mocked kernel32 decides."""
    import platform
    from deep4d_addon.training import lock
    model = tmp_path / "model"
    path = lock.lock_path(model)
    record = {"host": platform.node(), "started": "2026-12-22T00:00:00Z", "command": "train"}
    path.write_text(json.dumps({"pid": 11, **record}))                 # running: refused, lock kept
    with pytest.raises(Deep4DError) as e:
        lock.acquire(model)
    assert str(e.value) == (f"{model}: another training (pid 11 on {platform.node()}, since 2026-12-22T00:00:00Z) "
                            f"is writing this model folder; wait for it to finish or cancel it (its lock: {path})")
    assert json.loads(path.read_text())["pid"] == 11
    path.write_text(json.dumps({"pid": 12, **record}))                 # exited: stale, taken over
    assert lock.acquire(model) == path
    assert json.loads(path.read_text())["pid"] == os.getpid()
    lock.release(model)
    assert not path.exists()
    assert ("OpenProcess", 0x1000, False, 11) in windows.calls and ("OpenProcess", 0x1000, False, 12) in windows.calls


def test_os_kill_is_called_in_one_place_only():
    """The one liveness probe: no other engine, add-on or tool module calls os.kill (training/lock had a copy)."""
    import ast
    root = Path(__file__).resolve().parents[2]
    found = []
    for f in sorted(root.rglob("*.py")):
        if any(part in (".venv", "tests", "node_modules") or part.startswith(".") for part in f.relative_to(root).parts):
            continue
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "kill" \
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "os":
                found.append(f"{f.relative_to(root)}:{node.lineno}")
    assert [f.split(":")[0] for f in found] == ["deep4d_addon/core/fileio.py"], found        # pid_alive's POSIX branch


# -- item 15 ---------------------------------------------------------------------------------------------------
def test_append_refuses_a_name_differing_only_in_case(tmp_path):
    cap = capture(tmp_path)
    src = mesh_folder(tmp_path / "more")
    before = tree_digest(tmp_path)
    r = cli("import", src, cap, "--append", "--name", "WALK")
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == [f"error: {os.path.realpath(cap)}: sequence 'WALK' differs from 'walk' only "
                                     "in case (one folder on Windows and macOS disks); choose another name"]
    assert tree_digest(tmp_path) == before
    r = cli("import", src, cap, "--append", "--name", "run")           # another name is fine
    assert r.returncode == 0, r.stderr


def test_a_capture_listing_names_differing_only_in_case_is_refused(tmp_path):
    cap = capture(tmp_path)
    meta = json.loads((cap / "capture.json").read_text())
    meta["sequences"].append(dict(meta["sequences"][0], name="Walk"))
    (cap / "capture.json").write_text(json.dumps(meta))
    with pytest.raises(Deep4DError) as e:
        Capture.open(cap)
    assert str(e.value).endswith("capture.json: sequence 'Walk' differs from 'walk' only in case (one folder on "
                                 "Windows and macOS disks); choose another name"), str(e.value)


def test_synthetic_bvh_sequences_differing_only_in_case_get_distinct_names():
    from deep4d_addon.synth import _sequence_name
    taken = {"walk"}
    assert _sequence_name("Walk", taken) == "Walk_2"
    assert _sequence_name("WALK", taken) == "WALK_3"
