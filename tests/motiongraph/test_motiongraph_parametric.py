"""Parametric motions: a walk and a run blended by speed ("walk at 1.6 m/s"), on the demo capture (the
tiny one has no run).  The planned root speed must be within 10 % of the one asked for, and every blend step
within the transitions' smoothness bound."""
from __future__ import annotations

import numpy as np
import pytest

from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.motiongraph import build, graph as mg, parametric, plan



@pytest.fixture(scope="module")
def locomotion(tmp_path_factory):
    """The demo capture (walk, run, jump, wave), a quickly trained shape model of it and its graph."""
    from deep4d_addon import synth, training
    from deep4d_addon.model.modelfile import ModelFolder
    root = tmp_path_factory.mktemp("locomotion")
    synth.generate(root / "capture", "demo", seed=0)
    training.train(root / "capture", root / "model", parts="shape", preset="tiny", emit=lambda e: None)
    model = ModelFolder.open(root / "model")
    g, S = build.build_graph(model)
    return model, g, S, {n: model.latents(n) for n in model.sequence_names}


def test_the_walk_and_the_run_pair_up_and_nothing_else_does(locomotion):
    _, g, _, _ = locomotion
    assert [(g.sequence_names[q["slow"]], g.sequence_names[q["fast"]]) for q in g.parametric] == [("walk", "run")]
    q = g.parametric[0]
    assert 1.0 < q["slow_speed"] < 1.6 and 2.0 < q["fast_speed"] < 3.0
    g2 = mg.MotionGraph.from_dict(g.to_dict())
    assert g2.parametric == g.parametric


def test_the_cycle_is_found_on_a_made_up_motion():
    t = np.arange(90)
    x = np.stack([np.sin(2 * np.pi * t / 24), np.cos(2 * np.pi * t / 24)], axis=1)
    S = np.linalg.norm(x[:, None] - x[None], axis=-1)
    assert parametric.find_cycle(S / S.max(), 10)[0] == 24
    assert parametric.find_cycle(np.abs(t[:, None] - t[None]) / 90.0, 10) is None       # never comes back


def _speed(perf, start, end, fps):
    p = perf.root_position[start:end, :2].astype(np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() * fps / (end - start - 1))


@pytest.mark.parametrize("speed", [1.5, 1.9, 2.3])
def test_a_requested_speed_is_planned_within_ten_percent(locomotion, speed):
    _, g, _, tracks = locomotion
    perf = plan.performance(g, tracks, [plan.Request(20, "walk", speed)], 260, start_motion="walk")
    reached = perf.requests[0]["reached"]
    assert reached is not None and reached < 20 + 2 * g.fps
    got = _speed(perf, reached + 1, 260, g.fps)
    assert abs(got - speed) <= 0.1 * speed, (got, speed)
    blend = [s for s in perf.segments if s["kind"] == "blend"]
    assert blend and blend[0]["motion"] == "walk+run"


def test_blend_steps_stay_within_the_transitions_bound(locomotion):
    """Latent and world-space mesh steps of a performance that speeds up, slows down and leaves the blend
    for the jump: none larger than the largest captured step of the motions it plays."""
    from deep4d_addon.model.decoding import ShapeDecoder, to_world
    model, g, _, tracks = locomotion
    dec = ShapeDecoder(model)
    L = model.latent_dim

    def steps(codes, pos, rot):
        w = to_world(dec.decode(codes), pos, rot)
        return (np.linalg.norm(np.diff(codes[:, :L], axis=0), axis=1),
                np.sqrt((np.diff(w, axis=0) ** 2).sum(-1).mean(-1)))
    bound = [max(steps(*tracks[n])[k].max() for n in ("walk", "run")) for k in (0, 1)]
    reqs = [plan.Request(20, "walk", 2.2), plan.Request(120, "walk", 1.5), plan.Request(220, "run")]
    perf = plan.performance(g, tracks, reqs, 320, start_motion="walk")
    assert all(r["reached"] is not None for r in perf.requests), perf.requests
    in_blend = perf.sources[1:, 0] != perf.sources[1:, 2]       # steps into frames that mix two motions
    mu, verts = steps(perf.codes, perf.root_position, perf.root_rotation)
    assert in_blend.sum() > 100
    assert mu[in_blend].max() <= bound[0] and verts[in_blend].max() <= bound[1]


def test_speeds_outside_the_pair_and_motions_without_one_are_refused(locomotion):
    _, g, _, tracks = locomotion
    with pytest.raises(Deep4DError, match=r"9 m/s is outside what this pair of motions can blend: 1\.\d\d m/s to"):
        plan.performance(g, tracks, [plan.Request(10, "walk", 9.0)], 50)
    with pytest.raises(Deep4DError, match="'wave' has no parametric blend to set its speed"):
        plan.performance(g, tracks, [plan.Request(10, "wave", 1.0)], 50)
    assert plan.parse_request("40:walk@1.6") == plan.Request(40, "walk", 1.6)
    with pytest.raises(Deep4DError, match="the speed"):
        plan.parse_request("40:walk@fast")
