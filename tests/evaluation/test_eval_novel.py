"""``eval`` on motion the model never saw (issue 13 items 2 and 3, issue 12 item 5's speed).

* the same character with other sequences: those frames are reported under ``novel`` (per sequence, per body
  part, beside every baseline fitted on the model's training frames, read from the training capture);
* another character (vertex count, joint names) is refused, naming what differs;
* ``pose_distance``: 0 for a training frame, the known shift for a shifted pose;
* the Hausdorff distance through a spatial index (scipy's k-d tree or the numpy grid) equals brute force.
"""
import json
import shutil

import numpy as np
import pytest

from _support import cli
from deep4d_addon.evaluation import metrics
from deep4d_addon.geometry import spatial
from deep4d_addon.model import duplicates
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.capture_writer import CaptureWriter
from deep4d_addon.core.errors import Deep4DError


# -- the spatial index and the pose distance (no model) --------------------------------------------------------

@pytest.mark.parametrize("backend", ["kdtree", "grid"])
def test_index_hausdorff_equals_brute_force(backend):
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(400, 3)) * [0.3, 0.2, 0.9]            # a body-sized cloud
    for scale in (1e-4, 0.003, 0.05, 1.0):
        a = ref + rng.normal(scale=scale, size=ref.shape)
        b = ref + rng.normal(scale=scale, size=ref.shape)
        b[17] += 3.0                                            # an outlier on one side
        a[:40] = a[0]                                           # many points on one spot (a dense cell)
        exact = metrics.hausdorff_bruteforce(a, b)
        assert metrics.hausdorff(a, b, backend=backend) == pytest.approx(exact, rel=1e-12, abs=1e-15)
        table = spatial.neighbour_table(ref, k=6)
        assert metrics.hausdorff(a, b, table, backend=backend) == pytest.approx(exact, rel=1e-12, abs=1e-15)
    # The farthest point is not among those with the largest own-index bound: vertices that slid along the
    # surface (far from their own index, on another vertex) hide the one that left the surface by 2 cm.
    g = np.stack(np.meshgrid(np.arange(20), np.arange(20), indexing="ij"), -1).reshape(-1, 2) * 0.01
    plane = np.concatenate([g, np.zeros((400, 1))], axis=1)
    slid = plane[np.random.default_rng(5).permutation(400)]
    slid[5] = plane[5] + [0.0, 0.0, 0.02]
    exact = metrics.hausdorff_bruteforce(slid, plane)
    assert exact == pytest.approx(0.02) and metrics.hausdorff(slid, plane, backend=backend) == exact
    assert metrics.directed_hausdorff(slid, plane, backend=backend) == pytest.approx(0.02, rel=1e-12)
    # Distances of arbitrary queries (inside, on, far outside the set) to the nearest point.
    q = np.concatenate([rng.normal(size=(300, 3)) * 2, ref[:5], [[1e4, 0, 0], [0, -50, 3]]])
    np.testing.assert_allclose(spatial.PointIndex(ref, backend).distances(q),
                               spatial.nearest_distances_bruteforce(q, ref), rtol=1e-13, atol=1e-15)
    # Sets of other sizes (no correspondence), one point, identical sets.
    assert metrics.hausdorff(ref[:7], ref, backend=backend) == pytest.approx(metrics.hausdorff_bruteforce(ref[:7], ref))
    assert metrics.hausdorff(ref[:1], ref[1:2] + 0.5, backend=backend) == pytest.approx(
        metrics.hausdorff_bruteforce(ref[:1], ref[1:2] + 0.5))
    assert metrics.hausdorff(ref, ref.copy(), backend=backend) == 0.0


def test_the_grid_serves_where_scipy_is_missing(monkeypatch):
    monkeypatch.setattr(spatial, "_KDTree", None)
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(200, 3)), rng.normal(size=(200, 3))
    assert spatial.PointIndex(a).backend == "grid"
    assert metrics.hausdorff(a, b) == pytest.approx(metrics.hausdorff_bruteforce(a, b), rel=1e-12)
    st = metrics.ErrorStats(True)
    st.add(a[None], b[None])
    assert st.result()["mesh_hausdorff"] == pytest.approx(metrics.hausdorff_bruteforce(a, b), rel=1e-12)
    with pytest.raises(ValueError, match="scipy is not installed"):
        spatial.PointIndex(a, "kdtree")


