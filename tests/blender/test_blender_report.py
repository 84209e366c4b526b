"""The panel's Report button (issue 26): in background mode it runs the report command to the end in the
training Python and writes the page beside the model; without a model it cannot be pressed."""
import json
import os

import pytest

pytestmark = pytest.mark.slow


def test_report_of_the_active_character_is_written_beside_its_model(character, tiny_model, tmp_path):
    import bpy
    out = tmp_path / "rep"
    assert bpy.ops.deep4d.report(out_dir=str(out), frames=1) == {'FINISHED'}
    rep = json.loads((out / "report.json").read_text())
    assert rep["format"] == "deep4d-report" and os.path.samefile(rep["model"]["path"], tiny_model)
    assert (out / "report.html").stat().st_size > 10_000
    assert [p for p in rep["pictures"] if p.get("file", "").endswith("reconstruction_00.png")]
    # Again: the earlier report is replaced (only a report ever is).
    assert bpy.ops.deep4d.report(out_dir=str(out), frames=1) == {'FINISHED'}
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep.txt").write_text("x")
    with pytest.raises(RuntimeError, match="not a Deep4D report folder"):
        bpy.ops.deep4d.report(out_dir=str(mine), frames=1)
    assert (mine / "keep.txt").read_text() == "x" and len(list(mine.iterdir())) == 1


def test_report_needs_a_model(blender, tiny_capture):
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    assert not bpy.ops.deep4d.report.poll()
