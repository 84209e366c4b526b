"""The JSON-lines events the engine prints, defined once: their keys, one way to print them, one way to read them.

Commands run with ``--json-progress`` (``train`` always) print one JSON object a line on stdout, each with an
``"event"`` key; the Blender add-on (``jobs.py``) reads them.  The names and keys below are public API: a key
may be added, none renamed or removed.

========== =============================================================================================
event      keys (required; *optional*)
========== =============================================================================================
progress   ``stage``, ``done``, ``total``; *part* (training's texture read), *eta_s* (seconds left, while
           ``done < total``), *elapsed_s* (seconds the stage took, once ``done == total``)
start      ``part``, ``capture``, ``model_dir``, ``device``, ``epochs``, ``start_epoch``, ``frames``
           (``{"train": n, "val": n}``), ``deep4d``, ``torch``; shape: ``variant``, ``preset``,
           ``world_size``, ``vertices``, ``joints``, ``pca_components``; appearance: ``widths``, ``arch``,
           ``texture_size``, ``lods``, ``map_res``, ``stages``, ``parameters``, ``threads``, ``read_seconds``
epoch      ``part``, ``epoch`` (1-based), ``epochs``, ``loss``, ``recon``, ``best_epoch``, ``lr``, ``eta_s``,
           ``elapsed_s``; shape: ``kl``, ``val_rmse`` (metres), ``best_val_rmse``; appearance: ``stage``
           (``"64x64"``), ``fade``, ``val_mse``, ``val_psnr`` (dB), ``best_val_psnr``
checkpoint ``part``, ``epoch``, ``path``
stopped    ``part``, ``epoch``, ``reason`` (``"early stopping"`` or ``"epochs"``), ``best_epoch``
cancelled  ``signal`` (``"SIGTERM"``, ``"SIGINT"`` or ``"request"``: a ``cancel`` line on stdin or its end);
           training adds ``part``, ``epoch`` and ``checkpoint`` (the path of the checkpoint it saved)
warning    ``message``; *part*, *kind* (``"near_duplicates"``: held-out frames with a near-identical
           training frame, see ``metrics.near_duplicates``)
result     the command's result (each command's own keys); the last line, exit status 0
========== =============================================================================================

:func:`emit` prints one; :func:`check_event` says whether an object follows this schema (tests run it on
what commands print); :func:`progress_fraction` and :func:`progress_text` turn an event into the progress bar
and the one line of text that the CLI's console output, Blender's console and the add-on's panel all show.
"""
from __future__ import annotations

import json
import os
import sys

PARTS = ("shape", "appearance")
SIGNALS = ("SIGTERM", "SIGINT", "request")
STOP_REASONS = ("early stopping", "epochs")

# Value kinds.
INT, NUM, STR, LIST, DICT = "int", "number", "string", "list", "object"
OPT_NUM, OPT_INT, OPT_STR = "number or null", "int or null", "string or null"


class Spec:
    """One event: required and optional keys -> value kind; per training part, more of each."""

    def __init__(self, required: dict, optional: dict | None = None, *, by_part: dict | None = None,
                 open_keys: bool = False):
        self.required = dict(required)
        self.optional = dict(optional or {})
        self.by_part = {p: (dict(r), dict(o)) for p, (r, o) in (by_part or {}).items()}
        self.open_keys = open_keys       # other keys allowed (``result``)

    def keys_for(self, part) -> tuple[dict, dict]:
        req, opt = dict(self.required), dict(self.optional)
        extra_req, extra_opt = self.by_part.get(part, ({}, {}))
        req.update(extra_req)
        opt.update(extra_opt)
        return req, opt


SCHEMA = {
    "progress": Spec({"stage": STR, "done": INT, "total": INT},
                     {"part": STR, "eta_s": NUM, "elapsed_s": NUM}),
    "start": Spec({"part": STR, "capture": STR, "model_dir": STR, "device": STR, "epochs": INT,
                   "start_epoch": INT, "frames": DICT, "deep4d": STR, "torch": STR},
                  by_part={"shape": ({"variant": STR, "preset": STR, "world_size": INT, "vertices": INT,
                                      "joints": INT, "pca_components": OPT_INT}, {}),
                           "appearance": ({"widths": STR, "arch": STR, "texture_size": INT, "lods": LIST,
                                           "stages": LIST, "parameters": INT, "threads": INT,
                                           "read_seconds": NUM}, {"map_res": OPT_INT})}),
    "epoch": Spec({"part": STR, "epoch": INT, "epochs": INT, "loss": NUM, "recon": NUM, "best_epoch": INT,
                   "lr": NUM, "eta_s": NUM, "elapsed_s": NUM},
                  by_part={"shape": ({"kl": NUM, "val_rmse": NUM, "best_val_rmse": NUM}, {}),
                           "appearance": ({"stage": STR, "fade": NUM, "val_mse": NUM, "val_psnr": NUM,
                                           "best_val_psnr": OPT_NUM}, {})}),
    "checkpoint": Spec({"part": STR, "epoch": INT, "path": STR}),
    "stopped": Spec({"part": STR, "epoch": INT, "reason": STR, "best_epoch": INT}),
    "cancelled": Spec({"signal": STR}, {"part": STR, "epoch": INT, "checkpoint": STR}),
    "warning": Spec({"message": STR}, {"part": STR, "kind": STR}),
    "result": Spec({}, open_keys=True),
}
EVENTS = tuple(SCHEMA)


