"""Frame sources without Blender: timing at the ends and between frames, the root, levels of detail, baked
latents checked with messages a person can act on, any latent track through the same interface, and the
texture cache with decode-ahead behind a source."""
import math
import threading
import time

import numpy as np
import pytest

from deep4d_addon.playback import frames as playback
from deep4d_addon.rig import quat
from deep4d_addon.io.textures import to_blender_pixels
from deep4d_addon.io.capture import Capture
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.playback.framecache import FrameCache
from deep4d_addon.playback.baked import baked_tracks
from deep4d_addon.playback.decoders import ModelDecoders, MotionBuffers
from deep4d_addon.playback.frames import (
    BOUNCE, REPEAT, CapturedSequence, LatentTrack, Timing, decoded_sequence, pick_lod, root_matrices,
)

D, V = 4, 5
BASE = np.arange(V * 3, dtype=np.float32).reshape(V, 3)


class FakeShapeDecoder:
    """Latent -> vertices: BASE moved by the latent's first three values; counts its calls and batch sizes."""
    latent_dim, num_vertices = D, V

    def __init__(self):
        self.batches = []

    def decode(self, latent, out=None):
        z = np.asarray(latent, np.float32)
        z2 = z.reshape(1, -1) if z.ndim == 1 else z
        self.batches.append(len(z2))
        res = BASE[None] + z2[:, None, :3]
        res = res[0] if z.ndim == 1 else res
        if out is None:
            return res
        out[...] = res
        return out


def expected_shape(latent):
    return BASE + np.asarray(latent, np.float32)[:3]


class FakeAppearanceDecoder:
    """Latent -> an (s, s, 4) texture filled with the latent's last value; records the threads it ran on and
    fails on the latents listed in ``fail``."""
    lods = [4, 8]
    path = "fake_appearance.onnx"

    def __init__(self, fail=()):
        self.threads, self.fail = [], set(fail)

    def decode(self, latent, lod=None, out=None):
        self.threads.append(threading.get_ident())
        if float(latent[-1]) in self.fail:
            raise Deep4DError(f"cannot decode latent {float(latent[-1])}")
        out[...] = float(latent[-1])
        return out


def track(T=10, *, appearance=False, fail=(), **kw):
    """A latent track of arbitrary arrays (no captured sequence behind it): latent k = (k, 2k, 0, k)."""
    k = np.arange(T, dtype=np.float32)
    latents = np.stack([k, 2 * k, np.zeros(T, np.float32), k], axis=1)
    shape = FakeShapeDecoder()
    app = FakeAppearanceDecoder(fail) if appearance else None
    workers = [FakeAppearanceDecoder(fail) for _ in range(2)] if appearance else []
    return LatentTrack(latents, kw.pop("root_position", None), kw.pop("root_rotation", None),
                       ModelDecoders(shape, app, workers), **kw)


def worker_threads(src):
    return [t for w in src.decoders.appearance_workers for t in w.threads]


def wait_for(cond, timeout=10.0):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.01)
    return True


# -- timing ----------------------------------------------------------------------------------------------
def test_scene_frames_hold_the_first_and_last_frame_outside_the_sequence():
    t = Timing(start=10)
    assert [t.index(f, 6) for f in (1, 9, 10, 12, 15, 16, 100)] == [0, 0, 0, 2, 5, 5, 5]
    assert t.index(12, 1) == 0


def test_repeat_and_bounce_modes_map_frames_in_the_same_place():
    rep, bounce = Timing(1, REPEAT), Timing(1, BOUNCE)
    assert [rep.index(f, 4) for f in range(1, 11)] == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]
    assert [bounce.index(f, 4) for f in range(1, 11)] == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3]
    assert rep.index(0, 4) == 3 and bounce.index(0, 4) == 1
    with pytest.raises(Deep4DError, match="playback mode 'LOOP'"):
        Timing(1, "LOOP")


