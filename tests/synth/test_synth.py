"""The synthetic capture generator: a plausible, deterministic, capture-like performer (not skinned geometry)."""
import json

import numpy as np
import pytest

from deep4d_addon.rig import lbs, quat
from deep4d_addon import synth
from deep4d_addon.io.capture import Capture
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.rig.retarget import CANONICAL_JOINTS, CANONICAL_PARENTS
from deep4d_addon.rig.skeleton import Motion, forward_kinematics
from deep4d_addon.synth import body, motion as mocap, rig, texture


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "tiny"
    calls = []
    summary = synth.generate(out, "tiny", seed=0, progress=lambda *a: calls.append(a))
    return out, summary, calls


@pytest.fixture(scope="module")
def tiny_character():
    return synth.build_character("tiny", 0)


def _all_frames(cap):
    rot = np.concatenate([np.asarray(cap.rotations(s.name)) for s in cap.sequences])
    pos = np.concatenate([np.asarray(cap.joints(s.name)) for s in cap.sequences])
    verts = np.concatenate([np.asarray(cap.vertices(s.name)) for s in cap.sequences])
    return rot, pos, verts


# -- the capture --------------------------------------------------------------------------------------------

def test_tiny_capture_is_valid_and_within_the_preset_bounds(tiny):
    out, summary, _ = tiny
    cap = Capture.open(out)
    cap.validate(decode_textures=True)
    assert cap.joint_names == CANONICAL_JOINTS and cap.parents == CANONICAL_PARENTS
    assert cap.fps == 30.0
    assert len(cap.sequences) == 2 and all(1 <= s.frames <= 40 for s in cap.sequences)
    assert cap.num_vertices <= 1000
    assert cap.texture_size == (64, 64)
    F = len(cap.faces)
    assert cap.faces.dtype == np.int32 and cap.uv.shape == (F, 3, 2)
    assert cap.uv.min() >= 0.0 and cap.uv.max() <= 1.0
    for s in cap.sequences:
        v, j, r = cap.vertices(s.name), cap.joints(s.name), cap.rotations(s.name)
        assert v.shape == (s.frames, cap.num_vertices, 3) and j.shape == (s.frames, 22, 3)
        assert r is not None and r.shape == (s.frames, 22, 4)
        assert np.isfinite(v).all() and np.isfinite(j).all() and np.isfinite(r).all()
        assert np.allclose(np.linalg.norm(r, axis=-1), 1.0, atol=1e-5)
    assert summary["vertices"] == cap.num_vertices and summary["frames"] == cap.total_frames
    src = json.loads((out / "capture.json").read_text())["source"]
    assert src["generator"] == "deep4d-synth" and src["preset"] == "tiny" and src["seed"] == 0
    for s in cap.sequences:
        assert src["bvh"][s.name] == f"bvh/{s.name}.bvh"
        assert (out / src["bvh"][s.name]).is_file()


def test_the_performer_is_a_person_of_about_1_75_m(tiny):
    cap = Capture.open(tiny[0])
    head = CANONICAL_JOINTS.index("Head")
    for s in cap.sequences:
        v = np.asarray(cap.vertices(s.name))
        j = np.asarray(cap.joints(s.name))
        assert np.all(v[..., 2].min(axis=1) > -0.02)                  # never below the floor
        if s.name == "walk":
            height = v[..., 2].max(axis=1) - v[..., 2].min(axis=1)
            assert np.all((height > 1.68) & (height < 1.82))
            assert np.all(j[:, head, 2] > 1.45)
            width = np.ptp(v[:, :, 0] - j[:, :1, 0], axis=1)          # arms hanging at the sides
            assert np.all((width > 0.4) & (width < 0.9))
        else:
            assert np.all(j[:, head, 2] > 0.9)


