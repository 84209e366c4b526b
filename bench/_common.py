"""What the benches share: the repository root on ``sys.path`` (the one place that puts it there), the load
average, one timing helper, the ratio to a peer measured in the same run, and the Blender-side set-up.

Every bench is a script run from the repository root with the venv's Python, ``.venv/bin/python
bench/bench_x.py ARGS`` (the command in its docstring): Python puts ``bench/`` first on ``sys.path``, so a
bench's ``import _common`` finds this file, and importing it makes ``deep4d_addon`` importable.  Nothing here
or in a bench imports a test module; the tests import the Blender-side helpers from here
(``tests/_support.py``).
"""
from __future__ import annotations

import os
import re
import statistics
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ADDON = "deep4d"


def load_average() -> str:
    """``load average 0.52 0.61 0.70`` (1, 5 and 15 minutes): printed beside timings taken on a shared machine."""
    return "load average %.2f %.2f %.2f" % os.getloadavg()


class Timing(NamedTuple):
    """Seconds per call over several timed passes."""
    median: float
    best: float          # the fastest pass
    worst: float         # the slowest pass

    @property
    def rates(self) -> tuple[float, float, float]:
        """Calls per second: (median, slowest pass, fastest pass)."""
        return 1 / self.median, 1 / self.worst, 1 / self.best


def timed(fn, *, passes: int = 5, calls: int = 1, seconds: float | None = None, budget: float | None = None,
          setup=None, warmup: bool = True) -> Timing:
    """Time ``fn(i)`` (``i`` = 0 .. calls - 1 in each pass): ``passes`` passes of ``calls`` calls each.

    One untimed call comes first (``warmup``: sessions and caches filled), and it says how long a call takes:
    with ``seconds``, each pass makes as many calls as take about that long; with ``budget``, there are as many
    passes as fill about that many seconds in all (at least ``passes``).  ``setup()`` runs untimed before each
    pass (e.g. dropping what the previous pass left in a cache).
    """
    once = None
    if warmup or seconds is not None or budget is not None:
        t = time.perf_counter()
        fn(0)
        once = max(time.perf_counter() - t, 1e-9)
    if seconds is not None:
        calls = max(1, int(seconds / once))
    if budget is not None:
        passes = max(passes, int(budget / (once * calls)))
    times = []
    for _ in range(max(1, passes)):
        if setup is not None:
            setup()
        t = time.perf_counter()
        for i in range(calls):
            fn(i)
        times.append((time.perf_counter() - t) / calls)
    return Timing(statistics.median(times), min(times), max(times))


def ratio(seconds: float, peer_seconds: float) -> str:
    """Ours against a peer measured in the same run, as a ratio of times (< 1 is faster): ``0.87x``."""
    return f"{seconds / peer_seconds:.2f}x"


