"""The motion graph and dissimilarity pictures (deep4d_addon.motiongraph.picture, on matplotlib): what is drawn
where, what is refused, and that nothing needs matplotlib until a picture is asked for.

Positions come from the figures' own data coordinates (``ax.transData``), so the tests check that the pixels
agree with the input: a bright block of the matrix is a bright region where it belongs, sequence boundaries are
white lines, an added transition changes pixels only between its two frames, loops are thicker, cheap arcs light.
"""
import ast
import subprocess
import sys

import numpy as np
import pytest

from _support import ROOT
from deep4d_addon import cli
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.io.pngio import read_png
from deep4d_addon.motiongraph import picture as P

SEQS = [("walk", 5), ("run_2", 7), ("jump", 4)]


def small_S(seed=0):
    """A symmetric 16 x 16 dissimilarity in [0, 0.4]."""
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


def pixels(fig) -> np.ndarray:
    """The figure rendered: (H, W, 3) uint8, row 0 at the top."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()


def at(fig, x, y) -> tuple[int, int]:
    """(row, column) of the pixel at data point (x, y) of the figure's first axes."""
    px, py = fig.axes[0].transData.transform((x, y))
    return int(round(fig.canvas.get_width_height()[1] - py)), int(round(px))


def box(fig, x0, x1, y0, y1, pad=4) -> tuple[slice, slice]:
    """The pixel rows and columns of a data-coordinate box, ``pad`` pixels bigger each side."""
    (r0, c0), (r1, c1) = at(fig, x0, y0), at(fig, x1, y1)
    return (slice(min(r0, r1) - pad, max(r0, r1) + pad + 1), slice(min(c0, c1) - pad, max(c0, c1) + pad + 1))


