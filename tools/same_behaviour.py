"""Same behaviour before and after a change: the same training gives the same model folder, the same eval JSON
and pixel-identical renders (issue 24, "Done when").

    .venv/bin/python tools/same_behaviour.py BEFORE_REV [AFTER_REV] [--keep]

BEFORE_REV (and AFTER_REV when given) is checked out into a throwaway ``git worktree add --detach`` folder; AFTER
defaults to the working tree this script runs from, uncommitted changes included.  Both sides run with this
Python (``sys.executable``) and only through the public contract, so that a side with another module layout
runs the same way: the CLI (``python -m deep4d_addon``, run from the side's tree) and the add-on's Blender
operators (the add-on enabled from the side's tree through a link named ``deep4d``).  Nothing here imports an
engine module.

1. One synthetic capture, made once by the AFTER side (``synth --preset tiny --seed 0``).
2. Each side in turn, in the same folder (so every path either side writes is the same path; model.json
   records the capture's path and eval JSON the model's and the capture's): a fresh copy of that capture,
   ``train --preset tiny --seed 0 --threads 1`` (both parts: the capture has textures), ``eval --json``, then
   a fresh Blender (bpy module) that imports the capture, loads the model, plays a sequence and renders three
   frames (two with Workbench showing the decoded texture, one with 4-sample Cycles at a fixed seed).  One
   thread everywhere (OMP/MKL/OpenBLAS, ``--threads 1``), PYTHONHASHSEED=0, and a fresh DEEP4D_CACHE_DIR.
3. The comparison, one line per check ("same" or "DIFFERENT" with the first differing file, key or pixel):
   - every file of the two model folders byte for byte (a differing .npz also names its differing arrays),
     except ``model.json``, compared as JSON with these keys masked: ``created`` (the training's UTC
     timestamp) and every ``seconds`` (wall-clock durations: ``training.seconds``,
     ``appearance.training.seconds``);
   - the eval JSON with every ``seconds`` masked (the evaluation's wall-clock time).  Paths are not masked:
     both sides ran at the same paths, so they must be equal;
   - each rendered frame, pixel for pixel (8-bit RGBA);
   - per side, that the capture was not modified by train, eval or the add-on.

Exit status 0 when everything is the same, 1 on any difference, 2 when a side could not be run.  About 2-3
minutes on a loaded 2-core machine.  ``--keep`` keeps the work folder (trees removed) to look at.
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MASK = "<masked>"
# Keys masked wherever they appear, and why (see the module docstring).
MODEL_JSON_MASKED = ("created", "seconds")
EVAL_JSON_MASKED = ("seconds",)
SYNTH = ["synth", "--preset", "tiny", "--seed", "0"]
TRAIN = ["train", "--preset", "tiny", "--seed", "0", "--threads", "1"]
EVAL = ["eval", "--json"]
SIDE_TIMEOUT = 900


class RunFailed(Exception):
    pass


def _env(cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONSTARTUP")}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", NUMEXPR_NUM_THREADS="1",
               OMP_WAIT_POLICY="PASSIVE", PYTHONHASHSEED="0", DEEP4D_CACHE_DIR=str(cache),
               PYTHONDONTWRITEBYTECODE="1")
    return env


def _run(argv, *, cwd: Path, env: dict, log: Path, what: str) -> str:
    r = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=SIDE_TIMEOUT)
    log.write_text(f"$ {' '.join(map(str, argv))}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}", encoding="utf-8")
    if r.returncode != 0 or "Traceback" in r.stderr:
        tail = (r.stderr.strip() or r.stdout.strip()).splitlines()[-1:] or ["(no output)"]
        raise RunFailed(f"{what}: exit {r.returncode}: {tail[0]} (log: {log})")
    return r.stdout


def _cli(tree: Path, args, **kw) -> str:
    return _run([sys.executable, "-m", "deep4d_addon", *map(str, args)], cwd=tree, **kw)


def _git(*args, cwd: Path = ROOT) -> str:
    r = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        msg = (r.stderr.strip() or r.stdout.strip() or f"exit {r.returncode}").splitlines()[-1]
        raise RunFailed(f"git {' '.join(args)}: {msg}")
    return r.stdout.strip()


def digest(root: Path) -> dict:
    """Relative path -> sha256 of every file under ``root`` (links named by their target)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink():
            out[rel] = "link -> " + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


