"""Shared test set-up: the repository root, bench/, tests/ and its folders on sys.path, the shared real data,
Blender fixtures.

The tests sit in folders named after the engine's (``tests/rig/`` for ``deep4d_addon/rig/``, ...), plus
``blender/`` (the add-on in Blender), ``bench/`` (the benches' pieces) and ``house/`` (rules over the whole code
base).  Every folder is on sys.path, so a test module may import a helper of another by its name.

Test tiers: ``make test`` runs everything; ``make test-fast`` (``pytest -m "not slow"``) skips tests marked
``slow``: trainings, renders, the extension build and fresh Blender processes.  A test that asks for a
fixture in ``SLOW_FIXTURES`` (each trains a model) is marked ``slow`` here, so it never needs saying twice.
"""
import sys
from pathlib import Path

import pytest

_TESTS = Path(__file__).resolve().parent
TEST_FOLDERS = sorted(d for d in _TESTS.iterdir() if d.is_dir() and not d.name.startswith(("_", ".")))
for p in (_TESTS.parent, _TESTS.parent / "bench", _TESTS, *TEST_FOLDERS):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from _support import ROOT, SHARED_DATA  # noqa: E402

# The engine's user cache (stamps of captures already checked against a model): one throwaway folder per test
# session, for this process and every child, never the user's own.
import os as _os, tempfile as _tempfile  # noqa: E401,E402
_os.environ.setdefault("DEEP4D_CACHE_DIR", _tempfile.mkdtemp(prefix="deep4d-test-cache-"))

# Fixtures that train a model with the tiny preset's budget or on a capture of its own (test_motiongraph_parametric's
# demo capture, test_faults_drive's landmark capture).  A few-epoch training in a module fixture (quick_model,
# shape_model) is not slow: it takes seconds and many fast tests read its folder.
SLOW_FIXTURES = {"tiny_model", "tiny_shape_cli", "locomotion", "landmark_model"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


@pytest.fixture
def shared_data():
    """The real data folder beside the project; tests that need it skip where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def blender(tmp_path_factory):
    """The bpy module with factory settings and the Deep4D add-on enabled from this checkout.

    Yields the add-on package (``deep4d``), whose ``deep4d_addon`` is the engine as Blender sees it.
    """
    from _support import enable_addon_from_source
    yield enable_addon_from_source(tmp_path_factory.getbasetemp() / "addon")


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory):
    """The tiny synthetic capture (seed 0), made once per test session.  Treat it as read-only."""
    from deep4d_addon import synth
    out = tmp_path_factory.mktemp("shared_tiny") / "tiny"
    synth.generate(out, "tiny", seed=0)
    return out


@pytest.fixture(scope="session")
def tiny_model(tiny_capture, tmp_path_factory):
    """Pose2Shape trained on the tiny capture with the tiny preset's whole budget, once per session."""
    from deep4d_addon import training
    out = tmp_path_factory.mktemp("shared_tiny_model") / "model"
    training.train(tiny_capture, out, preset="tiny", emit=lambda e: None)
    return out


@pytest.fixture(scope="session")
def tiny_graph(tiny_model, tmp_path_factory):
    """``graph TINY_MODEL OUT`` through the CLI, once per session: the motion graph file.  Treat it as
    read-only (copy it to change it)."""
    from _support import cli
    out = tmp_path_factory.mktemp("shared_tiny_graph") / "graph.json"
    r = cli("graph", tiny_model, out, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture
def character(blender, tiny_capture, tiny_model):
    """The tiny capture imported as the active character, the tiny model loaded, playing "walk" from frame 1."""
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    assert bpy.ops.deep4d.load_model(directory=str(tiny_model)) == {'FINISHED'}
    assert bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1) == {'FINISHED'}
    return obj


@pytest.fixture(scope="session")
def tiny_shape_cli(tiny_capture, tmp_path_factory):
    """``train TINY OUT --preset tiny --epochs 3 --parts shape`` through the CLI, once per session: (the model
    folder, the JSON lines it printed).  Treat the folder as read-only (copy it to change it)."""
    from _support import cli, events
    out = tmp_path_factory.mktemp("tiny_shape_cli") / "model"
    r = cli("train", tiny_capture, out, "--preset", "tiny", "--epochs", "3", "--parts", "shape")
    assert r.returncode == 0, r.stderr
    return out, events(r.stdout)
