"""The command line of the engine, ``python -m deep4d_addon COMMAND …``.

Commands print their result as JSON on stdout and progress on stderr (``--json-progress`` puts progress on
stdout as JSON lines instead, for programs: the events of ``deep4d_addon/core/events.py``).  Bad input exits with
status 2 and one line on stderr that says what is wrong and where; no traceback.  That includes a bad
argument: a number flag is checked for type, range and finiteness as it is parsed (``--fps`` and ``--scale``
positive and finite, ``--landmarks`` a whole number of at least 3; the rules of ``deep4d_addon/core/checks.py``).

Every command runs inside one :class:`~deep4d_addon.core.cancel.CancelWatch`: SIGTERM, SIGINT or (with
``DEEP4D_CANCEL_ON_STDIN=1``) a ``cancel`` line on stdin or its end stop the work at its next progress point
(training: after the current step, with a checkpoint), leave no temporary folder behind, print one line
``error: … cancelled …`` on stderr (and, with JSON progress, a ``cancelled`` event) and exit with status
128 + the signal number (143 for SIGTERM and for a request by message, 130 for SIGINT).
"""
from __future__ import annotations

import argparse
import sys

from . import __version__
from .core import checks, events
from .core.cancel import Cancelled, CancelWatch
from .core.errors import Deep4DError, shown
from .core.progress import ConsoleProgress, JsonProgress

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad argument is one line on stderr (status 2), like every other bad input."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"error: {shown(message)} (see {self.prog} --help)\n")


def positive_number(text: str) -> float:
    """A flag's value: a positive finite number (``nan``, ``inf``, 0 and negatives are refused)."""
    problem = checks.number_problem(text, positive=True, text=True)
    if problem:
        raise argparse.ArgumentTypeError(f"{problem}, got {text!r}")
    return float(text)


def unit_fraction(text: str) -> float:
    """A flag's value: a finite number from 0 to 1."""
    problem = checks.number_problem(text, text=True)
    if problem:
        raise argparse.ArgumentTypeError(f"{problem}, got {text!r}")
    if not 0.0 <= float(text) <= 1.0:
        raise argparse.ArgumentTypeError(f"must be from 0 to 1, got {text!r}")
    return float(text)


def at_least_one(text: str) -> int:
    """A flag's value: a whole number of at least 1."""
    problem = checks.number_problem(text, integer=True, minimum=1, text=True)
    if problem:
        raise argparse.ArgumentTypeError(f"{problem}, got {text!r}")
    return int(text)


def at_least_three(text: str) -> int:
    """``--landmarks``: a whole number of at least 3 (``importers.MIN_LANDMARKS``: the pose input is their
    positions around their centroid, where one landmark always is)."""
    problem = checks.number_problem(text, integer=True, minimum=3, text=True)
    if problem:
        raise argparse.ArgumentTypeError(f"{problem} (landmarks are placed around their centroid), got {text!r}")
    return int(text)


def _progress(args):
    return JsonProgress() if getattr(args, "json_progress", False) else ConsoleProgress()


def cmd_import(args) -> dict:
    from .io import importers
    result = importers.import_source(
        args.source_dir, args.capture_dir, skeleton=args.skeleton, texture_dir=args.texture_dir, name=args.name,
        append=args.append, overwrite=args.overwrite, up_axis=args.up, scale=args.scale, fps=args.fps,
        landmarks=args.landmarks, progress=_progress(args))
    if not args.json_progress:          # for people: the notes (a landmark capture's limits above all) in words
        for note in result.get("notes", ()):
            print(f"note: {note}", file=sys.stderr)
    return result


def cmd_synth(args) -> dict:
    from . import synth
    return synth.generate(args.out, preset=args.preset, seed=args.seed, bvh_files=args.bvh or None,
                          overwrite=args.overwrite, progress=_progress(args))


def cmd_inspect(args) -> dict:
    from pathlib import Path
    from .io.capture import Capture
    from .io.capture_format import CAPTURE_JSON
    from .model.modelfile import MODEL_JSON
    folder = Path(args.capture)
    if (folder / MODEL_JSON).is_file() and not (folder / CAPTURE_JSON).is_file():
        from .model.modelfile import model_summary
        return model_summary(args.capture)
    return Capture.open(args.capture).summary()


