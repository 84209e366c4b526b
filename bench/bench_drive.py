"""Novel-motion mesh RMSE through the mocap retarget, against an LBS rig driven by the same motion (issue 11).

    .venv/bin/python bench/bench_drive.py MODEL_DIR BVH [BVH ...] [--frames N] [--workdir DIR]
        [--map PRESET] [--json OUT.json] [--keep-capture]

The model must have been trained on a synthetic capture (``synth``: capture.json ``source.generator``), so the
same character performing any BVH can be generated as ground truth.  For each BVH file (absent ones are
skipped with a message):

1. **Clip**: the file's frames after the lead-in :func:`deep4d_addon.rig.timing.lead_in` drops (the cgspeed
   T-pose frame), as many as make ``--frames`` frames at the capture's 30 fps, written as a new BVH by
   copying the header and those motion lines verbatim (``<workdir>/clips/<stem>.bvh``).  The same clipped
   file drives both sides, so neither drops or crops frames the other keeps.
2. **Ground truth**: ``synth.generate(<workdir>/truth, preset, seed, bvh_files=clips)`` with the preset and
   seed of the model's training capture: the same body (mesh, skeleton, texture seed) performing the clip.
   Reused when a previous run made it from byte-identical clips (``bench_drive.json`` stamp in it).
3. **Drive**: :func:`deep4d_addon.mocap.drive.drive` (what the CLI ``drive`` and the Blender operator use) on the
   clipped file: retarget onto the capture's recovered skeleton, resample to the capture's fps, encode.
   Decoded with ``ShapeDecoder.decode`` and placed with ``to_world`` as ``drive --meshes`` does.
4. **LBS**: ``--baseline classic`` (the default): eval's ``lbs_classic``, the rig a practitioner would build
   (:func:`deep4d_addon.rig.classic_lbs.choose_classic_lbs`: convex weights over each vertex's nearest joints,
   k and smoothing by leave-one-motion-out cross-validation); ``--baseline free``: eval's ``lbs``, the
   unconstrained fit of :func:`deep4d_addon.rig.lbs.fit_lbs`, which extrapolates on unseen motion.  Either is
   fitted on the model's training frames (``trainingset.training_set``, as eval fits it) and driven by the joints
   and rotations the drive returned; the reference column (5.) reads the same baseline of eval.
5. **Reference**: ``evaluate.evaluate(MODEL, truth)``: the model and eval's fitted LBS fed the ground-truth
   joints of the synthetic capture (eval's ``novel`` figures), so the retarget's own share is visible.

Frame alignment.  Synth and drive both retarget the clipped file and resample it with
``rig.timing.resample`` from its first frame at 30 fps (the capture's rate), so drive frame k and truth
frame k are the same instant; synth then crops to the preset's ``bvh_frames`` (200 for demo), and the
comparison covers the frames both have.  Synth also stages the take (``synth._place_on_stage``: one
translation for the whole take, soles on the floor, path centred), which drive does not: the same function is
applied here to the drive's own motion (never to the truth), over the frames compared.  The pose features are
in the root frame, so the codes do not change; the roots and the LBS joints move by that translation.
``root_mm`` and ``joints_mm`` (RMS over frames and joints of the retargeted joints against the truth's) then
show what the retarget itself leaves: the two retargets differ only in the target skeleton (synth: the rig;
drive: the one recovered from the training capture's joints and rotations).

Printed: per motion the mesh RMSE (mm) of the model and of LBS through the drive, their ratio, the same pair
fed the truth's joints (eval), the retarget's joint error, the mean distance from the training poses, the
90th percentile of the model's per-frame RMSE and the share of frames where it is at or below LBS's; then
per body part (the capture's ``source.parts``) model and LBS through the drive.  Metres in ``--json``.  Timings
are not reported (the figures do not depend on load), but the load average is printed.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from _common import load_average
from deep4d_addon.core.errors import Deep4DError

SYNTH_FPS = 30.0
STAMP = "bench_drive.json"


# -- clipping --------------------------------------------------------------------------------------------------

def split_bvh(text: str) -> tuple[list[str], str, list[str]]:
    """(header lines up to and including ``MOTION``, the ``Frame Time:`` line, one line per frame) of a BVH's
    text."""
    lines = text.splitlines()
    try:
        m = next(i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION")
    except StopIteration:
        raise Deep4DError("no MOTION section") from None
    rest = [ln for ln in lines[m + 1:] if ln.strip()]
    if len(rest) < 2 or not rest[0].strip().lower().startswith("frames:") \
            or not rest[1].strip().lower().startswith("frame time:"):
        raise Deep4DError("the MOTION section does not start with 'Frames:' and 'Frame Time:'")
    frames = int(rest[0].split(":", 1)[1])
    float(rest[1].split(":", 1)[1])
    data = rest[2:]
    if len(data) != frames:
        raise Deep4DError(f"'Frames: {frames}' but {len(data)} lines of motion")
    return lines[:m + 1], rest[1].strip(), data


def source_frames(frames: int, src_fps: float, fps: float = SYNTH_FPS) -> int:
    """The fewest source frames that resample (``rig.timing.resample``) to ``frames`` frames at ``fps`` (exactly
    ``frames`` where the source is at ``fps`` or faster)."""
    return int(math.ceil((frames - 1) * src_fps / fps - 1e-9)) + 1


def clip_bvh_text(text: str, skip: int, keep: int) -> str:
    """The BVH with its motion lines ``[skip, skip + keep)`` only; header and lines copied verbatim."""
    header, frame_time, data = split_bvh(text)
    part = data[skip:skip + keep]
    if len(part) < 2:
        raise Deep4DError(f"{len(data)} frames: nothing left after skipping {skip}")
    return "\n".join(header + [f"Frames: {len(part)}", frame_time] + part) + "\n"


def clip_bvh(path: Path, out: Path, frames: int) -> dict:
    """Write the clip of ``path`` (module docstring, step 1) to ``out``; {"skip", "keep", "source_fps"}."""
    from deep4d_addon.io.bvh import load_bvh
    from deep4d_addon.rig.timing import lead_in
    _, motion, _ = load_bvh(path)
    skip = lead_in(motion)
    keep = source_frames(frames, motion.fps)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(clip_bvh_text(path.read_text(errors="replace"), skip, keep))
    _, clipped, _ = load_bvh(out)
    again = lead_in(clipped)
    if again:
        raise Deep4DError(f"{out.name}: synth would drop {again} more lead-in frame(s) of the clip; frames would "
                          "not align")
    return {"skip": skip, "keep": clipped.num_frames, "source_fps": motion.fps}


# -- ground truth ------------------------------------------------------------------------------------------

def _digest(paths) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).name.encode() + b"\0" + Path(p).read_bytes())
    return h.hexdigest()


def ground_truth(clips: list[Path], out: Path, preset: str, seed: int, fresh: bool = False) -> Path:
    """The synthetic character performing the clips (reused when made from the same clips)."""
    from deep4d_addon import synth
    stamp = out / STAMP
    want = {"preset": preset, "seed": seed, "clips": _digest(clips)}
    if not fresh and stamp.is_file():
        try:
            if json.loads(stamp.read_text()) == want:
                print(f"reusing ground truth {out}")
                return out
        except ValueError:
            pass
    t0 = time.monotonic()
    synth.generate(out, preset=preset, seed=seed, bvh_files=clips, overwrite=True)
    stamp.write_text(json.dumps(want))
    print(f"ground truth: synth {preset} seed {seed}, {len(clips)} motion(s) in {time.monotonic() - t0:.0f} s")
    return out


# -- driving ------------------------------------------------------------------------------------------------

def stage_offset(skeleton, joints: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """The translation ``synth._place_on_stage`` gives the drive's motion (world joints and rotations of
    ``skeleton``, root joint 0 at the root position), (3,)."""
    from deep4d_addon.rig import quat
    from deep4d_addon.rig.skeleton import Motion
    from deep4d_addon.synth import _place_on_stage
    local = rotations.copy()
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            local[:, j] = quat.multiply(quat.conjugate(rotations[:, p]), rotations[:, j])
    root = joints[:, 0]
    placed = _place_on_stage(skeleton, Motion(root.copy(), local, SYNTH_FPS))
    return placed.root_positions[0] - root[0]


def drive_on_stage(model, clip: Path, truth_frames: int, joint_map: str = "auto", skeleton=None,
                   decoder=None) -> dict:
    """Steps 3 and the frame alignment of the module docstring for one clip: :func:`deep4d_addon.mocap.drive.drive`
    on it, cut to the frames the truth has too, moved by :func:`stage_offset` and decoded into the world.
    {"drive": drive's result, "frames": n, "shift" (3,), "joints" (n, J, 3) and "rotations" (n, J, 4) (what
    a rig is driven by), "root" (n, 3), "vertices" (n, V, 3) world}.  ``skeleton`` and ``decoder`` (the
    model's :func:`~deep4d_addon.mocap.drive.capture_skeleton` and :class:`~deep4d_addon.model.decoding.ShapeDecoder`)
    are made when not given."""
    from deep4d_addon.model.decoding import ShapeDecoder, to_world
    from deep4d_addon.mocap.drive import capture_skeleton, drive
    skeleton = capture_skeleton(model) if skeleton is None else skeleton
    decoder = ShapeDecoder(model) if decoder is None else decoder
    d = drive(model, clip, joint_map=joint_map)
    n = min(d["frames"], int(truth_frames))
    joints, rots = d["joints"][:n], d["rotations"][:n]
    shift = stage_offset(skeleton, joints, rots)
    root = (d["root_position"][:n] + shift).astype(np.float32)
    pred = to_world(decoder.decode(d["codes"][:n]), root, d["root_rotation"][:n])
    return {"drive": d, "frames": n, "shift": shift, "joints": joints + shift, "rotations": rots, "root": root,
            "vertices": pred}


def synthetic_source(model) -> dict | str:
    """The ``source`` of the model's training capture (capture.json) when ``synth`` made it (so the same
    character performing any BVH can be generated as ground truth); else the reason, a sentence."""
    from deep4d_addon.io.capture import Capture
    cap_path = model.manifest["capture"].get("path")
    try:
        src = Capture.open(cap_path).meta.get("source", {})
    except (Deep4DError, OSError, TypeError) as e:
        return f"the model's training capture {cap_path} cannot be read ({e}): no ground truth can be made"
    if src.get("generator") != "deep4d-synth":
        return f"{cap_path} is not a synthetic capture: no ground truth of a novel motion exists for it"
    return src


def _rms_mm(a, b) -> float:
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return float(1000 * np.sqrt(np.mean(np.sum(d * d, axis=-1))))


BASELINES = {"classic": "lbs_classic", "free": "lbs"}      # --baseline -> eval's baseline of the same fit


def fit_baseline(kind: str, train_set, faces):
    """The LBS rig of ``--baseline kind`` fitted on eval's training set, as eval fits it."""
    if kind == "free":
        from deep4d_addon.rig import lbs
        return lbs.fit_lbs(train_set.rotations, train_set.joints, train_set.world_vertices())
    from deep4d_addon.rig import classic_lbs
    return classic_lbs.choose_classic_lbs(train_set.rotations, train_set.joints, train_set.world_vertices(),
                                          train_set.names, faces=faces)


