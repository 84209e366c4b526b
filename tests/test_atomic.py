"""Atomic writes: the old file survives a failed write, no temporary file is left, errors name the file."""
import pytest

from deep4d_addon.atomic import atomic_open
from deep4d_addon.errors import Deep4DError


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
