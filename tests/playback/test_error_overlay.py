"""The error overlay's numbers without Blender: per-vertex distances in the world, the ramp's ends, neutral
colours where there is no captured frame, and the panel's statistics line."""
import numpy as np
import pytest

from deep4d_addon.playback import overlay
from deep4d_addon.rig import quat


def test_errors_are_world_distances_of_the_decoded_vertices_placed_by_the_root():
    rng = np.random.default_rng(0)
    local = rng.normal(size=(50, 3)).astype(np.float32)
    m = np.eye(4)
    m[:3, :3] = quat.to_matrix(quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.7))
    m[:3, 3] = (1.0, -2.0, 0.5)
    world = local @ m[:3, :3].T + m[:3, 3]
    offsets = rng.normal(size=(50, 3)) * 0.01
    captured = (world + offsets).astype(np.float32)
    o = overlay.ErrorOverlay(50)
    o.compare(local, m, captured, scale=0.02)
    want = np.linalg.norm(offsets, axis=1)
    np.testing.assert_allclose(o.errors, want, atol=2e-6)
    assert o.mean == pytest.approx(want.mean(), abs=1e-6) and o.max == pytest.approx(want.max(), abs=1e-6)


def test_the_ramp_runs_from_blue_at_zero_to_red_at_the_scale_and_stays_red_beyond():
    o = overlay.ErrorOverlay(4)
    captured = np.zeros((4, 3), np.float32)
    decoded = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.5, 0, 0]], np.float32)
    c = o.compare(decoded, np.eye(4), captured, scale=0.02).copy()
    blue, red = overlay.ramp_rgb(0.0), overlay.ramp_rgb(1.0)
    assert blue[2] > 0.5 and blue[0] < 0.05 and red[0] > 0.6 and red[2] < 0.01
    np.testing.assert_allclose(c[0, :3], blue, atol=1e-6)
    np.testing.assert_allclose(c[2, :3], red, atol=1e-6)
    np.testing.assert_allclose(c[3], c[2])                  # past the scale: red
    np.testing.assert_allclose(c[1, :3], overlay.ramp_rgb(0.5), atol=0.01)
    assert (c[:, 3] == 1.0).all()
    assert overlay.srgb_to_linear(1.0) == pytest.approx(1.0) and overlay.srgb_to_linear(0.5) == pytest.approx(
        0.214, abs=1e-3)


def test_neutral_colours_show_no_error_and_let_the_texture_through():
    o = overlay.ErrorOverlay(3)
    o.compare(np.ones((3, 3), np.float32), np.eye(4), np.zeros((3, 3), np.float32), scale=0.02)
    c = o.neutral()
    np.testing.assert_array_equal(c, np.tile(np.float32(overlay.NEUTRAL), (3, 1)))
    assert (c[:, 3] == 0.0).all() and o.mean is None and o.max is None and not o.errors.any()
    assert o.colours_flat.base is o.colours or o.colours_flat.base is o.colours.base


def test_buffers_are_reused_and_bad_input_is_refused():
    o = overlay.ErrorOverlay(5)
    a = o.compare(np.zeros((5, 3), np.float32), np.eye(4), np.zeros((5, 3), np.float32), scale=0.01)
    b = o.compare(np.ones((5, 3), np.float32), np.eye(4), np.zeros((5, 3), np.float32), scale=0.01)
    assert a is b
    with pytest.raises(ValueError, match="decoded"):
        o.compare(np.zeros((4, 3), np.float32), np.eye(4), np.zeros((5, 3), np.float32), scale=0.01)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="scale"):
            o.compare(np.zeros((5, 3), np.float32), np.eye(4), np.zeros((5, 3), np.float32), scale=bad)


def test_the_moving_mean_keeps_the_last_frames():
    m = overlay.MovingMean(3)
    assert m.mean is None
    for v in (1.0, 2.0, 3.0, 10.0):
        m.add(v)
    assert m.mean == pytest.approx(5.0) and m.count == 4
    m.clear()
    assert m.mean is None


def test_the_statistics_line():
    s = overlay.PlaybackStats()
    assert overlay.stats_lines(s) == ()
    s.vertices = 1234
    s.shape_ms.add(0.5)
    s.shape_ms.add(0.3)
    assert overlay.stats_lines(s) == ("Decode: shape 0.4 ms (mean of 2 frames)", "1,234 vertices")
    s.texture_ms.add(2.0)
    s.overlay_ms.add(0.25)
    s.lod = 256
    assert overlay.stats_lines(s, hits=7, lookups=9) == (
        "Decode: shape 0.4 ms, texture 2.0 ms, overlay 0.2 ms (mean of 2 frames)",
        "Cache 7/9 hits, texture 256\u00b2, 1,234 vertices")
