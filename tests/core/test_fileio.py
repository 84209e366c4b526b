"""Atomic writes: the old file survives a failed write, no temporary file is left, errors name the file."""
import pytest

from deep4d_addon.core.fileio import atomic_open
from deep4d_addon.core.errors import Deep4DError


def test_a_failed_write_keeps_the_previous_file_and_leaves_nothing(tmp_path):
    target = tmp_path / "data.json"
    target.write_text("old")
    with pytest.raises(ZeroDivisionError):
        with atomic_open(target, "w") as f:
            f.write("half of the new")
            1 / 0
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.json"]
    with atomic_open(target, "w", fsync=True) as f:
        f.write("new")
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.json"]


def test_an_unwritable_place_is_a_deep4d_error_naming_the_file(tmp_path):
    target = tmp_path / "missing_folder" / "x.png"
    with pytest.raises(Deep4DError, match=r"missing_folder/x\.png: cannot write"):
        with atomic_open(target) as f:
            f.write(b"x")


def test_json_with_nan_is_refused_by_field_and_nothing_is_written(tmp_path):
    from deep4d_addon.core.fileio import write_json_atomic
    target = tmp_path / "capture.json"
    with pytest.raises(Deep4DError, match=r"capture\.json: field 'sequences\[1\]\.fps' is not a finite number"):
        write_json_atomic(target, {"sequences": [{"fps": 1.0}, {"fps": float("nan")}]})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text, reason", [
    ('{"fps": NaN}', r"NaN is not a JSON number"),
    ('{"fps": Infinity}', r"Infinity is not a JSON number"),
    ('[1, 2]', r"not a capture \(the JSON is a list, not an object\)"),
    ('{"fps": ', r"unreadable JSON \(line 1, column 9"),
])
def test_read_json_names_the_file_and_the_reason(tmp_path, text, reason):
    from deep4d_addon.core.fileio import read_json
    p = tmp_path / "capture.json"
    p.write_text(text)
    with pytest.raises(Deep4DError, match=r"capture\.json: .*" + reason):
        read_json(p, what="capture")


def test_read_json_accepts_a_utf8_bom(tmp_path):
    from deep4d_addon.core.fileio import read_json
    p = tmp_path / "m.json"
    p.write_bytes(b"\xef\xbb\xbf" + b'{"a": 1}')
    assert read_json(p) == {"a": 1}


def test_replace_folder_swaps_and_keeps_nothing_of_the_old(tmp_path):
    from deep4d_addon.core.fileio import build_dir_beside, replace_folder
    target = tmp_path / "model"
    target.mkdir()
    (target / "old.txt").write_text("old")
    build = build_dir_beside(target)
    (build / "new.txt").write_text("new")
    replace_folder(build, target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"]


def test_merge_into_moves_new_folders_whole_merges_existing_ones_and_removes_the_build(tmp_path):
    from deep4d_addon.core.fileio import build_dir_beside, merge_into
    target = tmp_path / "cap"
    (target / "bvh").mkdir(parents=True)
    (target / "bvh" / "walk.bvh").write_text("walk")
    (target / "walk").mkdir()
    build = build_dir_beside(target / "deep4d", "append")
    (build / "run").mkdir()
    (build / "run" / "vertices.npy").write_text("v")
    (build / "bvh").mkdir()
    (build / "bvh" / "run.bvh").write_text("run")
    merge_into(build, target)
    assert sorted(str(p.relative_to(target)) for p in target.rglob("*")) == [
        "bvh", "bvh/run.bvh", "bvh/walk.bvh", "run", "run/vertices.npy", "walk"]


def test_the_manifests_fileio_recognises_are_the_capture_model_and_report_formats(tmp_path):
    from deep4d_addon.io import capture_format
    from deep4d_addon.model import modelfile
    from deep4d_addon.report import build
    from deep4d_addon.core.fileio import DEEP4D_MANIFESTS, deep4d_folder_kind
    assert DEEP4D_MANIFESTS == {capture_format.CAPTURE_JSON: capture_format.FORMAT, modelfile.MODEL_JSON: modelfile.FORMAT,
                                modelfile.TRAINING_JSON: modelfile.TRAINING_FORMAT, build.REPORT_JSON: build.FORMAT}
    (tmp_path / "model.json").write_text('{"format": "deep4d-model"}')
    assert deep4d_folder_kind(tmp_path) == "deep4d-model"
    (tmp_path / "model.json").write_text('{"format": "deep4d-model"')       # unreadable: not recognised
    assert deep4d_folder_kind(tmp_path) is None