def test_pose_distance_of_a_training_pose_is_zero_and_of_a_shifted_pose_its_shift():
    rng = np.random.default_rng(2)
    J = 22
    train = rng.normal(size=(50, J, 3)) * 0.4
    dist, idx = duplicates.nearest_pose_distance(train[[3, 17, 49]], train)
    assert dist.tolist() == [0.0, 0.0, 0.0] and idx.tolist() == [3, 17, 49]
    # Every joint moved by the same 3 mm: the RMS over joints is 3 mm.  One joint moved by s: s / sqrt(J).
    shift = np.array([0.0, 0.003, 0.0])
    dist, idx = duplicates.nearest_pose_distance(train[[5, 6]] + shift, train)
    np.testing.assert_allclose(dist, 0.003, rtol=1e-9)
    assert idx.tolist() == [5, 6]
    one = train[[8]].copy()
    one[0, 4] += [0.02, 0.0, 0.0]
    dist, idx = duplicates.nearest_pose_distance(one, train)
    assert dist[0] == pytest.approx(0.02 / np.sqrt(J), rel=1e-9) and idx[0] == 8
    # Chunked or not, the same answer; a pose far from all is as far as its nearest.
    far = rng.normal(size=(30, J, 3))
    d1, i1 = duplicates.nearest_pose_distance(far, train)
    d2, i2 = duplicates.nearest_pose_distance(far, train, chunk=1)
    brute = np.sqrt(((far[:, None] - train[None]) ** 2).sum(axis=3).mean(axis=2))
    np.testing.assert_array_equal(i1, brute.argmin(axis=1))
    np.testing.assert_allclose(d1, brute.min(axis=1), rtol=1e-12)
    np.testing.assert_array_equal(d1, d2)
    # near_duplicates shares it.
    r = duplicates.near_duplicates(train[[3]] + 1e-5, train)
    assert r["near_duplicates"] == 1 and r["nearest_pose_distance_m"]["max"] == pytest.approx(np.sqrt(3) * 1e-5, rel=1e-6)


def test_part_rmse_is_the_rmse_over_the_parts_vertices():
    rng = np.random.default_rng(3)
    truth = rng.normal(size=(3, 10, 3))
    pred = truth.copy()
    pred[:, 2:5] += [0.0, 0.0, 0.01]                           # only the part [2, 5) is off, by 1 cm
    st = metrics.ErrorStats(parts={"hand": (2, 5), "head": (5, 10)})
    st.add(pred[:2], truth[:2])
    st.add(pred[2:], truth[2:])
    parts = st.part_results()
    assert parts["hand"] == {"frames": 3, "mesh_rmse": pytest.approx(0.01)}
    assert parts["head"] == {"frames": 3, "mesh_rmse": 0.0}
    assert st.result()["mesh_rmse"] == pytest.approx(0.01 * np.sqrt(3 / 10))


def test_capture_parts_are_read_from_the_synthetic_capture(tiny_capture, tmp_path):
    from deep4d_addon.evaluation.matching import capture_parts
    cap = Capture.open(tiny_capture)
    ranges, info, problem = capture_parts(cap)
    assert problem is None and {"head", "hand_L", "hand_R", "shoe_L", "shoe_R", "tunic"} <= set(ranges)
    assert info["head"] == {"vertices": list(ranges["head"]), "cloth": False} and info["tunic"]["cloth"] is True
    assert sum(b - a for a, b in ranges.values()) == cap.num_vertices
    bad = shutil.copytree(tiny_capture, tmp_path / "bad")
    meta = json.loads((bad / "capture.json").read_text())
    meta["source"]["parts"]["head"] = [0, cap.num_vertices + 5]
    (bad / "capture.json").write_text(json.dumps(meta))
    ranges, _, problem = capture_parts(Capture.open(bad))
    assert ranges == {} and "part 'head' is [0, " in problem and f"within the {cap.num_vertices:,} vertices" in problem


