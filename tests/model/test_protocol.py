"""Issue 12: the train / validation / test protocol (split kinds), the near-duplicate report, velocity
features at sequence starts, and eval's baselines on a capture with a known answer."""
import json

import numpy as np
import pytest

from deep4d_addon.evaluation import metrics
from deep4d_addon.model import duplicates
from deep4d_addon.model import poseinput, protocol
from deep4d_addon.core.errors import Deep4DError

SEQS = [("walk", 120), ("run", 41), ("hop", 9), ("one", 1)]


def _runs(idx):
    """Contiguous runs of a sorted index list, as [start, stop) pairs."""
    idx = np.asarray(idx)
    if not len(idx):
        return []
    cuts = np.flatnonzero(np.diff(idx) != 1) + 1
    return [(int(r[0]), int(r[-1]) + 1) for r in np.split(idx, cuts)]


@pytest.mark.parametrize("kind", ["random", "block", "sequence"])
def test_split_kinds_cover_every_frame_once_and_reproduce(kind):
    split, proto = protocol.make_split(SEQS, kind=kind, seed=5, margin=16)
    for name, T in SEQS:
        sp = split[name]
        sets = [set(sp[k]) for k in ("train", "val", "test")]
        assert sum(len(s) for s in sets) == T and set().union(*sets) == set(range(T))
        assert all(sp[k] == sorted(sp[k]) for k in sp)
    assert proto["kind"] == kind and proto["frames"]["test"] > 0
    again, proto2 = protocol.make_split(SEQS, **protocol.protocol_args(proto))
    assert again == split and proto2 == proto
    assert protocol.make_split(SEQS, **{**protocol.protocol_args(proto), "seed": 6})[0] != split


def test_block_split_is_contiguous_and_away_from_the_ends():
    split, proto = protocol.make_split(SEQS, kind="block", seed=1, margin=16)
    walk = split["walk"]
    assert _runs(walk["val"]) == [tuple(proto["blocks"]["walk"]["val"])]
    assert _runs(walk["test"]) == [tuple(proto["blocks"]["walk"]["test"])]
    assert len(walk["val"]) == 24 and len(walk["test"]) == 18
    assert min(walk["val"] + walk["test"]) >= 16 and max(walk["val"] + walk["test"]) < 120 - 16
    for name in ("run", "hop"):
        assert len(_runs(split[name]["val"])) == 1 and len(_runs(split[name]["test"])) == 1


def test_random_split_keeps_the_old_validation_frames():
    old = protocol.sequence_split(SEQS[:2], seed=3)
    new, _ = protocol.make_split(SEQS[:2], seed=3)
    for name, _ in SEQS[:2]:
        assert new[name]["val"] == old[name]["val"] and not set(new[name]["test"]) & set(old[name]["val"])


def test_sequence_split_holds_out_whole_sequences():
    split, proto = protocol.make_split(SEQS, kind="sequence", held_out=["run"], seed=0)
    assert split["run"]["test"] == list(range(41)) and not split["run"]["train"]
    assert all(not split[n]["test"] for n in ("walk", "hop", "one"))
    assert proto["held_out"] == ["run"]
    assert protocol.parse_split("sequence:run,hop") == ("sequence", ["run", "hop"])
    for bad in ("blocks", "random:run", "sequence:"):
        with pytest.raises(Deep4DError, match="--split"):
            protocol.parse_split(bad)
    with pytest.raises(Deep4DError, match="no sequence named 'jog'"):
        protocol.make_split(SEQS, kind="sequence", held_out=["jog"])
    with pytest.raises(Deep4DError, match="fewer than all"):
        protocol.make_split(SEQS[:1], kind="sequence")


def test_near_duplicates_find_a_replayed_loop():
    rng = np.random.default_rng(0)
    loop = rng.normal(size=(24, 5, 3))
    poses = np.concatenate([loop, loop + 1e-5])          # a 24-frame loop played twice
    test = np.arange(30, 36)
    train = np.setdiff1d(np.arange(48), test)
    r = duplicates.near_duplicates(poses[test], poses[train], poses[test], poses[train])
    assert r["near_duplicates"] == 6 and r["nearest_pose_distance_m"]["max"] < 1e-4
    assert "replayed loop" in duplicates.duplicate_warning(r)
    r2 = duplicates.near_duplicates(loop[18:], loop[:18])
    assert r2["near_duplicates"] == 0 and duplicates.duplicate_warning(r2) is None
    idx, dist = duplicates.nearest_poses(poses[test], poses[train])
    assert np.array_equal(train[idx], test - 24)


