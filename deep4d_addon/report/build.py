"""``python -m deep4d_addon report MODEL_DIR CAPTURE OUT_DIR``: a report a user can read.

OUT_DIR gets ``report.html`` (self-contained: the pictures inlined), ``report.json`` (every figure the page
shows, format ``deep4d-report``) and ``images/`` (the pictures as PNG files):

* **Table 1** (:mod:`.tables`): eval's figures per sequence and split for the model and every baseline,
  from ``--eval FILE`` (an ``eval --json`` report of this model on this capture) or evaluated here;
* **Table 2** (:mod:`.sizes`): the capture as OBJ + PNG, Alembic + PNG and Draco + JPEG against the model
  folder, measured;
* **pictures**: captured | decoded | error per sequence and the latent interpolation (:mod:`.pictures`, drawn
  by Blender in a child process: the bpy module of this Python or ``--blender PATH``), the motion graph and
  its similarity matrix and the training curves (matplotlib), and, given ``--unseen-picture PNG``, the
  unseen-motion bench's ground truth | model | classic LBS picture.

Everything is checked before work starts (the output folder by the one output rule: never an input, never
inside one, an existing folder replaced only with ``--overwrite`` and only when it is a Deep4D report) and
built in a hidden folder beside OUT_DIR, swapped in at the end: a failure or a cancel leaves what was there.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from .. import __version__
from ..core import blender as blender_child
from ..core import fileio
from ..core.errors import Deep4DError
from ..core.progress import null_progress
from . import page, panels, pictures, plots, sizes, tables

REPORT_JSON = "report.json"
FORMAT = "deep4d-report"
VERSION = 1
IMAGES = "images"


class Options:
    """What the report is asked for (the CLI's flags; defaults for the panel's button)."""

    def __init__(self, *, eval_json=None, unseen_picture=None, blender=None, renders: bool = True,
                 frames_per_sequence: int = 3, overwrite: bool = False):
        self.eval_json = Path(eval_json) if eval_json else None
        self.unseen_picture = Path(unseen_picture) if unseen_picture else None
        self.blender, self.renders = blender, bool(renders)
        self.frames_per_sequence = int(frames_per_sequence)
        self.overwrite = bool(overwrite)


def check(model_dir, capture_dir, out_dir, opts: Options) -> Path:
    """Every refusal before any work, one line each; the output folder's real path."""
    for path, what in ((opts.eval_json, "--eval"), (opts.unseen_picture, "--unseen-picture")):
        if path is not None and not path.is_file():
            raise Deep4DError(f"{path}: not found ({what} names a file)")
    if opts.renders:
        blender_child.blender_command("render_panels.py", (), opts.blender)      # raises NoBlender
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise Deep4DError(plots.MISSING) from None
    inputs = [model_dir, capture_dir, opts.eval_json, opts.unseen_picture]
    return fileio.check_output_folder(out_dir, inputs, overwrite=opts.overwrite, kinds={FORMAT})


def _eval_report(model_dir, capture_dir, opts: Options, progress) -> tuple[dict, str]:
    if opts.eval_json is not None:
        ev = fileio.read_json(opts.eval_json, what="eval report", kind="other")
        tables.table1(ev)                                  # one line if it is not an eval report
        for key, given, what in (("model_dir", model_dir, "model"), ("capture", capture_dir, "capture")):
            named = ev.get(key)
            if isinstance(named, str) and not _same_folder(named, given):
                raise Deep4DError(f"{opts.eval_json}: an eval report of the {what} {named}, not of {given} "
                                  "(evaluate this one, or leave --eval out)")
        return ev, str(opts.eval_json)
    from ..evaluation.evaluate import evaluate
    return evaluate(model_dir, capture_dir, progress=progress), "evaluated by the report"