def peer_row(name: str, ours: float, peer: float, *, width: int = 38, scale: float = 1e3, unit: str = "ms") -> str:
    """One table row: the case, our time, the peer's time (seconds, shown in ``unit`` = seconds x ``scale``) and
    the ratio ours / peer."""
    return f"{name:<{width}} {ours * scale:9.1f} {unit} {peer * scale:11.1f} {unit} {ours / peer:8.2f}"


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, MiB (``VmHWM`` from /proc/self/status: the process's own
    peak, which ``ru_maxrss`` is not after a fork from a big parent)."""
    with open("/proc/self/status") as f:
        return int(re.search(r"VmHWM:\s*(\d+)", f.read()).group(1)) / 1024


def write_pc2(path: Path, frames: np.ndarray) -> None:
    """Point Cache 2 (what Blender's Mesh Cache modifier reads), as the export writes it."""
    from deep4d_addon.export.cache import write_pc2 as export_pc2
    export_pc2(path, frames)


# -- Blender side (bpy from the venv) ---------------------------------------------------------------------------

def addon_link_dir(base: Path) -> Path:
    """A folder holding ``deep4d`` -> this checkout, so Blender can enable the add-on from source."""
    base.mkdir(parents=True, exist_ok=True)
    link = base / ADDON
    if not link.exists():
        os.symlink(ROOT, link, target_is_directory=True)
    return base


def enable_addon_from_source(base: Path):
    """Factory settings, then the add-on enabled from this checkout in the running bpy module."""
    import bpy
    import addon_utils
    d = str(addon_link_dir(base))
    if d not in sys.path:
        sys.path.insert(0, d)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable(ADDON, default_set=True, handle_error=None)
    assert hasattr(bpy.ops.deep4d, "import_capture"), "the add-on did not register"
    return sys.modules[ADDON]


def import_bvh(path, name, *, update_scene_fps=True, **kw):
    """Blender's own BVH importer as the tests and benches call it: Y up to Z up at 1 m a unit (the engine
    guesses the units itself), the scene at the file's rate unless asked otherwise; the new armature,
    renamed ``name``."""
    import bpy
    before = set(bpy.data.objects)
    assert bpy.ops.import_anim.bvh(filepath=str(path), axis_forward='-Z', axis_up='Y', global_scale=1.0,
                                   update_scene_fps=update_scene_fps, **kw) == {'FINISHED'}
    arm = next(o for o in bpy.data.objects if o not in before and o.type == 'ARMATURE')
    arm.name = name
    return arm


def activate(obj):
    """Make ``obj`` the only selected and the active object."""
    import bpy
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)


def mesh_object(name: str, vertices, faces):
    """A new mesh object linked to the scene (the capture's topology, ``vertices`` V x 3)."""
    import bpy
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(vertices, float).tolist(), [], np.asarray(faces).tolist())
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def mesh_cache(obj, pc2: Path, frame_start: int = 1):
    """A Mesh Cache modifier on ``obj`` playing the PC2 file from ``frame_start`` (Blender's own peer)."""
    mod = obj.modifiers.new("cache", 'MESH_CACHE')
    mod.cache_format = 'PC2'
    mod.filepath = str(pc2)
    mod.frame_start = frame_start
    return mod


def export_alembic(obj, path: Path, start: int, end: int, *, uvs: bool = False) -> int:
    """Blender's own Alembic exporter on ``obj`` alone (its evaluated mesh, modifiers applied as in the
    viewport) for scene frames ``start`` .. ``end``, in this process; the file's bytes.  Positions (and the UVs
    with ``uvs``) only: no normals or generated coordinates (the frames' vertices, as the PC2 file holds them)."""
    import bpy
    activate(obj)
    r = bpy.ops.wm.alembic_export(filepath=str(path), start=start, end=end, selected=True, uvs=uvs,
                                  normals=False, orcos=False, export_custom_properties=False,
                                  evaluation_mode='VIEWPORT', as_background_job=False,
                                  init_scene_frame_range=False)
    assert r == {'FINISHED'}, r
    return Path(path).stat().st_size


def import_alembic(path: Path):
    """Blender's own Alembic importer, as a user plays a cache: the new object, with its MeshSequenceCache
    modifier reading ``path`` at the scene's frame (the scene's frame range left as it is)."""
    import bpy
    before = set(bpy.data.objects)
    r = bpy.ops.wm.alembic_import(filepath=str(path), set_frame_range=False, as_background_job=False)
    assert r == {'FINISHED'}, r
    new = [o for o in bpy.data.objects if o not in before and o.type == 'MESH']
    assert len(new) == 1 and new[0].modifiers[0].type == 'MESH_SEQUENCE_CACHE', new
    return new[0]


def image_sequence_load(paths, buf):
    """Blender's own PNG loader, one frame (``k``: the index into ``paths``): ``images.load`` and reading its
    pixels, what an image sequence on the material costs per frame change (in background mode an Image of
    source 'SEQUENCE' is never loaded, so the load is done here as Blender does it)."""
    import bpy

    def load(k):
        img = bpy.data.images.load(str(paths[k]), check_existing=False)
        img.pixels.foreach_get(buf)
        bpy.data.images.remove(img)
    return load