# The Blender side, run in a fresh Python with the bpy module.  The camera is placed from the captured mesh at
# frame 1 (before the model is loaded), so it does not depend on what either side's model decodes.
RENDER_SCRIPT = r'''
import json, math, sys
from pathlib import Path
ADDON_DIR, TREE, CAP, MODEL, OUT = sys.argv[1:6]
sys.path.insert(0, ADDON_DIR)
import bpy, addon_utils
import numpy as np
from mathutils import Vector

bpy.ops.wm.read_factory_settings(use_empty=True)
addon_utils.enable("deep4d", default_set=True, handle_error=None)
mod = sys.modules.get("deep4d")
where = str(Path(mod.__file__).resolve()) if mod is not None else "(not enabled)"
assert where.startswith(str(Path(TREE).resolve()) + "/"), f"the add-on came from {where}, not {TREE}"
assert bpy.ops.deep4d.import_capture(directory=CAP) == {'FINISHED'}
obj = bpy.context.active_object
scene = bpy.context.scene
scene.frame_set(1)
box = np.array([tuple(obj.matrix_world @ Vector(c)) for c in obj.bound_box])
lo, hi = box.min(0), box.max(0)
mid = (lo + hi) / 2
assert bpy.ops.deep4d.load_model(directory=MODEL) == {'FINISHED'}
sequences = [q.name for q in obj.deep4d.sequences]

cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
scene.collection.objects.link(cam)
scene.camera = cam
cam.data.type = 'ORTHO'
cam.data.ortho_scale = float((hi - lo).max()) * 1.25
cam.data.clip_end = 100.0
cam.location = (float(mid[0]), float(lo[1]) - 5.0, float(mid[2]))     # in front, looking along +Y (Z up)
cam.rotation_euler = (math.pi / 2, 0.0, 0.0)
world = bpy.data.worlds.new("W")
scene.world = world
world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0
scene.view_settings.view_transform = 'Standard'
scene.render.resolution_x = scene.render.resolution_y = 96
scene.render.resolution_percentage = 100
scene.render.film_transparent = True
scene.render.image_settings.file_format = 'PNG'
scene.render.image_settings.color_mode = 'RGBA'
scene.render.image_settings.color_depth = '8'
scene.display.shading.light = 'STUDIO'
scene.display.shading.color_type = 'TEXTURE'
scene.display.render_aa = '8'
scene.cycles.device = 'CPU'
scene.cycles.samples = 4
scene.cycles.seed = 0
scene.cycles.use_adaptive_sampling = False
scene.cycles.use_denoising = False
shots = [("workbench", sequences[0], 1), ("workbench", sequences[0], 20), ("cycles", sequences[-1], 10)]
done = []
for engine, seq, frame in shots:
    assert bpy.ops.deep4d.play_sequence(sequence=seq, frame_start=1) == {'FINISHED'}
    scene.render.engine = 'BLENDER_WORKBENCH' if engine == "workbench" else 'CYCLES'
    scene.frame_set(frame)
    assert obj.deep4d.status == "", obj.deep4d.status
    name = f"{engine}_{seq}_{frame:04d}"
    scene.render.filepath = str(Path(OUT) / f"{name}.png")
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(scene.render.filepath)
    img.colorspace_settings.name = 'Non-Color'
    w, h = img.size
    px = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(px)
    rgba = np.round(px.reshape(h, w, 4)[::-1] * 255).astype(np.uint8)      # rows top-down
    np.save(Path(OUT) / f"{name}.npy", rgba)
    done.append(name)
(Path(OUT) / "renders.json").write_text(json.dumps(done))
print("RENDERED", done)
'''


