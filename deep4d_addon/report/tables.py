"""The report's Table 1 (the paper's quality table) read from an eval JSON: nothing is recomputed.

:func:`table1` turns ``python -m deep4d_addon eval MODEL CAPTURE --json`` into rows, one per sequence and
split (train, val, test; then the whole capture), each with the model and every baseline eval reported for
that group: mesh RMSE / std / Hausdorff and stretch (p99.9, share of edges over 2x) for the shape, texture
MSE / SSIM / PSNR for the appearance, and the captured meshes' own stretch as the reference.  Figures keep
eval's units (metres, [0, 1] RGB, dB); the HTML page formats them.
"""
from __future__ import annotations

from ..core.errors import Deep4DError

SPLITS = ("train", "val", "test")
MESH_KEYS = ("mesh_rmse", "mesh_std", "mesh_hausdorff")
TEXTURE_KEYS = ("tex_mse", "tex_ssim", "tex_psnr")
# Table 1's columns: (key, heading, unit shown, scale from eval's unit, digits, better: "low" | "high").
COLUMNS = (
    ("mesh_rmse", "RMSE", "mm", 1000.0, 2, "low"),
    ("mesh_std", "std", "mm", 1000.0, 2, "low"),
    ("mesh_hausdorff", "Hausdorff", "mm", 1000.0, 2, "low"),
    ("stretch_p99_9", "stretch p99.9", "", 1.0, 3, "low"),
    ("stretch_over_2x", "edges over 2x", "%", 100.0, 3, "low"),
    ("tex_mse", "texture MSE", "x1e-4", 1e4, 3, "low"),
    ("tex_ssim", "SSIM", "", 1.0, 4, "high"),
    ("tex_psnr", "PSNR", "dB", 1.0, 2, "high"),
)
MODEL = "model"
CAPTURE = "capture"


def _figures(group: dict | None) -> dict:
    """The Table 1 figures of one eval group ({"mesh_rmse": ..., "stretch": {...}, "tex_psnr": ...})."""
    if not isinstance(group, dict):
        return {}
    out = {k: group[k] for k in (*MESH_KEYS, *TEXTURE_KEYS) if isinstance(group.get(k), (int, float))}
    st = group.get("stretch")
    if isinstance(st, dict):
        if isinstance(st.get("p99_9"), (int, float)):
            out["stretch_p99_9"] = st["p99_9"]
        if isinstance(st.get("over_2x"), (int, float)):
            out["stretch_over_2x"] = st["over_2x"]
    if isinstance(group.get("frames"), int):
        out["frames"] = group["frames"]
    return out


def _stretch_only(st: dict | None) -> dict:
    return _figures({"stretch": st}) if isinstance(st, dict) else {}


def _group(ev: dict, sequence: str | None, split: str) -> dict | None:
    """The model's group of eval for (sequence or the whole capture, split)."""
    if sequence is None:
        return (ev.get("overall") or {}).get(split)
    return ((ev.get("sequences") or {}).get(sequence) or {}).get(split)


def _baseline_group(b: dict, sequence: str | None, split: str) -> dict | None:
    if sequence is None:
        return b.get(split)
    return ((b.get("sequences") or {}).get(sequence) or {}).get(split)


def _capture_group(ev: dict, sequence: str | None, split: str) -> dict | None:
    cs = ev.get("capture_stretch") or {}
    if sequence is None:
        return (cs.get("overall") or {}).get(split)
    return ((cs.get("sequences") or {}).get(sequence) or {}).get(split)


def table1(ev: dict) -> dict:
    """Table 1 of an eval report: ``{"columns": [...], "methods": {name: what it is}, "rows": [{"sequence"
    (None: the whole capture), "split", "frames", "methods": {name: {column key: value}}}]}``; the model is
    ``"model"``, the captured meshes' stretch ``"capture"``, the baselines by eval's names.  Groups with no
    frames are left out.  Raises one line when ``ev`` is not an eval report."""
    if not isinstance(ev, dict) or not isinstance(ev.get("overall"), dict) or "sequences" not in ev:
        raise Deep4DError("not an eval report (no 'overall' and 'sequences'): make it with "
                          "python -m deep4d_addon eval MODEL_DIR CAPTURE --json")
    baselines = {n: b for n, b in (ev.get("baselines") or {}).items() if isinstance(b, dict)}
    methods = {MODEL: f"Deep4D ({ev.get('variant', 'model')})", CAPTURE: "the captured meshes (stretch only)"}
    for name, b in baselines.items():
        methods[name] = str(b.get("model") or b.get("input") or name)
    rows = []
    for sequence in [*sorted(ev.get("sequences") or {}), None]:
        for split in SPLITS:
            model = _figures(_group(ev, sequence, split))
            if not model.get("frames"):
                continue
            by = {MODEL: model}
            cap = _stretch_only(_capture_group(ev, sequence, split))
            if cap:
                by[CAPTURE] = cap
            for name, b in baselines.items():
                figs = _figures(_baseline_group(b, sequence, split))
                figs.pop("frames", None)
                if figs:
                    by[name] = figs
            rows.append({"sequence": sequence, "split": split, "frames": model["frames"], "methods": by})
    return {"columns": [{"key": k, "heading": h, "unit": u, "scale": s, "digits": d, "better": b}
                        for k, h, u, s, d, b in COLUMNS],
            "methods": methods, "rows": rows}


def best_baseline(row: dict, key: str, better: str = "low") -> tuple[str | None, float | None]:
    """(name, value) of the strongest baseline in a Table 1 row by ``key`` (the model and the capture aside)."""
    found = [(n, f[key]) for n, f in row["methods"].items() if n not in (MODEL, CAPTURE) and key in f]
    if not found:
        return None, None
    return (min if better == "low" else max)(found, key=lambda nv: nv[1])