def cmd_validate(args) -> dict:
    from .io.capture import Capture
    cap = Capture.open(args.capture)
    cap.validate(decode_textures=args.decode, progress=_progress(args))
    return {"capture": str(cap.root), "valid": True, "frames": cap.total_frames}


def cmd_train(args) -> dict:
    from . import training
    # A cancel arrives as training.Cancelled (cancel.Cancelled): main() reports it, after training has
    # printed its own ``cancelled`` event with the checkpoint.
    result = training.train(args.capture, args.model_dir, parts=args.parts, preset=args.preset,
                            device=args.device, resume=args.resume, variant=args.variant, epochs=args.epochs,
                            seed=args.seed, kl_weight=args.kl_weight, threads=args.threads,
                            appearance_widths=args.appearance_widths, appearance_epochs=args.appearance_epochs,
                            texture_cache_mb=args.texture_cache_mb, emit=events.emit,
                            split=_split_arg(args), keep_checkpoint=args.keep_checkpoint)
    if not result:          # a torchrun worker other than rank 0: rank 0 reports
        sys.exit(0)
    return result


def _split_arg(args) -> dict:
    from .model.protocol import parse_split
    kind, held = parse_split(args.split)
    return {"kind": kind, "held_out": held, "seed": args.split_seed, "val_fraction": args.val_fraction,
            "test_fraction": args.test_fraction}


def fraction(text: str) -> float:
    """A flag's value: a finite number from 0 to below 1."""
    problem = checks.number_problem(text, text=True)
    if problem or not 0 <= float(text) < 1:
        raise argparse.ArgumentTypeError(f"{problem or 'give a number from 0 to below 1'}, got {text!r}")
    return float(text)


def cmd_eval(args) -> dict:
    from .evaluation import evaluate as evaluation
    return evaluation.evaluate(args.model_dir, args.capture, hausdorff=not args.no_hausdorff,
                               baselines=not args.no_baselines, textures=not args.no_textures,
                               progress=_progress(args))


def _outputs(args, outputs, *, input_files=(), input_folders=()):
    """Every output of a command checked by the one rule (:func:`fileio.check_output_files`) before any work;
    ``outputs`` are (path or None, what, keep_kind) triples.  Returns the paths (None where not asked for)."""
    from .core.fileio import Output, check_output_files
    given = [Output(p, what, keep) if p else None for p, what, keep in outputs]
    check_output_files(given, input_files=input_files, input_folders=input_folders,
                       overwrite=getattr(args, "overwrite", False))
    return [o.path if o is not None else None for o in given]


def _training_capture_path(model_dir):
    """The capture folder a model's model.json names (read by drive for its skeleton), or None."""
    from pathlib import Path
    from .core.fileio import read_json
    from .model.modelfile import MODEL_JSON
    try:
        path = read_json(Path(model_dir) / MODEL_JSON, kind="model").get("capture", {}).get("path")
    except (Deep4DError, AttributeError):
        return None
    return path if isinstance(path, str) and path else None


def _is_graph_file(path) -> bool:
    from .core.fileio import read_json
    from .motiongraph import FORMAT
    try:
        return read_json(path, kind="graph").get("format") == FORMAT
    except Deep4DError:
        return False


def cmd_graph(args) -> dict:
    from .model.modelfile import ModelFolder
    from .motiongraph import build, graph as mg
    if args.image:              # before any work: the pictures need the training Python's matplotlib
        from .motiongraph.picture import require_matplotlib
        require_matplotlib("graph --image", "run without --image for the graph alone")
    images = [(f"{args.image}_graph.png", "graph picture", None), (f"{args.image}_similarity.png",
                                                                    "similarity picture", None)] \
        if args.image else []
    out, *_ = _outputs(args, [(args.out, "motion graph", _is_graph_file), *images],
                       input_folders=[args.model_dir])
    model = ModelFolder.open(args.model_dir)
    g, S = build.build_graph(model, theta=args.theta, alpha=args.alpha, b_min_s=args.b_min, b_max_s=args.b_max,
                             appearance_size=args.appearance_size, candidates_mode=args.candidates,
                             progress=_progress(args))
    result = {"graph": str(out)}
    if args.image:              # the pictures first: OUT.json is there only once every output is
        from .motiongraph import picture
        images = picture.write_images(args.image, g.to_dict(), S)
    mg.write_graph(out, g)
    result.update(g.stats)
    if args.image:
        result["images"] = images
    return result


