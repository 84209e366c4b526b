"""bench/bench_drive.py's clipping (which is what makes the drive's frames and the ground truth's the same
instants) and its table on made-up figures; the measurement itself needs a trained demo model (the bench)."""
import numpy as np
import pytest

import bench_drive as bd  # bench/ is on sys.path (conftest), as when the bench runs itself


def test_source_frames_are_the_fewest_that_resample_to_the_frames_asked():
    from deep4d_addon.rig.skeleton import Motion
    from deep4d_addon.rig.timing import resample
    for fps in (120.00048, 120.0, 60.0, 59.9988, 30.0, 24.0):
        keep = bd.source_frames(200, fps)
        m = Motion(np.zeros((keep, 3)), np.tile([1.0, 0, 0, 0], (keep, 2, 1)), fps)
        got = resample(m, 30.0).num_frames
        assert got == 200 if fps >= 30 else got >= 200, fps        # below 30 fps a frame is 1/fps apart
        less = Motion(np.zeros((keep - 1, 3)), np.tile([1.0, 0, 0, 0], (keep - 1, 2, 1)), fps)
        assert resample(less, 30.0).num_frames < 200, fps         # and no more source frames than needed


def test_clip_keeps_header_and_lines_verbatim_and_refuses_a_bad_motion_section():
    text = "HIERARCHY\r\nROOT Hips\n{\n}\nMOTION\r\nFrames: 4\nFrame Time: .0083333\n1 2\n3 4\n5 6\n7 8\n"
    out = bd.clip_bvh_text(text, 1, 2)
    assert out == "HIERARCHY\nROOT Hips\n{\n}\nMOTION\nFrames: 2\nFrame Time: .0083333\n3 4\n5 6\n"
    with pytest.raises(bd.Deep4DError, match="4.*3 lines"):
        bd.split_bvh(text.replace("7 8\n", ""))
    with pytest.raises(bd.Deep4DError, match="MOTION"):
        bd.split_bvh("HIERARCHY\nROOT Hips\n")


def test_a_clip_drops_the_lead_in_and_its_frames_are_the_originals_at_30_fps(tmp_path):
    """A 120 fps walk with a T-pose frame glued before it (as the cgspeed CMU files have): the clip starts
    after that frame, so resampling the clip (what synth and drive both do) gives the original's frames
    1, 5, 9, ... exactly: truth frame k and drive frame k are the same instant."""
    from deep4d_addon.rig import quat
    from deep4d_addon.io.bvh import load_bvh
    from deep4d_addon.io.bvh_write import write_bvh
    from deep4d_addon.rig.skeleton import Motion
    from deep4d_addon.synth import motion as mocap, rig
    from deep4d_addon.rig.timing import resample
    skel = rig.make_skeleton()
    walk = mocap.make_clip("walk", skel, np.random.default_rng(3), 120, 0, 120.0).captured()
    tpose = quat.identity((1, skel.num_joints))
    m = Motion(np.concatenate([walk.root_positions[:1], walk.root_positions]),
               np.concatenate([tpose, walk.local_rotations]), 120.0)
    src = tmp_path / "walk.bvh"
    write_bvh(src, skel, m)
    info = bd.clip_bvh(src, tmp_path / "clips" / "walk.bvh", 20)
    assert info["skip"] == 1 and info["keep"] == bd.source_frames(20, info["source_fps"]) in (77, 78)
    _, whole, _ = load_bvh(src)
    _, clipped, _ = load_bvh(tmp_path / "clips" / "walk.bvh")
    ours = resample(clipped, 30.0)
    assert ours.num_frames == 20
    np.testing.assert_allclose(ours.local_rotations, whole.local_rotations[1:78:4], atol=1e-5)
    np.testing.assert_allclose(ours.root_positions, whole.root_positions[1:78:4], atol=1e-5)


def result(model, lbs, eval_model=0.2, eval_lbs=0.1):
    part = {"model": 0.002, "lbs": 0.004, "cloth": False}
    motion = {"bvh": "a.bvh", "frames": 200, "model": model, "lbs": lbs, "ratio": model / lbs,
              "eval_model": eval_model, "eval_lbs": eval_lbs, "joints_mm": 1.5, "root_mm": 0.2,
              "rotation_deg": 0.1, "distance_mm": 80.0, "parts": {"head": part, "tunic": part | {"cloth": True}}}
    return {"motions": {"01_01": motion, "Walk-In-Circle": motion | {"distance_mm": None}},
            "overall": {"model": model, "lbs": lbs, "frames": 400, "eval_model": eval_model, "eval_lbs": eval_lbs},
            "parts": {"head": part, "tunic": part | {"cloth": True}}}


def test_table_shows_mm_and_ratios_of_the_same_run():
    t = bd.table(result(0.012, 0.024))
    row = next(ln for ln in t.splitlines() if ln.startswith("01_01"))
    assert "12.0" in row and "24.0" in row and "0.50x" in row          # drive: model, LBS, ratio
    assert "200.0" in row and "100.0" in row and "2.00x" in row        # truth's joints (eval novel)
    assert next(ln for ln in t.splitlines() if ln.startswith("all")).count("0.50x") == 1
    assert "tunic*" in t and "head " in t and "2.0 / 4.0 (0.50x)" in t
    assert bd.table(result(0.012, 0.024, eval_lbs=None)).count("-") > 0     # eval without LBS: a dash


def test_absent_bvh_files_are_skipped_with_a_message(capsys, tmp_path):
    """Only absent files: a line for each, nothing measured (not even the model opened), exit status 1."""
    code = bd.main([str(tmp_path / "no_model"), str(tmp_path / "nope.bvh"), str(tmp_path / "gone.bvh"),
                    "--workdir", str(tmp_path / "work")])
    out = capsys.readouterr().out
    assert code == 1
    assert "skipping" in out and "nope.bvh: not found" in out and "gone.bvh: not found" in out
    assert "nothing to measure" in out and not (tmp_path / "work").exists()
