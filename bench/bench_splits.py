"""Test RMSE of Pose2Shape and of every eval baseline over repeated splits, with the spread (issue 12).

    .venv/bin/python bench/bench_splits.py --captures CAPTURE [CAPTURE ...] [--variants deep4d+,paper]
        [--splits random,block,sequence] [--seeds 5 | --folds K] [--preset demo] [--epochs N]
        [--novel CAPTURE2 ...] [--json OUT.json] [--workdir DIR] [--keep] [--train-args "..."]

For each capture, split kind, variant and split seed, the project's own CLI runs as a subprocess, the way a
user runs it::

    python -m deep4d_addon train CAPTURE OUT --parts shape --preset P --variant V --split KIND
                                 --split-seed S --seed INIT --threads 1 [--epochs N]
    python -m deep4d_addon eval OUT CAPTURE --json --no-hausdorff --no-textures
    python -m deep4d_addon eval OUT CAPTURE2 --json --no-hausdorff --no-textures     (with --novel)

and the test-frame figures of eval's JSON are gathered: ``overall.test.mesh_rmse`` for the model and
``baselines.<name>.test.mesh_rmse`` for every baseline eval reports (ridge_joints, ridge, nearest, mean, lbs
where the capture has rotations; a skipped one is shown with eval's reason).  Printed, per capture, split
kind and variant: each figure's mean ± sd (min–max) over the runs in mm, the ratio model / best baseline
(the baseline with the lowest mean; and per run, model over that run's best baseline, which pairs the two on
the same split), train and eval seconds (wall clock of the subprocess, on a machine that may be shared:
compare ratios from one run, not seconds across runs), and the load average at the start and the end.
A failed train or eval is a row with its stage and its one-line error, never a traceback.

Seeds: ``--seeds N`` runs split seeds 0..N-1 for every split kind (``block`` places its blocks by the seed;
``sequence`` holds out the same sequence every time, the seed moving only its validation blocks, so its
spread is that of training alone).  ``--split-seed`` is passed, the initialisation seed stays ``--init-seed``.
``--folds K``: the CLI's split (``protocol.make_split``) has no folds, so the random split runs as K
*repeats* (split seeds 0..K-1, whose test sets may overlap, unlike k disjoint folds) and is labelled so.
``sequence`` runs only for captures with more than one sequence.  Each group says how many distinct test
sets its runs had (from ``model.json: split.<seq>.test``): on a short sequence the block split has no room to
move (the tiny synth's 40 frames with the 16-frame velocity margin), and then the seeds repeat one split.
The exit status is 0 when every run succeeded, else 1.

``--novel CAPTURE2`` (once for every capture, or once per capture in the same order): a capture of the same
character with motions the model never saw; each trained model is evaluated on it too, and where eval's JSON
has ``overall.novel`` (and ``baselines.<name>.novel``) a ``novel`` column is printed beside ``test``.

``--variants`` and ``--splits`` strings are passed to ``train`` as given (the CLI decides which exist).
``--json OUT.json`` writes every run and every summary (metres, as eval reports them).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT

MODEL = "model"
BASELINE_ORDER = ("ridge_joints", "ridge", "nearest", "mean", "lbs", "lbs_classic")   # eval's; others follow
ERROR_CHARS = 300


# -- numbers: pure functions (tests/bench/test_bench_splits.py) -------------------------------------------------

def stats(values) -> dict | None:
    """n, mean, sample sd (None for one value), min and max of the finite numbers in ``values``; None if
    there are none."""
    xs = [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
    if not xs:
        return None
    n = len(xs)
    mean = sum(xs) / n
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1)) if n > 1 else None
    return {"n": n, "mean": mean, "sd": sd, "min": min(xs), "max": max(xs)}


def _rmse(group) -> float | None:
    value = group.get("mesh_rmse") if isinstance(group, dict) else None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def baseline_names(names) -> list:
    """Eval's baselines in the table's order: the known ones first, any new one after them."""
    names = list(names)
    return [n for n in BASELINE_ORDER if n in names] + sorted(n for n in names if n not in BASELINE_ORDER)


def figures(result: dict, split: str) -> dict | None:
    """The ``split`` group of one eval JSON: {"model": rmse, "baselines": {name: rmse}, "skipped":
    {name: reason}, "frames": n}, or None when eval reported no such group (read defensively: keys that
    are absent or not numbers are left out, not errors)."""
    overall = result.get("overall") if isinstance(result, dict) else None
    if not isinstance(overall, dict) or not isinstance(overall.get(split), dict):
        return None
    out = {MODEL: _rmse(overall[split]), "baselines": {}, "skipped": {},
           "frames": overall[split].get("frames")}
    base = result.get("baselines")
    for name, b in (base.items() if isinstance(base, dict) else ()):
        if not isinstance(b, dict):
            continue
        if "skipped" in b:
            out["skipped"][name] = str(b["skipped"])
        elif isinstance(b.get(split), dict) and "mesh_rmse" in b[split]:    # mesh baselines only (not textures)
            value = _rmse(b[split])
            if value is not None:
                out["baselines"][name] = value
    return out


def best_of(baselines: dict) -> tuple[str | None, float | None]:
    """(name, value) of the lowest baseline figure; (None, None) if there is none."""
    known = {k: v for k, v in baselines.items() if v is not None}
    if not known:
        return None, None
    name = min(known, key=lambda k: (known[k], k))
    return name, known[name]


def summarise_figures(per_run: list) -> dict | None:
    """Spread over runs of ``figures()`` dicts (None entries are runs without the group): per method
    stats, eval's skip reasons, the best baseline by mean and model / best baseline, both as a ratio of
    the means and per run (model over that run's best baseline)."""
    runs = [f for f in per_run if f]
    if not runs:
        return None
    names = baseline_names({n for f in runs for n in f["baselines"]})
    methods = {MODEL: stats(f[MODEL] for f in runs)}
    for n in names:
        methods[n] = stats(f["baselines"].get(n) for f in runs)
    skipped = {}
    for f in runs:
        for n, why in f["skipped"].items():
            if n not in f["baselines"]:
                skipped.setdefault(n, why)
    means = {n: s["mean"] for n, s in methods.items() if n != MODEL and s}
    best, best_mean = best_of(means)
    model = methods[MODEL]
    ratio = model["mean"] / best_mean if model and best_mean else None
    per_run = []
    for f in runs:
        _, b = best_of(f["baselines"])
        if f[MODEL] is not None and b:
            per_run.append(f[MODEL] / b)
    return {"methods": methods, "skipped": skipped, "best_baseline": best, "ratio": ratio,
            "ratio_per_run": stats(per_run), "frames": stats(f.get("frames") for f in runs)}


def summarise(runs: list) -> list:
    """One summary per (capture, split, variant), in the order the runs came: the test (and novel)
    figures' spread, seconds, and the failed runs with their stage and error."""
    groups = {}
    for r in runs:
        groups.setdefault((r["capture"], r["split"], r["variant"]), []).append(r)
    out = []
    for (capture, split, variant), rs in groups.items():
        ok = [r for r in rs if r.get("ok")]
        novel_runs = [r.get("novel") for r in ok if r.get("novel_capture")]
        digests = [r.get("test_set") for r in ok]
        out.append({
            "capture": capture, "split": split, "variant": variant, "label": rs[0].get("label", "seeds"),
            "seeds": [r.get("seed") for r in rs], "runs": len(rs), "ok": len(ok),
            "distinct_test_sets": len(set(digests)) if ok and None not in digests else None,
            "test": summarise_figures([r.get("test") for r in ok]),
            "novel": summarise_figures(novel_runs) if novel_runs else None,
            "novel_errors": [{"seed": r.get("seed"), "error": r["novel_error"]} for r in ok if r.get("novel_error")],
            "train_seconds": stats(r.get("train_seconds") for r in ok),
            "eval_seconds": stats(r.get("eval_seconds") for r in ok),
            "notes": sorted({n for r in rs for n in r.get("notes", ())}),
            "failures": [{"seed": r.get("seed"), "stage": r.get("stage"), "error": r.get("error")}
                         for r in rs if not r.get("ok")],
        })
    return out


# -- text ---------------------------------------------------------------------------------------------------

def mm(value) -> str:
    return "—" if value is None else f"{1000 * value:.2f}"


def spread(s: dict | None, scale: float = 1000.0, digits: int = 2) -> str:
    """``12.70 ± 1.20 (11.02–14.10)`` (scaled; mm by default); one run has no sd: ``12.70``."""
    if not s:
        return "—"
    f = lambda v: f"{scale * v:.{digits}f}"     # noqa: E731
    if s["n"] == 1:
        return f(s["mean"])
    return f"{f(s['mean'])} ± {f(s['sd'])} ({f(s['min'])}–{f(s['max'])})"


def ratio_text(fig: dict | None) -> str:
    if not fig or fig["ratio"] is None:
        return "model / best baseline: —"
    text = f"model / best baseline ({fig['best_baseline']}): {fig['ratio']:.2f}"
    r = fig["ratio_per_run"]
    if r and r["n"] > 1:
        text += f" (per run {r['min']:.2f}–{r['max']:.2f})"
    return text


def group_lines(g: dict) -> list:
    """The detailed block of one (capture, split, variant)."""
    label = ("repeat" if g["label"] == "repeats" else "seed") + ("s" if g["runs"] != 1 else "")
    seeds = ", ".join(str(s) for s in g["seeds"])
    head = f"-- {g['split']}, variant {g['variant']}: {g['runs']} {label} (split seeds {seeds}), {g['ok']} ok"
    distinct = g.get("distinct_test_sets")
    if distinct is not None:
        head += f", {distinct} distinct test set{'s' if distinct != 1 else ''}"
    lines = [head]
    if g["label"] == "repeats":
        lines.append("   (--folds: random splits with their own seeds, whose test sets may overlap; not disjoint "
                     "folds, which train's --split does not make)")
    if distinct is not None and distinct < g["ok"]:
        lines.append("   (some seeds gave the same test frames on this capture: between those runs the spread "
                     "is training's alone)")
    for note in g["notes"]:
        lines.append(f"   ({note})")
    test, novel = g["test"], g["novel"]
    if test:
        names = [MODEL] + [n for n in test["methods"] if n != MODEL]
        if novel:
            names += [n for n in novel["methods"] if n not in names]
        w = max(12, max(len(n) for n in names))
        head = f"   {'RMSE, mm':<{w}}  {'test: mean ± sd (min–max)':<34}"
        if novel:
            head += "  novel: mean ± sd (min–max)"
        lines.append(head.rstrip())
        for n in names:
            row = f"   {n:<{w}}  {spread(test['methods'].get(n)):<34}"
            if novel:
                row += f"  {spread(novel['methods'].get(n))}"
            lines.append(row.rstrip())
        for n, why in test["skipped"].items():
            lines.append(f"   {n:<{w}}  skipped: {why}")
        frames = test["frames"]
        text = f"   {ratio_text(test)}" + (f"; {frames['mean']:.0f} test frames a run" if frames else "")
        dup = test.get("near_duplicates")
        if dup and dup["max"] > 0:
            text += f", {dup['mean']:.1f} of them within 1 mm of a training frame (split_report)"
        lines.append(text)
        if novel:
            lines.append(f"   novel: {ratio_text(novel)}")
        lines.append(f"   train {spread(g['train_seconds'], 1, 1)} s, eval {spread(g['eval_seconds'], 1, 1)} s")
    for e in g["novel_errors"]:
        lines.append(f"   novel eval failed, seed {e['seed']}: {e['error']}")
    for f in g["failures"]:
        lines.append(f"   FAILED seed {f['seed']}, {f['stage']}: {f['error']}")
    return lines


def summary_lines(groups: list) -> list:
    """One line per (capture, split, variant): the closing table (a ``failed`` column where runs failed)."""
    any_novel = any(g["novel"] for g in groups)
    any_failed = any(g["failures"] for g in groups)
    cols = ["capture", "split", "variant", "ok", "model test mm", "best baseline test mm", "model/best",
            "train s", "eval s"]
    if any_novel:
        cols += ["model novel mm", "best baseline novel mm", "model/best novel"]
    if any_failed:
        cols += ["failed"]
    rows = [cols]
    for g in groups:
        t, n = g["test"] or {}, g["novel"] or {}
        best = t.get("best_baseline")
        row = [g["capture"], g["split"], g["variant"], f"{g['ok']}/{g['runs']}",
               spread(t.get("methods", {}).get(MODEL)),
               f"{best} {spread(t['methods'][best])}" if best else "—",
               f"{t['ratio']:.2f}" if t.get("ratio") is not None else "—",
               spread(g["train_seconds"], 1, 1), spread(g["eval_seconds"], 1, 1)]
        if any_novel:
            nb = n.get("best_baseline")
            row += [spread(n.get("methods", {}).get(MODEL)), f"{nb} {spread(n['methods'][nb])}" if nb else "—",
                    f"{n['ratio']:.2f}" if n.get("ratio") is not None else "—"]
        if any_failed:
            f = g["failures"]
            first = f"{f[0]['stage']}: {f[0]['error']}" if f else ""
            row += [f"{len(f)}, {first[:70] + '…' if len(first) > 71 else first}" if f else ""]
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(cols))]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]


