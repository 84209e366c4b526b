"""The motion graph and dissimilarity pictures (deep4d_addon.motiongraph.picture): what is drawn where.

Positions come from the module's own layout (``graph_layout``, ``boundary_pixels``), so the tests check
that the pixels agree with it: boundary lines on the right rows and columns, arcs between their two nodes
and nowhere else, loops thicker, cost colours ordered, big matrices reduced by block means.
"""

import numpy as np
import pytest

from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.io.imageio import read_png
from deep4d_addon.motiongraph import picture as P

SEQS = [("walk", 5), ("run_2", 7), ("jump", 4)]


def small_S(seed=0):
    """A symmetric 16 x 16 dissimilarity in [0, 0.4] (so no pixel of it is white)."""
    rng = np.random.default_rng(seed)
    S = rng.random((16, 16)) * 0.4
    return (S + S.T) / 2


def graph(transitions=None, loop=0):
    """Three sequences; transitions (source seq, frame, target seq, frame, cost); seq 0 loops on edge 0."""
    if transitions is None:
        transitions = [(0, 45, 0, 10, 0.3),       # the loop of "walk": a jump back inside its row
                       (0, 52, 1, 58, 0.1),       # cheap, walk -> run
                       (1, 50, 2, 70, 0.9),       # costly, run -> jump
                       (2, 20, 2, 32, 0.5)]       # a short jump inside "jump"
    cols = list(zip(*transitions)) or [[]] * 5
    keys = ("source_sequence", "source_frame", "target_sequence", "target_frame", "cost")
    return {"format": "deep4d-motion-graph", "version": 1,
            "sequences": [{"name": "walk", "frames": 60, "core_start": 4, "core_end": 55, "loop": loop},
                          {"name": "run_2", "frames": 60, "core_start": 4, "core_end": 55, "loop": -1},
                          {"name": "jump", "frames": 80, "core_start": 4, "core_end": 75, "loop": -1}],
            "transitions": {k: list(c) for k, c in zip(keys, cols)}}


def drawn(img):
    """Pixels that are not the background."""
    return np.any(img != np.array(P.BACKGROUND, np.uint8), axis=2)


# -- similarity image ----------------------------------------------------------------------------------------

def test_similarity_pixels_lines_and_strips():
    S = small_S()
    img = P.similarity_image(S, SEQS)
    assert img.shape == (16 + P.STRIP, 16 + P.STRIP, 3) and img.dtype == np.uint8
    m = img[P.STRIP:, P.STRIP:]
    white = np.all(m == 255, axis=2)
    lines = [5, 12]                                   # where "run_2" and "jump" start
    assert list(P.boundary_pixels(SEQS, 16)) == [0, 5, 12]
    expect = np.zeros((16, 16), bool)
    expect[lines, :] = True
    expect[:, lines] = True
    assert np.array_equal(white, expect)
    # every other pixel is the ramp's colour of its frame pair, one pixel a pair
    np.testing.assert_array_equal(m[~expect], P.colour_ramp(S)[~expect])
    colours = P.sequence_colours(3)
    for seq, cols in enumerate((range(0, 5), range(5, 12), range(12, 16))):
        for c in cols:
            assert np.all(img[:P.STRIP, P.STRIP + c] == colours[seq])      # top strip
            assert np.all(img[P.STRIP + c, :P.STRIP] == colours[seq])      # left strip


def test_ramp_dark_is_similar_and_colours_distinct():
    ramp = P.colour_ramp(np.linspace(0, 1, 11)).astype(int).sum(axis=1)
    assert np.all(np.diff(ramp) > 0)                  # brighter with dissimilarity
    assert ramp[0] < 30 and ramp[-1] > 600
    colours = P.sequence_colours(12)
    assert len({tuple(c) for c in colours}) == 12