def test_subframes_lie_between_two_frames_and_hold_at_the_ends():
    t = Timing(start=10)
    assert t.position(12.0, 6) == (2, 3, 0.0)
    i0, i1, f = t.position(12.25, 6)
    assert (i0, i1) == (2, 3) and f == pytest.approx(0.25)
    assert t.position(15.5, 6) == (5, 5, 0.0)        # past the last frame: held
    assert t.position(8.75, 6) == (0, 1, 0.0)        # before the first frame: held
    i0, i1, f = Timing(1, REPEAT).position(4.5, 4)   # between the last frame and the first again
    assert (i0, i1) == (3, 0) and f == pytest.approx(0.5)
    i0, i1, f = Timing(1, BOUNCE).position(5.5, 4)   # on the way back: between frames 2 and 1
    assert (i0, i1) == (1, 2) and f == pytest.approx(0.5)


def test_a_frame_says_what_the_next_scene_frame_shows():
    src = track(T=5, timing=Timing(start=1))
    f = src.at(1)
    assert (f.key, f.next, f.ahead) == (("track", 0), ("track", 1), False)
    assert src.at(2).ahead, "one frame after the last goes forward"
    last = src.at(5)
    assert last.next == last.key == ("track", 4)
    assert not src.at(3).ahead
    assert src.at(9, playing=True).ahead


# -- root ------------------------------------------------------------------------------------------------
def test_the_root_is_interpolated_at_subframes_with_a_slerp():
    pos = np.array([[0, 0, 0], [2, 0, 0], [2, 4, 0]], np.float32)
    rot = np.stack([quat.IDENTITY, quat.from_axis_angle([0, 0, 1], math.pi / 2),
                    quat.from_axis_angle([0, 0, 1], math.pi)]).astype(np.float32)
    src = track(T=3, root_position=pos, root_rotation=rot, timing=Timing(start=1))
    np.testing.assert_allclose(src.at(2).matrix, root_matrices(pos, rot)[1], atol=1e-6)
    m = src.at(1, 0.5).matrix
    np.testing.assert_allclose(m[:3, 3], [1, 0, 0], atol=1e-6)
    half = quat.to_matrix(quat.from_axis_angle([0, 0, 1], math.pi / 4))
    np.testing.assert_allclose(m[:3, :3], half, atol=1e-6)
    np.testing.assert_allclose(m[3], [0, 0, 0, 1])
    # The same rotation written as -q takes the short way round too.
    src2 = track(T=3, root_position=pos, root_rotation=rot * np.array([[1], [-1], [1]], np.float32),
                 timing=Timing(start=1))
    np.testing.assert_allclose(src2.at(1, 0.5).matrix[:3, :3], half, atol=1e-6)
    # Past the end the root holds the last frame's.
    np.testing.assert_allclose(src.at(7, 0.5).matrix, root_matrices(pos, rot)[2], atol=1e-6)


def test_a_track_without_a_root_stays_at_the_origin():
    np.testing.assert_array_equal(track(T=3).at(2, 0.5).matrix, np.eye(4))


# -- levels of detail ------------------------------------------------------------------------------------
def test_level_of_detail_is_the_largest_no_larger_than_the_setting():
    assert pick_lod([16, 32, 64], '512') == 64
    assert pick_lod([64, 16, 32], '32') == 32
    assert pick_lod([32, 64], '16') == 32, "below every level: the smallest"
    assert pick_lod([16, 32, 64], 'FULL') == 64
    with pytest.raises(Deep4DError, match="no texture levels"):
        pick_lod([], 'FULL')


# -- baked latents ---------------------------------------------------------------------------------------
def baked(T=6, dim=D):
    rng = np.random.default_rng(0)
    return ({"walk": rng.random(T * dim, dtype=np.float32)},
            {"walk": rng.random(T * 3, dtype=np.float32)},
            {"walk": np.tile(np.array([1, 0, 0, 0], np.float32), T)})


