"""Motion graphs in the engine: the similarity and cost maths on hand-made cases, the pruning guarantee,
planning, smooth transitions, root motion, the stored form and bad input."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from _support import cli
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.motiongraph import build, graph as mg, plan, render, similarity



# -- maths on hand-made cases ---------------------------------------------------------------------------------
def test_rms_distances_match_brute_force():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(7, 5, 3)) + 100.0           # far from the origin: the centring must keep precision
    D = similarity.rms_distances(X.reshape(7, -1), 5)
    brute = np.sqrt(((X[:, None] - X[None]) ** 2).sum(-1).mean(-1))
    assert np.allclose(D, brute, atol=1e-4) and np.all(np.diag(D) == 0)


def test_mean_abs_distances_match_brute_force():
    rng = np.random.default_rng(1)
    X = rng.random((6, 12)).astype(np.float32)
    brute = np.abs(X[:, None] - X[None]).mean(-1)
    assert np.allclose(similarity.mean_abs_distances(X), brute, atol=1e-6)
    assert np.allclose(similarity.mean_abs_distances(X, chunk=2), brute, atol=1e-6)


def _frames(*seqs, textures=True):
    out = []
    for name, verts in seqs:
        T = len(verts)
        out.append(dict(name=name, codes=np.zeros((T, 4), np.float32), vertices=np.asarray(verts, np.float32),
                        textures=np.zeros((T, 3), np.float32) if textures else None))
    return out


def test_dissimilarity_weights_shape_velocity_and_appearance():
    # One vertex moving along x at 1 a frame, then stopping: velocities 1, 1, 1, 0 (frame 0 looks forward).
    verts = [[[0, 0, 0]], [[1, 0, 0]], [[2, 0, 0]], [[2, 0, 0]]]
    f = _frames(("a", verts))
    f[0]["textures"][3] = 1.0                       # only frame 3 looks different
    S, info = similarity.dissimilarity(f, theta=1.0)
    raw = np.array([[0, 1, 2, 3], [1, 0, 1, 2], [2, 1, 0, 1], [3, 2, 1, 0]], float)   # position + velocity
    assert np.allclose(S, raw / 3) and info["shape_max_m"] == pytest.approx(3)
    S0, _ = similarity.dissimilarity(f, theta=0.0)
    assert np.allclose(S0[3, :3], 1) and np.allclose(S0[:3, :3], 0)
    Sh, _ = similarity.dissimilarity(f, theta=0.5)
    assert np.allclose(Sh, 0.5 * S + 0.5 * S0) and Sh.max() <= 1
    with pytest.raises(Deep4DError, match="theta"):
        similarity.dissimilarity(f, theta=1.5)


def test_precost_is_the_mean_along_the_straight_blend():
    rng = np.random.default_rng(2)
    S = rng.random((12, 9))
    core_a, core_b, L, alpha = (2, 8), (2, 6), 3, 0.01
    M = build.precost(S, core_a, core_b, [L], alpha, False, 3)
    for i, u in enumerate(range(core_a[0], core_a[1] + 1)):
        for j, v in enumerate(range(core_b[0], core_b[1] + 1)):
            want = np.mean([S[u + k, v - L + 1 + k] for k in range(L)]) + alpha * (L - 1)
            assert M[i, j] == pytest.approx(want) if u + L <= 12 else M[i, j] == np.inf
    same = build.precost(S[:9, :9], (2, 6), (2, 6), [L], alpha, True, 3)
    assert np.isinf(same[0, 0]) and np.isfinite(same[4, 0])      # only jumps back by >= b_min in one motion


def test_dtw_path_follows_the_cheap_cells():
    cost = np.ones((4, 3))
    for i, j in [(0, 0), (1, 0), (2, 1), (3, 2)]:
        cost[i, j] = 0.0
    steps = build.dtw_path(cost)
    assert steps.tolist() == [mg.STEP_A, 0, 0]
    assert mg.warp_cells(steps).tolist() == [[0, 0], [1, 0], [2, 1], [3, 2]]


def test_vectorised_dtw_agrees_with_the_path_search():
    rng = np.random.default_rng(3)
    S = rng.random((30, 30))
    frames = [dict(codes=np.zeros((30, 1)))]
    cands = [(0, 20, 0, 8), (0, 15, 0, 12), (0, 25, 0, 5)]
    res = build.dtw_costs(S, cands, frames, [0], 3, 5, 0.01)
    for (A, u, B, v), (cost, mean, la, lb, L) in zip(cands, res):
        la, lb = int(la), int(lb)
        sub = S[u:u + la, v - lb + 1:v + 1]
        steps = build.dtw_path(sub)
        assert len(steps) + 1 == L
        assert sub[tuple(mg.warp_cells(steps).T)].mean() == pytest.approx(mean)
        assert cost == pytest.approx(mean + 0.01 * (L - 1))
        for la2 in range(3, min(5, 30 - u) + 1):        # nothing shorter or longer on A is cheaper for this lb
            sub2 = S[u:u + la2, v - lb + 1:v + 1]
            s2 = build.dtw_path(sub2)
            alt = sub2[tuple(mg.warp_cells(s2).T)].mean() + 0.01 * len(s2)
            assert alt >= cost - 1e-9


# -- a real graph ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_graph(tiny_model):
    g, S = build.build_graph(tiny_model, candidates_mode="all")
    return g, S


def _digraph(g: mg.MotionGraph, edges):
    """Node numbering and the (src, dst, cost) arrays of natural edges + the given transitions."""
    seqs = g.sequences
    node0 = np.cumsum([0] + [s.core_end - s.core_start + 1 for s in seqs])
    src, dst, cost = [], [], []
    for i, s in enumerate(seqs):
        n = s.core_end - s.core_start
        src += list(range(node0[i], node0[i] + n))
        dst += list(range(node0[i] + 1, node0[i] + n + 1))
        cost += [g.alpha / g.fps] * n
    for (A, u, B, v, c) in edges:
        src.append(node0[A] + u - seqs[A].core_start)
        dst.append(node0[B] + v - seqs[B].core_start)
        cost.append(c)
    return int(node0[-1]), np.array(src), np.array(dst), np.array(cost)


def _all_pairs(n, src, dst, cost):
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra
    return dijkstra(csr_matrix((cost, (src, dst)), shape=(n, n)), directed=True)


def test_pruned_graph_keeps_the_full_digraphs_shortest_paths(tiny_model, tiny_graph):
    """Against scipy on the digraph of every transition that has a smooth blend: same costs between all
    pairs of nodes, strongly connected, and far fewer transitions."""
    from deep4d_addon.model.modelfile import ModelFolder
    g, S = tiny_graph
    t = g.transitions
    kept = list(zip(t["source_sequence"], t["source_frame"], t["target_sequence"], t["target_frame"], t["cost"]))
    # The full digraph: every pair of nodes, costed and checked the way the build does.
    model = ModelFolder.open(tiny_model)
    frames = similarity.decode_frames(model)
    b_min, b_max = g.settings["b_min"], g.settings["b_max"]
    core = build.cores(frames, b_min)
    offsets = list(np.cumsum([0] + [len(f["codes"]) for f in frames][:-1]))
    cands = build.candidates(S, frames, core, offsets, b_min, b_max, g.alpha / g.fps, "all")
    res = build.dtw_costs(S, cands, frames, offsets, b_min, b_max, g.alpha / g.fps)
    smooth = build.Smoothness(model, frames, offsets, S, b_max, g.alpha / g.fps)
    full = []
    for c, r in zip(cands, res):
        if np.isfinite(r[0]):
            fit = smooth.fit(c, int(r[2]), int(r[3]))
            if fit is not None:
                full.append((*c, fit[4]))
    assert len(full) > len(kept)
    d_pruned = _all_pairs(*_digraph(g, kept))
    d_full = _all_pairs(*_digraph(g, full))
    assert np.isfinite(d_pruned).all() and g.stats["strongly_connected"] is True
    assert np.allclose(d_pruned, d_full, rtol=1e-9, atol=1e-9)


def test_every_kept_blend_is_smooth(tiny_model, tiny_graph):
    """No step of a transition's latent or world-space mesh is larger than the largest captured step of the
    two motions (decoded here independently of the build's own check)."""
    from deep4d_addon.model.decoding import ShapeDecoder, to_world
    from deep4d_addon.model.modelfile import ModelFolder
    g, _ = tiny_graph
    model = ModelFolder.open(tiny_model)
    dec = ShapeDecoder(model)
    tracks = {n: model.latents(n) for n in model.sequence_names}
    L = model.latent_dim

    def steps(codes, pos, rot):
        w = to_world(dec.decode(codes), pos, rot)
        return (np.linalg.norm(np.diff(codes[:, :L], axis=0), axis=1).max(),
                np.sqrt((np.diff(w, axis=0) ** 2).sum(-1).mean(-1)).max())
    bound = {n: steps(*tracks[n]) for n in tracks}
    worst = 0.0
    for e in range(0, g.num_transitions, 7):
        a = g.sequences[g.transitions["source_sequence"][e]]
        b = g.sequences[g.transitions["target_sequence"][e]]
        u = int(g.transitions["source_frame"][e])
        rows = [(g.transitions["source_sequence"][e], u, g.transitions["source_sequence"][e], u, 0.0, u, u)]
        plan._transition(g, e, rows)
        tr = render.Tracks.for_graph(g, tracks)
        codes, pos, rot = render.render(tr, np.array(rows, float))
        mu_step, v_step = steps(codes, pos, rot)
        lim = np.maximum(bound[a.name], bound[b.name])
        worst = max(worst, mu_step / lim[0], v_step / lim[1])
    assert worst <= 1.0 + 1e-4


def test_the_graph_survives_json_and_id_property_forms(tiny_graph):
    g, _ = tiny_graph
    d = json.loads(json.dumps(g.to_dict()))
    g2 = mg.MotionGraph.from_dict(d)
    assert g2.sequence_names == g.sequence_names and g2.num_transitions == g.num_transitions
    assert all(np.array_equal(g2.transitions[k], g.transitions[k]) for k in g.transitions)
    for e in (0, g.num_transitions - 1):
        assert np.array_equal(g2.warp(e), g.warp(e)) and len(g2.warp(e)) == g2.transitions["frames"][e] - 1


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(format="other"), "format"),
    (lambda d: d.update(version=9), "version 9"),
    (lambda d: d["transitions"].pop("cost"), "transitions.cost is missing"),
    (lambda d: d["transitions"]["la"].__setitem__(0, 999), "transition 0: its warp does not match"),
    (lambda d: d["transitions"]["source_frame"].__setitem__(0, 0), "transition 0: source frame 0 is not a node"),
    (lambda d: d["sequences"][0].update(core_end=10 ** 6), "do not lie inside"),
    (lambda d: d["transitions"]["cost"].__setitem__(1, "x"), "transitions.cost holds something other"),
])
def test_a_damaged_graph_is_refused_naming_the_field(tiny_graph, change, message):
    g, _ = tiny_graph
    d = json.loads(json.dumps(g.to_dict()))
    change(d)
    with pytest.raises(Deep4DError, match=message):
        mg.MotionGraph.from_dict(d, where="deep4d_graph")