# -- near-duplicate groups kept whole by the split ---------------------------------------------------------

def _replayed(seed=0):
    """Two sequences of (T, J, 3) poses: ``loop`` a 24-frame loop played twice (the replay 1e-5 m off, as a
    re-exported capture is), ``free`` a motion that never repeats; and their near-duplicate groups."""
    rng = np.random.default_rng(seed)
    loop = rng.normal(size=(24, 5, 3))
    poses = {"loop": np.concatenate([loop, loop + 1e-5]), "free": rng.normal(size=(60, 5, 3))}
    where = [(n, t) for n, P in poses.items() for t in range(len(P))]
    groups = [[list(where[i]) for i in g] for g in duplicates.duplicate_groups(np.concatenate(list(poses.values())))]
    return poses, groups


def test_duplicate_groups_are_the_loop_twins_and_close_under_chains():
    poses, groups = _replayed()
    assert groups == [[["loop", t], ["loop", t + 24]] for t in range(24)]
    assert duplicates.duplicate_groups(poses["free"]) == []
    chain = np.zeros((4, 2, 3))
    chain[:, 0, 0] = [0.0, 0.0009, 0.0018, 0.5]          # 0~1, 1~2 (0.9 mm apart), 0 and 2 are 1.8 mm apart
    assert duplicates.duplicate_groups(chain) == [[0, 1, 2]]


@pytest.mark.parametrize("kind", ["random", "block"])
def test_split_never_cuts_a_group_and_reports_it(kind):
    poses, groups = _replayed()
    seqs = [(n, len(P)) for n, P in poses.items()]
    for seed in range(6):
        split, proto = protocol.make_split(seqs, kind=kind, seed=seed, margin=16, groups=groups)
        where = {(n, t): k for n, sp in split.items() for k in sp for t in sp[k]}
        assert len(where) == sum(T for _, T in seqs)                                  # every frame, once
        assert all(len({where[tuple(m)] for m in g}) == 1 for g in groups), (kind, seed)
        rep = proto["duplicate_groups"]
        assert rep["groups"] == 24 and rep["frames"] == 48 and rep["split_across"] == 0
        plain, _ = protocol.make_split(seqs, kind=kind, seed=seed, margin=16)
        moved = sum(where[(n, t)] != k for n, sp in plain.items() for k in sp for t in sp[k])
        assert sum(rep["moved"].values()) == moved > 0
        assert split["free"] == plain["free"]                        # the sequence without repeats keeps its split
        assert protocol.make_split(seqs, **protocol.protocol_args(json.loads(json.dumps(proto)))) == (split, proto)
        # The sets keep about their sizes (a block is cut to take its twins along).
        for k in ("val", "test"):
            assert abs(len(split["loop"][k]) - len(plain["loop"][k])) <= 1
        if kind == "block":
            b0, b1 = proto["blocks"]["loop"]["test"]
            assert set(range(b0, b1)) <= set(split["loop"]["test"])
            assert set(split["loop"]["test"]) == {t % 24 for t in range(b0, b1)} | {t % 24 + 24 for t in range(b0, b1)}
    # The training report of a replayed loop: no test frame has a training twin any more.
    split, proto = protocol.make_split(seqs, kind=kind, seed=0, margin=16, groups=groups)
    P = poses["loop"]
    r = duplicates.near_duplicates(P[split["loop"]["test"]], P[split["loop"]["train"]])
    assert r["near_duplicates"] == 0


# Splits stored before groups existed (this module's SEQS, seed 5, margin 16), as sha256 of the sorted JSON.
STORED_SPLITS = {"random": "894ac4e422ffad4d", "block": "99429e36a88ab136"}


@pytest.mark.parametrize("kind", ["random", "block"])
def test_a_capture_without_repeats_keeps_its_stored_split(kind):
    import hashlib
    for groups in ((), [[["walk", 3]], [["run", 0]]]):            # none, or only single frames
        split, proto = protocol.make_split(SEQS, kind=kind, seed=5, margin=16, groups=groups)
        assert hashlib.sha256(json.dumps(split, sort_keys=True).encode()).hexdigest()[:16] == STORED_SPLITS[kind]
        assert "groups" not in proto and "duplicate_groups" not in proto
    assert split["run"] == protocol.make_split(SEQS, kind=kind, seed=5, margin=16)[0]["run"]
    with pytest.raises(Deep4DError, match="not in the capture"):
        protocol.make_split(SEQS, kind=kind, groups=[[["walk", 3], ["walk", 120]]])


