"""Pose2Shape on real data: the 60 frames of Vlasic's crane (10,002 vertices, 32 landmark vertices as the pose
input), read in place from ../shared/data.  Prints the validation RMSE beside the baselines (pytest -s)."""
import json
import time

import numpy as np
import pytest

pytestmark = pytest.mark.slow

from _support import cli  # noqa: E402
from deep4d_addon.io import importers
from deep4d_addon import training


def test_crane_pose2shape_beats_the_mean_shape(shared_data, tmp_path):
    src = shared_data / "meshseq" / "vlasic_crane"
    if not (src / "mesh_0000.obj").is_file():
        pytest.skip(f"{src} not found")
    cap = tmp_path / "crane"
    importers.import_mesh_folder(src, cap, name="crane")
    t = time.monotonic()
    result = training.train(cap, tmp_path / "model", preset="tiny", epochs=120, emit=lambda e: None)
    seconds = time.monotonic() - t
    r = cli("eval", tmp_path / "model", cap, "--json", timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    ours = rep["overall"]["val"]["mesh_rmse"]
    ridge = rep["baselines"]["ridge"]["val"]["mesh_rmse"]
    mean = rep["baselines"]["mean"]["val"]["mesh_rmse"]
    print(f"\ncrane (60 frames, 10,002 vertices, 32 landmarks), {seconds:.0f} s training: validation RMSE "
          f"Pose2Shape {ours * 1000:.2f} mm (Hausdorff {rep['overall']['val']['mesh_hausdorff'] * 1000:.2f} mm), "
          f"ridge {ridge * 1000:.2f} mm, mean shape {mean * 1000:.2f} mm; LBS: {rep['baselines']['lbs']}")
    assert np.isfinite([ours, ridge, mean]).all()
    assert rep["baselines"]["lbs"] == {"skipped": "the capture has no joint rotations (landmark or position-only "
                                                  "skeleton)"}
    assert result["val_rmse"] == pytest.approx(ours, rel=1e-3)
    assert ours < 0.1 * mean