def assert_a_picture(path, min_side=400, max_side=4000):
    img = read_png(path)
    assert img.dtype == np.uint8 and img.shape[2] in (3, 4)
    assert min_side <= img.shape[0] <= max_side and min_side <= img.shape[1] <= max_side, img.shape
    rgb = img[:, :, :3].astype(float)
    assert rgb.std() > 20                                         # not blank, not one colour
    h, w = rgb.shape[:2]
    assert np.abs(rgb[:h // 2, :w // 2].mean() - rgb[h // 2:, w // 2:].mean()) > 1 or \
        np.abs(rgb[:h // 2, w // 2:].mean() - rgb[h // 2:, :w // 2].mean()) > 1      # regions differ
    return img


# -- the similarity matrix -------------------------------------------------------------------------------------

def test_similarity_picture_is_a_readable_png(tmp_path):
    path = P.similarity_figure(small_S(), SEQS, tmp_path / "s.png")
    assert path == str(tmp_path / "s.png")
    assert_a_picture(path)
    assert [p.name for p in tmp_path.iterdir()] == ["s.png"]     # no temporary file left


def test_similarity_picture_shows_the_matrix_where_it_belongs():
    """walk x walk dissimilar (0.9), everything else alike (0.1): the walk block is bright, the rest dark, the
    boundaries white lines; the names label both axes and a colour bar says what the colours mean."""
    S = np.full((16, 16), 0.1)
    S[:5, :5] = 0.9
    fig = P.similarity_plot(S, SEQS)
    img = pixels(fig).astype(int)
    bright, dark = img[at(fig, 2.5, 2.5)].sum(), img[at(fig, 9.5, 13.5)].sum()
    assert bright > dark + 300
    r, c = at(fig, 9.5, 13.5)
    assert img[r - 3:r + 4, c - 3:c + 4].reshape(-1, 3).std(axis=0).max() < 2      # one colour inside a block
    r, _ = at(fig, 9.5, 12)                                     # the line where "jump" starts
    _, c = at(fig, 12, 9.5)
    assert img[r - 1:r + 2, at(fig, 9.5, 9.5)[1]].max(axis=0).min() > 230
    assert img[at(fig, 9.5, 9.5)[0], c - 1:c + 2].max(axis=0).min() > 230
    ax, bar = fig.axes
    assert [t.get_text() for t in ax.get_xticklabels()] == ["walk", "run_2", "jump"]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["walk", "run_2", "jump"]
    assert "dark = alike" in ax.get_title() and "dissimilarity" in bar.get_ylabel()


def test_big_matrix_is_shown_as_block_means():
    n = 3000
    seqs = [("a", 1000), ("b", 2000)]
    S = np.ones((n, n), np.float32)
    S[:1000, :1000] = 0
    S[1000:, 1000:] = 0
    fig = P.similarity_plot(S, seqs)
    assert fig.axes[0].images[0].get_array().shape == (P.MAX_CELLS, P.MAX_CELLS)
    img = pixels(fig).astype(int)
    assert img[at(fig, 2500, 200)].sum() > img[at(fig, 200, 200)].sum() + 300     # a vs b dissimilar


def test_block_means_not_samples():
    """Frames alternating 0 / 1 in 2 x 2 blocks: a mean gives 0.5 everywhere, picking one frame would not."""
    n = 2000
    parity = np.arange(n) % 2
    S = (parity[:, None] ^ parity[None, :]).astype(np.float64)
    assert np.allclose(P.block_means(S, n // 2), 0.5)
    assert P.block_means(S, n).dtype == np.float64 and np.array_equal(P.block_means(S, 5000), S)
    assert list(P.sequence_starts(SEQS)) == [0, 5, 12]


@pytest.mark.parametrize("S, seqs, message", [
    (np.zeros((16, 15)), SEQS, "square"),
    (np.zeros((16,)), SEQS, "square"),
    (np.where(np.eye(16) > 0, np.nan, 0.1), SEQS, r"not finite \(16 entries, first at \[0, 0\]"),
    (np.full((16, 16), np.inf), SEQS, "not finite"),
    (np.zeros((15, 15)), SEQS, "16 frames in all but the dissimilarity matrix is 15 x 15"),
    (np.zeros((16, 16)), [("a", 16), ("b", 0)], "positive whole number"),
    (np.zeros((16, 16)), [("a", "16")], "positive whole number"),
    (np.zeros((16, 16)), [], "no sequences"),
])
def test_bad_matrix_is_refused_in_one_line_and_nothing_written(S, seqs, message, tmp_path):
    with pytest.raises(Deep4DError, match=message) as e:
        P.similarity_figure(S, seqs, tmp_path / "s.png")
    assert "\n" not in str(e.value) and str(e.value).startswith("similarity picture: ")
    assert list(tmp_path.iterdir()) == []


# -- the graph -------------------------------------------------------------------------------------------------

def test_graph_picture_is_a_readable_png_with_names_title_colour_bar_and_legend(tmp_path):
    fig = P.graph_plot(graph())
    ax, bar = fig.axes
    assert [t.get_text() for t in ax.get_yticklabels()] == ["walk", "run_2", "jump"]
    assert ax.get_title() == "Motion graph: 3 sequences, 4 transitions (1 loop)"
    assert ax.get_xlabel() and "cost" in bar.get_ylabel() and bar.get_ylim() == pytest.approx((0.1, 0.9))
    assert len(fig.legends) == 1 and any("loop" in t.get_text() for t in fig.legends[0].get_texts())
    img = pixels(fig).astype(int)
    # core frames solid in the sequence's colour, the frames outside the core lighter
    for i, s in enumerate(graph()["sequences"]):
        core, lead_in = img[at(fig, (s["core_start"] + s["core_end"]) / 2, P.row_y(i, 3))], \
            img[at(fig, 1, P.row_y(i, 3))]
        assert core.sum() < lead_in.sum() - 60 and core.std() > 20          # a colour, not grey
    path = P.graph_figure(graph(), tmp_path / "g.png")
    assert path == str(tmp_path / "g.png")
    assert_a_picture(path)


@pytest.mark.parametrize("extra", [(0, 30, 2, 50, 0.4), (2, 60, 1, 8, 0.5)])
def test_one_transition_draws_between_its_two_frames_only(extra):
    base = graph()
    more = graph([*zip(*base["transitions"].values()), extra])
    fa, fb = P.graph_plot(base), P.graph_plot(more)
    a, b = pixels(fa), pixels(fb)
    assert np.allclose(fa.axes[0].get_position().bounds, fb.axes[0].get_position().bounds)
    inside = np.zeros(a.shape[:2], bool)
    inside[box(fa, *fa.axes[0].get_xlim(), *fa.axes[0].get_ylim(), pad=-2)] = True       # the plot, not the title
    diff = np.any(a != b, axis=2) & inside
    src_y, tgt_y = P.row_y(extra[0], 3), P.row_y(extra[2], 3)
    rows, cols = box(fa, min(extra[1], extra[3]), max(extra[1], extra[3]), min(src_y, tgt_y),
                     max(src_y, tgt_y) + P.STRIP_HEIGHT / 2 + 0.6, pad=6)
    assert diff.sum() > 100                                     # a curve, not a dot
    outside = diff.copy()
    outside[rows, cols] = False
    assert not outside.any()
    # the arc crosses the columns between its two frames (but where a strip or another arc hides it)
    lo, hi = sorted((at(fa, extra[1], 0)[1], at(fa, extra[3], 0)[1]))
    assert diff[:, lo + 3:hi - 3].any(axis=0).mean() > 0.85
    # and rises above the higher of the two strips
    assert np.nonzero(diff)[0].min() < at(fa, 0, max(src_y, tgt_y) + 0.3)[0]


def test_cheap_arcs_light_costly_dark():
    g = graph()
    fig = P.graph_plot(g)
    img = pixels(fig).astype(int)
    from matplotlib import colormaps
    tr = P._check_transitions(g, P._check_sequences(g))
    peaks = P.arc_points(tr, 3, 80)[:, P.ARC_POINTS // 2]

    def colour_near(e, want):
        r, c = at(fig, *peaks[e])
        near = img[r - 3:r + 4, c - 3:c + 4].reshape(-1, 3)
        best = near[np.argmin(np.abs(near - want).sum(axis=1))]
        assert np.abs(best - want).max() < 30, (best, want)
        return best
    cmap = colormaps["viridis_r"]
    cheap = colour_near(1, np.array(cmap(0.0)[:3]) * 255)        # cost 0.1, the cheapest
    costly = colour_near(2, np.array(cmap(1.0)[:3]) * 255)       # cost 0.9, the costliest
    assert cheap.sum() > costly.sum() + 200


def ink_across(fig, img, x, y0, y1) -> int:
    """How many pixels of column x (data) between heights y0 and y1 are drawn (not the white background)."""
    (r0, c), (r1, _) = at(fig, x, y1), at(fig, x, y0)
    return int((img[r0:r1, c] < 235).any(axis=1).sum())


def test_loop_edge_is_thicker():
    """The same arc (walk 45 -> 10) as walk's loop and as a plain transition: more ink across its peak."""
    loop, plain = P.graph_plot(graph(loop=0)), P.graph_plot(graph(loop=-1))
    mid, top = (45 + 10) / 2, P.row_y(0, 3) + P.STRIP_HEIGHT / 2 + 0.05
    thick, thin = ink_across(loop, pixels(loop), mid, top, top + 0.8), \
        ink_across(plain, pixels(plain), mid, top, top + 0.8)
    assert thin >= 1 and thick >= thin + 2, (thick, thin)


def test_graph_without_transitions_and_with_many_sequences():
    fig = P.graph_plot(graph(transitions=[], loop=-1))
    assert len(fig.axes) == 1 and fig.axes[0].get_title().endswith("0 transitions (0 loops)")    # no colour bar
    img = pixels(fig)
    strip = at(fig, 30, P.row_y(1, 3))
    above = at(fig, 30, P.row_y(1, 3) + 0.5)
    assert img[strip].astype(int).sum() < 600 and np.all(img[above] > 240)         # strips, nothing between
    many = {"sequences": [{"name": f"motion_{i:02d}_with_a_long_name_to_cut_short", "frames": 30,
                           "core_start": 2, "core_end": 27, "loop": -1} for i in range(30)], "transitions": {}}
    fig = P.graph_plot(many)
    labels = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert len(labels) == 30 and len(set(labels)) == 30 and max(map(len, labels)) <= P.MAX_NAME
    assert fig.get_size_inches()[1] > 3 * P.graph_plot(graph()).get_size_inches()[1]


@pytest.mark.parametrize("change, message", [
    (lambda g: g["transitions"]["target_frame"].__setitem__(2, 80), "transition 2 has target .*frame 80"),
    (lambda g: g["transitions"]["source_sequence"].__setitem__(1, 3), "transition 1 has source .*sequence 3"),
    (lambda g: g["transitions"]["cost"].__setitem__(0, float("nan")), "cost not finite"),
    (lambda g: g["transitions"]["cost"].pop(), "differ in length"),
    (lambda g: g["sequences"][1].__setitem__("loop", 9), "loop 9 is not a transition index"),
    (lambda g: g["sequences"][2].pop("core_end"), "lacks the field 'core_end'"),
    (lambda g: g["sequences"][0].__setitem__("frames", 0), "has 0 frames"),
    (lambda g: g["sequences"][0].__setitem__("frames", 2.5), "must be a whole number"),
    (lambda g: g.pop("sequences"), "no \"sequences\""),
])
def test_bad_graph_is_refused_in_one_line_and_nothing_written(change, message, tmp_path):
    g = graph()
    change(g)
    with pytest.raises(Deep4DError, match=message) as e:
        P.graph_figure(g, tmp_path / "g.png")
    assert "\n" not in str(e.value) and str(e.value).startswith("graph picture: ")
    assert list(tmp_path.iterdir()) == []


# -- files -------------------------------------------------------------------------------------------------

def test_write_images(tmp_path):
    g = graph()
    g["sequences"] = [dict(s, frames=f, core_start=0, core_end=f - 1) for s, (_, f) in zip(g["sequences"], SEQS)]
    g["transitions"] = {"source_sequence": [0, 1], "source_frame": [2, 3], "target_sequence": [1, 2],
                        "target_frame": [4, 1], "cost": [0.2, 0.7]}
    paths = P.write_images(tmp_path / "walk", g, small_S())
    assert paths == [str(tmp_path / "walk_graph.png"), str(tmp_path / "walk_similarity.png")]
    for p in paths:
        assert_a_picture(p)
    assert P.write_images(str(tmp_path / "only"), g) == [str(tmp_path / "only_graph.png")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["only_graph.png", "walk_graph.png", "walk_similarity.png"]


def test_write_images_checks_both_inputs_before_writing_either(tmp_path):
    with pytest.raises(Deep4DError, match="square"):
        P.write_images(tmp_path / "x", graph(), np.zeros((3, 4)))
    with pytest.raises(Deep4DError, match="200 frames in all but the dissimilarity matrix is 16 x 16"):
        P.write_images(tmp_path / "x", graph(), small_S())
    assert list(tmp_path.iterdir()) == []


def test_a_failed_write_leaves_no_file(tmp_path):
    with pytest.raises(Deep4DError, match="nowhere"):
        P.graph_figure(graph(), tmp_path / "nowhere" / "g.png")
    assert list(tmp_path.iterdir()) == []


# -- without matplotlib ----------------------------------------------------------------------------------------

def test_no_engine_module_imports_matplotlib_at_its_top():
    """matplotlib is the training Python's: imported inside the functions that draw, so Blender's Python (numpy
    and onnxruntime) imports every engine module."""
    offenders = []
    for f in sorted((ROOT / "deep4d_addon").rglob("*.py")):
        for node in ast.parse(f.read_text(encoding="utf-8")).body:
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            if any(n.split(".")[0] == "matplotlib" for n in names):
                offenders.append(f"{f.relative_to(ROOT)}:{node.lineno}")
    assert not offenders


def test_the_engine_imports_without_matplotlib():
    code = ("import sys; sys.modules['matplotlib'] = None\n"
            "import deep4d_addon.cli, deep4d_addon.motiongraph.picture as P\n"
            "print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_without_matplotlib_pictures_are_refused_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)       # what `import matplotlib` finds: ImportError
    with pytest.raises(Deep4DError) as e:
        P.write_images(tmp_path / "x", graph(), np.zeros((200, 200)))
    assert str(e.value) == "a motion-graph picture needs matplotlib in this Python (pip install matplotlib)"
    # the command refuses before any work: the model folder is not even opened, nothing is written
    code = cli.main(["graph", str(tmp_path / "no_model"), str(tmp_path / "g.json"), "--image", str(tmp_path / "p")])
    assert code == cli.EXIT_BAD_INPUT
    assert capsys.readouterr().err.splitlines() == [
        "error: graph --image needs matplotlib in this Python (pip install matplotlib); "
        "run without --image for the graph alone"]
    assert list(tmp_path.iterdir()) == []