# -- running the CLI ------------------------------------------------------------------------------------------

def one_line_error(rc, stderr: str, what: str) -> str:
    """The CLI's ``error: …`` line (or the last line it printed), shortened, with the exit status."""
    lines = [ln.strip() for ln in (stderr or "").splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    text = (errors or lines or ["(no output)"])[-1]
    if len(text) > ERROR_CHARS:
        text = text[:ERROR_CHARS - 1] + "…"
    return f"{what} {'timed out' if rc is None else f'exit {rc}'}: {text}"


def run_cli(args, timeout: float) -> tuple[int | None, str, str, float]:
    """``python -m deep4d_addon ARGS`` from the repository root: (exit status or None on a time-out,
    stdout, stderr, wall seconds)."""
    t = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, "-m", "deep4d_addon", *args], cwd=ROOT, capture_output=True,
                           text=True, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")
        return None, out, f"error: timed out after {timeout:g} s", time.perf_counter() - t
    except OSError as e:
        return 127, "", f"error: cannot start {sys.executable}: {e.strerror or e}", time.perf_counter() - t
    return r.returncode, r.stdout, r.stderr, time.perf_counter() - t


def last_result(stdout: str) -> dict | None:
    """The ``result`` event among training's JSON lines."""
    found = None
    for line in stdout.splitlines():
        try:
            ev = json.loads(line)
        except ValueError:
            continue
        if isinstance(ev, dict) and ev.get("event") == "result":
            found = ev
    return found