def test_big_matrix_is_reduced_by_block_means():
    n = 3000
    seqs = [("a", 1000), ("b", 2000)]
    S = np.ones((n, n), np.float32)
    S[:1000, :1000] = 0
    S[1000:, 1000:] = 0
    img = P.similarity_image(S, seqs)
    assert img.dtype == np.uint8 and max(img.shape[:2]) <= 1024 and img.shape[0] == img.shape[1]
    m = img.shape[0] - P.STRIP
    line = P.boundary_pixels(seqs, m)[1]
    assert abs(line - 1000 * m / n) <= 1
    col = img[P.STRIP:, P.STRIP + line]
    assert np.all(col == 255)
    assert np.array_equal(img[P.STRIP + 10, P.STRIP + m - 10], P.colour_ramp(1.0))
    assert np.array_equal(img[P.STRIP + 10, P.STRIP + 10], P.colour_ramp(0.0))
    assert max(P.similarity_image(S, seqs, size=200).shape[:2]) <= 200


def test_block_means_not_samples():
    """Frames alternating 0 / 1 in 2 x 2 blocks: a mean gives 0.5 everywhere, picking one frame would not."""
    n = 2000
    parity = np.arange(n) % 2
    S = (parity[:, None] ^ parity[None, :]).astype(np.float64)
    img = P.similarity_image(S, [("x", n)], size=n // 2 + P.STRIP)
    assert img.shape[0] == n // 2 + P.STRIP
    assert np.all(img[P.STRIP:, P.STRIP:] == P.colour_ramp(0.5))


@pytest.mark.parametrize("S, seqs, message", [
    (np.zeros((16, 15)), SEQS, "square"),
    (np.zeros((16,)), SEQS, "square"),
    (np.where(np.eye(16) > 0, np.nan, 0.1), SEQS, "not finite"),
    (np.full((16, 16), np.inf), SEQS, "not finite"),
    (np.zeros((15, 15)), SEQS, "16 frames in all but the dissimilarity matrix is 15 x 15"),
    (np.zeros((16, 16)), [("a", 16), ("b", 0)], "positive whole number"),
    (np.zeros((16, 16)), [("a", "16")], "positive whole number"),
    (np.zeros((16, 16)), [], "no sequences"),
])
def test_bad_matrix_raises(S, seqs, message):
    with pytest.raises(Deep4DError, match=message):
        P.similarity_image(S, seqs)


# -- graph image ---------------------------------------------------------------------------------------------

def test_graph_image_shape_strips_and_legend():
    g = graph()
    img = P.graph_image(g, width=900)
    lay = P.graph_layout(g, width=900)
    assert img.dtype == np.uint8 and img.shape == (lay.height, 900, 3)
    colours = P.sequence_colours(3)
    for i, s in enumerate(g["sequences"]):
        y = int(lay.strip_top(i)) + P.NODE_HEIGHT // 2
        core = int(lay.x((s["core_start"] + s["core_end"]) // 2))
        assert np.array_equal(img[y, core], colours[i])
        lead_in = int(lay.x(1))
        assert np.array_equal(img[y, lead_in], P._tint(colours[i]))
        assert img[y, lead_in].astype(int).sum() > colours[i].astype(int).sum()     # lighter
        # the name left of the strip is drawn in the text colour
        assert np.any(np.all(img[y - 4:y + 4, :lay.x0] == P.TEXT, axis=2))
        # the legend shows each colour
        assert np.any(np.all(img[:lay.top] == colours[i], axis=2))
    wide = P.graph_image(g)
    assert wide.shape[1] == 1600


def arc_box(lay, src_seq, src_frame, tgt_seq, tgt_frame, pad=5):
    """(x0, x1, y0, y1) a transition's arc must stay inside: between its nodes, above their strips, below
    the arc space of the higher row."""
    xs, xt = lay.x(src_frame), lay.x(tgt_frame)
    top = min(lay.strip_top(src_seq), lay.strip_top(tgt_seq)) - P.ARC_SPACE
    bottom = max(lay.strip_top(src_seq), lay.strip_top(tgt_seq))
    return min(xs, xt) - pad, max(xs, xt) + pad, top, bottom + pad


@pytest.mark.parametrize("extra", [(0, 30, 2, 50, 0.4), (1, 12, 1, 40, 0.6), (2, 60, 1, 8, 0.5)])
def test_one_transition_draws_between_its_nodes_only(extra):
    base = graph()
    more = graph([*zip(*base["transitions"].values()), extra])
    a, b = P.graph_image(base, colour_by="target"), P.graph_image(more, colour_by="target")
    diff = np.any(a != b, axis=2)
    ys, xs = np.nonzero(diff)
    lay = P.graph_layout(base)
    x0, x1, y0, y1 = arc_box(lay, *extra[:4])
    assert ys.size > 50                                   # a curve, not a dot
    assert xs.min() >= x0 and xs.max() <= x1 and ys.min() >= y0 and ys.max() <= y1
    # the arc crosses the columns between its nodes (but where a strip or a later arc hides it)
    lo, hi = sorted((int(lay.x(extra[1])), int(lay.x(extra[3]))))
    assert diff[:, lo + 3:hi - 3].any(axis=0).mean() > 0.85
    # and rises above the higher of the two strips
    upper = min(lay.strip_top(extra[0]), lay.strip_top(extra[2]))
    assert ys.min() < upper - P.ARC_SPACE // 2
    # where it lands: a dot in the target sequence's colour
    tx, ty = int(round(lay.x(extra[3]))), int(lay.strip_top(extra[2])) - 1
    assert np.array_equal(b[ty, tx], P.sequence_colours(3)[extra[2]])


def test_cost_colours_cheap_light_costly_dark():
    g = graph()
    img = P.graph_image(g)
    lay = P.graph_layout(g)
    t = g["transitions"]

    def landing(e):
        return img[int(lay.strip_top(t["target_sequence"][e])) - 1, int(round(lay.x(t["target_frame"][e])))]
    cheap, costly = landing(1).astype(int).sum(), landing(2).astype(int).sum()
    assert cheap > costly + 200
    assert np.array_equal(landing(1), P.colour_ramp(0.85))        # the cheapest
    assert np.array_equal(landing(2), P.colour_ramp(0.15))        # the costliest


def vertical_run(img, lay, seq, x):
    """How many pixels are drawn in column x of a row's arc space (an arc's thickness at its top)."""
    top = int(lay.strip_top(seq))
    return int(drawn(img[top - P.ARC_SPACE:top - 2, x:x + 1]).sum())


def test_loop_edge_is_thicker():
    """The same arc (walk 45 -> 10) is 4 px at its peak as the loop and 2 px as a plain transition."""
    as_loop = P.graph_image(graph(loop=0))
    plain = P.graph_image(graph(loop=-1))
    lay = P.graph_layout(graph())
    mid = int(round(lay.x((45 + 10) / 2)))
    assert vertical_run(as_loop, lay, 0, mid) == 4
    assert vertical_run(plain, lay, 0, mid) == 2


def test_graph_without_transitions_and_many_sequences():
    g = graph(transitions=[], loop=-1)
    img = P.graph_image(g)
    lay = P.graph_layout(g)
    strips = np.zeros(img.shape[0], bool)
    for i in range(3):
        strips[int(lay.strip_top(i)):int(lay.strip_top(i)) + P.NODE_HEIGHT] = True
    arcs = drawn(img[~strips][:, lay.x0:])
    arcs[:lay.top] = False                                # the legend
    assert not arcs.any()
    many = {"sequences": [{"name": f"motion_{i:02d}", "frames": 30, "core_start": 2, "core_end": 27,
                           "loop": -1} for i in range(30)], "transitions": {}}
    img = P.graph_image(many, width=400)
    assert P.graph_layout(many, width=400).top > 3 * 16   # the legend wrapped onto several lines
    assert img.shape[1] == 400


@pytest.mark.parametrize("change, message", [
    (lambda g: g["transitions"]["target_frame"].__setitem__(2, 80), "transition 2 has target .*frame 80"),
    (lambda g: g["transitions"]["source_sequence"].__setitem__(1, 3), "transition 1 has source .*sequence 3"),
    (lambda g: g["transitions"]["cost"].__setitem__(0, float("nan")), "cost not finite"),
    (lambda g: g["transitions"]["cost"].pop(), "differ in length"),
    (lambda g: g["sequences"][1].__setitem__("loop", 9), "loop 9 is not a transition index"),
    (lambda g: g["sequences"][2].pop("core_end"), "lacks the field 'core_end'"),
    (lambda g: g["sequences"][0].__setitem__("frames", 0), "has 0 frames"),
    (lambda g: g.pop("sequences"), "no \"sequences\""),
])
def test_bad_graph_raises(change, message):
    g = graph()
    change(g)
    with pytest.raises(Deep4DError, match=message):
        P.graph_image(g)


def test_bad_options_raise():
    with pytest.raises(Deep4DError, match="coloured by 'cost' or 'target'"):
        P.graph_image(graph(), colour_by="rainbow")
    with pytest.raises(Deep4DError, match="too small"):
        P.graph_image(graph(), width=60)


def test_font():
    glyphs = {ch: P.text_mask(ch) for ch in "ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.?"}
    assert all(m.shape == (7, 5) and m.any() for m in glyphs.values())
    assert len({m.tobytes() for m in glyphs.values()}) == len(glyphs)
    assert np.array_equal(P.text_mask("walk_2"), P.text_mask("WALK_2"))
    assert P.text_mask("ab c").shape == (7, 4 * 6 - 1) and not P.text_mask(" ").any()
    assert np.array_equal(P.text_mask("é"), P.text_mask("?"))
    letter_a = [".###.", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"]
    assert ["".join("#" if v else "." for v in row) for row in P.text_mask("a")] == letter_a


def test_big_graph_draws():
    """2,000 frames, 500 transitions (its time is in bench/bench_graph.py, not asserted here)."""
    rng = np.random.default_rng(1)
    n, k = 20, 500
    g = {"sequences": [{"name": f"s{i}", "frames": 100, "core_start": 4, "core_end": 95, "loop": i}
                       for i in range(n)],
         "transitions": {"source_sequence": rng.integers(0, n, k).tolist(),
                         "source_frame": rng.integers(0, 100, k).tolist(),
                         "target_sequence": rng.integers(0, n, k).tolist(),
                         "target_frame": rng.integers(0, 100, k).tolist(), "cost": rng.random(k).tolist()}}
    img = P.graph_image(g)
    assert drawn(img).mean() > 0.1


# -- files ---------------------------------------------------------------------------------------------------

def test_write_images(tmp_path):
    g = graph()
    g["sequences"] = [dict(s, frames=f) for s, (_, f) in zip(g["sequences"], SEQS)]
    g["transitions"] = {"source_sequence": [0, 1], "source_frame": [2, 3], "target_sequence": [1, 2],
                        "target_frame": [4, 1], "cost": [0.2, 0.7]}
    g["sequences"][0]["loop"] = 0
    S = small_S()
    paths = P.write_images(tmp_path / "walk", g, S)
    assert paths == [str(tmp_path / "walk_graph.png"), str(tmp_path / "walk_similarity.png")]
    assert np.array_equal(read_png(paths[0]), P.graph_image(g))
    assert np.array_equal(read_png(paths[1]), P.similarity_image(S, SEQS))
    only = P.write_images(str(tmp_path / "only"), g)
    assert only == [str(tmp_path / "only_graph.png")]
    assert read_png(only[0]).shape[2] == 3


def test_write_images_bad_matrix_writes_nothing(tmp_path):
    with pytest.raises(Deep4DError, match="square"):
        P.write_images(tmp_path / "x", graph(), np.zeros((3, 4)))
    assert list(tmp_path.iterdir()) == []