def cmd_animate(args) -> dict:
    import numpy as np
    from .core.fileio import save_npy_atomic
    from .model.modelfile import ModelFolder
    from .motiongraph import graph as mg, plan
    plan.check_frames(args.frames)          # from the request alone, before anything is read
    out, roots = _outputs(args, [(args.out, "latent track", None), (args.roots, "root track", None)],
                          input_files=[args.graph], input_folders=[args.model_dir])
    requests = [plan.parse_request(r) for r in args.request or ()]
    model = ModelFolder.open(args.model_dir)
    g = mg.read_graph(args.graph)
    g.check_model(model)
    tracks = {name: model.latents(name) for name in model.sequence_names}
    p = plan.performance(g, tracks, requests, args.frames, start_motion=args.start, progress=_progress(args))
    save_npy_atomic(out, p.codes)
    if roots is not None:
        save_npy_atomic(roots, np.concatenate([p.root_position, p.root_rotation], axis=1).astype(np.float32))
    return {"track": str(out), "roots": str(roots) if roots else None, "frames": p.frames,
            "code_dim": int(p.codes.shape[1]), "requests": p.requests, "segments": p.segments,
            "warnings": p.warnings, "plan_ms": p.plan_ms}


def fraction_closed(text: str) -> float:
    """A flag's value: a finite number from 0 to 1."""
    problem = checks.number_problem(text, text=True)
    if problem or not 0 <= float(text) <= 1:
        raise argparse.ArgumentTypeError(f"{problem or 'give a number from 0 to 1'}, got {text!r}")
    return float(text)


def cmd_drive(args) -> dict:
    import numpy as np
    from .model.decoding import ShapeDecoder, to_world
    from .mocap.drive import drive
    from .core.fileio import save_npy_atomic
    from .model.modelfile import ModelFolder
    from pathlib import Path
    asked = [("codes", args.out, "latent track"), ("roots", args.roots, "root track"),
             ("meshes", args.meshes, "mesh track")]
    from .rig.jointmap import is_preset_file
    map_file = args.map if is_preset_file(args.map) else None
    paths = _outputs(args, [(path, what, None) for _, path, what in asked], input_files=[args.mocap, map_file],
                     input_folders=[args.model_dir, _training_capture_path(args.model_dir)])
    outs = {key: p for (key, _, _), p in zip(asked, paths) if p is not None}
    if not Path(args.mocap).is_file():
        raise Deep4DError(f"{args.mocap}: mocap file not found")
    model = ModelFolder.open(args.model_dir)
    d = drive(model, args.mocap, joint_map=args.map, scale=args.scale if args.scale else "auto",
              in_place=args.in_place, skip_lead_in=args.skip_lead_in, progress=_progress(args),
              learnt_space=args.learnt_space)
    save_npy_atomic(outs["codes"], d["codes"])
    if "roots" in outs:
        save_npy_atomic(outs["roots"], np.concatenate([d["root_position"], d["root_rotation"]], axis=1))
    if "meshes" in outs:
        local = ShapeDecoder(model).decode(d["codes"])
        save_npy_atomic(outs["meshes"], to_world(local, d["root_position"], d["root_rotation"]))
    dist = d["distance"]
    from .rig.jointmap import describe
    unmapped = describe(d["joint_map"], model.manifest["capture"]["joint_names"])
    return {"joint_map": d["joint_map"], "unmapped": unmapped, "learnt_space": args.learnt_space,
            "track": str(outs["codes"]), **{k: str(v) for k, v in outs.items() if k != "codes"},
            "frames": d["frames"], "fps": d["fps"], "code_dim": int(d["codes"].shape[1]), "scale": d["scale"],
            "skipped_frames": d["skipped"], "dropped_joints": d["dropped_joints"],
            "distance_m": None if dist is None else {"mean": round(float(np.mean(dist)), 5),
                                                     "max": round(float(np.max(dist)), 5)},
            "stretch": _stretch_summary(d.get("stretch"), d.get("capture_stretch"))}


def cmd_export(args) -> dict:
    from .export import export_performance, performance
    return export_performance(args.model_dir, args.out, sequence=args.sequence, track=args.track, roots=args.roots,
                              bvh=args.bvh, joint_map=args.map, frames=performance.parse_frames(args.frames),
                              texture=not args.no_texture, texture_size=args.texture_size, capture=args.capture,
                              start=args.start_frame, blender_binary=args.blender, overwrite=args.overwrite,
                              progress=_progress(args))


