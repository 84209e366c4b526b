"""The report's HTML page: one self-contained file (the pictures inlined as PNG data), readable offline and
mailable; every figure comes from the report's JSON (:mod:`.build`), formatted here and nowhere else."""
from __future__ import annotations

import base64
import html
from pathlib import Path

from . import tables

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1280px;
color:#1d1d1f;padding:0 1em;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{margin-top:1.8em;border-bottom:1px solid #ddd;padding-bottom:.2em}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.86em}
th,td{padding:.25em .6em;border-bottom:1px solid #e6e6e6;text-align:right;white-space:nowrap}
th{background:#f4f5f7;text-align:center}td.name,th.name{text-align:left}
tr.model td{background:#eef5ff;font-weight:600}tr.capture td{color:#666;font-style:italic}
td.best{text-decoration:underline}.note{color:#555;font-size:.9em}.missing{color:#a33}
img{max-width:100%;height:auto;border:1px solid #eee;margin:.4em 0}details{margin:.4em 0}
summary{cursor:pointer;font-weight:600}code{background:#f4f5f7;padding:0 .25em}
"""


def _e(text) -> str:
    return html.escape(str(text), quote=True)


def _fmt(value, col: dict) -> str:
    if value is None:
        return "–"
    return f"{value * col['scale']:.{col['digits']}f}"


def _img(path, alt: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{data}">'


def _bytes(n) -> str:
    if n is None:
        return "–"
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.2f} {unit}"
    return f"{n} B"


def table1_html(t1: dict, row: dict) -> str:
    """One group of Table 1 (a sequence or the whole capture, one split): a method a line."""
    cols = [c for c in t1["columns"] if any(c["key"] in f for f in row["methods"].values())]
    best = {c["key"]: tables.best_baseline(row, c["key"], c["better"])[0] for c in cols}
    head = "".join(f"<th>{_e(c['heading'])}{' (' + _e(c['unit']) + ')' if c['unit'] else ''}</th>" for c in cols)
    lines = [f"<table><tr><th class=name>method</th>{head}</tr>"]
    order = [tables.MODEL, tables.CAPTURE] + [n for n in row["methods"] if n not in (tables.MODEL, tables.CAPTURE)]
    for name in order:
        figs = row["methods"].get(name)
        if figs is None:
            continue
        cls = {"model": "model", "capture": "capture"}.get(name, "")
        cells = "".join(f"<td{' class=best' if best[c['key']] == name else ''}>{_fmt(figs.get(c['key']), c)}</td>"
                        for c in cols)
        title = _e(t1["methods"].get(name, name))
        lines.append(f'<tr class="{cls}"><td class=name title="{title}">{_e(name)}</td>{cells}</tr>')
    lines.append("</table>")
    return "\n".join(lines)


def _table1_section(rep: dict) -> str:
    t1 = rep["table1"]
    out = ["<h2>Table 1: quality</h2>",
           "<p class=note>From the eval report (<code>eval --json</code>), not recomputed. The model's row is "
           "shaded; the strongest baseline of each column is underlined; the capture's row is the captured "
           "meshes' own stretch (the reference a decoder should match). Held-out frames (val, test) were never "
           "trained on.</p>"]
    whole = [r for r in t1["rows"] if r["sequence"] is None]
    for r in whole:
        out.append(f"<h3>whole capture, {_e(r['split'])} ({r['frames']} frames)</h3>")
        out.append(table1_html(t1, r))
    for r in (r for r in t1["rows"] if r["sequence"] is not None):
        out.append(f"<details><summary>{_e(r['sequence'])}, {_e(r['split'])} ({r['frames']} frames)</summary>")
        out.append(table1_html(t1, r))
        out.append("</details>")
    return "\n".join(out)


def _table2_section(rep: dict) -> str:
    t2 = rep["table2"]
    m = t2["model"]
    tex = "x".join(str(v) for v in t2["texture_size"]) if t2.get("texture_size") else "none"
    out = ["<h2>Table 2: size</h2>",
           f"<p>{t2['vertices']:,} vertices, {t2['faces']:,} triangles, {t2['frames']:,} frames, texture "
           f"{tex}. Every size is measured on this capture and this model folder.</p>",
           "<table><tr><th class=name>original</th><th>meshes</th><th>textures</th><th>total</th>"
           "<th>÷ model folder</th><th>÷ playback files</th><th class=name>how</th></tr>"]
    for o in t2["originals"]:
        ratio = (lambda r: "–" if r is None else f"{r:.1f}x")
        note = _e(o.get("note") or "")
        cls = " class=missing" if o["bytes"] is None else ""
        out.append(f"<tr><td class=name>{_e(o['name'])}</td><td>{_bytes(o['mesh_bytes'])}</td>"
                   f"<td>{_bytes(o['texture_bytes'])}</td><td>{_bytes(o['bytes'])}</td>"
                   f"<td>{ratio(o['ratio_folder'])}</td><td>{ratio(o['ratio_playback'])}</td>"
                   f"<td class=name><span{cls}>{note}</span></td></tr>")
    out.append("</table>")
    out.append("<table><tr><th class=name>model file</th><th>size</th></tr>")
    for name, n in m["files"].items():
        out.append(f"<tr><td class=name>{_e(name)}</td><td>{_bytes(n)}</td></tr>")
    out.append(f"<tr class=model><td class=name>whole folder</td><td>{_bytes(m['folder_bytes'])}</td></tr>"
               f"<tr><td class=name>playback files ({_e(', '.join(m['playback_files']))})</td>"
               f"<td>{_bytes(m['playback_bytes'])}</td></tr>"
               f"<tr><td class=name>encoder (for the mocap drive)</td><td>{_bytes(m['encoder_bytes'])}</td></tr>"
               "</table>")
    return "\n".join(out)


def _pictures_section(rep: dict, out_dir: Path) -> str:
    out = ["<h2>Pictures</h2>"]
    for p in rep["pictures"]:
        out.append(f"<h3>{_e(p['title'])}</h3>")
        if p.get("note"):
            out.append(f"<p class=note>{_e(p['note'])}</p>")
        if p.get("file"):
            out.append(_img(out_dir / p["file"], p["title"]))
        else:
            out.append(f"<p class=missing>{_e(p.get('missing', 'not made'))}</p>")
    return "\n".join(out)


def summary_lines(rep: dict) -> list[str]:
    """The page's first lines, in words: the model on held-out frames of the whole capture beside the strongest
    baseline and the classic rig, its texture beside the best texture baseline, and the size against each
    original (the figures are Table 1's and Table 2's, nothing else)."""
    lines = []
    for row in rep["table1"]["rows"]:
        if row["sequence"] is not None or row["split"] not in ("val", "test"):
            continue
        m = row["methods"]["model"]
        text = f"{row['split']} ({row['frames']} held-out frames): mesh RMSE {1000 * m['mesh_rmse']:.2f} mm"
        name, value = tables.best_baseline(row, "mesh_rmse", "low")
        if name:
            text += f" (strongest baseline {name} {1000 * value:.2f} mm, {m['mesh_rmse'] / value:.2f}x"
            rig = row["methods"].get("lbs_classic", {}).get("mesh_rmse")
            text += f"; classic LBS {1000 * rig:.2f} mm)" if rig and name != "lbs_classic" else ")"
        if m.get("tex_psnr") is not None:
            tname, tvalue = tables.best_baseline(row, "tex_psnr", "high")
            text += f"; texture {m['tex_psnr']:.2f} dB" + (f" (best baseline {tname} {tvalue:.2f} dB)" if tname else "")
        lines.append(text)
    sized = [f"{o['ratio_folder']:.1f}x smaller than {o['name']}" if o["ratio_folder"] >= 1 else
             f"{1 / o['ratio_folder']:.1f}x larger than {o['name']}"
             for o in rep["table2"]["originals"] if o.get("ratio_folder")]
    if sized:
        lines.append(f"the model folder ({_bytes(rep['table2']['model']['folder_bytes'])}) is " + ", ".join(sized))
    return lines


def write_page(rep: dict, out_dir: Path, path: Path) -> None:
    """``report.html`` for the report ``rep`` whose pictures are in ``out_dir``."""
    head = rep["model"]
    parts = [f"<!doctype html><html lang=en><head><meta charset=utf-8><title>Deep4D report: {_e(head['name'])}"
             f"</title><style>{CSS}</style></head><body>",
             f"<h1>Deep4D report: {_e(head['name'])}</h1>",
             f"<p class=note>Model <code>{_e(head['path'])}</code> ({_e(head['variant'])}, parts "
             f"{_e(', '.join(head['parts']))}), capture <code>{_e(rep['capture']['path'])}</code>; made "
             f"{_e(rep['created'])} by Deep4D {_e(rep['deep4d'])} in {rep['seconds']['total']:.0f} s.</p>",
             "<ul>" + "".join(f"<li>{_e(line)}</li>" for line in summary_lines(rep)) + "</ul>",
             _table1_section(rep), _table2_section(rep), _pictures_section(rep, out_dir), "</body></html>"]
    from ..core.fileio import atomic_open
    with atomic_open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write("\n".join(parts))
