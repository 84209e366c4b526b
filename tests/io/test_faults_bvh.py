"""Fault corpus, issue 23 item 10: the BVH reader in one pass and bounded memory.

Before: every MOTION value went into a Python list before float64 (a 25 MB BVH took 1.1 GB and 41 s, a 500 MB
one passed 8 GB and failed with a MemoryError traceback); joint names were looked up in a list and duplicates
numbered in a ``while`` loop over it (3,000 joints all named ``x``, 1 MB, and 50,000 distinct joints ran past
90 s); SIGTERM was ignored while parsing.  Now (``bvh.read_bvh``): numpy parses the rows 4 MiB of text at a time
straight into the motion's arrays, names are in a set, a cancel point comes with each block, and the limits
(``MAX_JOINTS`` 20,000; ``MAX_POSES`` 10^8 frames x joints: 10^6 frames of 100 joints) are refused with one line
from the header.  Each case runs in a fresh process under a time limit; memory from VmHWM in the child.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from _support import ROOT
from bench_bvh import write_bvh

READ = """
import json, re, sys
from deep4d_addon.io import bvh
from deep4d_addon.core.errors import Deep4DError
status = lambda key: int(re.search(key + r':\\s*(\\d+)', open('/proc/self/status').read()).group(1)) / 1024
base = status('VmRSS')
try:
    skel, motion, info = bvh.read_bvh(sys.argv[1])
    arrays = sum(a.nbytes for a in (motion.root_positions, motion.local_rotations, motion.local_translations)
                 if a is not None) / 2**20
    out = {"names": skel.names[:4] + skel.names[-2:], "joints": skel.num_joints, "frames": motion.num_frames,
           "arrays_mb": arrays, "first": motion.local_rotations[0, -1].tolist()}
except Deep4DError as e:
    out = {"error": str(e)}