def run_side(label: str, tree: Path, pristine: Path, work: Path) -> tuple[Path, float]:
    """Train, evaluate and render on ``tree`` in ``work/run`` (the same folder for every side), then move the
    results to ``work/label``.  Returns that folder and the seconds it took."""
    t0 = time.monotonic()
    run = work / "run"
    if run.exists():
        shutil.rmtree(run)
    run.mkdir()
    cap, model, renders, cache = run / "capture", run / "model", run / "renders", run / "cache"
    shutil.copytree(pristine, cap, symlinks=True)
    renders.mkdir()
    cache.mkdir()
    env = _env(cache)
    where = _run([sys.executable, "-c", "import deep4d_addon; print(deep4d_addon.__file__)"], cwd=tree, env=env,
                 log=run / "where.log", what=f"{label}: import deep4d_addon").strip()
    if not Path(where).resolve().is_relative_to(tree.resolve()):
        raise RunFailed(f"{label}: python -m deep4d_addon runs {where}, not the code in {tree}")
    _cli(tree, [*TRAIN[:1], cap, model, *TRAIN[1:]], env=env, log=run / "train.log", what=f"{label}: train")
    out = _cli(tree, [*EVAL[:1], model, cap, *EVAL[1:]], env=env, log=run / "eval.log", what=f"{label}: eval")
    (run / "eval.json").write_text(out, encoding="utf-8")
    link_dir = run / "addon"
    link_dir.mkdir()
    os.symlink(tree, link_dir / "deep4d", target_is_directory=True)
    script = run / "render.py"
    script.write_text(RENDER_SCRIPT, encoding="utf-8")
    _run([sys.executable, script, link_dir, tree, cap, model, renders], cwd=run, env=env,
         log=run / "render.log", what=f"{label}: render")
    (run / "capture_digest.json").write_text(json.dumps(digest(cap), indent=1), encoding="utf-8")
    dest = work / label
    run.rename(dest)
    return dest, time.monotonic() - t0


# --- comparisons: each returns (same?, detail) ---

def masked(value, keys):
    if isinstance(value, dict):
        return {k: (MASK if k in keys else masked(v, keys)) for k, v in value.items()}
    if isinstance(value, list):
        return [masked(v, keys) for v in value]
    return value


