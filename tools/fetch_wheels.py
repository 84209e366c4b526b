"""Download the wheels that blender_manifest.toml lists into wheels/ (skipping those already there).

The manifest is the single list: each wheel's file name says its package, version, Python tag and platform,
so each is fetched with ``pip download --no-deps`` for exactly that platform.  Run by ``make wheels``.
"""
from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def manifest_wheels() -> list[Path]:
    data = tomllib.loads((ROOT / "blender_manifest.toml").read_text(encoding="utf-8"))
    return [ROOT / w for w in data.get("wheels", [])]


def pip_args(wheel: Path) -> list[str]:
    parts = wheel.name[:-len(".whl")].split("-")
    name, version, py_tag, _abi, plat = parts[0], parts[1], parts[-3], parts[-2], parts[-1]
    args = ["download", "--no-deps", "--only-binary=:all:", "-d", str(wheel.parent), f"{name}=={version}"]
    if plat != "any":
        args += ["--platform", plat.split(".")[0], "--implementation", "cp"]
        if py_tag.startswith("cp"):
            args += ["--python-version", py_tag[2:]]
        if _abi not in ("none",):
            args += ["--abi", _abi]
    return args


def main() -> int:
    wheels = manifest_wheels()
    missing = [w for w in wheels if not w.is_file()]
    for w in missing:
        print(f"fetching {w.name}", flush=True)
        subprocess.run([sys.executable, "-m", "pip", "-q", *pip_args(w)], check=True)
        if not w.is_file():
            print(f"error: pip did not produce {w.name}; fix the name in blender_manifest.toml", file=sys.stderr)
            return 1
    print(f"wheels: {len(wheels)} listed, {len(missing)} fetched, all present in {ROOT / 'wheels'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
