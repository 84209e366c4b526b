"""One picture of a model driven by motion it never saw: ground truth | Deep4D model | classic LBS (issue 22).

    .venv/bin/python bench/bench_unseen_picture.py MODEL_DIR BVH [--frames 3] [--clip-frames 90] [--at F,F,..]
        [--out PNG] [--json OUT.json] [--workdir DIR] [--map PRESET] [--scale-mm MM] [--fresh]

For a model trained on a synthetic capture (``synth``), as :mod:`bench_drive` does (its functions, imported):
the BVH clipped to ``--clip-frames`` frames at 30 fps after its lead-in (``bench_drive.clip_bvh``), the same
character performing the clip generated as ground truth (``bench_drive.ground_truth``, reused from
``--workdir`` when made from the same clip), and the model driven by the clip through
:func:`deep4d_addon.mocap.drive.drive`, placed as synth places the truth (``bench_drive.drive_on_stage``).  The
classic rig is eval's ``baselines.lbs_classic``: :func:`deep4d_addon.rig.classic_lbs.choose_classic_lbs` on the
model's training frames (``trainingset.training_set``), ``k`` and the weight smoothing by leave-one-motion-out
cross-validation; driven by the joints and rotations the drive returned, so both columns read the same
retargeted motion.  The fitted rig is cached in ``--workdir`` (keyed by model.json and classic_lbs.py).

The picture (``--out``, default ``<workdir>/<clip>.png``): one row per shown frame, columns ground truth
(grey) | model | classic LBS, each mesh coloured by its per-vertex error against the truth (one colour scale
for the whole picture: ``--scale-mm``, or the 95th percentile of the shown errors rounded up), with the frame's
RMSE and stretch p99.9 under it.  The frames: ``--frames`` of them, by default those farthest from the training
poses (the drive's pose distance, which reads neither method's output), each at least ``clip / (2 frames)``
apart; ``--pick even``: evenly spaced inside the clip; or the frames ``--at``.  Each row is
seen flat on (orthographic) from 25 degrees off the truth's facing at that frame and 8 degrees above, the same
view and placement for its three meshes (centred on the truth's bounding box, so a model that drifts shows it).
Stretch is eval's (:data:`deep4d_addon.geometry.surface.STRETCH`): |log(edge length / that edge's mean length over the
training frames)|, p99.9 over the frame's edges.  Rendered by Blender's Workbench in a child process
(``blender_child/render_panels.py``, through ``core.blender``: this Python's bpy module or ``$DEEP4D_BLENDER``).

``--json``: per shown frame and column the RMSE, the largest vertex error and the stretch p99.9 and max; the
same over the whole clip; the rig's ``k`` and cross-validation; the seconds each step took.  Metres.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

import bench_drive as bd
import _common  # noqa: F401  (puts the repository root on sys.path)
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.report import panels

COLUMNS = tuple(c for c, _ in panels.COLUMNS)
# The picture's pieces (the report draws with them too); named here as the bench always had them.
PANEL_W, PANEL_H, HEADER, FOOTER = panels.PANEL_W, panels.PANEL_H, panels.HEADER, panels.FOOTER
TOP_PAD, BOTTOM_PAD, TURN_DEG, ELEVATION_DEG = panels.TOP_PAD, panels.BOTTOM_PAD, panels.TURN_DEG, panels.ELEVATION_DEG
RAMP, colour_ramp, nice_ceiling, tick_step = panels.RAMP, panels.colour_ramp, panels.nice_ceiling, panels.tick_step
pick_frames, layout, render = panels.pick_frames, panels.layout, panels.render


# -- figures -------------------------------------------------------------------------------------------------

def frame_figures(pred, truth, edges, reference) -> dict:
    """RMSE, largest vertex error and stretch (p99.9, max) of one frame (V, 3) against the truth's."""
    from deep4d_addon.geometry import surface
    err = np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(truth, np.float64), axis=-1)
    st = surface.stretch(np.asarray(pred)[None], edges, reference)
    return {"rmse": float(np.sqrt(np.mean(err ** 2))), "error_max": float(err.max()),
            "stretch_p99_9": st["p99_9"], "stretch_max": st["max"]}