out.update(base_mb=base, peak_mb=status('VmHWM'))
print(json.dumps(out))
"""


def read_in_child(path, timeout=120):
    """What ``read_bvh`` made of ``path`` in a fresh process (``timeout``: a hang guard; how long a read takes
    is bench/bench_bvh.py's)."""
    r = subprocess.run([sys.executable, "-c", READ, str(path)], capture_output=True, text=True, cwd=ROOT,
                       timeout=timeout)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def hierarchy(names, frames=2, value="0.0"):
    """A chain of joints named ``names`` (three rotation channels each, six on the root), ``frames`` rows."""
    out = ["HIERARCHY", f"ROOT {names[0]}", "{", "OFFSET 0 0 0",
           "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for n in names[1:]:
        out += [f"JOINT {n}", "{", "OFFSET 0 0.01 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
    out += ["End Site", "{", "OFFSET 0 0.01 0", "}"] + ["}"] * len(names)
    row = " ".join([value] * (3 + 3 * len(names)))
    return "\n".join(out + ["MOTION", f"Frames: {frames}", "Frame Time: 0.033333"] + [row] * frames) + "\n"


def test_3000_joints_all_named_x_are_numbered_as_blender_numbers_them(tmp_path):
    p = tmp_path / "xs.bvh"
    p.write_text(hierarchy(["x"] * 3000))
    got = read_in_child(p, timeout=60)                   # before: past 90 s (bench_bvh.py --sizes 2x3000:x)
    assert got["joints"] == 3000 and got["names"] == ["x", "x.001", "x.002", "x.003", "x.2998", "x.2999"]


def test_10000_distinct_joints_keep_their_names(tmp_path):
    p = tmp_path / "many.bvh"
    p.write_text(hierarchy([f"j{k}" for k in range(10_000)], frames=20, value="1.5"))
    got = read_in_child(p, timeout=60)                   # bench_bvh.py --sizes 20x10000
    assert got["joints"] == 10_000 and got["frames"] == 20 and got["names"][-1] == "j9999"


def test_more_than_20000_joints_is_one_line(tmp_path):
    p = tmp_path / "too_many.bvh"
    p.write_text(hierarchy([f"j{k}" for k in range(20_001)]))
    got = read_in_child(p, timeout=60)
    line = 6 + 4 * 19_999                                   # the JOINT line of the 20,001st joint
    assert got["error"] == f"too_many.bvh line {line}: more than 20,000 joints; not a figure's skeleton"


def test_past_10_8_joint_poses_is_refused_from_the_header(tmp_path):
    """Frames: 2,000,000 of 100 joints: refused at the Frames line, before any row is read (the file is small)."""
    text = hierarchy([f"j{k}" for k in range(100)], frames=1).replace("Frames: 1", "Frames: 2000000")
    p = tmp_path / "long.bvh"
    p.write_text(text)
    got = read_in_child(p)
    n = text.splitlines().index("Frames: 2000000") + 1
    assert got["error"] == (f"long.bvh line {n}: 2,000,000 frames of 100 joints are more than 100,000,000 joint "
                            "poses (their rotations would take 6.0 GiB); split the clip")
    assert got["peak_mb"] < 150


def test_a_large_clip_reads_within_3x_its_arrays(tmp_path):
    """20,000 frames of 100 joints (50 MB of text, 61 MiB of rotations; the interpreter with numpy is ~40 MiB).
    Before: a Python list of every value (a 25 MB file peaked at 1.1 GB)."""
    p = tmp_path / "big.bvh"
    size = write_bvh(p, 20_000, 100)
    got = read_in_child(p, timeout=300)
    assert got["frames"] == 20_000 and got["joints"] == 100
    grown = got["peak_mb"] - got["base_mb"]
    assert grown < 3 * got["arrays_mb"], (grown, got["arrays_mb"], size)
    assert got["peak_mb"] < 3 * got["arrays_mb"], got


def test_the_values_are_those_of_the_file(tmp_path):
    """The streaming parse reads what a whole-file parse does: every row across block boundaries."""
    from deep4d_addon.io import bvh
    p = tmp_path / "rows.bvh"
    write_bvh(p, 30_000, 30)                               # 24 MB: six blocks
    skel, motion, info = bvh.read_bvh(p)
    lines = p.read_text().splitlines()
    data = np.loadtxt(lines[lines.index("MOTION") + 3:])
    assert data.shape == (30_000, 93)
    np.testing.assert_array_equal(motion.root_positions, data[:, :3])
    from deep4d_addon.rig import quat
    np.testing.assert_allclose(motion.local_rotations[:, 5], quat.from_euler(data[:, 18:21], "ZXY", degrees=True))  # 6 + 3 x 4


# The child says when the parse reaches its first cancel point (after the first block), then holds there until
# the SIGTERM has come: the signal arrives mid-parse, whatever the machine's speed.
SIGTERM_CHILD = """
import sys, time
from deep4d_addon.io import bvh
from deep4d_addon.core import cancel
check_active = cancel.check_active

def first_point(at=None):
    if cancel.check_active is first_point:
        cancel.check_active = check_active
        print('parsing', at, flush=True)
        t0 = time.monotonic()
        while cancel.active().requested is None and time.monotonic() - t0 < 60:
            time.sleep(0.01)
    check_active(at=at)

cancel.check_active = first_point
with cancel.CancelWatch(label='read') as w:
    try:
        bvh.read_bvh(sys.argv[1])
    except cancel.Cancelled as e:
        print('cancelled', e.exit_status, flush=True)
        sys.exit(e.exit_status)
print('finished')
"""


def test_sigterm_stops_a_long_parse(tmp_path):
    """Before: SIGTERM was ignored while parsing.  A cancel point comes with each 4 MiB block: exit 143."""
    p = tmp_path / "big.bvh"
    write_bvh(p, 10_000, 100)                              # 25 MB of text: several blocks
    proc = subprocess.Popen([sys.executable, "-c", SIGTERM_CHILD, str(p)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline().startswith("parsing "), proc.stderr.read()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143 and out.strip() == "cancelled 143", (proc.returncode, out, err)