def measure(model_dir: Path, truth_dir: Path, clips: dict, joint_map: str = "auto", baseline: str = "classic"
            ) -> dict:
    """Every figure of the module docstring for the clips {sequence name in truth: clipped BVH path}."""
    from deep4d_addon.evaluation import evaluate, matching, sequences, trainingset
    from deep4d_addon.io.capture import Capture
    from deep4d_addon.model.decoding import ShapeDecoder
    from deep4d_addon.mocap.drive import capture_skeleton
    from deep4d_addon.model.modelfile import ModelFolder
    model = ModelFolder.open(model_dir)
    truth = Capture.open(truth_dir)
    match = matching.capture_match(model, truth)
    parts, part_info, problem = matching.capture_parts(truth)
    if problem:
        print(f"no per-part figures: {problem}")
    t0 = time.monotonic()
    train_set = trainingset.training_set(model, truth, match, {}, model.pose_input)
    if isinstance(train_set, str):
        raise Deep4DError(f"LBS cannot be fitted: {train_set}")
    fitted = fit_baseline(baseline, train_set, truth.faces)
    print(f"{BASELINES[baseline]} fitted on {len(train_set.X)} training frames in {time.monotonic() - t0:.1f} s")
    t0 = time.monotonic()
    ref = evaluate.evaluate(model_dir, truth_dir, hausdorff=False, textures=False)
    print(f"eval (truth's joints) in {time.monotonic() - t0:.1f} s")
    skeleton = capture_skeleton(model)
    decoder = ShapeDecoder(model)
    ours = sequences.Collector(False, parts)
    base = sequences.Collector(False, parts)
    rows = {}
    for name, clip in clips.items():
        gt_joints = np.asarray(truth.joints(name), dtype=np.float64)
        staged = drive_on_stage(model, clip, len(gt_joints), joint_map, skeleton, decoder)
        d, n, shift = staged["drive"], staged["frames"], staged["shift"]
        joints, rots, pred = staged["joints"], staged["rotations"], staged["vertices"]
        verts = np.asarray(truth.vertices(name)[:n])
        ours.add(name, "drive", pred, verts)
        base.add(name, "drive", np.asarray(fitted.predict(rots, joints), dtype=np.float32), verts)
        gt_rot = np.asarray(truth.rotations(name), dtype=np.float64)[:n]
        dots = np.abs(np.sum(gt_rot * rots, axis=-1)).clip(0, 1)
        rows[name] = {"bvh": Path(clip).name, "frames": n, "drive_frames": d["frames"],
                      "truth_frames": len(gt_joints), "stage_shift_m": [float(v) for v in shift],
                      "root_mm": _rms_mm(joints[:, 0], gt_joints[:n, 0]),
                      "joints_mm": _rms_mm(joints, gt_joints[:n]),
                      "rotation_deg": float(np.degrees(2 * np.arccos(dots)).mean()),
                      "distance_mm": None if d["distance"] is None else float(1000 * np.mean(d["distance"][:n]))}
    seqs, overall = ours.report()
    bseqs, boverall = base.report()
    pm, pb = ours.part_report(part_info), base.part_report(part_info)
    ref_lbs = ref.get("baselines", {}).get(BASELINES[baseline], {})
    for name, row in rows.items():
        row["model"] = seqs[name]["drive"]["mesh_rmse"]
        row["lbs"] = bseqs[name]["drive"]["mesh_rmse"]
        row["model_frame_rmse"] = seqs[name]["drive"]["frame_rmse"]
        row["lbs_frame_rmse"] = bseqs[name]["drive"]["frame_rmse"]
        fm = np.sqrt(ours.per[(name, "drive")].frame_ms)
        fb = np.sqrt(base.per[(name, "drive")].frame_ms)
        row["frames_at_or_below_lbs"] = float(np.mean(fm <= fb))
        row["ratio"] = row["model"] / row["lbs"]
        row["eval_model"] = ref["sequences"][name]["novel"]["mesh_rmse"]
        row["eval_lbs"] = ref_lbs.get("sequences", {}).get(name, {}).get("novel", {}).get("mesh_rmse")
        row["eval_frames"] = ref["sequences"][name]["novel"]["frames"]
        row["parts"] = {p: {"model": pm[p]["sequences"][name]["drive"]["mesh_rmse"],
                            "lbs": pb[p]["sequences"][name]["drive"]["mesh_rmse"],
                            "cloth": bool(part_info[p].get("cloth"))} for p in pm}
    return {"model_dir": str(model_dir), "truth": str(truth_dir), "joint_map": joint_map,
            "baseline": BASELINES[baseline], "motions": rows,
            "overall": {"model": overall["drive"]["mesh_rmse"], "lbs": boverall["drive"]["mesh_rmse"],
                        "frames": overall["drive"]["frames"],
                        "eval_model": ref["overall"]["novel"]["mesh_rmse"],
                        "eval_lbs": ref_lbs.get("novel", {}).get("mesh_rmse")},
            "parts": {p: {"model": pm[p]["drive"]["mesh_rmse"], "lbs": pb[p]["drive"]["mesh_rmse"],
                          "cloth": bool(part_info[p].get("cloth"))} for p in pm}}