def eval_json(rc, stdout: str, stderr: str, what: str) -> tuple[dict | None, str | None]:
    if rc != 0:
        return None, one_line_error(rc, stderr, what)
    try:
        result = json.loads(stdout)
    except ValueError:
        return None, f"{what}: its stdout is not JSON ({stdout[:80]!r})"
    return (result, None) if isinstance(result, dict) else (None, f"{what}: its JSON is not an object")


def inspect_capture(path: str, timeout: float) -> tuple[dict | None, str | None]:
    rc, out, err, _ = run_cli(["inspect", path], timeout)
    return eval_json(rc, out, err, "inspect")


def train_and_eval(spec: dict, opts) -> dict:
    """One run: train, eval on the capture (and on the novel one); a record with the figures or the error."""
    rec = {k: spec[k] for k in ("capture", "capture_path", "split", "variant", "seed", "label")}
    rec.update(ok=False, stage="train", error=None, notes=[])
    out = Path(spec["model_dir"])
    args = ["train", spec["capture_path"], str(out), "--parts", "shape", "--preset", opts.preset,
            "--variant", spec["variant"], "--split", spec["split"], "--split-seed", str(spec["seed"]),
            "--seed", str(opts.init_seed), "--threads", "1"]
    if opts.epochs is not None:
        args += ["--epochs", str(opts.epochs)]
    args += opts.extra_train
    rc, stdout, stderr, seconds = run_cli(args, opts.timeout)
    result = last_result(stdout)
    if rc != 0 or result is None:
        rec["error"] = one_line_error(rc, stderr, "train") if rc != 0 else "train: no result event on stdout"
        return rec
    rec["train_seconds"] = seconds
    rec["train_reported_seconds"] = result.get("seconds")
    rec["protocol"] = result.get("split")
    warnings = [ev.get("message") for ev in map(_json_or_none, stdout.splitlines())
                if isinstance(ev, dict) and ev.get("event") == "warning"]
    if warnings:
        rec["warnings"] = warnings
    held = (result.get("split") or {}).get("held_out") if isinstance(result.get("split"), dict) else None
    if spec["split"].partition(":")[0] == "sequence" and held:
        rec["notes"].append(f"test = held-out sequence {', '.join(held)} in every run; the seed moves the "
                            "validation blocks")
    rec["test_set"] = test_frames_digest(out / "model.json")
    rec["stage"] = "eval"
    tail = ["--json", "--no-hausdorff", "--no-textures"]
    rc, stdout, stderr, seconds = run_cli(["eval", str(out), spec["capture_path"], *tail], opts.timeout)
    result, error = eval_json(rc, stdout, stderr, "eval")
    if error:
        rec["error"] = error
        return rec
    rec["eval_seconds"] = seconds
    rec["eval_reported_seconds"] = result.get("seconds")
    rec["test"] = figures(result, "test")
    if rec["test"] is None or rec["test"][MODEL] is None:
        rec["error"] = "eval: no overall.test.mesh_rmse in its JSON (no test frames in this split?)"
        return rec
    split_report = result.get("split_report")
    if isinstance(split_report, dict) and isinstance(split_report.get("test"), dict):
        rec["test"]["near_duplicates"] = split_report["test"].get("near_duplicates")
    rec["ok"], rec["stage"] = True, None
    if spec.get("novel_path"):
        rec["novel_capture"] = spec["novel_path"]
        rc, stdout, stderr, seconds = run_cli(["eval", str(out), spec["novel_path"], *tail], opts.timeout)
        result, error = eval_json(rc, stdout, stderr, "eval on the novel capture")
        if error:
            rec["novel_error"] = error
        else:
            rec["novel_eval_seconds"] = seconds
            rec["novel"] = figures(result, "novel")
            overall = result.get("overall")
            rec["novel_eval_splits"] = sorted(overall) if isinstance(overall, dict) else []
            if rec["novel"] is None:
                rec["notes"].append("eval's JSON on the novel capture has no overall.novel (its frames are "
                                    "reported under other splits); no novel column")
    return rec