def emit(obj: dict, stream=None, indent: int | None = None) -> None:
    """Print one event as a JSON line (stdout by default; ``indent``: a JSON document for people) and flush, so a
    reading parent sees it now.

    When nobody reads stdout any more (the parent died: its end of the pipe is closed), the line is dropped and
    stdout goes to the null device from then on, and a child that its parent manages (``cancel.STDIN_ENV``)
    stops at its next cancel point, with its checkpoint, as when its stdin ends: the two pipes close together
    when Blender is closed, and whichever the child notices first must not lose the training."""
    stream = stream or sys.stdout
    try:
        stream.write(json.dumps(obj, indent=indent) + "\n")
        stream.flush()
    except BrokenPipeError:
        if stream is not sys.stdout:
            raise
        from . import cancel
        _silence_stdout()
        cancel.parent_gone("by the end of stdout (the parent process is gone)")


def _silence_stdout() -> None:
    """Point file descriptor 1 at the null device, so later writes (and the flush at exit) do not fail."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def _is_kind(value, kind: str) -> bool:
    if kind.endswith(" or null"):
        if value is None:
            return True
        kind = kind[:-len(" or null")]
    if kind == INT:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == NUM:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == STR:
        return isinstance(value, str)
    if kind == LIST:
        return isinstance(value, list)
    if kind == DICT:
        return isinstance(value, dict)
    raise ValueError(f"unknown value kind {kind!r}")


def event_problems(obj) -> list[str]:
    """What is wrong with ``obj`` as an event (empty: it follows the schema)."""
    if not isinstance(obj, dict):
        return [f"not a JSON object: {obj!r}"]
    name = obj.get("event")
    if name not in SCHEMA:
        return [f"unknown event {name!r} (known: {', '.join(EVENTS)})"]
    spec = SCHEMA[name]
    part = obj.get("part")
    problems = []
    if "part" in obj and part not in PARTS:
        problems.append(f"{name}: part {part!r} is not one of {', '.join(PARTS)}")
    required, optional = spec.keys_for(part)
    for key, kind in required.items():
        if key not in obj:
            problems.append(f"{name}: missing {key!r}")
        elif not _is_kind(obj[key], kind):
            problems.append(f"{name}: {key!r} should be a {kind}, not {obj[key]!r}")
    for key, kind in optional.items():
        if key in obj and not _is_kind(obj[key], kind):
            problems.append(f"{name}: {key!r} should be a {kind}, not {obj[key]!r}")
    if not spec.open_keys:
        unknown = sorted(set(obj) - set(required) - set(optional) - {"event"})
        if unknown:
            problems.append(f"{name}: keys not in the schema: {', '.join(map(repr, unknown))}")
    if name == "cancelled" and obj.get("signal") not in SIGNALS:
        problems.append(f"cancelled: signal {obj.get('signal')!r} is not one of {', '.join(SIGNALS)}")
    if name == "stopped" and obj.get("reason") not in STOP_REASONS:
        problems.append(f"stopped: reason {obj.get('reason')!r} is not one of {', '.join(STOP_REASONS)}")
    return problems


def check_event(obj) -> str:
    """Raise ValueError naming every problem unless ``obj`` follows the schema; returns the event's name."""
    problems = event_problems(obj)
    if problems:
        raise ValueError("; ".join(problems))
    return obj["event"]


def progress_fraction(event: dict) -> float | None:
    """How far the work is (0..1) after ``event``; None for events that do not move the bar."""
    kind = event.get("event")
    if kind == "progress":
        total = event.get("total") or 0
        return float(event.get("done", 0)) / total if total else 0.0
    if kind == "epoch":
        epochs = event.get("epochs") or 0
        return float(event.get("epoch", 0)) / epochs if epochs else 0.0
    return None


def _seconds(value) -> str:
    return f"{float(value):.0f} s"


def progress_text(event: dict) -> str:
    """The one line that says where the work is, e.g. ``shape epoch 3/200, validation 4.2 mm, 31 s left``
    or ``import 12/40, 5 s left``; "" for an object that is not a known event."""
    kind = event.get("event")
    part = event.get("part")
    lead = f"{part} " if part else ""
    if kind == "progress":
        stage, done, total = event.get("stage", ""), event.get("done", 0), event.get("total") or 0
        msg = lead + (f"{stage} {done}/{total}" if total else stage)
        if total and done >= total and event.get("elapsed_s") is not None:
            msg += f" in {float(event['elapsed_s']):.1f} s"
        elif event.get("eta_s") is not None:
            msg += f", {_seconds(event['eta_s'])} left"
        return msg
    if kind == "epoch":
        msg = lead + f"epoch {event.get('epoch')}/{event.get('epochs') or 0}"
        if event.get("stage"):
            msg += f" ({event['stage']})"
        if event.get("val_rmse") is not None:
            msg += f", validation {1000 * float(event['val_rmse']):.1f} mm"
        if event.get("val_psnr") is not None:
            msg += f", validation {float(event['val_psnr']):.1f} dB"
        if event.get("eta_s") is not None:
            msg += f", {_seconds(event['eta_s'])} left"
        return msg
    if kind == "start":
        start, epochs = event.get("start_epoch") or 0, event.get("epochs")
        if epochs is None:
            return lead + "starting"
        return lead + (f"resuming at epoch {start}/{epochs}" if start else f"starting, {epochs} epochs")
    if kind == "warning":
        return lead + f"warning: {event.get('message', '')}"
    if kind == "checkpoint":
        return lead + f"checkpoint saved at epoch {event.get('epoch')}"
    if kind == "stopped":
        return lead + (f"stopped at epoch {event.get('epoch')} ({event.get('reason')}), best epoch "
                       f"{event.get('best_epoch')}")
    if kind == "cancelled":
        msg = lead + "cancelled"
        if event.get("epoch") is not None:
            msg += f" at epoch {event['epoch']}"
        if event.get("checkpoint"):
            msg += ", checkpoint saved"
        return msg
    if kind == "result":
        return "done"
    return ""