# -- the table -----------------------------------------------------------------------------------------------

def _mm(v) -> str:
    return "-" if v is None else f"{1000 * v:.1f}"


def _ratio(a, b) -> str:
    return "-" if a is None or not b else f"{a / b:.2f}x"


def _p90(spread) -> str:
    return "-" if not spread or spread.get("p90") is None else _mm(spread["p90"])


def _share(v) -> str:
    return "-" if v is None else f"{100 * v:.0f}%"


def table(result: dict) -> str:
    head = (f"{'motion':<22} {'frames':>6} {'drive model':>11} {'drive LBS':>9} {'ratio':>6} | "
            f"{'truth model':>11} {'truth LBS':>9} {'ratio':>6} | {'joints':>6} {'root':>6} {'rot':>5} "
            f"{'dist':>6} {'p90':>6} {'<=LBS':>6}")
    out = ["mesh RMSE (mm): through the retarget (drive) and fed the truth's joints (eval novel); retarget error "
           "of the joints and root (mm), rotations (deg), mean distance from the training poses (mm); per-frame RMSE of "
           "the model through the drive: 90th percentile (mm) and the share of frames at or below LBS's; LBS is eval's "
           f"{result.get('baseline', 'lbs')}", head,
           "-" * len(head)]
    for name, r in result["motions"].items():
        dist = "-" if r["distance_mm"] is None else f"{r['distance_mm']:.0f}"
        out.append(f"{name[:22]:<22} {r['frames']:>6} {_mm(r['model']):>11} {_mm(r['lbs']):>9} "
                   f"{_ratio(r['model'], r['lbs']):>6} | {_mm(r['eval_model']):>11} {_mm(r['eval_lbs']):>9} "
                   f"{_ratio(r['eval_model'], r['eval_lbs']):>6} | {r['joints_mm']:>6.1f} {r['root_mm']:>6.1f} "
                   f"{r['rotation_deg']:>5.1f} {dist:>6} {_p90(r.get('model_frame_rmse')):>6} "
                   f"{_share(r.get('frames_at_or_below_lbs')):>6}")
    o = result["overall"]
    out.append(f"{'all':<22} {o['frames']:>6} {_mm(o['model']):>11} {_mm(o['lbs']):>9} "
               f"{_ratio(o['model'], o['lbs']):>6} | {_mm(o['eval_model']):>11} {_mm(o['eval_lbs']):>9} "
               f"{_ratio(o['eval_model'], o['eval_lbs']):>6} |")
    if result["parts"]:
        names = list(result["motions"])
        out += ["", "per body part through the retarget, model / LBS mm (ratio); * cloth"]
        out.append(f"{'part':<12} " + " ".join(f"{n[:20]:>20}" for n in names) + f" {'all':>20}")
        for p, all_ in result["parts"].items():
            cells = [result["motions"][n]["parts"][p] for n in names] + [all_]
            out.append(f"{p + ('*' if all_['cloth'] else ''):<12} " + " ".join(
                f"{_mm(c['model']) + ' / ' + _mm(c['lbs']) + ' (' + _ratio(c['model'], c['lbs']) + ')':>20}"
                for c in cells))
    return "\n".join(out)