# -- eval end to end (trains the tiny model once per session) -------------------------------------------------

def _one_error(r) -> str:
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


def _eval(model, capture, *flags) -> dict:
    r = cli("eval", model, capture, "--json", *flags)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def own_report(tiny_model, tiny_capture):
    return _eval(tiny_model, tiny_capture)


@pytest.fixture(scope="module")
def renamed(tiny_capture, tmp_path_factory):
    """The tiny capture with its sequence 'wave' renamed 'wave2': the same character, a sequence the model has
    no split for (its frames are exactly wave's)."""
    out = shutil.copytree(tiny_capture, tmp_path_factory.mktemp("renamed") / "tiny")
    (out / "wave").rename(out / "wave2")
    meta = json.loads((out / "capture.json").read_text())
    for s in meta["sequences"]:
        if s["name"] == "wave":
            s["name"] = "wave2"
    (out / "capture.json").write_text(json.dumps(meta))
    return out


@pytest.fixture(scope="module")
def renamed_report(tiny_model, renamed):
    return _eval(tiny_model, renamed)


def _pooled_rmse(figs: dict, splits) -> float:
    """The RMSE over the union of groups (each mesh_rmse weighted by its frames; same vertex count)."""
    n = sum(figs[s]["frames"] for s in splits)
    return float(np.sqrt(sum(figs[s]["frames"] * figs[s]["mesh_rmse"] ** 2 for s in splits) / n))


def test_eval_reports_a_sequence_the_model_was_not_trained_on_as_novel(renamed_report, own_report, tiny_model):
    r = renamed_report
    m = json.loads((tiny_model / "model.json").read_text())
    match = r["capture_match"]
    assert match["sequences"]["wave2"] == {"frames": 40, "trained_frames": None, "evaluated_as": "novel",
                                           "reason": "the model was not trained on a sequence of this name"}
    assert match["sequences"]["walk"]["evaluated_as"] == "split" and match["missing"] == ["wave"]
    # walk keeps the model's split; wave2 is novel, every frame of it.
    assert set(r["sequences"]["walk"]) == {"train", "val", "test"}
    assert set(r["sequences"]["wave2"]) == {"novel"} and r["overall"]["novel"]["frames"] == 40
    for split in ("train", "val", "test"):
        assert r["sequences"]["walk"][split] == own_report["sequences"]["walk"][split]
    # wave2's frames are wave's: the model's figure on them is its figure on all of wave's frames.
    wave = own_report["sequences"]["wave"]
    assert r["sequences"]["wave2"]["novel"]["mesh_rmse"] == pytest.approx(
        _pooled_rmse(wave, ("train", "val", "test")), rel=1e-6)
    # The baselines are fitted on the model's training frames, wave's read from the training capture.
    ts = r["training_set"]
    assert ts["frames"] == sum(len(sp["train"]) for sp in m["split"].values())
    assert ts["sequences"]["wave"]["read_from"] == m["capture"]["path"]
    assert ts["sequences"]["walk"]["read_from"] == r["capture"]
    for name in ("lbs", "ridge", "ridge_joints", "nearest", "mean"):
        b, own = r["baselines"][name], own_report["baselines"][name]
        assert b["novel"]["frames"] == 40 and set(b["sequences"]["wave2"]) == {"novel"}
        assert b["novel"]["mesh_rmse"] == pytest.approx(_pooled_rmse(own["sequences"]["wave"],
                                                                      ("train", "val", "test")), rel=1e-5), name
        assert b["sequences"]["walk"]["test"]["mesh_rmse"] == pytest.approx(
            own["sequences"]["walk"]["test"]["mesh_rmse"], rel=1e-6)