def test_baked_latents_become_per_frame_arrays():
    mu, pos, rot = baked()
    out = baked_tracks(mu, pos, rot, D, frames={"walk": 6})
    m, p, r = out["walk"]
    assert m.shape == (6, D) and p.shape == (6, 3) and r.shape == (6, 4)
    np.testing.assert_array_equal(m.ravel(), mu["walk"])


def _damage(what):
    mu, pos, rot = baked()
    dim, frames = D, {"walk": 6}
    if what == "no latents":
        mu = None
    elif what == "no positions":
        pos = None
    elif what == "not a table":
        rot = 7
    elif what == "sequence missing":
        pos = {}
    elif what == "partial frame":       # (no sequence table: the table's frame count would be named instead)
        mu["walk"], frames = mu["walk"][:-1], None
    elif what == "frame counts":
        pos["walk"], frames = pos["walk"][:-3], None
    elif what == "sequence table":
        frames = {"walk": 7}
    elif what == "dim zero":
        dim = 0
    elif what == "dim text":
        dim = "128"
    elif what == "dim missing":
        dim = None
    elif what == "nan":
        mu["walk"][3] = np.nan
    elif what == "text":
        rot["walk"] = "1, 0, 0, 0"
    elif what == "empty":
        mu["walk"], pos["walk"], rot["walk"] = (np.zeros(0, np.float32),) * 3
        frames = None
    elif what == "beyond float32":
        pos["walk"] = pos["walk"].astype(np.float64)
        pos["walk"][5] = 1e39
    elif what == "not unit":
        rot["walk"][8:12] = (0.0, 0.0, 0.0, 0.0)
    elif what == "wrong width":
        mu["walk"] = np.zeros((6, 5), np.float32)
    elif what == "true/false":
        pos["walk"] = np.ones(18, dtype=bool)
    elif what == "table in a table":
        mu["walk"] = {"mu": mu["walk"]}
    return mu, pos, rot, dim, frames


@pytest.mark.parametrize("what, message", [
    ("no latents", "no latents baked on this character (no deep4d_latents); train or load a model"),
    ("no positions", "deep4d_root_position is missing (the character has deep4d_latents); load the model again"),
    ("not a table", "deep4d_root_rotation is the single number 7, not a table of sequences; load the model again"),
    ("sequence missing", "deep4d_root_position['walk'] is missing; load the model again"),
    ("partial frame", "deep4d_latents['walk'] holds 23 numbers, not whole frames of 4 (deep4d_latent_dim); load "
                      "the model again"),
    ("frame counts", "sequence 'walk': 6 frames in deep4d_latents, 5 in deep4d_root_position and 6 in "
                     "deep4d_root_rotation; load the model again"),
    ("sequence table", "deep4d_latents['walk'] holds 24 numbers; the character's sequence has 7 frames of 4 "
                       "(deep4d_latent_dim), 28 numbers; load the model again"),
    ("dim zero", "deep4d_latent_dim must be a whole number of at least 1, got 0; load the model again"),
    ("dim text", "deep4d_latent_dim must be a whole number of at least 1, got '128'; load the model again"),
    ("dim missing", "deep4d_latent_dim is missing (the character has deep4d_latents); load the model again"),
    ("nan", "deep4d_latents['walk']: frame 0 holds nan (number 3), not a finite float32; load the model again"),
    ("text", "deep4d_root_rotation['walk'] is text, not an array of numbers; load the model again"),
    ("empty", "deep4d_latents['walk'] holds no frames; load the model again"),
    ("beyond float32", "deep4d_root_position['walk']: frame 1 holds 1e+39 (number 2), not a finite float32; load "
                       "the model again"),
    ("not unit", "deep4d_root_rotation['walk']: frame 2 is not a unit quaternion (w, x, y, z); load the model "
                 "again"),
    ("wrong width", "deep4d_latents['walk'] is an array of shape (6, 5), expected 4 numbers per frame; load the "
                    "model again"),
    ("true/false", "deep4d_root_position['walk'] holds true/false values, not numbers; load the model again"),
    ("table in a table", "deep4d_latents['walk'] is a table, not an array of numbers; load the model again"),
])
def test_every_mismatch_in_baked_latents_is_named(what, message):
    mu, pos, rot, dim, frames = _damage(what)
    with pytest.raises(Deep4DError) as e:
        baked_tracks(mu, pos, rot, dim, frames=frames)
    assert str(e.value) == message


