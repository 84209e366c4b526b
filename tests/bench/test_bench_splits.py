"""bench/bench_splits.py's numbers and table on made-up eval results (no training: the bench itself runs the
CLI; this checks what it makes of the JSON it gets back)."""
import math
from types import SimpleNamespace

import pytest

import bench_splits as bs  # bench/ is on sys.path (conftest), as when the bench runs itself


def eval_result(model, novel=None, lbs=0.030, **baselines):
    """The shape of ``eval --json`` the bench reads: overall.<split>.mesh_rmse, baselines.<name>.<split>."""
    base = {"ridge_joints": 0.010, "ridge": 0.020, "nearest": 0.040, "mean": 0.150} | baselines
    out = {"overall": {"train": {"mesh_rmse": 0.001, "frames": 50}, "test": {"mesh_rmse": model, "frames": 12}},
           "baselines": {n: {"train": {"mesh_rmse": 0.0}, "test": {"mesh_rmse": v, "frames": 12}}
                         for n, v in base.items()},
           "split_report": {"test": {"near_duplicates": 0}}}
    out["baselines"]["lbs"] = {"skipped": "the capture has no joint rotations"} if lbs is None else \
        {"test": {"mesh_rmse": lbs}}
    out["baselines"]["mean_texture"] = {"test": {"tex_mse": 0.01}}        # not a mesh figure: left out
    if novel is not None:
        out["overall"]["novel"] = {"mesh_rmse": novel, "frames": 40}
        out["baselines"]["ridge_joints"]["novel"] = {"mesh_rmse": 2 * novel}
    return out


def run(seed, result=None, split="random", variant="deep4d+", error=None, novel=False, test_set="a"):
    rec = {"capture": "tiny", "capture_path": "/c/tiny", "split": split, "variant": variant, "seed": seed,
           "label": "seeds", "notes": [], "ok": error is None, "stage": "train" if error else None, "error": error}
    if error is None:
        rec |= {"test": bs.figures(result, "test"), "train_seconds": 10.0 + seed, "eval_seconds": 2.0,
                "test_set": test_set}
        if novel:
            rec |= {"novel_capture": "/c/novel", "novel": bs.figures(result, "novel")}
    return rec


def test_stats_mean_sample_sd_and_range():
    s = bs.stats([1.0, 2.0, 3.0, 6.0])
    assert s["n"] == 4 and s["mean"] == 3.0 and (s["min"], s["max"]) == (1.0, 6.0)
    assert s["sd"] == pytest.approx(math.sqrt(14 / 3))          # n - 1 in the denominator
    assert bs.stats([0.5])["sd"] is None                          # one run has no spread, and says so
    assert bs.stats([None, float("nan"), True]) is None           # nothing finite: no figure, no NaN


def test_figures_reads_test_and_skips_what_is_not_a_mesh_baseline():
    f = bs.figures(eval_result(0.012, lbs=None), "test")
    assert f["model"] == 0.012 and f["frames"] == 12
    assert set(f["baselines"]) == {"ridge_joints", "ridge", "nearest", "mean"}    # no lbs, no mean_texture
    assert f["skipped"] == {"lbs": "the capture has no joint rotations"}
    assert bs.figures(eval_result(0.012), "novel") is None        # eval without a novel split: no column
    assert bs.figures({"no": "overall"}, "test") is None


def test_best_baseline_ratio_of_means_and_per_run():
    runs = [run(0, eval_result(0.012)), run(1, eval_result(0.018, ridge_joints=0.006, lbs=0.005))]
    (g,) = bs.summarise(runs)
    t = g["test"]
    assert t["methods"]["model"]["mean"] == pytest.approx(0.015)
    assert t["methods"]["model"]["sd"] == pytest.approx(math.sqrt(2) * 0.003)
    assert t["methods"]["ridge_joints"]["mean"] == pytest.approx(0.008)
    # by the means ridge_joints (8 mm) beats lbs (17.5 mm); per run the best is ridge_joints then lbs
    assert t["best_baseline"] == "ridge_joints" and t["ratio"] == pytest.approx(0.015 / 0.008)
    assert t["ratio_per_run"]["min"] == pytest.approx(1.2) and t["ratio_per_run"]["max"] == pytest.approx(3.6)
    assert list(t["methods"]) == ["model", "ridge_joints", "ridge", "nearest", "mean", "lbs"]
    assert g["train_seconds"]["mean"] == 10.5 and g["ok"] == 2 and g["failures"] == []
    text = "\n".join(bs.group_lines(g))
    assert "15.00 ± 4.24 (12.00–18.00)" in text
    assert "model / best baseline (ridge_joints): 1.88 (per run 1.20–3.60)" in text


def test_failed_run_is_a_row_with_its_error_and_the_rest_still_counts():
    err = "train exit 2: error: argument --variant: invalid choice: 'corrective'"
    runs = [run(0, eval_result(0.012)), run(1, error=err),
            run(0, variant="corrective", error=err), run(1, variant="corrective", error=err)]
    g, bad = bs.summarise(runs)
    assert (g["ok"], g["runs"]) == (1, 2) and g["test"]["methods"]["model"]["n"] == 1
    assert g["failures"] == [{"seed": 1, "stage": "train", "error": err}]
    assert bad["ok"] == 0 and bad["test"] is None
    lines = bs.group_lines(bad)
    assert any(ln.strip().startswith("FAILED seed 0, train: train exit 2") for ln in lines)
    table = bs.summary_lines([g, bad])
    assert "failed" in table[0]
    row = next(ln for ln in table if "corrective" in ln)
    assert "0/2" in row and "train exit 2" in row and "—" in row


def test_novel_column_only_when_eval_reports_novel():
    without = bs.summarise([run(0, eval_result(0.012), novel=True)])
    assert without[0]["novel"] is None
    assert "novel" not in " ".join(bs.group_lines(without[0]) + bs.summary_lines(without))
    (g,) = bs.summarise([run(0, eval_result(0.012, novel=0.1), novel=True),
                         run(1, eval_result(0.014, novel=0.3), novel=True)])
    assert g["novel"]["methods"]["model"]["mean"] == pytest.approx(0.2)
    assert g["novel"]["best_baseline"] == "ridge_joints" and g["novel"]["ratio"] == pytest.approx(0.5)
    assert "model novel mm" in bs.summary_lines([g])[0]


def test_repeats_and_a_seed_that_did_not_move_the_test_set_are_said():
    (g,) = bs.summarise([run(0, eval_result(0.02)), run(1, eval_result(0.02))])
    assert g["distinct_test_sets"] == 1
    assert any("same test frames" in ln for ln in bs.group_lines(g))
    opts = SimpleNamespace(workdir="/w", captures=["/c/a", "/c/b"], novel=[], splits=["random", "block", "sequence"],
                           variants=["deep4d+", "corrective"], seeds=2, folds=3)
    infos = {"/c/a": {"sequences": [{}, {}]}, "/c/b": {"sequences": [{}]}}
    specs, problems = bs.plan(opts, infos)
    random = [s for s in specs if s["split"] == "random"]
    assert {s["label"] for s in random} == {"repeats"} and len(random) == 2 * 2 * 3     # 2 captures, 2 variants
    assert {s["label"] for s in specs if s["split"] != "random"} == {"seeds"}
    assert [p["capture"] for p in problems] == ["b"] and "sequence" in problems[0]["error"]
    assert len({s["model_dir"] for s in specs}) == len(specs)
    rows = bs.group_lines(bs.summarise([run(0, eval_result(0.02)) | {"label": "repeats"}])[0])
    assert "1 repeat " in rows[0]