# -- main ---------------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model_dir", type=Path)
    ap.add_argument("bvh", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=200,
                    help="frames of each motion at 30 fps (default 200; synth's demo preset keeps at most 200)")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/bench_drive"))
    ap.add_argument("--map", default="auto", help="joint map preset passed to drive (default auto)")
    ap.add_argument("--baseline", choices=sorted(BASELINES), default="classic",
                    help="the LBS beside the model: classic (eval's lbs_classic, the default) or free (eval's "
                         "unconstrained lbs)")
    ap.add_argument("--json", type=Path, help="write every figure (metres) to this file")
    ap.add_argument("--fresh", action="store_true", help="regenerate the ground truth even if it is there")
    args = ap.parse_args(argv)
    if args.frames < 2:
        ap.error("--frames must be at least 2")
    print(f"{load_average()} at the start")
    present = []
    for path in args.bvh:
        if path.is_file():
            present.append(path)
        else:
            print(f"skipping {path}: not found")
    if not present:
        print("no BVH file found: nothing to measure")
        return 1
    from deep4d_addon.model.modelfile import ModelFolder
    from deep4d_addon.synth import _sequence_name
    model = ModelFolder.open(args.model_dir)
    src = synthetic_source(model)
    if isinstance(src, str):
        print(src)
        return 1
    clips, taken = {}, set()
    for path in present:
        out = args.workdir / "clips" / f"{path.stem}.bvh"
        info = clip_bvh(path, out, args.frames)
        name = _sequence_name(out.stem, taken)
        clips[name] = out
        print(f"{path.name}: {info['source_fps']:g} fps, lead-in {info['skip']} frame(s) dropped, "
              f"{info['keep']} source frames kept -> {name}")
    truth = ground_truth(list(clips.values()), args.workdir / "truth", src["preset"], int(src["seed"]),
                         fresh=args.fresh)
    result = measure(args.model_dir, truth, clips, args.map, args.baseline)
    print()
    print(table(result))
    result["load_average_end"] = list(os.getloadavg())
    print(f"\n{load_average()} at the end")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