def _hips_spec(lags, start="one-sided"):
    return {"root": {"mode": "hips", "joint": 0, "left": 1, "right": 2}, "joints": 3, "velocity_lags": lags,
            "fps": 30.0, "velocity_start": start}


def test_velocity_of_frame_zero_is_the_motion_not_rest():
    T, J = 20, 3
    joints = np.zeros((T, J, 3))
    joints[:, 1, 0], joints[:, 2, 0] = 1.0, -1.0
    joints[:, :, 1] = (np.arange(T) * 0.1)[:, None]        # constant 3 m/s along +Y
    lags = [1, 4, 8, 16]
    f = poseinput.PoseInput(_hips_spec(lags)).features(joints)
    vel = f[:, J * 3:].reshape(T, len(lags), J, 3)
    np.testing.assert_allclose(vel[..., 1], 3.0, atol=1e-5)   # every frame, frame 0 included, every lag
    np.testing.assert_allclose(vel[..., [0, 2]], 0.0, atol=1e-6)
    # Model folders trained before keep the features they were trained on (frames before the start repeat 0).
    old = poseinput.PoseInput(_hips_spec(lags, start=None) | {"velocity_start": "repeat"}).features(joints)
    assert np.allclose(old[0, J * 3:], 0.0)
    spec = _hips_spec(lags)
    del spec["velocity_start"]
    np.testing.assert_array_equal(poseinput.PoseInput(spec).features(joints), old)
    # A one-frame motion has no velocity to read: zero, not NaN.
    assert np.all(poseinput.PoseInput(_hips_spec(lags)).features(joints[:1])[:, J * 3:] == 0)
    with pytest.raises(Deep4DError, match="velocity_start"):
        poseinput.PoseInput(_hips_spec(lags, start="mirror"))


@pytest.mark.parametrize("start", ["one-sided", "repeat"])
def test_last_frames_features_alone_equal_the_windows_last_row(start):
    """PoseInput.last_features (the live drive's: one frame at a time) is features(...)[-1:] for every
    window length, shorter than the longest lag or not, heading degenerate on some frames or not."""
    rng = np.random.default_rng(3)
    spec = _hips_spec([1, 4, 8, 16], start)
    pin = poseinput.PoseInput(spec)
    for T in (1, 2, 3, 5, 8, 9, 16, 17, 25):
        joints = rng.normal(size=(T, 3, 3))
        if T > 3:
            joints[1, 1], joints[1, 2] = joints[1, 0] + [0, 0, 1], joints[1, 0] - [0, 0, 1]   # hips vertical
        want = pin.features(joints)[-1:]
        got = pin.last_features(joints)
        assert got.dtype == np.float32 and got.shape == want.shape == (1, pin.dim)
        np.testing.assert_array_equal(got, want)
    with pytest.raises(Deep4DError, match="joints have shape"):
        pin.last_features(np.zeros((0, 3, 3)))


def test_frame_spread_of_error_stats():
    st = metrics.ErrorStats()
    truth = np.zeros((4, 10, 3))
    pred = truth.copy()
    pred[:, :, 0] = np.array([1.0, 2.0, 3.0, 4.0])[:, None] * 1e-3
    st.add(pred, truth)
    r = st.result()["frame_rmse"]
    assert r["p50"] == pytest.approx(2.5e-3) and r["max"] == pytest.approx(4e-3)
    lo, hi = r["rmse_ci95"]
    assert 1e-3 <= lo <= st.result()["mesh_rmse"] <= hi <= 4e-3


# -- trained: the protocol end to end, and baselines with a known answer --------------------------------------