# -- planning -------------------------------------------------------------------------------------------------
def _tracks(tiny_model):
    from deep4d_addon.model.modelfile import ModelFolder
    m = ModelFolder.open(tiny_model)
    return {n: m.latents(n) for n in m.sequence_names}


def test_without_requests_the_motion_plays_as_captured_then_loops(tiny_model, tiny_graph):
    g, _ = tiny_graph
    tracks = _tracks(tiny_model)
    codes, pos, rot = tracks["walk"]
    p = plan.performance(g, tracks, [], 200, start_motion="walk")
    n = g.sequences[0].core_end + 1
    assert np.allclose(p.codes[:n], codes[:n], atol=1e-6)
    assert np.allclose(p.root_position[:n], pos[:n], atol=1e-4)          # the captured root, exactly
    assert np.allclose(np.abs((p.root_rotation[:n] * rot[:n]).sum(1)), 1, atol=1e-5)
    assert set(p.sources[:, 0].astype(int)) == {0} and set(p.sources[:, 2].astype(int)) == {0}
    assert any(s["kind"] == "transition" and s["from"] == s["to"] == "walk" for s in p.segments)


def test_a_request_transitions_to_its_motion_and_the_root_does_not_jump(tiny_model, tiny_graph, monkeypatch):
    g, _ = tiny_graph
    tracks = _tracks(tiny_model)
    plans = []                                      # per planning, the nodes its Dijkstra expanded, in order
    path, out_edges = plan.Planner.path, mg.MotionGraph.out_edges

    class Expanding(dict):
        def get(self, node, default=None):
            plans[-1].append(node)
            return dict.get(self, node, default)

    monkeypatch.setattr(mg.MotionGraph, "out_edges", lambda graph: Expanding(out_edges(graph)))
    monkeypatch.setattr(plan.Planner, "path", lambda planner, *a: plans.append([]) or path(planner, *a))
    p = plan.performance(g, tracks, [plan.Request(15, "wave"), plan.Request(70, "walk")], 140, start_motion="walk")
    r1, r2 = p.requests
    assert r1["planned_at"] == 15 and r1["reached"] is not None and r1["reached"] < 15 + 2 * g.settings["b_max"]
    assert p.sources[r1["reached"], 2] == g.index("wave") and p.sources[r1["reached"], 4] == 1.0
    assert r2["reached"] is not None and p.sources[-1, 2] == g.index("walk")
    # Each planning expands a node at most once, so never more than the graph has (its time: bench_graph.py).
    nodes = sum(q.core_end - q.core_start + 1 for q in g.sequences)
    assert len(plans) == len(p.plan_ms) == 2
    assert all(0 < len(seen) == len(set(seen)) <= nodes for seen in plans), [len(seen) for seen in plans]
    # Root: no step bigger than the largest captured one (ground plane and height).
    cap = max(np.linalg.norm(np.diff(tracks[n][1], axis=0), axis=1).max() for n in tracks)
    assert np.linalg.norm(np.diff(p.root_position, axis=0), axis=1).max() <= cap * 1.05
    assert np.allclose(np.linalg.norm(p.root_rotation, axis=1), 1, atol=1e-5)


