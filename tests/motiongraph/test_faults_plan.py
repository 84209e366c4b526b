"""Fault corpus, issue 23 item 2: long performances plan in bounded memory, with cancel points, and anything
past the stated limit (``plan.MAX_FRAMES``, 2,000,000 frames) is refused from the request alone.

Before (tiny model, code 282 floats): ``animate --frames 100000`` peaked at 1.14 GB in 5.0 s, 300,000 at
3.29 GB in 10.8 s (10^6 ~11 GB by the same slope; the issue saw 10.6 GB), 10^9 grew until killed with
SIGTERM ignored; ``add_motion_request(frame=2**31-1)`` hung Blender, also when its .blend was opened.  The
planner kept one Python tuple a frame and rendered every frame's codes in float64 at once; now each planned
frame is 7 float64 in one buffer, natural runs are laid out at once, and the codes are rendered 16,384 frames
at a time into the float32 output (bit-identical to rendering them all at once).
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from _support import ROOT, cli_start, run_blender_script, status_after_open, tree_digest



@pytest.fixture(scope="module")
def graph_file(tiny_graph):
    return tiny_graph


def animate_measured(*args, timeout=300):
    """``animate ARGS`` in a child that reports its own peak resident memory (MiB, VmHWM) on its last stderr
    line (see test_faults_memory.import_measured)."""
    code = ("import re, sys\nfrom deep4d_addon.cli import main\nrc = main(sys.argv[1:])\n"
            "kb = int(re.search(r'VmHWM:\\s*(\\d+)', open('/proc/self/status').read()).group(1))\n"
            "print('PEAK_MB', kb / 1024, file=sys.stderr)\nsys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code, "animate", *map(str, args)], capture_output=True, text=True,
                       cwd=ROOT, timeout=timeout)
    lines = r.stderr.strip().splitlines()
    return r.returncode, r.stdout, lines[:-1], float(lines[-1].split()[1])


def test_a_million_frames_plan_within_2_gib_beyond_the_output(tiny_model, graph_file, tmp_path):
    out = tmp_path / "track.npy"
    rc, stdout, err, peak = animate_measured(tiny_model, graph_file, out, "--frames", "1000000", "--request",
                                             "20:wave", "--request", "200:walk")
    assert rc == 0, err
    codes = np.load(out, mmap_mode="r")
    assert codes.shape[0] == 1_000_000 and codes.dtype == np.float32
    output_mb = codes.nbytes / 2 ** 20
    assert peak - output_mb < 2048, (peak, output_mb)      # measured: 1,296 MiB peak for a 1,076 MiB output
    res = json.loads(stdout)
    assert res["frames"] == 1_000_000 and [q["motion"] for q in res["requests"]] == ["wave", "walk"]


@pytest.mark.parametrize("frames", ["2000001", "1000000000", str(2 ** 63)])
def test_past_the_limit_is_refused_from_the_request_alone(tiny_model, graph_file, tmp_path, frames):
    before = tree_digest(tmp_path)
    rc, stdout, err, peak = animate_measured(tiny_model, graph_file, tmp_path / "t.npy", "--frames", frames,
                                             timeout=60)
    assert rc == 2 and err == [f"error: a performance of {int(frames):,} frames is past the limit of 2,000,000 "
                               "frames; plan it in parts"], err
    assert peak < 300, peak                                  # nothing planned (before: grew until killed)
    assert tree_digest(tmp_path) == before


def test_sigterm_stops_a_long_plan_at_its_next_cancel_point(tiny_model, graph_file, tmp_path):
    """Before, SIGTERM only printed "stopping at the next step" and the plan went on."""
    out = tmp_path / "t.npy"
    p = cli_start(["animate", tiny_model, graph_file, out, "--frames", "2000000", "--json-progress"])
    try:
        for line in p.stdout:
            if '"progress"' in line:            # planning has started
                p.send_signal(signal.SIGTERM)
                break
        rest, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 143, err
    assert err.strip().splitlines()[-1].startswith("error: "), err
    assert "Traceback" not in err and not out.exists() and list(tmp_path.iterdir()) == []


def test_rendering_in_chunks_is_bit_identical(tiny_model, graph_file, monkeypatch):
    from deep4d_addon.model.modelfile import ModelFolder
    from deep4d_addon.motiongraph import graph as mg, plan, render
    m = ModelFolder.open(tiny_model)
    g = mg.read_graph(graph_file)
    tracks = {n: m.latents(n) for n in m.sequence_names}
    reqs = [plan.Request(20, "wave"), plan.Request(200, "walk"), plan.Request(201, "wave"), plan.Request(900, "walk")]
    whole = plan.performance(g, tracks, reqs, 3000)
    monkeypatch.setattr(render, "RENDER_CHUNK", 7)
    chunked = plan.performance(g, tracks, reqs, 3000)
    for k in range(4):
        assert np.array_equal(whole[k], chunked[k]), k
    assert whole.segments == chunked.segments and whole.requests == chunked.requests


def test_far_requests_in_blender_are_refused_at_once_and_from_a_saved_blend(tiny_capture, tiny_model, graph_file,
                                                                          tmp_path):
    blend = tmp_path / "far.blend"
    out = run_blender_script(f"""
        import re, time, bpy, addon_utils
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(tiny_capture)!r})
        obj = bpy.context.active_object
        assert bpy.ops.deep4d.load_model(directory={str(tiny_model)!r}) == {{'FINISHED'}}
        from deep4d.operators import graph_ops
        graph_ops.store_graph(obj, {str(graph_file)!r})
        obj.deep4d.playback = 'GRAPH'
        try:
            bpy.ops.deep4d.add_motion_request(frame=2 ** 31 - 1, motion="wave")
        except RuntimeError as e:
            print("REFUSED", str(e).strip())
        t0 = time.perf_counter()
        assert bpy.ops.deep4d.add_motion_request(frame=100000, motion="wave") == {{'FINISHED'}}
        bpy.context.scene.frame_set(3)
        print("FAR", round(time.perf_counter() - t0, 1), repr(obj.deep4d.status))
        kb = int(re.search(r'VmHWM:\\s*(\\d+)', open('/proc/self/status').read()).group(1))
        print("PEAK_MB", kb // 1024)
        item = obj.deep4d.motion_requests.add()          # what a script, or an older Deep4D, could have saved
        item.frame, item.motion = 2 ** 31 - 1, "walk"
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
    """, tmp=tmp_path, timeout=300)
    assert "REFUSED Error: tiny: frame 2147483647 is past Blender's last frame 1048574" in out, out[-2000:]
    far = next(ln for ln in out.splitlines() if ln.startswith("FAR"))
    assert far.endswith("''"), far
    peak = int(next(ln for ln in out.splitlines() if ln.startswith("PEAK_MB")).split()[1])
    assert peak < 1500, peak         # before: 1.4 GB beyond Blender's own for this request alone (issue 23)
    out = status_after_open(blend, tmp_path)
    assert "STATUS \"motion request at frame 2147483647 (walk) is past Blender's last frame 1048574; remove it\"" \
        in out, out[-2000:]