def test_a_sequence_without_baked_latents_or_of_another_size_is_named():
    out = baked_tracks(*baked()[:3], D)
    dec = ModelDecoders(FakeShapeDecoder())
    with pytest.raises(Deep4DError, match=r"no baked latents for sequence 'run' \(baked: walk\)"):
        decoded_sequence(out, "run", dec)
    other = baked_tracks(*baked(dim=8)[:3], 8)
    with pytest.raises(Deep4DError, match=r"sequence 'walk': baked latents are 8-d, the model decodes 4-d"):
        decoded_sequence(other, "walk", dec)
    walk = decoded_sequence(out, "walk", dec, timing=Timing(3))
    assert (walk.name, walk.frames, walk.timing) == ("walk", 6, Timing(3))


@pytest.mark.parametrize("change, message", [
    (dict(latents=np.zeros((4, 3))), r"track 'x': latents have shape \(4, 3\), expected \(frames, 4\)"),
    (dict(latents=np.zeros((0, 4))), r"track 'x': no frames"),
    (dict(root_position=np.zeros((3, 3))), r"root positions have shape \(3, 3\), expected \(4, 3\)"),
    (dict(root_rotation=np.zeros((4, 4))), r"root rotations are not unit quaternions"),
    (dict(root_position=np.full((4, 3), np.inf)), r"root positions hold NaN or infinite values"),
])
def test_a_track_of_bad_arrays_is_refused_with_its_name(change, message):
    args = dict(latents=np.zeros((4, D)), root_position=None, root_rotation=None)
    args.update(change)
    with pytest.raises(Deep4DError, match=message):
        LatentTrack(args["latents"], args["root_position"], args["root_rotation"],
                    ModelDecoders(FakeShapeDecoder()), name="x")


# -- shapes and velocity ---------------------------------------------------------------------------------
def test_any_latent_track_plays_its_shapes_and_velocity_through_the_same_buffers():
    """A third source (a planned performance, a mocap drive): arrays of its own, the same interface."""
    src = track(T=10, timing=Timing(start=1))
    motion = MotionBuffers(src.num_vertices)
    fps = 24.0
    for f in (1, 2, 3, 10, 11):
        frame = src.at(f)
        motion.load(src, frame, fps)
        k = min(f - 1, 9)
        np.testing.assert_array_equal(motion.co, expected_shape(src.latents[k]))
        np.testing.assert_array_equal(motion.co_flat, motion.co.ravel())
        want = (expected_shape(src.latents[min(k + 1, 9)]) - expected_shape(src.latents[k])) * fps
        np.testing.assert_allclose(motion.velocity, want, rtol=1e-6)
    assert not motion.velocity.any(), "held past the end: no motion"


def test_playing_forward_decodes_the_next_shapes_in_one_batch():
    src = track(T=40, timing=Timing(start=1))
    calls = src.decoders.shape.batches
    motion = MotionBuffers(src.num_vertices, ahead=8)
    motion.load(src, src.at(1), 24.0)
    assert calls == [2], "a frame on its own decodes itself and the next one"
    for f in range(2, 17):
        motion.load(src, src.at(f), 24.0)
        np.testing.assert_array_equal(motion.co, expected_shape(src.latents[f - 1]))
    assert calls == [2, 8, 8, 8], "15 frames forward: three batches of 8, each giving 7 frames and the next"
    motion.load(src, src.at(30), 24.0)       # a jump: this frame and the next only
    assert calls[-1] == 2


def test_the_buffers_refuse_a_source_of_another_vertex_count():
    with pytest.raises(Deep4DError, match="5 vertices per frame, the buffers hold 7"):
        MotionBuffers(7).load(track(), track().at(1), 24.0)


