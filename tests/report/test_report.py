"""The report (issue 26): Table 1 is eval's figures and nothing else, Table 2's sizes are what the formats
really take, every picture is drawn and shows something, and the refusals come before any work in one line,
leaving what was there."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from _support import ROOT, cli
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.report import sizes, tables


@pytest.fixture(scope="module")
def textured(tiny_capture, tmp_path_factory):
    """Both parts trained for a few epochs on the tiny capture, its eval report beside it."""
    from deep4d_addon import training
    out = tmp_path_factory.mktemp("report_model") / "model"
    training.train(tiny_capture, out, preset="tiny", epochs=4, appearance_epochs=9, emit=lambda e: None)
    r = cli("eval", out, tiny_capture, "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    ev = out.parent / "eval.json"
    ev.write_text(r.stdout)
    return out, ev


# -- Table 1 ------------------------------------------------------------------------------------------------

def _group(rmse, psnr=None, p999=0.3):
    g = {"frames": 5, "mesh_rmse": rmse, "mesh_std": rmse / 2, "mesh_hausdorff": 4 * rmse,
         "stretch": {"p99": 0.1, "p99_9": p999, "max": 1.0, "over_2x": 0.001}}
    if psnr is not None:
        g.update(tex_mse=10 ** (-psnr / 10), tex_psnr=psnr, tex_ssim=0.99)
    return g


def test_table1_quotes_eval_for_every_sequence_split_and_baseline_without_recomputing():
    ev = {"variant": "corrective", "overall": {"test": _group(0.003, 38.0)},
          "sequences": {"walk": {"test": _group(0.004, 37.0), "train": _group(0.001, 45.0)}},
          "capture_stretch": {"overall": {"test": {"p99_9": 0.25, "over_2x": 0.0}}},
          "baselines": {"lbs_classic": {"model": "classic LBS", "test": _group(0.02),
                                        "sequences": {"walk": {"test": _group(0.021)}}},
                        "mean_texture": {"input": "mean", "test": {"tex_mse": 1e-3, "tex_psnr": 30.0,
                                                                   "tex_ssim": 0.98}}}}
    t1 = tables.table1(ev)
    rows = {(r["sequence"], r["split"]): r for r in t1["rows"]}
    assert set(rows) == {("walk", "test"), ("walk", "train"), (None, "test")}
    whole = rows[(None, "test")]["methods"]
    assert whole["model"]["mesh_rmse"] == 0.003 and whole["model"]["tex_psnr"] == 38.0
    assert whole["model"]["stretch_p99_9"] == 0.3 and whole["capture"] == {"stretch_p99_9": 0.25,
                                                                            "stretch_over_2x": 0.0}
    assert whole["lbs_classic"]["mesh_hausdorff"] == 0.08 and whole["mean_texture"]["tex_psnr"] == 30.0
    assert rows[("walk", "test")]["methods"]["lbs_classic"]["mesh_rmse"] == 0.021
    assert "lbs_classic" not in rows[("walk", "train")]["methods"]          # eval has no such group
    assert tables.best_baseline(rows[(None, "test")], "tex_psnr", "high") == ("mean_texture", 30.0)
    with pytest.raises(Deep4DError, match="not an eval report"):
        tables.table1({"model_dir": "x"})


def test_the_page_opens_with_the_held_out_figures_and_the_sizes_in_words():
    from deep4d_addon.report import page
    ev = {"overall": {"test": _group(0.003, 38.0), "train": _group(0.001, 45.0)}, "sequences": {},
          "baselines": {"lbs_classic": {"test": _group(0.02)}, "ridge": {"test": _group(0.0025)},
                        "mean_texture": {"test": {"tex_mse": 1e-3, "tex_psnr": 30.0, "tex_ssim": 0.98}}}}
    rep = {"table1": tables.table1(ev),
           "table2": {"model": {"folder_bytes": 10_000_000},
                      "originals": [{"name": "OBJ + PNG", "ratio_folder": 31.8},
                                    {"name": "Draco + JPEG", "ratio_folder": 0.5},
                                    {"name": "Alembic + PNG", "ratio_folder": None}]}}
    lines = page.summary_lines(rep)
    assert len(lines) == 2                                           # test only: train is not held out
    assert lines[0].startswith("test (5 held-out frames): mesh RMSE 3.00 mm (strongest baseline ridge 2.50 mm, "
                               "1.20x; classic LBS 20.00 mm); texture 38.00 dB (best baseline mean_texture 30.00 dB)")
    assert lines[1] == "the model folder (10.00 MB) is 31.8x smaller than OBJ + PNG, 2.0x larger than Draco + JPEG"


# -- Table 2 ------------------------------------------------------------------------------------------------

def test_obj_bytes_are_those_of_a_file_that_reads_back_as_the_mesh(tiny_capture, tmp_path):
    from deep4d_addon.io.capture import Capture
    from deep4d_addon.io.objio import read_obj
    cap = Capture.open(tiny_capture)
    sizer = sizes.ObjSizer(cap.faces, cap.uv)
    v = np.asarray(cap.vertices("walk")[3])
    path = tmp_path / "frame.obj"
    path.write_bytes(sizer.frame_text(v).encode())
    assert path.stat().st_size == sizer.frame_bytes(v)
    mesh = read_obj(path)
    np.testing.assert_allclose(mesh.vertices, v, atol=5e-7)
    assert len(mesh.faces) == len(cap.faces)


def test_draco_frames_decode_to_the_mesh_within_its_quantisation_step(tiny_capture):
    import DracoPy
    from deep4d_addon.io.capture import Capture
    cap = Capture.open(tiny_capture)
    sizer = sizes.DracoSizer(cap.faces, cap.uv)
    v = np.asarray(cap.vertices("walk")[0], np.float64)
    data = sizer.encode(v)
    raw = 12 * len(sizer.point_of) + 12 * len(cap.faces) + 8 * len(sizer.tex)     # float32 points, UVs; int32
    assert len(data) == sizer.frame_bytes(v) and len(data) < raw / 2
    mesh = DracoPy.decode(data)
    points = np.asarray(mesh.points).reshape(-1, 3)
    assert len(points) == len(sizer.point_of) and len(np.asarray(mesh.faces).reshape(-1, 3)) == len(cap.faces)
    step = np.ptp(v, axis=0).max() / (2 ** sizes.DRACO_BITS - 1)
    # Draco reorders the points: each decoded point lies within a step of the mesh point it came from.
    from deep4d_addon.geometry.spatial import PointIndex
    dist = PointIndex(v[sizer.point_of]).distances(points)
    assert float(np.max(dist)) <= step * np.sqrt(3)


def test_model_sizes_count_every_file_once_by_part(textured):
    model, _ = textured
    m = sizes.model_sizes(model)
    assert m["folder_bytes"] == sum(p.stat().st_size for p in model.iterdir() if p.is_file())
    assert m["playback_bytes"] + m["encoder_bytes"] + m["other_bytes"] == m["folder_bytes"]
    assert "shape_encoder.onnx" not in m["playback_files"] and "appearance_decoder.onnx" in m["playback_files"]


# -- the whole report ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def report(textured, tiny_capture, tmp_path_factory):
    model, ev = textured
    out = tmp_path_factory.mktemp("report") / "rep"
    r = cli("report", model, tiny_capture, out, "--eval", ev, "--frames", "2")
    assert r.returncode == 0, r.stderr[-3000:]
    return out, json.loads(r.stdout), json.loads(ev.read_text())


@pytest.mark.slow
def test_the_report_quotes_eval_exactly(report):
    out, result, ev = report
    rep = json.loads((out / "report.json").read_text())
    assert rep["format"] == "deep4d-report" and result["report"] == str(out / "report.html")
    seen = 0
    for row in rep["table1"]["rows"]:
        seq, split = row["sequence"], row["split"]
        group = ev["overall"][split] if seq is None else ev["sequences"][seq][split]
        model = row["methods"]["model"]
        for key in ("mesh_rmse", "mesh_std", "mesh_hausdorff", "tex_mse", "tex_ssim", "tex_psnr"):
            assert model[key] == group[key], (seq, split, key)
        assert model["stretch_p99_9"] == group["stretch"]["p99_9"]
        for name, b in ev["baselines"].items():
            bg = b.get(split) if seq is None else b.get("sequences", {}).get(seq, {}).get(split)
            if bg and "mesh_rmse" in bg:
                assert row["methods"][name]["mesh_rmse"] == bg["mesh_rmse"], (seq, split, name)
        seen += 1
    assert seen >= 3
    html = (out / "report.html").read_text()
    rmse_mm = ev["overall"]["test"]["mesh_rmse"] * 1000
    assert f"{rmse_mm:.2f}" in html                            # what the page shows is the JSON's figure


@pytest.mark.slow
def test_every_picture_is_there_and_shows_something(report):
    from deep4d_addon.io.pngio import read_png
    out, result, _ = report
    rep = json.loads((out / "report.json").read_text())
    files = [p["file"] for p in rep["pictures"]]
    assert None not in files, rep["pictures"]
    names = {f.split("/")[-1] for f in files}
    assert {"reconstruction_00.png", "reconstruction_01.png", "interpolation.png", "motion_graph_graph.png",
            "motion_graph_similarity.png", "training_curves.png"} <= names
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(files)           # self-contained
    for f in files:
        img = read_png(out / f)[..., :3].astype(float)
        assert img.std() > 10, f                                        # not blank, not constant
        h, w = img.shape[:2]
        assert abs(img[:, : w // 2].mean() - img[:, w // 2:].mean()) > 0.05 or \
            abs(img[: h // 2].mean() - img[h // 2:].mean()) > 0.05, f
    # Captured | decoded | error: the error column is coloured, the captured one wears its texture.
    fig = rep["figures"]["reconstruction"][0]
    assert len(fig["frames"]) == 2 and all(f["split"] in ("test", "val") for f in fig["frames"])
    assert all(0 < f["rmse"] < 0.05 for f in fig["frames"])


@pytest.mark.slow
def test_table2_is_measured_and_the_ratios_follow(report, tiny_capture):
    out, _, _ = report
    t2 = json.loads((out / "report.json").read_text())["table2"]
    png = sum(p.stat().st_size for p in tiny_capture.rglob("*.png"))
    obj = next(o for o in t2["originals"] if o["name"] == "OBJ + PNG")
    assert obj["texture_bytes"] == png and obj["mesh_bytes"] > 80 * 935 * 3 * 8
    for o in t2["originals"]:
        if o["bytes"] is not None:
            assert o["ratio_folder"] == pytest.approx(o["bytes"] / t2["model"]["folder_bytes"])


def test_refusals_come_first_in_one_line_and_leave_what_was_there(textured, tiny_capture, tmp_path):
    model, ev = textured
    shutil.copytree(tiny_capture, tmp_path / "cap2")             # the same capture elsewhere: another eval's
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    cases = [
        ((model, tiny_capture, mine), "already exists"),
        ((model, tiny_capture, mine, "--overwrite"), "not a Deep4D report folder"),
        ((model, tiny_capture, model / "rep"), "inside the input folder"),
        ((model, tiny_capture, tiny_capture), "is the input"),
        ((model, tiny_capture, tmp_path / "r", "--eval", tmp_path / "nope.json"), "nope.json: not found"),
        ((model, tiny_capture, tmp_path / "r", "--eval", ev.parent / "model" / "model.json", "--no-renders"),
         "not an eval report"),
        ((tmp_path / "no_model", tiny_capture, tmp_path / "r", "--no-renders"), "no_model"),
        ((model, tmp_path / "cap2", tmp_path / "r", "--eval", ev, "--no-renders"), "an eval report of the capture"),
    ]
    for args, message in cases:
        r = cli("report", *args)
        assert r.returncode == 2, (args, r.stdout[-500:])
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, r.stderr)
    assert (mine / "notes.txt").read_text() == "keep me" and sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    assert not (tmp_path / "r").exists() and not (model / "rep").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def _fault_cli(code, place, *args):
    """The command line where every write under ``place`` fails with ``code`` (tests/fault_writes.py)."""
    return subprocess.run([sys.executable, str(ROOT / "tests" / "fault_writes.py"), code, str(place), "--",
                           *map(str, args)], capture_output=True, text=True, cwd=ROOT, timeout=600)


def test_a_full_disk_leaves_no_report_and_keeps_the_previous_one(textured, tiny_capture, tmp_path):
    model, ev = textured
    out = tmp_path / "rep"
    r = cli("report", model, tiny_capture, out, "--eval", ev, "--no-renders")
    assert r.returncode == 0, r.stderr[-2000:]
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    r = _fault_cli("ENOSPC", tmp_path, "report", model, tiny_capture, out, "--eval", ev, "--no-renders",
                  "--overwrite")
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.returncode != 0 and len(errors) == 1 and "No space left" in errors[0], r.stderr[-2000:]
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_without_blender_the_report_says_so_in_one_line(textured, tiny_capture, tmp_path, monkeypatch):
    from deep4d_addon.core import blender
    from deep4d_addon.report import build
    monkeypatch.setattr(blender, "has_bpy", lambda: False)
    monkeypatch.delenv(blender.ENV, raising=False)
    model, ev = textured
    with pytest.raises(blender.NoBlender, match="no Blender to run") as e:
        build.build_report(model, tiny_capture, tmp_path / "r", build.Options(eval_json=ev))
    assert "\n" not in str(e.value) and not (tmp_path / "r").exists()
    with pytest.raises(blender.NoBlender, match="not an executable Blender"):
        build.build_report(model, tiny_capture, tmp_path / "r", build.Options(eval_json=ev,
                                                                               blender=str(tmp_path / "bl")))
    shutil.rmtree(tmp_path / "r", ignore_errors=True)