def _linear_capture(path):
    """A capture whose vertices are an exact affine map of the joints, rows of the map summing to one (so the
    root-frame vertices are an exact linear map of the root-relative joints): sequence ``loop`` is a 24-frame
    loop played twice, ``free`` a motion that never repeats."""
    from deep4d_addon.io.capture_writer import CaptureWriter
    rng = np.random.default_rng(7)
    J, V = 6, 30
    W = rng.random((V, J))
    W /= W.sum(axis=1, keepdims=True)
    b = rng.normal(scale=0.05, size=(V, 3))
    base = rng.normal(scale=0.3, size=(J, 3))
    amp = rng.normal(scale=0.1, size=(J, 3))
    freq, phase = rng.uniform(0.5, 2.0, (J, 3)), rng.random((J, 3))

    def motion(t):          # never repeats within the sequence: a drift and incommensurate frequencies
        return base + amp * np.sin(0.2 * freq * t + 6.28 * phase) + np.array([0.02 * t, 0, 0])

    faces = np.array([[i, i + 1, i + 2] for i in range(0, V - 2, 3)], dtype=np.int32)
    with CaptureWriter(path, fps=30, joints=[f"bone{j}" for j in range(J)], parents=[-1] + [0] * (J - 1),
                       faces=faces, uv=np.zeros((len(faces), 3, 2), np.float32), texture_size=(0, 0)) as w:
        for name, T in (("loop", 48), ("free", 60)):
            s = w.add_sequence(name, T)
            for t in range(T):
                if name == "loop":
                    k = t % 24
                    joints = base + amp * np.sin(2 * np.pi * k / 24 * np.round(freq) + 6.28 * phase)
                else:
                    joints = motion(t)
                s.write_frame(t, vertices=(W @ joints + b).astype(np.float32), joints=joints.astype(np.float32))
    return path


@pytest.fixture(scope="module")
def linear_capture(tmp_path_factory):
    return _linear_capture(tmp_path_factory.mktemp("linear") / "cap")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["random", "block"])
def test_ridge_baselines_are_exact_on_a_linear_capture_and_the_loop_is_flagged(linear_capture, tmp_path, kind):
    from deep4d_addon.evaluation import evaluate
    from deep4d_addon import training
    out = tmp_path / "model"
    ev = []
    res = training.train(linear_capture, out, parts="shape", preset="tiny", epochs=2, threads=1, emit=ev.append,
                         split={"kind": kind, "seed": 3})
    m = json.loads((out / "model.json").read_text())
    frames = [(s["name"], s["frames"]) for s in m["capture"]["sequences"]]
    assert protocol.make_split(frames, **protocol.protocol_args(m["protocol"]))[0] == m["split"]     # stored split reproduces
    assert m["protocol"]["kind"] == kind and m["metrics"]["test_rmse"] == res["test_rmse"] is not None
    # The replayed loop: each frame and its twin a cycle away are one group, kept in one set, so no test frame
    # has a training twin and the train command has nothing to warn about.
    rep, loop = m["split_report"], m["split"]["loop"]
    assert rep["duplicate_groups"]["groups"] == 24 and rep["duplicate_groups"]["split_across"] == 0
    assert m["protocol"]["duplicate_groups"] == rep["duplicate_groups"]
    assert loop["test"] and all((t + 24) % 48 in loop["test"] for t in loop["test"])
    assert rep["near_duplicates"] == 0 and rep["test"]["frames"] == m["protocol"]["frames"]["test"]
    assert not [e for e in ev if e["event"] == "warning" and e.get("kind") == "near_duplicates"]
    r = evaluate.evaluate(out, linear_capture, hausdorff=False)
    assert r["overall"]["test"]["frames"] == m["protocol"]["frames"]["test"]
    assert r["split_report"]["near_duplicates"] == m["split_report"]["near_duplicates"]
    assert r["split_report"]["duplicate_groups"] == m["split_report"]["duplicate_groups"]
    base = r["baselines"]
    scale = base["mean"]["test"]["mesh_rmse"]
    assert scale > 1e-3
    assert base["ridge_joints"]["test"]["mesh_rmse"] < 1e-3 * scale
    assert base["ridge"]["test"]["mesh_rmse"] < 0.1 * scale     # 4x the inputs, so CV picks more penalty
    # The loop's test frames have no training twin to recall (before groups: 1e-4 x the mean shape's error).
    assert base["nearest"]["sequences"]["loop"]["test"]["mesh_rmse"] > 1e-2 * scale
    assert base["nearest"]["test"]["mesh_rmse"] < scale
    assert "frame_rmse" in r["overall"]["test"] and base["lbs"].get("skipped")
