"""The built extension zip: validates, keeps dev files out, installs through Blender's own extension machinery
into a temporary user repository, enables as ``bl_ext.<repo>.deep4d``, and survives a disable/enable trip."""
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

from _support import ROOT, run_blender_script

pytestmark = pytest.mark.slow        # builds the zips, installs one in a fresh Blender process


def blender_ext() -> Path:
    return next(Path(sysconfig.get_paths()["purelib"], "bpy").glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))


def manifest():
    return tomllib.loads((ROOT / "blender_manifest.toml").read_text())


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    missing = [w for w in manifest()["wheels"] if not (ROOT / w).is_file()]
    assert not missing, f"wheels missing (run `make wheels`): {missing[:3]}"
    out = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, str(blender_ext()), "validate", str(ROOT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([sys.executable, str(blender_ext()), "build", "--source-dir", str(ROOT), "--output-dir",
                        str(out), "--split-platforms"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def test_one_zip_per_platform_with_its_wheels_only(built):
    m = manifest()
    assert m["id"] == "deep4d" and m["blender_version_min"] == "4.2.0"
    zips = {p.name for p in built.glob("*.zip")}
    assert zips == {f"deep4d-{m['version']}-{p.replace('-', '_')}.zip" for p in m["platforms"]}
    with zipfile.ZipFile(built / f"deep4d-{m['version']}-linux_x64.zip") as z:
        names = z.namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names and "deep4d_addon/io/capture.py" in names
    assert not [n for n in names if n.startswith(("tests/", "bench/", ".venv/", ".git/", "tools/", "scripts/"))]
    assert not [n for n in names if n.endswith(".pyc")]
    wheels = [n for n in names if n.endswith(".whl")]
    ort = [w for w in wheels if "onnxruntime" in w]
    assert len(ort) == 2 and all("manylinux" in w for w in ort)
    assert any("cp311" in w for w in ort) and any("cp313" in w for w in ort)
    assert not [w for w in wheels if "win_amd64" in w or "macosx" in w]


def test_zip_installs_enables_and_round_trips(built, tmp_path):
    zip_path = next(built.glob("*linux_x64.zip"))
    out = run_blender_script(f"""
        import bpy, addon_utils
        bpy.ops.wm.read_factory_settings(use_empty=True)
        repo_dir = {str(tmp_path / 'repo')!r}
        repo = bpy.context.preferences.extensions.repos.new(name="deep4d_test", module="deep4d_test",
                                                            custom_directory=repo_dir, source='USER')
        r = bpy.ops.extensions.package_install_files(filepath={str(zip_path)!r}, repo="deep4d_test",
                                                     enable_on_install=True)
        assert r == {{'FINISHED'}}, r
        mod = "bl_ext.deep4d_test.deep4d"
        assert mod in bpy.context.preferences.addons.keys(), list(bpy.context.preferences.addons.keys())
        assert hasattr(bpy.ops.deep4d, "import_capture") and hasattr(bpy.types, "DEEP4D_PT_main")
        prefs = bpy.context.preferences.addons[mod].preferences
        assert hasattr(prefs, "training_python")
        import importlib
        engine = importlib.import_module(mod + ".deep4d_addon.io.capture")
        assert engine.FORMAT == "deep4d-capture"
        addon_utils.disable(mod, default_set=True)
        assert not hasattr(bpy.types, "DEEP4D_PT_main") and not hasattr(bpy.types.Object, "deep4d")
        addon_utils.enable(mod, default_set=True)
        assert hasattr(bpy.types, "DEEP4D_PT_main") and hasattr(bpy.types.Object, "deep4d")
        n = sum(getattr(h, "__module__", "").startswith(mod) for h in bpy.app.handlers.frame_change_pre)
        assert n == 1, n
        print("EXTENSION-OK")
    """, tmp=tmp_path)
    assert "EXTENSION-OK" in out
