"""Paths and helpers shared by the tests (importable because conftest puts tests/ on sys.path)."""
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap

# The add-on's Blender-side set-up is the benches' too: one copy, in bench/_common.py (which imports no test).
# conftest puts bench/ on sys.path; a fresh process that imports this module (run_blender_script) needs it too.
if str(ROOT / "bench") not in sys.path:
    sys.path.insert(0, str(ROOT / "bench"))
from _common import ADDON, activate, addon_link_dir, enable_addon_from_source, import_bvh  # noqa: F401,E402


def run_blender_script(code: str, *, tmp: Path, timeout: int = 600, env=None) -> str:
    """Run ``code`` in a fresh Python with the bpy module; fail on a non-zero exit or a Traceback.

    The script gets ``ADDON_PATH`` (a folder with the add-on as ``deep4d``) on sys.path.  Blender can exit 0
    after a script error, so the output is checked for tracebacks as well.
    """
    script = tmp / f"script_{abs(hash(code)) % 10**8}.py"
    prelude = f"import sys\nsys.path.insert(0, {str(addon_link_dir(tmp / 'addon'))!r})\n"
    script.write_text(prelude + textwrap.dedent(code), encoding="utf-8")
    full_env = dict(os.environ, **(env or {}))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=timeout,
                       env=full_env, cwd=tmp)
    out = r.stdout + r.stderr
    assert r.returncode == 0, f"exit {r.returncode}\n{out[-4000:]}"
    assert "Traceback" not in out, out[-4000:]
    return out


def render_blend_in_fresh_process(blend: Path, *, tmp: Path, check: str = "") -> str:
    """What ``blender -b BLEND -a`` does on a farm: a new process with the add-on enabled opens BLEND and renders
    its animation.  ``check`` is Python run after opening (with ``obj``, the first Deep4D character, if any);
    the output has ``STATUS <repr of that character's status>`` after the render.
    """
    return run_blender_script(f"""
import bpy, addon_utils
addon_utils.enable("deep4d", default_set=True)
bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
obj = next((o for o in bpy.context.scene.objects if o.deep4d.is_character), None)
{textwrap.dedent(check).strip()}
bpy.ops.render.render(animation=True)
print("STATUS", repr(obj.deep4d.status if obj is not None else None))
""", tmp=tmp)


def cli(*args, env=None, timeout=600, cwd=None):
    """``python -m deep4d_addon ARGS`` (from the repository root unless ``cwd``), output captured.

    The one way tests run the engine's command line (``env`` replaces the environment when given)."""
    return subprocess.run([sys.executable, "-m", "deep4d_addon", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd or ROOT, env=env, timeout=timeout)


def events(stdout: str) -> list:
    """The JSON lines a command printed."""
    return [json.loads(line) for line in stdout.splitlines() if line.strip()]


def cli_start(args, *, env=None, stdin=None):
    """``python -m deep4d_addon ARGS`` started from the repository root (pipes for stdout and stderr, and for
    stdin when ``stdin`` is ``subprocess.PIPE``): the running counterpart of :func:`cli`."""
    return subprocess.Popen([sys.executable, "-m", "deep4d_addon", *map(str, args)], stdin=stdin,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)


def cli_until_sigterm(args, stop, timeout=300):
    """Start ``python -m deep4d_addon ARGS``, send SIGTERM once ``stop(events so far)`` is true, wait for it.

    Returns (exit status, every JSON line it printed, its stderr).
    """
    p = cli_start(args)
    seen = []
    try:
        for line in p.stdout:
            seen.append(json.loads(line))
            if stop(seen):
                p.send_signal(signal.SIGTERM)
                break
        rest, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, seen + events(rest), err


def tree_digest(root: Path) -> dict:
    """Every entry under ``root`` (hidden ones included; links not followed, named by their target) with its
    kind and the hash of its bytes: equal before and after a command means the command touched nothing."""
    out = {}
    for dirpath, dirs, files in os.walk(root, followlinks=False):
        for name in dirs + files:
            p = Path(dirpath) / name
            rel = os.fsdecode(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "link -> " + os.fsdecode(os.readlink(p))
            elif p.is_dir():
                out[rel] = "folder"
            else:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def image_pixels(image):
    """A bpy Image's pixels as float32 (height, width, 4), rows bottom-up as Blender stores them."""
    import numpy as np
    w, h = image.size
    px = np.empty(w * h * 4, np.float32)
    image.pixels.foreach_get(px)
    return px.reshape(h, w, 4)


def mesh_co(obj):
    """A mesh object's vertex positions (object space) as float32 (V, 3), read from its position attribute."""
    import numpy as np
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.attributes["position"].data.foreach_get("vector", co)
    return co.reshape(-1, 3)


class FakeLayout:
    """A stand-in for a panel's ``UILayout`` that records what is drawn, shared by every nested layout, and
    checks that each property and operator drawn exists: ``drawn`` holds ("label", text, icon), ("prop",
    name), ("operator", idname, text) and ("list", list type, property) tuples."""

    def __init__(self, drawn=None):
        self.drawn = [] if drawn is None else drawn
        self.use_property_split = False

    def __getattr__(self, name):                    # row(), column(), box(), split(), separator(), ...
        return lambda *a, **k: FakeLayout(self.drawn)

    def prop(self, data, name, **kw):
        assert hasattr(data, name), name
        self.drawn.append(("prop", name))

    def operator(self, idname, **kw):
        import bpy
        assert getattr(bpy.ops.deep4d, idname.split(".")[1]).idname(), idname
        self.drawn.append(("operator", idname, kw.get("text")))
        return type("Props", (), {})()

    def label(self, text="", **kw):
        self.drawn.append(("label", text, kw.get("icon")))

    def template_list(self, list_type, list_id, data, prop, active_data, active_prop, **kw):
        import bpy
        assert hasattr(bpy.types, list_type) and hasattr(data, prop) and hasattr(active_data, active_prop)
        self.drawn.append(("list", list_type, prop))

    def labels(self) -> list:
        return [d[1] for d in self.drawn if d[0] == "label"]

    def draw_panel(self, panel_type, context):
        panel_type.draw(type("P", (), {"layout": self})(), context)
        return self


def status_after_open(blend, tmp, frame: int = 5, timeout: float = 120) -> str:
    """What a fresh Blender prints after opening ``blend`` and going to ``frame``: the first character's
    Status as a line ``STATUS '<text>'`` (what a farm render of that frame would meet)."""
    return run_blender_script(f"""
        import bpy, addon_utils
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        obj = next(o for o in bpy.context.scene.objects if o.deep4d.is_character)
        bpy.context.scene.frame_set({int(frame)})
        print("STATUS", repr(obj.deep4d.status))
    """, tmp=tmp, timeout=timeout)