def test_frames_digest(model_json: Path) -> str | None:
    """A short digest of the model's test frames (``model.json: split.<seq>.test``), so runs whose seeds
    gave the same test set can be told apart from runs that really moved it; None if unreadable."""
    try:
        split = json.loads(model_json.read_text(encoding="utf-8")).get("split")
        tests = {name: sp.get("test", []) for name, sp in sorted(split.items())}
    except (OSError, ValueError, AttributeError):
        return None
    return hashlib.sha1(json.dumps(tests, sort_keys=True).encode()).hexdigest()[:12]


def _json_or_none(line):
    try:
        return json.loads(line)
    except ValueError:
        return None


# -- the bench ------------------------------------------------------------------------------------------------

def _list(values) -> list:
    """``a,b c`` -> [a, b, c]: flags take comma- or space-separated lists."""
    return [v.strip() for text in values for v in text.split(",") if v.strip()]


def plan(opts, infos: dict) -> tuple[list, list]:
    """(run specs, capture-level problems): capture x split kind x variant x seed, in that order."""
    specs, problems = [], []
    workdir = Path(opts.workdir)
    seen = {}
    for i, path in enumerate(opts.captures):
        info = infos[path]
        name = Path(path).name or f"capture{i}"
        if name in seen:
            name = f"{name}_{i}"
        seen[name] = path
        if info.get("error"):
            problems.append({"capture": name, "capture_path": path, "error": info["error"]})
            continue
        novel = opts.novel[0] if len(opts.novel) == 1 else (opts.novel[i] if opts.novel else None)
        for split in opts.splits:
            if split.partition(":")[0] == "sequence" and len(info.get("sequences", [])) < 2:
                problems.append({"capture": name, "capture_path": path, "split": split,
                                 "error": f"skipped: the capture has {len(info.get('sequences', []))} sequence; "
                                          "the sequence split needs at least two"})
                continue
            label, n = ("repeats", opts.folds) if (split == "random" and opts.folds) else ("seeds", opts.seeds)
            for variant in opts.variants:
                safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in variant)
                for seed in range(n):
                    specs.append({"capture": name, "capture_path": path, "split": split, "variant": variant,
                                  "seed": seed, "label": label, "novel_path": novel,
                                  "model_dir": str(workdir / name / split / safe / f"seed{seed}")})
    return specs, problems


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--captures", nargs="+", required=True, metavar="CAPTURE")
    ap.add_argument("--variants", nargs="+", default=["deep4d+"], metavar="V",
                    help="passed to train --variant as given (comma- or space-separated; default deep4d+)")
    ap.add_argument("--splits", nargs="+", default=["random", "block", "sequence"], metavar="KIND",
                    help="passed to train --split as given: random, block, sequence[:NAME] (comma- or "
                         "space-separated; default random,block,sequence)")
    ap.add_argument("--seeds", type=int, default=3, help="split seeds 0..N-1 per split kind (default 3)")
    ap.add_argument("--folds", type=int, default=None, metavar="K",
                    help="the random split as K repeats (split seeds 0..K-1; the CLI has no disjoint folds)")
    ap.add_argument("--init-seed", type=int, default=0, help="train --seed, the same for every run (default 0)")
    ap.add_argument("--preset", default="demo", help="train --preset (default demo)")
    ap.add_argument("--epochs", type=int, default=None, help="train --epochs (quick runs)")
    ap.add_argument("--train-args", default="", metavar="ARGS",
                    help="more train flags for every run, e.g. \"--val-fraction 0.25\"")
    ap.add_argument("--novel", nargs="+", default=[], metavar="CAPTURE2",
                    help="capture(s) of the same character with unseen motions: one for all, or one per capture")
    ap.add_argument("--workdir", default=None, help="where the model folders go (default: a temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the model folders (default: removed after eval)")
    ap.add_argument("--json", default=None, metavar="OUT.json", help="write every run and summary as JSON")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per train or eval (default 3600)")
    opts = ap.parse_args(argv)
    opts.variants, opts.splits = _list(opts.variants), _list(opts.splits)
    if opts.seeds < 1 or (opts.folds is not None and opts.folds < 1):
        ap.error("--seeds and --folds need at least 1")
    if opts.novel and len(opts.novel) not in (1, len(opts.captures)):
        ap.error(f"--novel: give one capture for all, or one per capture ({len(opts.captures)})")
    try:
        opts.extra_train = shlex.split(opts.train_args)
    except ValueError as e:
        ap.error(f"--train-args: {e}")
    opts.captures = [str(Path(c).resolve()) for c in opts.captures]
    opts.novel = [str(Path(c).resolve()) for c in opts.novel]
    return opts


