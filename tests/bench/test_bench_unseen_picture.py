"""bench/bench_unseen_picture.py: its frame choice, colour scale and layout on made-up input, then the whole bench
on the tiny model driven by a motion it never saw (a procedural run; the tiny capture has walk and wave): the
picture is there, every panel has a mesh drawn, the truth's panels are grey and the others coloured, and the
JSON has each column's RMSE per shown frame."""
import json

import numpy as np

import bench_unseen_picture as bp  # bench/ is on sys.path (conftest), as when the bench runs itself


def test_frames_far_from_training_are_apart_and_even_ones_inside_the_clip():
    d = np.zeros(40)
    d[10], d[11], d[30] = 5.0, 4.9, 3.0                   # 11 is next to 10: the second pick is 30, not 11
    assert bp.pick_frames(40, 2, d) == [10, 30]
    assert bp.pick_frames(40, 3) == [10, 20, 30]
    assert bp.pick_frames(3, 5) == [0, 1, 2]
    assert len(bp.pick_frames(40, 3, np.arange(40.0))) == 3


def test_colour_scale_and_ticks():
    assert bp.nice_ceiling(62.0) == 80.0 and bp.nice_ceiling(0.031) == 0.04 and bp.nice_ceiling(100.0) == 100.0
    assert bp.tick_step(80.0) == 20.0 and bp.tick_step(150.0) == 25.0 and bp.tick_step(1.0) == 0.2
    np.testing.assert_allclose(bp.colour_ramp([0.0, 1.0, 7.0, -1.0]), bp.RAMP[[0, -1, -1, 0]])


def test_each_mesh_lands_in_its_panel():
    """Two rows of three boxes (the truth facing -y, the others moved): after the layout each box's vertices
    project inside its own panel, whatever its world position."""
    box = np.array([(x, y, z) for x in (-0.2, 0.2) for y in (-0.1, 0.1) for z in (0.0, 1.8)])
    faces = np.array([(0, 1, 2)])
    names = ["LeftUpLeg", "RightUpLeg"]
    rows = []
    for k, at in enumerate(((0.0, 0.0, 0.0), (5.0, -3.0, 0.0))):
        truth = box + at
        rows.append({"vertices": {"ground_truth": truth, "model": truth + (0.05, 0, 0), "lbs_classic": truth},
                     "errors": {c: np.zeros(len(box)) for c in bp.COLUMNS}, "names": names,
                     "joints": np.array([(0.1, 0, 0.9), (-0.1, 0, 0.9)]) + at, "label": f"row {k}",
                     "figures": {c: c for c in bp.COLUMNS}})
    labels = {"title": "t", "subtitle": "s", "columns": ["a", "b", "c"], "key": "k"}
    scene = bp.layout(rows, faces, labels, 0.05)
    W, H = scene["image"]
    assert (W, H) == (3 * bp.PANEL_W, bp.HEADER + 2 * bp.PANEL_H + bp.FOOTER)
    s = scene["metres_per_pixel"]
    for i in range(2):
        for j in range(3):
            v = scene["meshes"][3 * i + j][0]
            px, py = v[:, 0] / s + W / 2, H / 2 - v[:, 1] / s
            assert j * bp.PANEL_W <= px.min() and px.max() <= (j + 1) * bp.PANEL_W, (i, j)
            top = bp.HEADER + i * bp.PANEL_H
            assert top <= py.min() and py.max() <= top + bp.PANEL_H, (i, j)
    assert {t["text"] for t in scene["texts"]} >= {"t", "s", "a", "b", "c", "k", "row 0", "row 1"}


def test_the_picture_of_the_tiny_model_on_a_motion_it_never_saw(tiny_model, tmp_path):
    from deep4d_addon.io.bvh_write import write_bvh
    from deep4d_addon.io.pngio import read_png
    from deep4d_addon.synth import motion as mocap, rig
    skel = rig.make_skeleton()
    run = mocap.make_clip("run", skel, np.random.default_rng(5), 30, 0, 30.0).captured()
    bvh = tmp_path / "run.bvh"
    write_bvh(bvh, skel, run)
    png, js = tmp_path / "pic.png", tmp_path / "pic.json"
    code = bp.main([str(tiny_model), str(bvh), "--clip-frames", "20", "--frames", "2", "--out", str(png),
                    "--json", str(js), "--workdir", str(tmp_path / "work")])
    assert code == 0
    img = read_png(png)
    assert img.shape[:2] == (bp.HEADER + 2 * bp.PANEL_H + bp.FOOTER, 3 * bp.PANEL_W)
    assert img.std() > 5
    for i in range(2):
        for j, col in enumerate(bp.COLUMNS):
            top = bp.HEADER + i * bp.PANEL_H
            panel = img[top + bp.TOP_PAD:top + bp.PANEL_H - bp.BOTTOM_PAD,
                        j * bp.PANEL_W + 4:(j + 1) * bp.PANEL_W - 4].astype(int)
            drawn = np.any(panel < 235, axis=2)
            assert drawn.mean() > 0.01, (i, col)                 # a mesh, not an empty panel
            spread = (panel.max(axis=2) - panel.min(axis=2))[drawn]
            if col == "ground_truth":
                assert np.median(spread) < 12, (i, col)           # grey
            else:
                assert np.median(spread) > 40, (i, col)           # coloured by error
    result = json.loads(js.read_text())
    assert result["picture"] == str(png) and result["columns"] == list(bp.COLUMNS)
    assert len(result["frames"]) == 2 == len(result["shown_frames"])
    for f in result["frames"]:
        assert f["ground_truth"]["rmse"] == 0.0
        for col in ("model", "lbs_classic"):
            assert 0 < f[col]["rmse"] < 0.5 and np.isfinite(f[col]["stretch_p99_9"])
    assert result["lbs_classic"]["k"] >= 1
