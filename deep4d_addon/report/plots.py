"""The report's plots, drawn with matplotlib in the training Python (imported here only, lazily: the engine
and Blender never need it): the training curves of each part, from model.json's ``training.history``."""
from __future__ import annotations

import os
from pathlib import Path

from ..core.errors import Deep4DError

MISSING = "the report's plots need matplotlib in this Python (pip install matplotlib)"


def _figure(width_in: float, height_in: float):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as e:
        raise Deep4DError(MISSING) from e
    fig = Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig, path) -> str:
    """Write ``fig`` as a PNG atomically (a temporary name in the same folder, then renamed)."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.part.png")
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return str(path)


def _series(history: list, key: str) -> tuple[list, list]:
    xs, ys = [], []
    for rec in history or []:
        if isinstance(rec, dict) and isinstance(rec.get(key), (int, float)) and isinstance(rec.get("epoch"), int):
            xs.append(rec["epoch"])
            ys.append(rec[key])
    return xs, ys


def training_curves(manifest: dict, path) -> str | None:
    """Training loss and validation figure per epoch, one panel per part (shape: loss and validation RMSE in
    mm; appearance: loss and validation MSE, its resolution stages marked), log scale; None when model.json
    has no history (a model trained before the report existed)."""
    shape = (manifest.get("training") or {}).get("history") or []
    app = ((manifest.get("appearance") or {}).get("training") or {}).get("history") or []
    parts = [p for p in (("shape", shape), ("appearance", app)) if p[1]]
    if not parts:
        return None
    fig = _figure(5.2 * len(parts), 3.4)
    axes = fig.subplots(1, len(parts), squeeze=False)[0]
    for ax, (name, hist) in zip(axes, parts):
        x, loss = _series(hist, "loss")
        ax.plot(x, loss, color="#3b6fb6", label="training loss")
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel("training loss")
        ax.set_title("Pose2Shape" if name == "shape" else "Pose2Appearance")
        twin = ax.twinx()
        if name == "shape":
            xv, yv = _series(hist, "val_rmse")
            twin.plot(xv, [1000 * y for y in yv], color="#d0562c", label="validation RMSE (mm)")
            twin.set_ylabel("validation RMSE (mm)")
        else:
            xv, yv = _series(hist, "val_mse")
            twin.plot(xv, yv, color="#d0562c", label="validation MSE")
            twin.set_ylabel("validation MSE")
            last = None
            for rec in hist:
                stage = rec.get("stage") if isinstance(rec, dict) else None
                if stage and stage != last and isinstance(rec.get("epoch"), int):
                    ax.axvline(rec["epoch"], color="#999999", lw=0.6, ls=":")
                    ax.text(rec["epoch"], 1.0, f" {stage}", transform=ax.get_xaxis_transform(), fontsize=7,
                            va="top", color="#555555")
                    last = stage
            if yv and min(yv) > 0:
                twin.set_yscale("log")
        lines = ax.get_lines()[:1] + twin.get_lines()[:1]
        ax.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="upper right")
    return save(fig, path)