# -- the classic rig, cached ----------------------------------------------------------------------------------

def classic_rig(model_dir: Path, train_set, faces, cache: Path, fresh: bool = False):
    """Eval's ``lbs_classic`` rig of the model (module docstring), from ``cache`` when made there for the same
    model.json and classic_lbs.py; (rig, seconds spent fitting, 0 when read)."""
    from deep4d_addon.rig import classic_lbs
    h = hashlib.sha256()
    for p in (Path(model_dir) / "model.json", Path(classic_lbs.__file__)):
        h.update(p.read_bytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    key = h.hexdigest()
    if not fresh and cache.is_file():
        try:
            with np.load(cache, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    rig = classic_lbs.ClassicLbs(z["weights"], z["support"], z["rest"], z["rest_rotations"],
                                                 z["rest_joints"], int(z["rest_index"]), json.loads(str(z["cv"])))
                    print(f"reusing the classic rig {cache} (k={rig.cv['k']})")
                    return rig, 0.0
        except (OSError, KeyError, ValueError):
            pass
    t0 = time.monotonic()
    rig = classic_lbs.choose_classic_lbs(train_set.rotations, train_set.joints, train_set.world_vertices(),
                                         train_set.names, faces=faces)
    seconds = time.monotonic() - t0
    print(f"classic LBS chosen by leave-one-motion-out CV on {len(train_set.X)} training frames: k={rig.cv['k']} "
          f"in {seconds:.0f} s")
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_name(cache.stem + ".part.npz")
    np.savez(tmp, key=key, weights=rig.weights, support=rig.support, rest=rig.rest,
             rest_rotations=rig.rest_rotations, rest_joints=rig.rest_joints, rest_index=rig.rest_index,
             cv=json.dumps(rig.cv, default=float))
    os.replace(tmp, cache)
    return rig, seconds


# -- the whole bench -------------------------------------------------------------------------------------------

def make_picture(model_dir: Path, bvh: Path, *, frames: int = 3, clip_frames: int = 90, at=None, pick="far",
                 out: Path | None = None, workdir: Path = Path("/tmp/bench_unseen_picture"),
                 joint_map: str = "auto", scale_mm: float | None = None, fresh: bool = False) -> dict:
    """Everything of the module docstring; the figures (the JSON's content), ``picture`` the PNG's path."""
    from deep4d_addon.evaluation import matching, trainingset
    from deep4d_addon.io.capture import Capture
    from deep4d_addon.model.modelfile import ModelFolder
    from deep4d_addon.synth import _sequence_name
    seconds = {}
    t_all = time.monotonic()
    model_dir, bvh, workdir = Path(model_dir), Path(bvh), Path(workdir)
    model = ModelFolder.open(model_dir)
    src = bd.synthetic_source(model)
    if isinstance(src, str):
        raise Deep4DError(src)
    t0 = time.monotonic()
    clip = workdir / "clips" / f"{bvh.stem}.bvh"
    info = bd.clip_bvh(bvh, clip, clip_frames)
    name = _sequence_name(clip.stem, set())
    truth_dir = bd.ground_truth([clip], workdir / "truth" / name, src["preset"], int(src["seed"]), fresh=fresh)
    seconds["ground_truth"] = time.monotonic() - t0
    truth = Capture.open(truth_dir)
    match = matching.capture_match(model, truth)
    train_set = trainingset.training_set(model, truth, match, {}, model.pose_input)
    if isinstance(train_set, str):
        raise Deep4DError(f"the classic rig cannot be fitted: {train_set}")
    if train_set.rotations is None:
        raise Deep4DError("the training capture has no joint rotations: no classic rig")
    rig, seconds["lbs_classic_fit"] = classic_rig(model_dir, train_set, truth.faces,
                                                  workdir / "lbs_classic.npz", fresh)
    reference = trainingset.stretch_reference(truth, train_set)
    if reference is None:
        raise Deep4DError("the capture has no faces: no stretch figure")
    edges, ref = reference

    t0 = time.monotonic()
    gt_all = np.asarray(truth.vertices(name), dtype=np.float64)
    staged = bd.drive_on_stage(model, clip, len(gt_all), joint_map)
    n = staged["frames"]
    gt_all = gt_all[:n]
    pred = {"ground_truth": gt_all, "model": np.asarray(staged["vertices"], np.float64),
            "lbs_classic": rig.predict(staged["rotations"], staged["joints"])}
    seconds["drive"] = time.monotonic() - t0
    distance = staged["drive"]["distance"]
    distance = None if distance is None else np.asarray(distance, dtype=np.float64)[:n]
    if at:
        shown = sorted({int(f) for f in at})
        bad = [f for f in shown if not 0 <= f < n]
        if bad:
            raise Deep4DError(f"--at {bad}: the clip has frames 0..{n - 1}")
    else:
        shown = pick_frames(n, frames, distance if pick == "far" else None)

    from deep4d_addon.geometry import surface
    overall = {}
    for col in COLUMNS:
        d = pred[col] - gt_all
        overall[col] = {"rmse": float(np.sqrt(np.mean(np.sum(d * d, axis=-1)))),
                        "stretch": surface.stretch(pred[col], edges, ref)}
    per_frame, rows = [], []
    joints = np.asarray(truth.joints(name), dtype=np.float64)
    for f in shown:
        figs = {col: frame_figures(pred[col][f], gt_all[f], edges, ref) for col in COLUMNS}
        errors = {col: np.linalg.norm(pred[col][f] - gt_all[f], axis=-1) for col in COLUMNS}
        far = None if distance is None else float(distance[f])
        per_frame.append({"frame": f, "time_s": f / truth.fps, "pose_distance": far, **figs})
        text = {col: (f"stretch p99.9 {figs[col]['stretch_p99_9']:.2f}" if col == "ground_truth" else
                      f"RMSE {1000 * figs[col]['rmse']:.1f} mm · stretch p99.9 {figs[col]['stretch_p99_9']:.2f}")
                for col in COLUMNS}
        rows.append({"vertices": {c: pred[c][f] for c in COLUMNS}, "errors": errors, "joints": joints[f],
                     "names": truth.joint_names, "label": f"frame {f} ({f / truth.fps:.2f} s)" + (
                         "" if far is None else f"  ·  {1000 * far:.0f} mm from the training poses"),
                     "figures": text})
    if scale_mm:
        scale_m = scale_mm / 1000
    else:
        shown_err = np.concatenate([r["errors"][c] for r in rows for c in COLUMNS[1:]])
        scale_m = nice_ceiling(1000 * float(np.percentile(shown_err, 95))) / 1000
    o = overall
    labels = {
        "title": f"{bvh.stem}: motion the model never saw  ·  model {Path(*model_dir.absolute().parts[-2:])}  ·  "
                 f"synthetic capture ({src['preset']}, seed {src['seed']})",
        "subtitle": (f"whole clip ({n} frames at {truth.fps:g} fps): RMSE model {1000 * o['model']['rmse']:.1f} mm, "
                     f"classic LBS {1000 * o['lbs_classic']['rmse']:.1f} mm  ·  stretch p99.9 truth "
                     f"{o['ground_truth']['stretch']['p99_9']:.2f}, model {o['model']['stretch']['p99_9']:.2f}, "
                     f"classic LBS {o['lbs_classic']['stretch']['p99_9']:.2f}"),
        "columns": ["ground truth", "Deep4D model (mocap drive)", f"classic LBS (k={rig.cv['k']}, eval's rig)"],
        "key": "per-vertex error against the truth (colours stop at the top of the bar); ground truth in grey  ·  "
               "stretch: |log(edge length / its mean in training)|, p99.9 of the frame's edges"}
    out = Path(out) if out else workdir / f"{name}.png"
    scene = layout(rows, np.asarray(truth.faces), labels, scale_m)
    seconds["render"] = render(scene, out)
    seconds["total"] = time.monotonic() - t_all
    return {"model_dir": str(model_dir), "bvh": str(bvh), "picture": str(out.absolute()),
            "clip": {"path": str(clip), "frames": n, "fps": truth.fps, "source_fps": info["source_fps"],
                     "lead_in_skipped": info["skip"], "source_frames_kept": info["keep"]},
            "truth": str(truth_dir), "columns": list(COLUMNS), "units": "metres; stretch as surface.STRETCH",
            "shown_frames": shown, "frames": per_frame, "clip_overall": overall,
            "lbs_classic": {"k": rig.cv["k"], "rest_frame": [train_set.names[rig.rest_index],
                                                             int(train_set.frames[rig.rest_index])],
                            "cross_validation": rig.cv},
            "colour_scale_m": scale_m, "view": {"turn_deg": TURN_DEG, "elevation_deg": ELEVATION_DEG},
            "image_px": list(scene["image"]), "seconds": seconds}


def table(result: dict) -> str:
    head = f"{'frame':>6} " + " ".join(f"{c + ' mm / p99.9':>24}" for c in COLUMNS)
    out = ["per shown frame: RMSE (mm) / stretch p99.9", head, "-" * len(head)]
    for r in result["frames"]:
        out.append(f"{r['frame']:>6} " + " ".join(
            f"{1000 * r[c]['rmse']:>15.1f} / {r[c]['stretch_p99_9']:>5.2f}" for c in COLUMNS))
    o = result["clip_overall"]
    out.append(f"{'clip':>6} " + " ".join(f"{1000 * o[c]['rmse']:>15.1f} / {o[c]['stretch']['p99_9']:>5.2f}"
                                          for c in COLUMNS))
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model_dir", type=Path)
    ap.add_argument("bvh", type=Path)
    ap.add_argument("--frames", type=int, default=3, help="frames shown (default 3)")
    ap.add_argument("--pick", choices=("far", "even"), default="far",
                    help="which: the farthest from the training poses, apart (default), or evenly spaced")
    ap.add_argument("--clip-frames", type=int, default=90,
                    help="frames of the clip at 30 fps (default 90; synth's preset may keep fewer)")
    ap.add_argument("--at", help="the frames shown instead, comma-separated indices into the clip")
    ap.add_argument("--out", type=Path, help="the PNG (default <workdir>/<clip>.png)")
    ap.add_argument("--json", type=Path, help="write the figures (metres) to this file")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/bench_unseen_picture"))
    ap.add_argument("--map", default="auto", help="joint map preset passed to drive (default auto)")
    ap.add_argument("--scale-mm", type=float, help="error at the top of the colour scale (default: automatic)")
    ap.add_argument("--fresh", action="store_true", help="regenerate the ground truth and refit the rig")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.clip_frames < 2:
        ap.error("--frames must be at least 1 and --clip-frames at least 2")
    at = None
    if args.at:
        try:
            at = [int(v) for v in args.at.split(",") if v.strip()]
        except ValueError:
            ap.error("--at takes comma-separated frame numbers")
    if not args.bvh.is_file():
        print(f"skipping {args.bvh}: not found")
        return 1
    try:
        result = make_picture(args.model_dir, args.bvh, frames=args.frames, clip_frames=args.clip_frames, at=at,
                              pick=args.pick, out=args.out, workdir=args.workdir, joint_map=args.map, scale_mm=args.scale_mm,
                              fresh=args.fresh)
    except Deep4DError as e:
        print(f"no picture: {e}")
        return 1
    print()
    print(table(result))
    s = result["seconds"]
    print(f"\nseconds: ground truth {s['ground_truth']:.0f}, classic rig {s['lbs_classic_fit']:.0f}, drive "
          f"{s['drive']:.0f}, render {s['render']:.0f}, total {s['total']:.0f} (load average "
          f"{os.getloadavg()[0]:.2f})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1, default=float))
        print(f"wrote {args.json}")
    print(f"picture: {result['picture']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
