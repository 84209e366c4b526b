"""bench/bench_training.py's and bench/bench_memory.py's readings of what the CLI gives back, on made-up JSON
lines and files (no training, no Blender: the benches themselves run those)."""
import json
import math

import bench_memory as bm  # bench/ is on sys.path (conftest), as when the bench runs itself
import bench_training as bt


def training_events(shape_elapsed, appearance=()):
    """A training's JSON lines as the bench reads them: start events with the training frames, epoch events
    with cumulative ``elapsed_s`` (and the appearance's growth ``stage``)."""
    ev = [{"event": "start", "part": "shape", "frames": {"train": 100, "val": 20, "test": 10}}]
    ev += [{"event": "epoch", "part": "shape", "epoch": i + 1, "elapsed_s": t} for i, t in enumerate(shape_elapsed)]
    ev += [{"event": "start", "part": "appearance", "frames": {"train": 100, "val": 20}}]
    ev += [{"event": "epoch", "part": "appearance", "epoch": i + 1, "elapsed_s": t, "stage": s}
           for i, (t, s) in enumerate(appearance)]
    return ev


def test_the_shape_rate_leaves_the_set_up_before_the_first_epoch_out():
    r = bt.per_epoch(training_events([30.0, 30.5, 31.0, 31.5]), "shape")
    assert r["setup_s"] == 30.0 and math.isclose(r["epoch_s"], 0.5) and math.isclose(r["fps"], 200.0)


def test_the_appearance_rate_is_the_full_size_phase_timed_from_the_epoch_before_it():
    ev = training_events([1.0, 2.0], [(1.0, "4x4"), (2.0, "8x8"), (6.0, "16x16"), (10.0, "16x16")])
    r = bt.per_epoch(ev, "appearance")
    assert r["stage"] == "16x16" and math.isclose(r["epoch_s"], 4.0) and math.isclose(r["fps"], 25.0)


def test_a_subset_capture_lists_only_its_sequences_and_copies_their_files(tmp_path):
    cap = tmp_path / "cap"
    for name in ("walk", "run", "bvh"):
        (cap / name).mkdir(parents=True)
        (cap / name / "x.npy").write_bytes(b"1")
    (cap / "topology.npz").write_bytes(b"t")
    (cap / "capture.json").write_text(json.dumps({
        "source": {"bvh": {"walk": "bvh/walk.bvh", "run": "bvh/run.bvh"}},
        "sequences": [{"name": "walk", "frames": 3}, {"name": "run", "frames": 2}]}))
    sub = bt.subset(cap, 1, tmp_path / "sub")
    m = json.loads((sub / "capture.json").read_text())
    assert [s["name"] for s in m["sequences"]] == ["walk"] and list(m["source"]["bvh"]) == ["walk"]
    assert sorted(p.name for p in sub.iterdir()) == ["bvh", "capture.json", "topology.npz", "walk"]
    assert not any(p.is_symlink() for p in sub.rglob("*"))


def test_the_memory_bench_requests_every_other_motion_then_the_first_again(tmp_path):
    g = tmp_path / "graph.json"
    g.write_text(json.dumps({"sequences": [{"name": "walk"}, {"name": "run"}, {"name": "jump"}]}))
    assert bm.requests_for(g, 2000) == [[501, "run"], [1001, "jump"], [1501, "walk"]]


def test_an_epoch_of_a_small_set_counts_the_passes_that_reach_the_minimum():
    r = bt.per_epoch(training_events([30.0, 30.5, 31.0]), "shape", least=256)
    assert r["samples"] == 300 and math.isclose(r["fps"], 600.0)