def test_bvh_written_beside_the_capture_replays_the_joints(tiny):
    from deep4d_addon.io import bvh
    out = tiny[0]
    cap = Capture.open(out)
    for s in cap.sequences:
        skel, motion, _ = bvh.load_bvh(out / "bvh" / f"{s.name}.bvh", scale=1.0)
        assert motion.num_frames == s.frames and abs(motion.fps - 30.0) < 1e-3
        pos, _rot = forward_kinematics(skel, motion)
        names = [n for n in skel.names]
        order = [names.index(n) for n in CANONICAL_JOINTS]
        assert np.abs(pos[:, order] - np.asarray(cap.joints(s.name))).max() < 1e-3


def test_progress_is_reported_for_every_frame(tiny):
    out, summary, calls = tiny
    frames = [c for c in calls if c[0] != "prepare"]
    assert len(frames) == summary["frames"]
    assert [c[1] for c in frames] == list(range(1, summary["frames"] + 1))
    assert all(c[2] == summary["frames"] for c in frames)
    assert {c[0] for c in frames} == {"synthesize"}
    assert [c[1] for c in calls if c[0] == "prepare"] == [0, 1, 2, 3]


def test_edges_never_stretch_far_beyond_their_rest_length(tiny, tiny_character):
    cap = Capture.open(tiny[0])
    mesh = tiny_character.mesh
    e = mesh.edges
    rest = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    assert np.array_equal(cap.faces, mesh.faces)
    worst = 0.0
    for s in cap.sequences:
        v = np.asarray(cap.vertices(s.name), dtype=np.float64)
        ratio = np.linalg.norm(v[:, e[:, 0]] - v[:, e[:, 1]], axis=2) / rest
        worst = max(worst, float(ratio.max()))
    print(f"worst edge stretch on the tiny capture: {worst:.2f} x rest")
    assert worst < 1.8


def test_textures_change_with_the_pose_but_the_print_stays(tiny):
    cap = Capture.open(tiny[0])
    seq = cap.sequences[0].name
    a = cap.texture(seq, 0).astype(np.float64)
    b = cap.texture(seq, cap.sequences[0].frames - 1).astype(np.float64)
    assert a.shape == (64, 64, 3)
    assert np.abs(a - b).mean() > 0.5                              # pose-dependent shading
    corr = np.corrcoef(a.ravel(), b.ravel())[0, 1]
    assert 0.9 < corr < 1.0                                        # the same static print


def test_generation_is_deterministic_per_seed(tiny, tiny_capture, tmp_path):
    out = tiny[0]
    again = tiny_capture                        # seed 0 generated again, by the session's fixture
    other = tmp_path / "other"
    synth.generate(other, "tiny", seed=1)
    for s in Capture.open(out).sequences:
        for kind in ("vertices", "joints", "rotations"):
            assert (out / s.name / f"{kind}.npy").read_bytes() == (again / s.name / f"{kind}.npy").read_bytes()
        assert (out / s.name / "textures" / "000007.png").read_bytes() == \
               (again / s.name / "textures" / "000007.png").read_bytes()
        assert (out / "bvh" / f"{s.name}.bvh").read_bytes() == (again / "bvh" / f"{s.name}.bvh").read_bytes()
        v0 = np.load(out / s.name / "vertices.npy")
        v1 = np.load(other / s.name / "vertices.npy")
        assert v0.shape == v1.shape and np.abs(v0 - v1).max() > 0.01
    assert (out / "topology.npz").read_bytes() == (again / "topology.npz").read_bytes()


def test_lbs_cannot_reproduce_the_capture_cloth_is_where_it_fails(tiny):
    cap = Capture.open(tiny[0])
    rot, pos, verts = _all_frames(cap)
    model = lbs.fit_lbs(rot, pos, verts)
    per_vertex = model.residual(rot, pos, verts)
    total = float(np.sqrt(np.mean(per_vertex ** 2)))
    parts = cap.meta["source"]["parts"]
    cloth = np.concatenate([np.arange(*parts[p]) for p in cap.meta["source"]["cloth_parts"]])
    head = np.arange(*parts["head"])
    cloth_rmse = float(np.sqrt(np.mean(per_vertex[cloth] ** 2)))
    head_rmse = float(np.sqrt(np.mean(per_vertex[head] ** 2)))
    print(f"LBS residual RMSE {1000 * total:.2f} mm on the tiny capture "
          f"(cloth {1000 * cloth_rmse:.2f} mm, head {1000 * head_rmse:.3f} mm)")
    # Millimetres, not numerical noise (the same fit is exact to 1e-13 m on LBS data, see test_lbs.py);
    # 80 frames against 88 free parameters per vertex is a generous fit: the demo preset leaves about 12 mm.
    assert total > 0.002 and cloth_rmse > 0.0025
    assert head_rmse < 0.05 * cloth_rmse


