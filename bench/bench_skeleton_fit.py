"""Skeleton fit (issue 25) against ground truth: the synthetic demo's true joints, and classic LBS with the true
skeleton on the same held-out frames; or, for a real capture (no truth), its held-out RMSE and time.

    .venv/bin/python bench/bench_skeleton_fit.py [--capture DIR] [--workdir /tmp/bench_rig] [--seed 1]
    .venv/bin/python bench/bench_skeleton_fit.py --capture /tmp/crane_capture --no-truth [--template F.bvh]

Without ``--capture`` it makes ``synth --preset demo --seed SEED`` in the work folder (600 frames) once.  The fit
reads the meshes only (the capture's joints are the truth it is scored against).  Prints, as JSON: the rest
frame found, the template's joint error on it, the fitted joints' mean error over every frame (mm: mean over
joints, and the worst joint's), the limb bones' direction error (degrees, mean over frames and limb bones:
upper arm, forearm, thigh, shin), the held-out RMSE of the fitted rig beside classic LBS with the true
joints and rotations (weights by the same ``choose_classic_lbs`` on the same training frames), and seconds.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deep4d_addon.io import fitted_skeleton
from deep4d_addon.rig import classic_lbs, skeleton_fit, skeleton_template
from deep4d_addon.io.capture import Capture
from deep4d_addon.core.progress import ConsoleProgress

LIMBS = [(f"{s}{a}", f"{s}{b}") for s in ("Left", "Right")
         for a, b in (("Arm", "ForeArm"), ("ForeArm", "Hand"), ("UpLeg", "Leg"), ("Leg", "Foot"))]


def _angle(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", type=Path)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/bench_rig"))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-truth", action="store_true", help="a real capture: no joint figures")
    ap.add_argument("--template", type=Path, help="a BVH template (first frame aligned to the mesh)")
    ap.add_argument("--rest-frame", type=int, default=None)
    ap.add_argument("--dem-bones", metavar="PYTHON",
                    help="also time py-dem-bones (SSDR without a skeleton: as many bones as joints, 4 influences, "
                         "30 iterations) on the same frames, run by this interpreter (a throwaway venv with it)")
    args = ap.parse_args(argv)
    cap_dir = args.capture
    if cap_dir is None:
        from deep4d_addon import synth
        cap_dir = args.workdir / f"demo_seed{args.seed}"
        if not (cap_dir / "capture.json").is_file():
            synth.generate(cap_dir, "demo", seed=args.seed, progress=ConsoleProgress())
    cap = Capture.open(cap_dir)
    X = np.concatenate([np.asarray(cap.vertices(s), dtype=np.float64) for s in cap.sequence_names])
    seq = np.concatenate([np.full(s.frames, i) for i, s in enumerate(cap.sequences)])
    out = {"capture": str(cap_dir), "frames": int(len(X)), "vertices": int(X.shape[1])}
    t0 = time.monotonic()
    if args.template:
        r = args.rest_frame or 0
        tpl = fitted_skeleton.bvh_template(args.template, X[r], f"frame {r}")
    else:
        r = skeleton_template.detect_rest_frame(X) if args.rest_frame is None else args.rest_frame
        tpl = skeleton_template.place_humanoid(X[r])
    out["template_seconds"] = round(time.monotonic() - t0, 2)
    out["rest_frame"] = int(r)
    truth = None if args.no_truth else np.concatenate([np.asarray(cap.joints(s), dtype=np.float64)
                                                       for s in cap.sequence_names])
    if truth is not None:
        out["template_error_mm"] = round(float(np.linalg.norm(tpl.joints - truth[r], axis=1).mean()) * 1000, 1)
    t0 = time.monotonic()
    fit = skeleton_fit.fit_skeleton(X, tpl, r, seq, faces=cap.faces, progress=ConsoleProgress())
    out["fit_seconds"] = round(time.monotonic() - t0, 1)
    out["held_out_frames"] = fit.report["held_out_frames"]
    out["rig_held_out_rmse_mm"] = round(fit.report["held_out_rmse"] * 1000, 2)
    out["weights_k"] = int(fit.rig.k)
    if truth is not None:
        names = fit.names
        err = np.linalg.norm(fit.joints - truth, axis=-1).mean(axis=0)
        out["joints_mean_mm"] = round(float(err.mean()) * 1000, 1)
        out["worst_joint"] = {"name": names[int(np.argmax(err))], "mean_mm": round(float(err.max()) * 1000, 1)}
        out["joints_mm"] = {n: round(float(e) * 1000, 1) for n, e in zip(names, err)}
        idx = {n: i for i, n in enumerate(names)}
        ang = [_angle(fit.joints[:, idx[b]] - fit.joints[:, idx[a]], truth[:, idx[b]] - truth[:, idx[a]])
               for a, b in LIMBS]
        out["limb_bone_deg_mean"] = round(float(np.mean(ang)), 2)
        out["limb_bone_deg"] = {f"{a}->{b}": round(float(np.mean(x)), 2) for (a, b), x in zip(LIMBS, ang)}
        # Classic LBS with the true skeleton, weights fitted on the same training frames (the rest frame first).
        train = fit.train
        tr = np.concatenate([[r], np.flatnonzero(train & (np.arange(len(X)) != r))])
        ho = np.flatnonzero(~train)
        rot = np.concatenate([np.asarray(cap.rotations(s), dtype=np.float64) for s in cap.sequence_names])
        t0 = time.monotonic()
        true_rig = classic_lbs.choose_classic_lbs(rot[tr], truth[tr], X[tr], sequences=seq[tr], faces=cap.faces,
                                                  candidates=(1, 2, 3, 4, 6))
        d = true_rig.predict(rot[ho], truth[ho]) - X[ho]
        true_rmse = float(np.sqrt(np.mean(np.sum(d * d, axis=-1))))
        out["true_skeleton_lbs_held_out_rmse_mm"] = round(true_rmse * 1000, 2)
        out["rmse_ratio"] = round(fit.report["held_out_rmse"] / true_rmse, 3)
        out["true_lbs_seconds"] = round(time.monotonic() - t0, 1)
    if args.dem_bones:
        out["dem_bones"] = dem_bones(args.dem_bones, X, r, len(fit.names), cap.faces, args.workdir)
        pred = fit.rig.predict(fit.rotations, fit.joints)
        out["rig_all_frames_rmse_mm"] = round(float(np.sqrt(np.mean(np.sum((pred - X) ** 2, axis=-1)))) * 1000, 2)
    print(json.dumps(out, indent=1))
    return 0


_DEM_BONES = """
import json, sys, time
import numpy as np
import py_dem_bones
z = np.load(sys.argv[1])
X, r, bones, faces = z["X"], int(z["r"]), int(z["bones"]), z["faces"]
t0 = time.monotonic()
res = py_dem_bones.solve_skinning(X[r], X, bones, faces=faces, max_influences=4, iterations=30)
sec = time.monotonic() - t0
W, M = np.asarray(res.weights), np.asarray(res.transforms)        # (B, V), (F, B, 4, 4) column vectors
u = X[r]
rec = np.einsum("bv,fbij,vj->fvi", W, M[:, :, :3, :3], u) + np.einsum("bv,fbi->fvi", W, M[:, :, :3, 3])
out = {"seconds": round(sec, 1), "bones": int(W.shape[0]),
       "all_frames_rmse_mm": round(float(np.sqrt(np.mean(np.sum((rec - X) ** 2, axis=-1)))) * 1000, 2)}
print(json.dumps(out))
"""


def dem_bones(python: str, X, r, bones, faces, workdir: Path) -> dict:
    """py-dem-bones' time (and all-frames RMSE where its result reconstructs) on the same frames."""
    import subprocess
    workdir.mkdir(parents=True, exist_ok=True)
    data = workdir / "dem_bones_input.npz"
    np.savez(data, X=X, r=r, bones=bones, faces=faces)
    p = subprocess.run([python, "-c", _DEM_BONES, str(data)], capture_output=True, text=True)
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"exit {p.returncode}"}
    return json.loads(p.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    sys.exit(main())