def test_novel_frames_are_reported_per_body_part_for_the_model_and_the_baselines(renamed_report, renamed):
    r = renamed_report
    parts = Capture.open(renamed).meta["source"]["parts"]
    assert set(r["parts"]) == set(parts)
    for part in ("head", "hand_L", "hand_R", "shoe_L", "shoe_R"):
        p = r["parts"][part]
        assert p["vertices"] == parts[part] and p["cloth"] is False
        assert p["novel"]["frames"] == 40 and p["novel"]["mesh_rmse"] > 0
        assert p["sequences"]["wave2"]["novel"] == p["novel"]
        assert set(p["sequences"]["walk"]) == {"train", "val", "test"}
        lbs = r["baselines"]["lbs"]["parts"][part]
        assert lbs["novel"]["frames"] == 40 and lbs["novel"]["mesh_rmse"] > 0
    # The parts cover the mesh: their squared errors add up to the whole.
    V = sum(b - a for a, b in parts.values())
    whole = sum((b - a) * r["parts"][n]["novel"]["mesh_rmse"] ** 2 for n, (a, b) in parts.items()) / V
    assert np.sqrt(whole) == pytest.approx(r["overall"]["novel"]["mesh_rmse"], rel=1e-6)
    assert r["parts"]["tunic"]["cloth"] is True


def test_pose_distance_is_zero_on_training_frames_and_says_which_frame_is_nearest(renamed_report, own_report,
                                                                                   tiny_model):
    split = json.loads((tiny_model / "model.json").read_text())["split"]
    own = own_report["pose_distance"]
    assert own["training_frames"] == sum(len(sp["train"]) for sp in split.values())
    for name in ("walk", "wave"):
        seq = own["sequences"][name]
        assert seq["frame_index"] == list(range(40)) and len(seq["distance"]) == len(seq["nearest"]) == 40
        assert seq["train"]["max"] == 0.0 and seq["val"]["mean"] > 0 and seq["test"]["mean"] > 0
        for t in split[name]["train"]:
            assert seq["distance"][t] == 0.0 and seq["nearest"][t] == [name, t]
    # wave2 is wave under another name: its frames that are wave's training frames are at distance 0 too.
    novel = renamed_report["pose_distance"]["sequences"]["wave2"]
    for t in split["wave"]["train"]:
        assert novel["distance"][t] == 0.0 and novel["nearest"][t] == ["wave", t]
    assert novel["novel"]["max"] == pytest.approx(own["sequences"]["wave"]["test"]["max"]) or \
        novel["novel"]["max"] >= own["sequences"]["wave"]["test"]["max"]
    overall = renamed_report["pose_distance"]["overall"]
    assert overall["novel"]["frames"] == 40 and overall["train"]["max"] == 0.0


def test_pose_distance_of_a_shifted_joint_is_its_shift(tiny_model, renamed, tmp_path):
    """One joint of every frame of wave2 moved by 1 cm (along the root frame's Z, the heading axis): a frame that
    is a training frame of wave is now 1 cm / sqrt(J) from it (no other training frame is nearer)."""
    shifted = shutil.copytree(renamed, tmp_path / "shifted")
    joints = np.load(shifted / "wave2" / "joints.npy")
    k = Capture.open(shifted).joint_names.index("Head")
    joints[:, k, 2] += 0.01
    np.save(shifted / "wave2" / "joints.npy", joints)
    r = _eval(tiny_model, shifted, "--no-baselines", "--no-hausdorff", "--no-textures")
    split = json.loads((tiny_model / "model.json").read_text())["split"]["wave"]["train"]
    seq = r["pose_distance"]["sequences"]["wave2"]
    expected = 0.01 / np.sqrt(joints.shape[1])
    for t in split:
        assert seq["nearest"][t] == ["wave", t]
        assert seq["distance"][t] == pytest.approx(expected, rel=1e-4)


def test_a_synthetic_capture_of_the_same_character_driven_by_bvh_is_novel(tiny_model, tiny_capture, tmp_path):
    """``synth --bvh`` of the file the tiny capture wrote for its wave: the same body performing the same motion
    read back from BVH (other frames, other cloth), evaluated as novel beside fitted LBS."""
    from deep4d_addon import synth
    out = tmp_path / "bvh"
    synth.generate(out, "tiny", seed=0, bvh_files=[tiny_capture / "bvh" / "wave.bvh"])
    r = _eval(tiny_model, out, "--no-textures")
    assert r["capture_match"]["sequences"]["wave"]["evaluated_as"] == "novel"
    assert set(r["overall"]) == {"novel"}
    assert r["training_set"]["sequences"]["walk"]["read_from"] == str(tiny_capture)
    lbs = r["baselines"]["lbs"]
    assert lbs["novel"]["frames"] == r["overall"]["novel"]["frames"] > 0
    assert {"head", "hand_L", "shoe_R"} <= set(lbs["parts"]) and lbs["parts"]["head"]["novel"]["mesh_rmse"] > 0
    # The same motion: its poses are close to the training poses (well within 5 cm).
    assert 0 < r["pose_distance"]["overall"]["novel"]["median"] < 0.05