def test_bad_arguments_are_reported(tmp_path, tiny):
    with pytest.raises(Deep4DError, match="preset"):
        synth.generate(tmp_path / "x", "huge")
    with pytest.raises(Deep4DError, match="seed"):
        synth.generate(tmp_path / "x", "tiny", seed=-1)
    with pytest.raises(Deep4DError, match="no_such.bvh"):
        synth.generate(tmp_path / "x", "tiny", bvh_files=[tmp_path / "no_such.bvh"])
    with pytest.raises(Deep4DError, match="already exists"):
        synth.generate(tiny[0], "tiny")
    assert not (tmp_path / "x").exists()


# -- the mesh and its atlas ---------------------------------------------------------------------------------

@pytest.mark.parametrize("preset", ["tiny", "demo"])
def test_one_mesh_with_a_non_overlapping_uv_atlas(preset):
    p = synth.PRESETS[preset]
    skel = rig.make_skeleton()
    parts = body.make_parts(skel, p.density)
    mesh = body.build_mesh(parts, p.texture_size)
    V = len(mesh.vertices)
    if preset == "demo":
        assert 3000 <= V <= 5000
    assert mesh.faces.min() == 0 and mesh.faces.max() == V - 1
    assert len(np.unique(mesh.faces)) == V                         # no stray vertex
    margin = 1.0 / p.texture_size
    rects = [pt.chart for pt in parts]
    for i, (x0, y0, w, h) in enumerate(rects):
        assert x0 >= 0 and y0 >= 0 and x0 + w <= 1 and y0 + h <= 1
        f = mesh.face_part == i
        uv = mesh.uv[f]
        assert uv[..., 0].min() >= x0 - 1e-6 and uv[..., 0].max() <= x0 + w + 1e-6
        assert uv[..., 1].min() >= y0 - 1e-6 and uv[..., 1].max() <= y0 + h + 1e-6
        for j, (a0, b0, aw, bh) in enumerate(rects[:i]):
            apart = (x0 >= a0 + aw + margin or a0 >= x0 + w + margin or
                     y0 >= b0 + bh + margin or b0 >= y0 + h + margin)
            assert apart, f"charts {parts[i].name} and {parts[j].name} overlap or touch"
    # Triangles face outwards: the mesh encloses positive volume part by part.
    tri = mesh.vertices[mesh.faces]
    signed = np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    for i, pt in enumerate(parts):
        assert signed[mesh.face_part == i].sum() > 0, pt.name


def test_rasterised_atlas_and_fast_textures():
    character = synth.build_character("tiny", 0)
    mesh = character.mesh
    tri, bary = texture.rasterize(mesh.uv, 64)
    hit = tri >= 0
    assert hit.mean() > 0.4
    assert np.allclose(bary[hit].sum(axis=1), 1.0, atol=1e-5) and bary[hit].min() >= -1e-5
    # the texel's interpolated uv is the texel centre
    r, c = np.divmod(np.nonzero(hit)[0], 64)
    uv = np.einsum("nk,nkc->nc", bary[hit], mesh.uv[tri[hit]])
    assert np.abs(uv[:, 0] - (c + 0.5) / 64).max() < 1e-4
    assert np.abs(uv[:, 1] - (1 - (r + 0.5) / 64)).max() < 1e-4
    # a paper-scale texture frame from the baked layout
    parts = body.make_parts(rig.make_skeleton(), 1.0)
    big = body.build_mesh(parts, 1024)
    baker = texture.TextureBaker(big, 1024, 0)
    V = len(big.vertices)
    rng = np.random.default_rng(0)
    img = baker.frame(rng.uniform(size=V), rng.uniform(size=V), rng.uniform(size=V))
    assert img.shape == (1024, 1024, 3) and img.dtype == np.uint8   # its speed: bench/bench_synth.py