# -- textures --------------------------------------------------------------------------------------------
def test_textures_come_at_the_level_asked_through_the_cache():
    src = track(T=10, appearance=True, timing=Timing(start=1))
    assert src.lods == (4, 8)
    frame = src.at(3)
    px = src.texture(frame.key, 4)
    assert px.shape == (4, 4, 4) and px.dtype == np.float32 and np.all(px == 2.0)
    assert src.texture(frame.key, 4) is px, "the second ask comes from the cache"
    assert src.texture(frame.key, 8).shape == (8, 8, 4)
    with pytest.raises(Deep4DError, match="no 16x16 level of detail"):
        src.texture(frame.key, 16)
    assert track(T=3).texture(("track", 0), 4) is None, "a model without appearance gives no texture"
    src.close()


def test_playing_forward_decodes_the_next_textures_ahead_on_a_worker(monkeypatch):
    src = track(T=30, appearance=True, timing=Timing(start=1))
    src.prefetch = 4
    main = threading.get_ident()
    for f in (1, 2):
        frame = src.at(f)
        src.texture(frame.key, 4)
    cache = src.texture_cache
    want = [("track", k) for k in range(2, 6)]
    assert wait_for(lambda: all(k in cache for k in want)), "the next frames were not decoded ahead"
    assert worker_threads(src) and main not in worker_threads(src)
    assert all(t == main for t in src.decoders.appearance.threads)
    hits = cache.hits
    src.texture(src.at(3).key, 4)
    assert cache.hits == hits + 1
    # A jump (scrubbing) decodes only the frame shown: the workers are asked for nothing (a request is made,
    # and its workers started, inside texture(), so this is known when it returns).
    src.close()
    asked = []
    monkeypatch.setattr(FrameCache, "prefetch", lambda cache, keys: asked.append(list(keys)))
    src.texture(src.at(20).key, 4)
    assert ("track", 19) in src.texture_cache and asked == []
    src.texture(src.at(21).key, 4)                  # the next frame forward asks again
    assert asked == [[("track", k) for k in range(21, 25)]]
    src.close()


def test_a_frame_the_worker_failed_on_fails_when_shown_and_names_it():
    src = track(T=10, appearance=True, fail={4.0}, timing=Timing(start=1))
    for f in (1, 2):
        src.texture(src.at(f).key, 4)
    assert wait_for(lambda: len(worker_threads(src)) >= 4)
    src.texture(src.at(3).key, 4)       # frame 4's failure on the worker is not frame 3's error
    assert src.texture_cache.errors == []
    with pytest.raises(Deep4DError, match="cannot decode latent 4.0"):
        src.texture(src.at(5).key, 4)
    src.close()