def test_baselines_are_skipped_with_the_reason_when_the_training_capture_moved(tiny_model, renamed, tmp_path):
    moved = shutil.copytree(tiny_model, tmp_path / "model")
    m = json.loads((moved / "model.json").read_text())
    m["capture"]["path"] = str(tmp_path / "gone")
    (moved / "model.json").write_text(json.dumps(m))
    r = _eval(moved, renamed, "--no-hausdorff")
    reason = (f"the model's training capture {tmp_path / 'gone'} is not available (not found: moved or deleted?); "
              "the baselines and the pose distance are measured on the model's training frames, which are in it")
    assert r["baselines"]["lbs"] == {"skipped": reason} and r["baselines"]["mean"] == {"skipped": reason}
    assert r["pose_distance"] == {"skipped": reason} and r["training_set"] == {"skipped": reason}
    assert r["overall"]["novel"]["frames"] == 40 and "novel" in r["parts"]["head"]     # the model's own figures stay


def test_baselines_refuse_a_training_capture_that_changed(tiny_model, renamed, tmp_path):
    changed = shutil.copytree(renamed, tmp_path / "changed")     # stands in for the training capture, wave renamed
    moved = shutil.copytree(tiny_model, tmp_path / "model")
    m = json.loads((moved / "model.json").read_text())
    m["capture"]["path"] = str(changed)
    (moved / "model.json").write_text(json.dumps(m))
    r = _eval(moved, renamed, "--no-hausdorff", "--no-textures")
    assert "sequences 'wave' differ" in r["baselines"]["lbs"]["skipped"]


def test_eval_refuses_another_character_by_its_vertex_count(tiny_model, tiny_capture, tmp_path):
    cap = Capture.open(tiny_capture)
    V = cap.num_vertices
    faces = cap.faces[(cap.faces < V - 1).all(axis=1)]          # the last vertex dropped, and its triangles
    other = tmp_path / "smaller"
    with CaptureWriter(other, fps=cap.fps, joints=cap.joint_names, parents=cap.parents, faces=faces,
                       uv=np.zeros((len(faces), 3, 2), np.float32), texture_size=(0, 0)) as w:
        s = w.add_sequence("walk", 3, with_rotations=True)
        for t in range(3):
            s.write_frame(t, vertices=np.asarray(cap.vertices("walk")[t])[:-1],
                          joints=np.asarray(cap.joints("walk")[t]), rotations=np.asarray(cap.rotations("walk")[t]))
    msg = _one_error(cli("eval", tiny_model, other, "--json"))
    assert msg == f"error: {other}: model trained on {V:,} vertices, capture has {V - 1:,}"


def test_eval_refuses_another_character_by_its_joint_names(tiny_model, tiny_capture, tmp_path):
    other = shutil.copytree(tiny_capture, tmp_path / "renamed_joint")
    meta = json.loads((other / "capture.json").read_text())
    k = meta["joints"].index("RightHand")
    meta["joints"][k] = "R_Wrist"
    (other / "capture.json").write_text(json.dumps(meta))
    msg = _one_error(cli("eval", tiny_model, other, "--json"))
    assert msg == f"error: {other}: another character: the capture's joint {k} is 'R_Wrist', the model's is 'RightHand'"
    from deep4d_addon.evaluation.matching import capture_match
    from deep4d_addon.model.modelfile import ModelFolder
    with pytest.raises(Deep4DError, match="another character"):
        capture_match(ModelFolder.open(tiny_model), Capture.open(other))