def test_a_request_for_the_current_motion_costs_nothing(tiny_model, tiny_graph):
    g, _ = tiny_graph
    p = plan.performance(g, _tracks(tiny_model), [(20, "walk")], 40, start_motion="walk")
    assert p.requests[0]["cost"] == 0.0 and p.requests[0]["reached"] == 20


@pytest.mark.parametrize("requests, message", [
    ([(10, "fly")], r"no motion 'fly' in the motion graph \(it has walk, wave\)"),
    ([(30, "wave"), (10, "walk")], "give requests in frame order"),
    ([(10, "wave"), (10, "walk")], "one request a frame"),
    ([(500, "wave")], "outside the performance"),
])
def test_bad_requests_are_refused_clearly(tiny_model, tiny_graph, requests, message):
    g, _ = tiny_graph
    with pytest.raises(Deep4DError, match=message):
        plan.performance(g, _tracks(tiny_model), requests, 100)


def test_a_request_before_the_last_was_reached_is_replanned_with_a_warning(tiny_model, tiny_graph):
    g, _ = tiny_graph
    p = plan.performance(g, _tracks(tiny_model), [(12, "wave"), (13, "walk")], 80, start_motion="walk")
    assert p.warnings and ("planned again" in p.warnings[0] or "still going to wave" in p.warnings[0])