def test_text_font_spells_the_logo():
    x, y = np.meshgrid(np.linspace(-0.2, 0.2, 400), np.linspace(-0.05, 0.05, 100))
    m = texture.text_mask(x, y, "DEEP4D", 0.07)
    assert 0.1 < m.mean() < 0.6
    assert not texture.text_mask(x + 0.5, y, "DEEP4D", 0.07).any()


# -- motion -------------------------------------------------------------------------------------------------

def _clip(kind, seed=0, frames=150):
    skel = rig.make_skeleton()
    clip = mocap.make_clip(kind, skel, np.random.default_rng(seed), frames, 30)
    pos, rot = forward_kinematics(skel, clip.captured())
    return clip, pos, rot, rig.foot_points(pos, rot)


@pytest.mark.parametrize("kind, speed", [("walk", (1.0, 1.8)), ("run", (1.8, 4.0)), ("wave", (0.0, 0.15))])
def test_locomotion_speed_and_planted_feet(kind, speed):
    clip, pos, rot, feet = _clip(kind)
    root = pos[:, 0]
    v = np.linalg.norm(np.diff(root[:, :2], axis=0), axis=1) * 30.0
    assert speed[0] < v.mean() < speed[1]
    assert feet[..., 2].min() > -0.01                                 # never through the floor
    # a sole point on the floor stays where it is (no skating)
    moving = []
    for t in range(1, len(feet)):
        on = (feet[t, ..., 2] < 0.004) & (feet[t - 1, ..., 2] < 0.004)
        moving += list(np.linalg.norm(feet[t, ..., :2] - feet[t - 1, ..., :2], axis=-1)[on] * 30.0)
    assert np.median(moving) < 0.25
    # the pelvis bobs
    if kind in ("walk", "run"):
        assert 0.02 < np.ptp(root[:, 2]) < 0.15


def test_jump_crouches_flies_and_lands():
    clip, pos, rot, feet = _clip("jump")
    hips = pos[:, 0, 2]
    stand = np.median(hips)
    assert hips.min() < stand - 0.2                                   # crouch
    airborne = feet[..., 2].min(axis=(1, 2)) > 0.05
    assert airborne.sum() >= 5                                        # flight
    assert hips.max() > stand + 0.1


def test_seeds_vary_the_motion():
    _, a, _, _ = _clip("walk", 0)
    _, b, _, _ = _clip("walk", 1)
    assert np.abs(a - b).max() > 0.05


# -- deformation --------------------------------------------------------------------------------------------

def test_cloth_depends_on_history_skin_does_not(tiny_character):
    ch = tiny_character
    skel = ch.skeleton
    rest = skel.rest_positions()[:1]
    poses = rig.pose({"L_arm_abd": 10, "R_arm_abd": 10}, 1)
    lifted = rig.pose({"L_arm_abd": 10, "R_arm_abd": 10, "L_hip_flex": 40, "spine_flex": 20}, 1)
    pa, ra = forward_kinematics(skel, Motion(rest, poses, 30.0))
    pb, rb = forward_kinematics(skel, Motion(rest, lifted, 30.0))
    d1 = ch.deformer()
    d1.settle(pa[0], ra[0])
    v_moving, _ = d1.step(pb[0], rb[0])            # arrives at pose B from pose A
    d2 = ch.deformer()
    d2.settle(pb[0], rb[0])
    v_resting, _ = d2.step(pb[0], rb[0])           # has been at pose B all along
    cloth = d1.cloth
    skin_diff = np.abs(v_moving[~cloth] - v_resting[~cloth]).max()
    cloth_diff = np.linalg.norm(v_moving[cloth] - v_resting[cloth], axis=1).max()
    assert skin_diff < 1e-9
    assert cloth_diff > 0.01