def first_json_difference(a, b, where=""):
    """(path, a's value, b's value) of the first difference in document order, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if k not in a or k not in b:
                return f"{where}/{k}", a.get(k, "(absent)"), b.get(k, "(absent)")
            d = first_json_difference(a[k], b[k], f"{where}/{k}")
            if d:
                return d
        if list(a) != list(b):
            return f"{where} (key order)", list(a), list(b)
        return None
    if isinstance(a, list) and isinstance(b, list):
        for i, (u, v) in enumerate(zip(a, b)):
            d = first_json_difference(u, v, f"{where}[{i}]")
            if d:
                return d
        if len(a) != len(b):
            return f"{where} (length)", len(a), len(b)
        return None
    if type(a) is not type(b) or a != b:
        return where or "/", a, b
    return None


def count_json_leaves_differing(a, b) -> int:
    if isinstance(a, dict) and isinstance(b, dict):
        return sum(count_json_leaves_differing(a.get(k), b.get(k)) for k in set(a) | set(b))
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return sum(count_json_leaves_differing(u, v) for u, v in zip(a, b))
    return int(type(a) is not type(b) or a != b)


def _short(v) -> str:
    s = json.dumps(v) if not isinstance(v, str) else repr(v)
    return s if len(s) <= 80 else s[:77] + "..."


def compare_json(a, b, keys) -> tuple[bool, str]:
    a, b = masked(a, keys), masked(b, keys)
    d = first_json_difference(a, b)
    if d is None:
        return True, ""
    n = count_json_leaves_differing(a, b)
    return False, f"first at {d[0]}: {_short(d[1])} != {_short(d[2])} ({n} value(s) differ)"


def _npz_detail(a: bytes, b: bytes) -> str:
    import numpy as np
    try:
        za, zb = np.load(io.BytesIO(a), allow_pickle=False), np.load(io.BytesIO(b), allow_pickle=False)
        names = sorted(set(za.files) | set(zb.files))
        bad = []
        for n in names:
            if n not in za.files or n not in zb.files:
                bad.append(f"{n} only on one side")
                continue
            x, y = za[n], zb[n]
            if x.shape != y.shape or x.dtype != y.dtype:
                bad.append(f"{n} {x.dtype}{list(x.shape)} vs {y.dtype}{list(y.shape)}")
            elif not np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
                diff = np.abs(x.astype(np.float64) - y.astype(np.float64)) if x.dtype.kind in "fiub" else None
                bad.append(f"{n} (max |diff| {diff.max():.3g})" if diff is not None else n)
        return "; arrays differing: " + (", ".join(bad) if bad else "none (only the zip container)")
    except (ValueError, OSError, zipfile.BadZipFile) as e:
        return f"; not readable as npz: {e}"


def compare_model_folders(a: Path, b: Path) -> list[tuple[str, bool, str]]:
    fa = {p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file()}
    fb = {p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file()}
    rows = []
    if fa != fb:
        rows.append(("model folder: file names", False,
                     f"only before: {sorted(fa - fb) or '-'}; only after: {sorted(fb - fa) or '-'}"))
    else:
        rows.append(("model folder: file names", True, f"{len(fa)} files: {', '.join(sorted(fa))}"))
    for rel in sorted(fa & fb):
        x, y = (a / rel).read_bytes(), (b / rel).read_bytes()
        if rel == "model.json":
            ok, detail = compare_json(json.loads(x), json.loads(y), MODEL_JSON_MASKED)
            rows.append((f"model folder: {rel} (JSON; masked: {', '.join(MODEL_JSON_MASKED)})", ok, detail))
            continue
        if x == y:
            rows.append((f"model folder: {rel}", True, f"{len(x)} bytes"))
            continue
        off = next((i for i, (u, v) in enumerate(zip(x, y)) if u != v), min(len(x), len(y)))
        detail = f"first differing byte at offset {off} (sizes {len(x)} and {len(y)})"
        if rel.endswith(".npz"):
            detail += _npz_detail(x, y)
        rows.append((f"model folder: {rel}", False, detail))
    return rows


def compare_renders(a: Path, b: Path) -> list[tuple[str, bool, str]]:
    import numpy as np
    na, nb = json.loads((a / "renders.json").read_text()), json.loads((b / "renders.json").read_text())
    rows = []
    if na != nb:
        rows.append(("renders: frames", False, f"{na} vs {nb}"))
    for name in [n for n in na if n in nb]:
        x, y = np.load(a / f"{name}.npy", allow_pickle=False), np.load(b / f"{name}.npy", allow_pickle=False)
        if x.shape != y.shape:
            rows.append((f"render {name}", False, f"size {x.shape[1]}x{x.shape[0]} vs {y.shape[1]}x{y.shape[0]}"))
            continue
        bad = np.argwhere((x != y).any(axis=2))
        if len(bad) == 0:
            covered = int((x[..., 3] > 0).sum())
            rows.append((f"render {name}", True, f"{x.shape[1]}x{x.shape[0]} px, {covered} covered"))
        else:
            r, c = bad[0]
            rows.append((f"render {name}", False, f"{len(bad)} pixel(s) differ; first at x={c}, y={r} (from the "
                         f"top): RGBA {x[r, c].tolist()} vs {y[r, c].tolist()}; max |diff| "
                         f"{int(np.abs(x.astype(int) - y.astype(int)).max())}"))
    return rows


def compare(before: Path, after: Path, pristine_digest: dict) -> list[tuple[str, bool, str]]:
    rows = compare_model_folders(before / "model", after / "model")
    ea = json.loads((before / "eval.json").read_text())
    eb = json.loads((after / "eval.json").read_text())
    ok, detail = compare_json(ea, eb, EVAL_JSON_MASKED)
    rows.append((f"eval JSON (masked: {', '.join(EVAL_JSON_MASKED)})", ok, detail))
    rows += compare_renders(before / "renders", after / "renders")
    for label, side in (("before", before), ("after", after)):
        dig = json.loads((side / "capture_digest.json").read_text())
        changed = sorted(k for k in set(dig) | set(pristine_digest) if dig.get(k) != pristine_digest.get(k))
        rows.append((f"capture untouched by the {label} side", not changed,
                     f"changed: {', '.join(changed[:5])}" if changed else f"{len(dig)} files"))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="tools/same_behaviour.py",
        description="Train, evaluate and render the same tiny capture on two revisions through the CLI and the "
                    "Blender operators only, and say whether the model folders, eval JSON and renders are the "
                    "same (issue 24). Exit 0 same, 1 different, 2 could not run.",
        epilog="Example: tools/same_behaviour.py b5b141f   (b5b141f against this working tree); "
               "tools/same_behaviour.py b5b141f b5b141f   (a revision against itself: nondeterminism)")
    ap.add_argument("before", metavar="BEFORE_REV", help="the revision before the change")
    ap.add_argument("after", metavar="AFTER_REV", nargs="?", default=None,
                    help="the revision after (default: this checkout's working tree, uncommitted changes included)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (model folders, logs, renders)")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="same_behaviour_"))
    trees: list[Path] = []
    try:
        try:
            sides = []
            for label, rev in (("before", args.before), ("after", args.after)):
                if rev is None:
                    sides.append((label, ROOT, "working tree " + str(ROOT)))
                    continue
                commit = _git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
                tree = work / "trees" / label
                _git("worktree", "add", "--detach", "--quiet", str(tree), commit)
                trees.append(tree)
                sides.append((label, tree, f"{rev} = {commit[:10]}"))
            for label, _, what in sides:
                print(f"{label}: {what}", flush=True)
            pristine = work / "pristine" / "capture"
            pristine.parent.mkdir()
            _cli(sides[1][1], [SYNTH[0], pristine, *SYNTH[1:]], env=_env(work / "pristine" / "cache"),
                 log=work / "pristine" / "synth.log", what="after: synth")
            pristine_digest = digest(pristine)
            done = {}
            for label, tree, _ in sides:
                done[label], secs = run_side(label, tree, pristine, work)
                print(f"{label}: trained, evaluated and rendered in {secs:.0f} s", flush=True)
        except (RunFailed, subprocess.TimeoutExpired, OSError) as e:
            print(f"could not run: {e}", flush=True)
            return 2
        rows = compare(done["before"], done["after"], pristine_digest)
        width = max(len(r[0]) for r in rows)
        for name, ok, detail in rows:
            print(f"{'same     ' if ok else 'DIFFERENT'}  {name:<{width}}  {detail}".rstrip(), flush=True)
        bad = sum(not ok for _, ok, _ in rows)
        print(f"{'all same' if not bad else f'{bad} DIFFERENT'}: {len(rows)} checks in {time.monotonic() - t0:.0f} s"
              + (f"; work folder kept: {work}" if args.keep else ""))
        return 1 if bad else 0
    finally:
        for tree in trees:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)
        subprocess.run(["git", "worktree", "prune"], cwd=ROOT, capture_output=True)
        if args.keep:
            shutil.rmtree(work / "trees", ignore_errors=True)
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