def test_short_motions_and_one_motion_captures(tiny_model):
    from deep4d_addon.model.modelfile import ModelFolder
    m = ModelFolder.open(tiny_model)
    frames = similarity.decode_frames(m)
    with pytest.raises(Deep4DError, match=r"motion 'walk' has 40 frames: blends of at least 21"):
        build.cores(frames, 21)
    g, _ = build.build_graph(m, frames=frames[:1])
    assert "one motion" in g.stats["warning"] and g.sequences[0].loop >= 0 and g.stats["strongly_connected"]


def test_a_graph_built_for_another_model_is_refused(tiny_model, tiny_graph, tmp_path):
    g, _ = tiny_graph
    g.check_model(tiny_model)
    other = tmp_path / "model"
    shutil.copytree(tiny_model, other)
    with np.load(other / "latents.npz") as z:
        data = {k: z[k].copy() for k in z.files}
    data["walk.mu"][0, 0] += 1.0
    np.savez(other / "latents.npz", **data)
    with pytest.raises(Deep4DError, match="built for another model"):
        g.check_model(other)


# -- the command line -----------------------------------------------------------------------------------------
def test_graph_and_animate_commands(tiny_model, tmp_path):
    out = tmp_path / "graph.json"
    r = cli("graph", tiny_model, out, "--image", tmp_path / "pic")
    assert r.returncode == 0, r.stderr
    stats = json.loads(r.stdout)
    for key in ("nodes", "edges", "build_seconds", "strongly_connected"):
        assert key in stats
    assert stats["strongly_connected"] is True and (tmp_path / "pic_graph.png").is_file()
    track = tmp_path / "track.npy"
    r = cli("animate", tiny_model, out, "--request", "15:wave", "--request", "60:walk", "--frames", "90", track,
            "--roots", tmp_path / "roots.npy")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    codes = np.load(track)
    assert codes.shape == (90, res["code_dim"]) and np.load(tmp_path / "roots.npy").shape == (90, 7)
    assert [q["motion"] for q in res["requests"]] == ["wave", "walk"]
    # The same again is the same track (what two farm workers compute).
    again = tmp_path / "again.npy"
    assert cli("animate", tiny_model, out, "--request", "15:wave", "--request", "60:walk", "--frames", "90",
               again).returncode == 0
    assert np.array_equal(np.load(again), codes)