def main(argv=None) -> int:
    opts = parse_args(argv)
    temporary = opts.workdir is None
    if temporary:
        opts.workdir = tempfile.mkdtemp(prefix="bench_splits_")
    opts.workdir = str(Path(opts.workdir).resolve())
    load_start = os.getloadavg()
    print(f"load average {load_start[0]:.2f} at the start; preset {opts.preset}"
          + (f", {opts.epochs} epochs" if opts.epochs is not None else "") + f"; models in {opts.workdir}")
    infos = {}
    for path in dict.fromkeys(opts.captures):
        info, error = inspect_capture(path, opts.timeout)
        infos[path] = info if info else {"error": error}
    specs, problems = plan(opts, infos)
    runs, started = [], time.time()
    try:
        for k, spec in enumerate(specs, 1):
            try:
                rec = train_and_eval(spec, opts)
            except Exception as e:      # a bench bug (an eval JSON of a shape it did not expect): a row, not a stop
                rec = {k: spec[k] for k in ("capture", "capture_path", "split", "variant", "seed", "label")}
                rec.update(ok=False, stage="bench", error=f"{type(e).__name__}: {e}", notes=[])
            runs.append(rec)
            if not opts.keep:
                _remove(spec["model_dir"], opts.workdir)
            if rec["ok"]:
                t = rec["test"]
                best, value = best_of(t["baselines"])
                line = (f"model {mm(t[MODEL])} mm, best baseline {best} {mm(value)} mm, "
                        f"train {rec['train_seconds']:.1f} s, eval {rec['eval_seconds']:.1f} s")
            else:
                line = f"FAILED at {rec['stage']}: {rec['error']}"
            print(f"[{k}/{len(specs)}] {spec['capture']} {spec['split']} {spec['variant']} seed {spec['seed']}: "
                  f"{line}", flush=True)
    except KeyboardInterrupt:
        print(f"interrupted after {len(runs)} of {len(specs)} runs; the table holds those", flush=True)
    groups = summarise(runs)
    print()
    for cap in dict.fromkeys([s["capture"] for s in specs] + [p["capture"] for p in problems]):
        path = next((s["capture_path"] for s in specs if s["capture"] == cap), None) or \
            next(p["capture_path"] for p in problems if p["capture"] == cap)
        info = infos.get(path) or {}
        desc = f"{len(info['sequences'])} sequences, {info.get('frames')} frames" if info.get("sequences") else ""
        print(f"== {cap} ({path}) {desc}".rstrip())
        for p in problems:
            if p["capture"] == cap:
                print(f"-- {p.get('split', 'capture')}: {p['error']}")
        for g in groups:
            if g["capture"] == cap:
                print("\n".join(group_lines(g)))
    load_end = os.getloadavg()
    print("\nsummary (test RMSE in mm, mean ± sd (min–max) over the runs; seconds wall clock):")
    print("\n".join(summary_lines(groups)))
    print(f"\nload average {load_end[0]:.2f} at the end ({load_start[0]:.2f} at the start); "
          f"{time.time() - started:.0f} s in all")
    if opts.json:
        from deep4d_addon.core.fileio import write_json_atomic
        from deep4d_addon.core.errors import Deep4DError
        data = {"bench": "bench_splits", "argv": sys.argv[1:] if argv is None else list(argv), "units": "m",
                "settings": {k: getattr(opts, k) for k in ("captures", "variants", "splits", "seeds", "folds",
                                                           "init_seed", "preset", "epochs", "extra_train",
                                                           "novel", "workdir", "keep")},
                "load_average": {"start": list(load_start), "end": list(load_end)},
                "captures": infos, "problems": problems, "runs": runs, "summary": groups}
        try:
            write_json_atomic(opts.json, data)
        except (Deep4DError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"wrote {opts.json}")
    if temporary and not opts.keep:
        shutil.rmtree(opts.workdir, ignore_errors=True)     # the bench's own temporary folder
    return 0 if runs and all(r["ok"] for r in runs) else 1


def _remove(path, workdir) -> None:
    """Delete a folder the bench made inside its work folder (never anything outside it), and the folders
    above it that are left empty."""
    p, w = Path(path).resolve(), Path(workdir).resolve()
    if p != w and w not in p.parents:
        return
    shutil.rmtree(p, ignore_errors=True)
    for parent in p.parents:
        if parent == w or w not in parent.parents:
            break
        try:
            parent.rmdir()
        except OSError:
            break


if __name__ == "__main__":
    sys.exit(main())