def cmd_rig(args) -> dict:
    from .io import fitted_skeleton as skeleton_fit_capture
    return skeleton_fit_capture.rig_capture(args.capture, args.out, template=args.template,
                                            rest_frame=args.rest_frame, max_rmse=args.max_rmse,
                                            overwrite=args.overwrite, progress=_progress(args))


def cmd_report(args) -> dict:
    from .core.cancel import check_active
    from .report import build
    opts = build.Options(eval_json=args.eval, unseen_picture=args.unseen_picture, blender=args.blender,
                         renders=not args.no_renders, frames_per_sequence=args.frames, overwrite=args.overwrite)
    rep = build.build_report(args.model_dir, args.capture, args.out, opts, progress=_progress(args),
                             cancel=check_active)
    t2 = rep["table2"]
    return {"report": rep["report"], "json": rep["report"][:-len("report.html")] + build.REPORT_JSON,
            "pictures": [p["file"] for p in rep["pictures"] if p.get("file")],
            "compression": {o["name"]: o["ratio_folder"] for o in t2["originals"]},
            "model_bytes": t2["model"]["folder_bytes"], "seconds": rep["seconds"]}


def _stretch_summary(st, captured) -> dict | None:
    """The drive's per-frame stretch p99.9, with the training capture's own for comparison (model.json)."""
    import numpy as np
    if st is None:
        return None
    return {"definition": "per frame, p99.9 over the mesh's edges of |log(edge length / its mean length over the "
                          "training frames)|",
            "per_frame": [round(float(v), 4) for v in st], "max": round(float(np.max(st)), 4),
            "median": round(float(np.median(st)), 4),
            "captured": None if captured is None else {k: round(v, 4) for k, v in captured.items()}}


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m deep4d_addon",
                                description="Deep4D engine: import captures, make synthetic ones, inspect them, "
                                            "train and evaluate models.")
    p.add_argument("--version", action="version", version=f"deep4d {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    imp = sub.add_parser("import", help="import a folder of per-frame meshes, or a capture folder",
                         description="Import SOURCE_DIR (per-frame OBJ/PLY meshes with textures, or a Deep4D "
                                     "capture folder) into CAPTURE_DIR.")
    imp.add_argument("source_dir", metavar="SOURCE_DIR")
    imp.add_argument("capture_dir", metavar="CAPTURE_DIR")
    imp.add_argument("--skeleton", metavar="FILE", help="BVH file or joints array (.npy T×J×3, .csv) for the sequence")
    imp.add_argument("--texture-dir", metavar="DIR", help="folder with one texture image per frame")
    imp.add_argument("--name", metavar="SEQUENCE", help="sequence name (default: the source folder's name)")
    imp.add_argument("--append", action="store_true", help="add the sequence to an existing capture")
    imp.add_argument("--overwrite", action="store_true", help="replace CAPTURE_DIR if it exists")
    imp.add_argument("--up", choices=("Y", "Z"), default="Y",
                     help="up axis of the source files (default Y, as OBJ/BVH usually are; converted to Z up)")
    imp.add_argument("--scale", type=positive_number, default=1.0, help="source units to metres (default 1)")
    imp.add_argument("--fps", type=positive_number, default=None, help="frame rate (default: the BVH's, else 30)")
    imp.add_argument("--landmarks", type=at_least_three, default=32,
                     help="landmark vertices used as pose input when there is no skeleton (default 32)")
    imp.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    imp.set_defaults(func=cmd_import)

    syn = sub.add_parser("synth", help="generate a synthetic capture")
    syn.add_argument("out", metavar="OUT")
    syn.add_argument("--preset", choices=("tiny", "demo", "full"), default="demo")
    syn.add_argument("--seed", type=int, default=0)
    syn.add_argument("--bvh", nargs="+", metavar="FILE", help="drive the character with these BVH files instead")
    syn.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    syn.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    syn.set_defaults(func=cmd_synth)

    ins = sub.add_parser("inspect", help="print a JSON summary of a capture or a model folder",
                         description="Print a JSON summary of CAPTURE (sequences, frames, vertices, joints, "
                                     "texture size, bytes, and pose_input: landmarks or a skeleton, whether mocap "
                                     "can drive a model of it) or of a model folder (its parts, sequences, "
                                     "metrics and input).")
    ins.add_argument("capture", metavar="CAPTURE")
    ins.set_defaults(func=cmd_inspect)

    val = sub.add_parser("validate", help="check every frame of a capture")
    val.add_argument("capture", metavar="CAPTURE")
    val.add_argument("--decode", action="store_true", help="decode every texture as well")
    val.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    val.set_defaults(func=cmd_validate)

    tr = sub.add_parser("train", help="train Pose2Shape and Pose2Appearance on a capture (needs PyTorch)",
                        description="Train the model's parts on CAPTURE and write the model folder MODEL_DIR "
                                    "atomically.  Prints JSON lines on stdout (see deep4d_addon/training/).")
    tr.add_argument("capture", metavar="CAPTURE")
    tr.add_argument("model_dir", metavar="MODEL_DIR")
    tr.add_argument("--parts", default=None, metavar="PARTS",
                    help="shape, appearance or shape,appearance (default: both when the capture has textures, "
                         "else shape); appearance alone adds the part to the shape model in MODEL_DIR")
    tr.add_argument("--appearance-widths", choices=("basis", "paper"), default=None,
                    help="basis (default: mean/pattern textures + a learnt low-rank basis + a small conv "
                         "residual, fast to decode) or paper (the paper's PGGAN-width generator)")
    tr.add_argument("--appearance-epochs", type=int, default=None,
                    help="total appearance epochs over all growth phases (default: the widths preset's)")
    tr.add_argument("--texture-cache-mb", type=int, default=None,
                    help="decoded textures kept in memory while training the appearance (default 2048 MiB)")
    tr.add_argument("--preset", choices=("auto", "tiny", "demo", "full"), default="auto",
                    help="epochs, batch and widths (default auto: demo at any capture size; tiny, for tests, is no "
                         "faster on small captures; full is for a GPU)")
    tr.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                    help="auto picks CUDA where torch has it")
    tr.add_argument("--resume", action="store_true",
                    help="continue from MODEL_DIR/checkpoint.pt: a cancelled or interrupted training, or a finished "
                         "one trained with --keep-checkpoint (give a larger --epochs)")
    tr.add_argument("--keep-checkpoint", action="store_true",
                    help="keep the training files in the finished MODEL_DIR (checkpoint.pt, shape.pt, "
                         "appearance.pt); by default it holds only what playback reads")
    tr.add_argument("--variant", choices=("corrective", "deep4d+", "paper"), default=None,
                    help="corrective (default: a skinned or linear base + a learnt corrective that fades "
                         "away from the training poses), deep4d+ (velocities + PCA decoder) or the paper's plain "
                         "Pose2Shape")
    tr.add_argument("--epochs", type=int, default=None,
                    help="total shape epochs (upper bound; early stopping)")
    tr.add_argument("--seed", type=int, default=0, help="initialisation seed, and the split's unless --split-seed")
    tr.add_argument("--split", default="random", metavar="KIND",
                    help="how frames are held out: random (default; per sequence, seeded), block (per sequence "
                         "one contiguous validation block and one test block, away from the ends: unseen "
                         "motion), sequence[:NAME,...] (those sequences, default the last, are the test set)")
    tr.add_argument("--split-seed", type=int, default=None, help="the split's seed (default: --seed)")
    tr.add_argument("--val-fraction", type=fraction, default=None,
                    help="validation frames per sequence (default 0.2; early stopping watches them)")
    tr.add_argument("--test-fraction", type=fraction, default=None,
                    help="test frames per sequence (default 0.15; never seen in training, reported by eval)")
    tr.add_argument("--kl-weight", type=float, default=None, help="omega, the weight of the KL term")
    tr.add_argument("--threads", type=int, default=None,
                    help="CPU threads for torch (default: 1 for deep4d+, all cores for the paper variant)")
    tr.set_defaults(func=cmd_train, json_progress=True, prints_cancelled=True)

    ev = sub.add_parser("eval", help="mesh (and texture) error of a trained model against a capture, with "
                                     "baselines",
                        description="Decode every frame of CAPTURE through MODEL_DIR's ONNX encoder and "
                                    "decoders and report RMSE, spread and Hausdorff distance per sequence "
                                    "and split (train, val, test; novel for sequences the model was not "
                                    "trained on) and per body part, beside the LBS, ridge, nearest-pose and "
                                    "mean-shape baselines fitted on the model's training frames, each frame's "
                                    "distance to the nearest training pose, and the texture MSE, PSNR and SSIM "
                                    "beside the mean texture (JSON on stdout). CAPTURE may be another capture "
                                    "of the same character; another character is refused.")
    ev.add_argument("model_dir", metavar="MODEL_DIR")
    ev.add_argument("capture", metavar="CAPTURE")
    ev.add_argument("--json", action="store_true", help="JSON on stdout (the default output)")
    ev.add_argument("--no-hausdorff", action="store_true", help="skip the Hausdorff distances (faster)")
    ev.add_argument("--no-baselines", action="store_true", help="skip the baselines (LBS, ridge, nearest pose, "
                    "mean shape, mean texture)")
    ev.add_argument("--no-textures", action="store_true",
                    help="skip the texture figures of a model with an appearance part")
    ev.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    ev.set_defaults(func=cmd_eval)
    gr = sub.add_parser("graph", help="build the motion graph of a trained model",
                        description="Build the Deep4D motion graph of MODEL_DIR's captured frames (similarity of "
                                    "decoded shapes and textures, DTW-costed transitions, pruned to the union of "
                                    "all-pairs shortest-path trees) and write it to OUT.json; prints its "
                                    "statistics as JSON.")
    gr.add_argument("model_dir", metavar="MODEL_DIR")
    gr.add_argument("out", metavar="OUT.json")
    gr.add_argument("--theta", type=fraction_closed, default=None,
                    help="weight of shape against appearance similarity, 0-1 (default 0.5)")
    gr.add_argument("--alpha", type=positive_number, default=None,
                    help="cost of a second of transition or playback against a full dissimilarity (default 0.5)")
    gr.add_argument("--b-min", type=positive_number, default=None, help="shortest blend, seconds (default 1/3)")
    gr.add_argument("--b-max", type=positive_number, default=None, help="longest blend, seconds (default 2)")
    gr.add_argument("--appearance-size", type=at_least_one, default=None,
                    help="texture size the appearance similarity is computed at (default 16)")
    gr.add_argument("--candidates", choices=("auto", "all", "minima"), default=None,
                    help="transitions costed: every pair of frames (all), local minima of a pre-cost (minima) or "
                         "all below 160 nodes (auto, default)")
    gr.add_argument("--image", metavar="PREFIX", help="also write PREFIX_graph.png and PREFIX_similarity.png "
                    "(needs matplotlib: the training Python has it)")
    gr.add_argument("--overwrite", action="store_true", help="replace the pictures, and OUT.json even when it is "
                    "not a motion graph, if they exist (a motion graph file is replaced without it)")
    gr.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    gr.set_defaults(func=cmd_graph)
    an = sub.add_parser("animate", help="plan a performance through a motion graph and write its latent track",
                        description="Plan the performance asked for by --request FRAME:MOTION (frames from 0) "
                                    "through GRAPH.json and write the latent track (frames x code, float32) to "
                                    "OUT.npy; prints the plan as JSON.")
    an.add_argument("model_dir", metavar="MODEL_DIR")
    an.add_argument("graph", metavar="GRAPH.json")
    an.add_argument("out", metavar="OUT.npy")
    an.add_argument("--request", action="append", metavar="FRAME:MOTION[@SPEED]",
                    help="from frame FRAME go to MOTION (repeat the flag, in frame order); @SPEED (m/s) plays the "
                         "motion's parametric blend at that speed, e.g. 40:walk@1.6")
    an.add_argument("--frames", type=at_least_one, required=True,
                    help="frames of the performance (at most 2,000,000)")
    an.add_argument("--start", metavar="MOTION", help="the motion it starts in (default the first)")
    an.add_argument("--roots", metavar="ROOTS.npy", help="also write the root track (frames x 7: x y z, w x y z)")
    an.add_argument("--overwrite", action="store_true", help="replace OUT.npy / ROOTS.npy if they exist")
    an.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    an.set_defaults(func=cmd_animate)
    dr = sub.add_parser("drive", help="drive a trained model with BVH mocap and write its latent track",
                        description="Retarget MOCAP.bvh onto the capture's skeleton (its bone lengths; the pelvis "
                                    "scaled by leg length), resample it to the capture's frame rate, encode every "
                                    "frame with the Pose2Shape encoder and write the codes (frames x code, "
                                    "float32) to OUT.npy; prints JSON with each frame's distance from the "
                                    "captured poses summarised.")
    dr.add_argument("model_dir", metavar="MODEL_DIR")
    dr.add_argument("mocap", metavar="MOCAP.bvh")
    dr.add_argument("out", metavar="OUT.npy")
    dr.add_argument("--map", default="auto", metavar="PRESET|FILE.json",
                    help="joint naming of the mocap: auto (default, detected), canonical (the synthetic skeleton), "
                         "mixamo (canonical names, any namespace prefix), cmu_motionbuilder, cmu_3dsmax, daz, "
                         "reallusion_cc, or a joint map preset file (*.json, format deep4d-joint-map)")
    dr.add_argument("--scale", type=positive_number, default=None,
                    help="metres per BVH unit (default: guessed from the figure's height)")
    dr.add_argument("--in-place", action="store_true", help="keep the root where it starts on the ground")
    dr.add_argument("--learnt-space", type=unit_fraction, default=None, metavar="S",
                    help="pull each frame's latent S (0..1) of the way to the blend of the latents of the captured "
                         "frames nearest its pose (the joint rotations still follow the mocap)")
    dr.add_argument("--skip-lead-in", action="store_true",
                    help="drop leading frames that snap into the take (the T-pose frame cgspeed CMU files start with)")
    dr.add_argument("--roots", metavar="ROOTS.npy", help="also write the root track (frames x 7: x y z, w x y z)")
    dr.add_argument("--meshes", metavar="MESHES.npy", help="also write the decoded meshes (frames x V x 3, world)")
    dr.add_argument("--overwrite", action="store_true", help="replace the output files if they exist")
    dr.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    dr.set_defaults(func=cmd_drive)
    rg = sub.add_parser("rig", help="fit a skeleton and skinning to a mesh-only capture and write it as a new "
                                    "skeleton capture",
                        description="Fit an articulated skeleton (the canonical humanoid placed on a rest-like "
                                    "frame, or --template FILE.bvh), constant bone lengths, per-frame joints and "
                                    "rotations and convex skinning weights to CAPTURE's meshes, and write "
                                    "OUT_CAPTURE: the same meshes and textures with the fitted joints, rotations "
                                    "and skeleton, and the weights in skinning.npz.  CAPTURE is not modified.")
    rg.add_argument("capture", metavar="CAPTURE")
    rg.add_argument("out", metavar="OUT_CAPTURE")
    rg.add_argument("--template", metavar="FILE.bvh|FILE.json",
                    help="a skeleton aligned to the mesh on the rest frame (needed for a non-humanoid), its joint "
                         "names kept: a BVH whose first frame stands so, or a deep4d-skeleton-template JSON of "
                         "joint positions in the capture's space (what Blender's Fit Skeleton writes from an "
                         "armature)")
    rg.add_argument("--rest-frame", metavar="N|SEQUENCE:N", default=None,
                    help="the frame the template is placed on (default: detected for the humanoid, the first "
                         "frame with --template)")
    rg.add_argument("--max-rmse", type=positive_number, default=None, metavar="METRES",
                    help="refuse a fit whose held-out reconstruction RMSE is larger (default 4 %% of the figure's "
                         "height)")
    rg.add_argument("--overwrite", action="store_true", help="replace OUT_CAPTURE if it is a capture")
    rg.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    rg.set_defaults(func=cmd_rig)
    rp = sub.add_parser("report", help="write a report a user can read: Tables 1 and 2 with pictures (HTML + JSON)",
                        description="Write OUT_DIR/report.html (self-contained), report.json and images/: Table 1 "
                                    "(eval's figures for the model and every baseline, per sequence and split), "
                                    "Table 2 (the capture as OBJ + PNG, Alembic + PNG and Draco + JPEG against the "
                                    "model folder, measured), and pictures: captured | decoded | error, a latent "
                                    "interpolation, the motion graph, the training curves.  Renders come from "
                                    "Blender in a child process (this Python's bpy module or --blender); plots "
                                    "need matplotlib.")
    rp.add_argument("model_dir", metavar="MODEL_DIR")
    rp.add_argument("capture", metavar="CAPTURE")
    rp.add_argument("out", metavar="OUT_DIR")
    rp.add_argument("--eval", metavar="EVAL.json", help="the eval --json report of MODEL_DIR on CAPTURE to quote "
                                                        "(default: evaluated here)")
    rp.add_argument("--unseen-picture", metavar="PNG", help="bench/bench_unseen_picture.py's picture to include "
                                                            "(decoded against classic LBS on a motion never captured)")
    rp.add_argument("--frames", type=int, default=3, metavar="N",
                    help="frames shown per sequence in captured | decoded | error (default 3)")
    rp.add_argument("--blender", metavar="PATH", help="a Blender binary to render with (default: $DEEP4D_BLENDER, "
                                                      "else this Python's bpy module)")
    rp.add_argument("--no-renders", action="store_true", help="no Blender: tables, plots and the graph only")
    rp.add_argument("--overwrite", action="store_true", help="replace OUT_DIR if it is a Deep4D report")
    rp.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    rp.set_defaults(func=cmd_report)
    ex = sub.add_parser("export", help="export a performance as Alembic (with velocities) or USD, by Blender",
                        description="Decode a performance of the model (a captured sequence, a latent track of "
                                    "animate or drive, or a BVH clip driven now) and write it with Blender's own "
                                    "exporter to OUT (.abc, .usd, .usdc or .usda: world vertices, one sample a "
                                    "frame, point velocities), the textures as OUT_texture/0001.png ... beside it. "
                                    "Runs Blender as a child process (--blender, $DEEP4D_BLENDER, or this "
                                    "Python's bpy module).")
    ex.add_argument("model_dir", metavar="MODEL_DIR")
    ex.add_argument("out", metavar="OUT")
    ex.add_argument("--sequence", metavar="NAME", help="a captured sequence (its baked latents)")
    ex.add_argument("--track", metavar="TRACK.npy", help="a latent track written by animate or drive")
    ex.add_argument("--roots", metavar="ROOTS.npy", help="the track's root track (frames x 7; default: the origin)")
    ex.add_argument("--bvh", metavar="FILE.bvh", help="a mocap clip, driven as drive does")
    ex.add_argument("--map", default="auto", metavar="PRESET|FILE.json", help="--bvh's joint naming (see drive)")
    ex.add_argument("--frames", metavar="A:B", help="only the performance's frames A up to, not including, B")
    ex.add_argument("--start-frame", type=int, default=1, help="the scene frame of the first frame (default 1)")
    ex.add_argument("--no-texture", action="store_true", help="the mesh only")
    ex.add_argument("--texture-size", type=at_least_one, default=None, help="a level of detail (default: full)")
    ex.add_argument("--capture", metavar="CAPTURE", help="the training capture (default: the one model.json names)")
    ex.add_argument("--blender", metavar="PATH", help="the Blender binary to run (default $DEEP4D_BLENDER or bpy)")
    ex.add_argument("--overwrite", action="store_true", help="replace OUT and its texture folder if they exist")
    ex.add_argument("--json-progress", action="store_true", help="progress as JSON lines on stdout")
    ex.set_defaults(func=cmd_export)
    return p


def _tell(text: str) -> None:
    """One line on stderr; nothing when nobody reads it any more (the parent process is gone)."""
    try:
        print(text, file=sys.stderr)
    except BrokenPipeError:
        pass


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    json_progress = getattr(args, "json_progress", False)
    watch = CancelWatch(label=args.command)
    try:
        with watch:
            result = args.func(args)
    except Cancelled as e:
        if json_progress and not getattr(args, "prints_cancelled", False):     # training prints its own
            events.emit({"event": "cancelled", "signal": watch.requested or "SIGTERM"})
        _tell(f"error: {e}")
        return e.exit_status
    except Deep4DError as e:
        _tell(f"error: {e}")
        return EXIT_BAD_INPUT
    except OSError as e:                # a read or write no engine code turned into a Deep4DError: still one line
        where = f"{e.filename}: " if e.filename else ""
        _tell(f"error: {where}{e.strerror or e}")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        _tell("error: interrupted")
        return 130
    if json_progress:
        events.emit({"event": "result", **result})
    else:
        events.emit(result, indent=1)
    return 0