def test_commands_refuse_bad_input_and_keep_files(tiny_model, tmp_path):
    mine = tmp_path / "mine.json"
    mine.write_text('{"mine": true}')
    r = cli("graph", tiny_model, mine)
    assert r.returncode == 2 and "not a motion graph written by Deep4D" in r.stderr
    assert mine.read_text() == '{"mine": true}'
    r = cli("graph", tiny_model, tiny_model / "graph.json")
    assert r.returncode == 2 and "inside" in r.stderr and not (tiny_model / "graph.json").exists()
    r = cli("animate", tiny_model, mine, "--frames", "10", tmp_path / "t.npy")
    assert r.returncode == 2 and "format" in r.stderr
    r = cli("animate", tiny_model, mine, "--request", "walk", "--frames", "10", tmp_path / "t.npy")
    assert r.returncode == 2 and "FRAME:MOTION" in r.stderr


def test_graph_stops_on_a_cancel_message_and_writes_nothing(tiny_model, tmp_path):
    """Cancelled like every command (the Blender build's Cancel): status 143, one error line, no file."""
    import os
    import subprocess
    from _support import cli_start
    from deep4d_addon.core import cancel
    env = dict(os.environ, **{cancel.STDIN_ENV: "1"})
    out = tmp_path / "graph.json"
    p = cli_start(["graph", tiny_model, out, "--json-progress", "--candidates", "all"], env=env,
                  stdin=subprocess.PIPE)
    for line in p.stdout:                      # wait for the work to start, then ask it to stop
        if '"progress"' in line:
            p.stdin.write("cancel\n")
            p.stdin.flush()
            break
    p.stdout.read()
    err = p.stderr.read()
    assert p.wait(timeout=120) == 143, err
    assert "cancelled" in err and not out.exists() and list(tmp_path.iterdir()) == []