def _same_folder(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def _graph_pictures(model, images: Path, progress) -> tuple[list, dict]:
    """The motion graph's two pictures (built here as ``graph`` builds it) and its figures."""
    from ..motiongraph import build, picture
    if len(model.sequence_names) < 1:
        return [], {}
    g, S = build.build_graph(model, progress=progress)
    paths = picture.write_images(images / "motion_graph", g.to_dict(), S)
    stats = {k: g.stats[k] for k in ("nodes", "edges", "transitions", "strongly_connected", "build_seconds")
             if k in g.stats}
    return [Path(p).name for p in paths], stats


def _mesh_pictures(model, capture, ev: dict, images: Path, opts: Options, progress, cancel) -> tuple[list, dict]:
    """Fig. 10 per sequence and Fig. 6/8, laid out here and drawn in one Blender child."""
    from ..evaluation.matching import capture_match, frame_groups
    dec = pictures.Decoded(model, capture)
    match = capture_match(model, capture)
    groups = frame_groups(model, capture, match)
    # Only sequences holding the very frames the model baked: its latents are of those frames.
    names = [s.name for s in capture.sequences if s.name in model.sequence_names
             and match["sequences"][s.name]["evaluated_as"] != "novel"]
    jobs, entries, figures = [], [], {"reconstruction": []}
    for k, name in enumerate(names):
        scene, figs = pictures.reconstruction_scene(dec, name, groups[name], opts.frames_per_sequence)
        file = f"reconstruction_{k:02d}.png"
        jobs.append((scene, images / file))
        entries.append({"title": f"{name}: captured | decoded | error (the paper's Fig. 10)", "file": file,
                        "note": "per-vertex distance of the decoded mesh from the captured one; held-out frames "
                                "first"})
        figures["reconstruction"].append(figs)
        progress("pictures", k + 1, len(names) + 1)
    if names:
        scene, figures["interpolation"] = pictures.interpolation_scene(dec)
        jobs.append((scene, images / "interpolation.png"))
        entries.append({"title": "latent interpolation (the paper's Fig. 6 and 8)", "file": "interpolation.png",
                        "note": "shape and texture decoded along a straight line between two distant latents"})
    figures["render_seconds"] = panels.render_many(jobs, blender=opts.blender, cancel=cancel)
    progress("pictures", len(names) + 1, len(names) + 1)
    return entries, figures


def _alembic_size(capture, opts: Options, cancel) -> tuple[int | None, str | None]:
    """Bytes of the capture's meshes as one Alembic cache written by Blender's exporter (the export command's
    writer), or (None, why not)."""
    from ..export import cache
    if not opts.renders:
        return None, "not measured: --no-renders (Blender writes the Alembic cache)"
    return cache.capture_alembic_bytes(capture, binary=opts.blender, cancel=cancel)


def build_report(model_dir, capture_dir, out_dir, opts: Options | None = None, *, progress=null_progress,
                 cancel=None) -> dict:
    """Everything of the module docstring; the report's JSON (what ``report.json`` holds)."""
    from ..io.capture import Capture
    from ..model.modelfile import ModelFolder
    opts = opts or Options()
    t_all = time.monotonic()
    target = check(model_dir, capture_dir, out_dir, opts)
    model, capture = ModelFolder.open(model_dir), Capture.open(capture_dir)
    model.check_capture(capture)            # the pictures decode onto this capture's mesh: the same character
    seconds = {}
    t0 = time.monotonic()
    ev, ev_source = _eval_report(model_dir, capture_dir, opts, progress)
    seconds["eval"] = time.monotonic() - t0
    build = fileio.build_dir_beside(target, "report")
    try:
        images = build / IMAGES
        images.mkdir()
        rep = _contents(model, capture, ev, ev_source, images, opts, progress, cancel, seconds)
        seconds["total"] = time.monotonic() - t_all
        rep["seconds"] = {k: round(v, 2) for k, v in seconds.items()}
        fileio.write_json_atomic(build / REPORT_JSON, rep)
        page.write_page(rep, build, build / "report.html")
        fileio.replace_folder(build, target)
    except BaseException:
        fileio.remove_tree(build)
        raise
    rep["report"] = str(target / "report.html")
    return rep


def _contents(model, capture, ev, ev_source, images: Path, opts: Options, progress, cancel, seconds) -> dict:
    t0 = time.monotonic()
    t1 = tables.table1(ev)
    cap_sizes = sizes.capture_sizes(capture, progress)
    abc, abc_missing = _alembic_size(capture, opts, cancel)
    t2 = sizes.table2(cap_sizes, sizes.model_sizes(model.path), abc, abc_missing)
    seconds["sizes"] = time.monotonic() - t0
    entries, figures = [], {}
    t0 = time.monotonic()
    if opts.renders:
        entries, figures = _mesh_pictures(model, capture, ev, images, opts, progress, cancel)
    else:
        entries.append({"title": "captured | decoded | error, latent interpolation",
                        "missing": "not drawn: --no-renders"})
    seconds["renders"] = time.monotonic() - t0
    if opts.unseen_picture is not None:
        shutil.copyfile(opts.unseen_picture, images / "unseen.png")
        entries.append({"title": "decoded against classic LBS on a motion never captured (the paper's Fig. 12)",
                        "file": "unseen.png", "note": f"bench/bench_unseen_picture.py: {opts.unseen_picture.name}"})
    t0 = time.monotonic()
    files, figures["graph"] = _graph_pictures(model, images, progress)
    seconds["graph"] = time.monotonic() - t0
    for file, title in zip(files, ("the motion graph", "the similarity matrix of the motion graph")):
        entries.append({"title": title, "file": file})
    curves = plots.training_curves(model.manifest, images / "training_curves.png")
    entries.append({"title": "training curves", "file": Path(curves).name} if curves else
                   {"title": "training curves", "missing": "model.json has no training history (trained before "
                                                           "the report existed): retrain to see the curves"})
    return {"format": FORMAT, "version": VERSION, "deep4d": __version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "model": {"path": str(model.path), "name": model.path.name, "variant": model.manifest.get("variant"),
                      "parts": ["shape"] + (["appearance"] if model.has_appearance else [])},
            "capture": {"path": str(capture.root), "sequences": [s.name for s in capture.sequences]},
            "eval": ev_source, "table1": t1, "table2": t2,
            "pictures": [{**e, "file": f"{IMAGES}/{e['file']}" if e.get("file") else None} for e in entries],
            "figures": figures, "units": "metres, [0, 1] RGB, dB; sizes in bytes"}