# -- the captured sequence -------------------------------------------------------------------------------
def test_the_captured_sequence_is_a_source_with_its_meshes_and_pngs(tiny_capture):
    cap = Capture.open(tiny_capture)
    src = CapturedSequence(cap, "wave", timing=Timing(start=5))
    T = cap.sequence("wave").frames
    assert (src.frames, src.num_vertices) == (T, cap.num_vertices)
    motion = MotionBuffers(src.num_vertices)
    frame = src.at(5 + 3)
    motion.load(src, frame, 30.0)
    np.testing.assert_array_equal(motion.co, cap.vertices("wave")[3])
    np.testing.assert_allclose(motion.velocity, (cap.vertices("wave")[4] - cap.vertices("wave")[3]) * 30.0,
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(frame.matrix, np.eye(4))
    assert src.lods == (max(cap.texture_size),)
    np.testing.assert_array_equal(src.texture(frame.key, src.lods[0]), to_blender_pixels(cap.texture("wave", 3)))
    assert src.at(5 + T + 10).key == ("wave", T - 1)
    src.close()


@pytest.fixture
def clock(monkeypatch):
    """``playback.clock`` moved by hand: the once-a-second look at files on disk, without sleeping."""
    class Clock:
        now = 100.0

        def advance(self, seconds=playback.CHECK_EVERY):
            self.now += seconds
    c = Clock()
    monkeypatch.setattr(playback, "clock", lambda: c.now)
    return c


def test_a_captured_sequence_names_its_folder_within_a_second_and_on_every_frame_while_it_is_gone(
        tiny_capture, tmp_path, clock, monkeypatch):
    """Frames decoded ahead and files still open must not hide that the capture went away (item 14); the
    folder is looked at on the first frame, then at most once a second (not on every frame)."""
    import shutil
    root = tmp_path / "cap"
    shutil.copytree(tiny_capture, root)
    cap = Capture.open(root)
    src = CapturedSequence(cap, "walk", timing=Timing(start=1))
    motion = MotionBuffers(src.num_vertices, ahead=8)
    looked = []
    check = src.check
    monkeypatch.setattr(src, "check", lambda: (looked.append(clock.now), check()))
    for f in (1, 2):                            # forward: the next 8 shapes and textures are read ahead
        frame = src.at(f)
        motion.load(src, frame, 30.0)
        src.texture(frame.key, src.lods[0])
    assert looked == [100.0], "the folder is looked at on the first frame only, within the second"
    root.rename(tmp_path / "away")
    motion.load(src, src.at(3), 30.0)           # within the second: from the files still open
    np.testing.assert_array_equal(motion.co, cap.vertices("walk")[2])
    clock.advance()
    for f in (4, 5):                            # a second later, and every frame while it is gone
        with pytest.raises(Deep4DError) as e:
            src.at(f)
        assert str(e.value) == f"capture folder not found: {root}"
    assert looked == [100.0, 101.0, 101.0]
    (tmp_path / "away").rename(root)
    motion.load(src, src.at(4), 30.0)
    np.testing.assert_array_equal(motion.co, cap.vertices("walk")[3])
    src.close()


def test_a_live_track_decodes_each_code_once_on_the_calling_thread_into_one_buffer():
    """LiveTrack (the live mocap drive's source): the texture of the code set last, decoded where it is asked
    for (no worker), once per code, into one buffer per level of detail; a failed decode is not taken for
    the next frame's texture."""
    from deep4d_addon.playback.frames import LiveTrack
    app = FakeAppearanceDecoder(fail={9.0})
    workers = [FakeAppearanceDecoder() for _ in range(2)]
    src = LiveTrack(ModelDecoders(FakeShapeDecoder(), app, workers), name="live")
    with pytest.raises(Deep4DError, match="no pose evaluated yet"):
        src.at(1)
    src.set([1, 2, 0, 5], np.zeros(3), [1, 0, 0, 0])
    key = src.at(1).key
    first = src.texture(key, 8)
    assert first.shape == (8, 8, 4) and np.all(first == 5.0)
    assert src.texture(key, 8) is first and len(app.threads) == 1          # the same code: not decoded again
    src.set([1, 2, 0, 5], np.zeros(3), [1, 0, 0, 0])
    assert src.at(2).key == key                                           # the same code again: the same key
    src.set([1, 2, 0, 7], np.zeros(3), [1, 0, 0, 0])
    key2 = src.at(3).key
    assert key2 != key
    second = src.texture(key2, 8)
    assert second is first and np.all(second == 7.0)                       # one buffer, new pixels
    assert np.all(src.texture(key2, 4) == 7.0)
    assert set(app.threads) == {threading.get_ident()} and not worker_threads(src)
    src.set([0, 0, 0, 9], np.zeros(3), [1, 0, 0, 0])
    with pytest.raises(Deep4DError, match="cannot decode latent 9"):
        src.texture(src.at(4).key, 8)
    src.set([0, 0, 0, 3], np.zeros(3), [1, 0, 0, 0])
    assert np.all(src.texture(src.at(5).key, 8) == 3.0)
    with pytest.raises(Deep4DError, match="no 16x16 level"):
        src.texture(src.at(5).key, 16)
    out = np.empty((V, 3), np.float32)
    src.shape(src.at(5).key, out)
    np.testing.assert_array_equal(out, expected_shape([0, 0, 0, 3]))