def test_biceps_bulge_is_non_linear_in_the_elbow_angle(tiny_character):
    ch = tiny_character
    skel = ch.skeleton
    d = ch.deformer()
    arm = ch.mesh.parts[[p.name for p in ch.mesh.parts].index("arm_L")]
    ids = np.arange(arm.first, arm.first + arm.count)
    bulge = []
    for elbow in (0.0, 30.0, 60.0, 90.0, 120.0):
        local = rig.pose({"L_arm_abd": 10, "L_elbow": elbow}, 1)
        p, r = forward_kinematics(skel, Motion(skel.rest_positions()[:1], local, 30.0))
        skinned, n = d.skin(p[0], r[0])
        bulged = d._bulge(skinned.copy(), n, r[0])
        bulge.append(np.linalg.norm(bulged[ids] - skinned[ids], axis=1).max())
    bulge = np.array(bulge)
    assert bulge[0] == 0.0 and bulge[-1] > 0.006
    steps = np.diff(bulge)
    assert steps.max() > 2.0 * steps.min() + 1e-4                    # not proportional to the angle


def test_simulation_survives_violent_motion(tiny_character):
    ch = tiny_character
    skel = ch.skeleton
    rng = np.random.default_rng(5)
    T = 45
    local = quat.from_axis_angle(rng.normal(size=(T, 22, 3)), rng.uniform(0, 2.5, (T, 22)))
    root = np.cumsum(rng.normal(0, 0.3, (T, 3)), axis=0) + np.array([0, 0, 1.0])
    pos, rot = forward_kinematics(skel, Motion(root, local, 30.0))
    d = ch.deformer()
    d.settle(pos[0], rot[0], 5)
    e = ch.mesh.edges
    cloth_edges = d.cloth[e[:, 0]] & d.cloth[e[:, 1]]
    rest = np.linalg.norm(ch.mesh.vertices[e[:, 0]] - ch.mesh.vertices[e[:, 1]], axis=1)
    for t in range(T):
        v, shading = d.step(pos[t], rot[t])
        assert np.isfinite(v).all()
        assert all(np.isfinite(a).all() for a in shading.values())
        tgt, _ = d.target(pos[t], rot[t])
        assert np.linalg.norm(v[d.cloth] - tgt[d.cloth], axis=1).max() < 0.3
        ratio = np.linalg.norm(v[e[cloth_edges, 0]] - v[e[cloth_edges, 1]], axis=1) / rest[cloth_edges]
        assert ratio.max() < 2.5


# -- external mocap -----------------------------------------------------------------------------------------

def test_an_external_bvh_drives_the_performer(tmp_path, shared_data):
    src = shared_data / "bvh" / "xia_cmu_skeleton" / "neutral_01_000.bvh"
    if not src.is_file():
        pytest.skip(f"{src} not found")
    out = tmp_path / "bvh_drive"
    summary = synth.generate(out, "tiny", bvh_files=[src])
    cap = Capture.open(out)
    cap.validate()
    assert [s.name for s in cap.sequences] == ["neutral_01_000"]
    s = cap.sequences[0]
    assert s.frames == 40 == summary["frames"]                     # 327 frames at 120 fps, cropped
    v = np.asarray(cap.vertices(s.name))
    j = np.asarray(cap.joints(s.name))
    assert np.isfinite(v).all()
    assert v[..., 2].min() > -0.05 and 1.55 < v[..., 2].max() < 1.95
    travel = np.linalg.norm(j[-1, 0, :2] - j[0, 0, :2])
    assert 0.8 < travel < 3.0                                      # a walk, 1.3 s of it
    meta = cap.meta["source"]
    assert meta["motion"] == "bvh" and meta["bvh_inputs"] == ["neutral_01_000.bvh"]
    assert (out / "bvh" / "neutral_01_000.bvh").is_file()
