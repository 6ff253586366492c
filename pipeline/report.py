"""The run's ``report.html``: one self-contained page a user can open from ``file://``.

What it shows, all read from the run folder and the run document (``run.json``
as a dict): the status and total time; the route and why (the planner's route
table); the fallbacks the run took, in a box; the stages' warnings; per-stage
backend, cache state, time and peak memory; the model renders (PNGs embedded as
``data:`` URIs); the model summary and landmark table from ``model/``; each
simulation's PNGs and CSV tables. No script, no font, no external resource.

No patient identifiers: the report names inputs by their kind (``ct``,
``photos.frontal``, ...), never by path, and every input or output path that
appears in free text (warnings, reasons, fallbacks) is replaced by a
placeholder such as ``<inputs.ct>``.

This module only reads files: no image or mesh processing, stdlib only.
"""

from __future__ import annotations

import base64
import csv
import json
import re
from collections.abc import Iterable, Sequence
from html import escape
from pathlib import Path
from typing import Any

from pipeline.atomic import write_text_atomic
from pipeline.privacy import Redactor, config_paths

__all__ = ["write_report"]

REPORT_NAME = "report.html"
MAX_TABLE_ROWS = 500
_FRAME_PNG = re.compile(r"^frame_\d+\.png$")

_CSS = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif;
       color: #1d2330; background: #f6f7f9; margin: 0; }
main { max-width: 1180px; margin: 0 auto; padding: 24px 28px 48px; background: #fff; }
h1 { font-size: 26px; margin: 0 0 4px; }
h2 { font-size: 19px; margin: 30px 0 10px; padding-bottom: 4px; border-bottom: 2px solid #d9dee7; }
h3 { font-size: 16px; margin: 20px 0 8px; }
.sub { color: #5a6272; margin: 0 0 16px; }
.facts { display: flex; flex-wrap: wrap; gap: 10px; margin: 12px 0; }
.fact { background: #eef2f8; border-radius: 6px; padding: 8px 14px; }
.fact b { display: block; font-size: 12px; color: #5a6272; font-weight: 600; text-transform: uppercase; }
.fact span { font-size: 17px; font-weight: 600; }
.ok, .pass { color: #17723a; } .failed, .fail { color: #b3261e; } .warn { color: #8a4b08; }
table { border-collapse: collapse; margin: 6px 0 12px; font-size: 13px; }
th, td { border: 1px solid #d9dee7; padding: 4px 9px; text-align: left; vertical-align: top; }
th { background: #eef2f8; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.chosen td { background: #e3f4e8; font-weight: 600; }
.fallback { border: 3px solid #d9822b; background: #fff4e5; border-radius: 8px; padding: 10px 18px; margin: 16px 0; }
.fallback h2 { border: 0; margin: 4px 0 8px; color: #8a4b08; }
.failure { border: 3px solid #b3261e; background: #fdecea; border-radius: 8px; padding: 10px 18px; margin: 16px 0; }
.failure h2 { border: 0; margin: 4px 0 8px; color: #b3261e; } .failure .msg { white-space: pre-wrap; }
.warnings li { margin: 3px 0; }
.qc { border-radius: 8px; padding: 10px 18px; margin: 16px 0; border: 3px solid #17723a; background: #eef8f1; }
.qc.warn { border-color: #d9822b; background: #fff4e5; } .qc.fail { border-color: #b3261e; background: #fdecea; }
.qc h2 { border: 0; margin: 4px 0 8px; }
tr.fail td { background: #fbd9d5; } tr.warn td { background: #ffe9cc; } tr.skip td { color: #5a6272; }
.none { color: #5a6272; font-style: italic; }
.gallery { display: flex; flex-wrap: wrap; gap: 14px; }
figure { margin: 0; background: #fafbfc; border: 1px solid #d9dee7; border-radius: 6px; padding: 6px; }
figure img { display: block; max-width: 100%; height: auto; max-height: 340px; }
figcaption { font-size: 12px; color: #5a6272; margin-top: 4px; text-align: center; }
details { margin: 8px 0; } summary { cursor: pointer; font-weight: 600; }
code { background: #eef2f8; padding: 0 4px; border-radius: 3px; }
"""


# ---------------------------------------------------------------- redaction


def _redactor(run_doc: dict[str, Any], run_dir: Path) -> Redactor:
    """Input and output paths in free text -> placeholders (run.json is already redacted by the
    runner; a run document given otherwise, or with ``record_paths``, is redacted here)."""
    plan_inputs = (run_doc.get("plan") or {}).get("inputs") or {}
    pairs = [*config_paths(run_doc.get("config") or {}), (run_dir, "<output>")]
    pairs += [(v, f"<inputs.{k}>") for k, v in plan_inputs.items() if isinstance(v, str)]
    return Redactor(pairs)


# ---------------------------------------------------------------- html bits


def _e(text: Any) -> str:
    return escape("" if text is None else str(text), quote=True)


def _fmt(value: Any) -> str:
    if value is None or value == "":
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.2f}"
    if isinstance(value, list | tuple):
        return ", ".join(str(v) for v in value) or "–"
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True, default=str)
    return str(value)


def _is_num(value: Any) -> bool:
    if isinstance(value, int | float) and not isinstance(value, bool):
        return True
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return False
        return value.strip() != ""
    return False


def _table(
    header: Sequence[str], rows: Iterable[Sequence[Any]], row_class: Sequence[str] | None = None, red: Any = None
) -> str:
    """An HTML table; cells are formatted, escaped (and redacted if ``red`` is given)."""
    clean = red or (lambda s: s)
    out = ["<table><thead><tr>", *(f"<th>{_e(h)}</th>" for h in header), "</tr></thead><tbody>"]
    for i, row in enumerate(rows):
        cls = row_class[i] if row_class and i < len(row_class) and row_class[i] else ""
        out.append(f'<tr class="{_e(cls)}">' if cls else "<tr>")
        for cell in row:
            num = ' class="num"' if _is_num(cell) else ""
            out.append(f"<td{num}>{_e(clean(_fmt(cell)))}</td>")
        out.append("</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _figure(path: Path, caption: str) -> str:
    kind = "gif" if path.suffix.lower() == ".gif" else "png"
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (
        f'<figure><img src="data:image/{kind};base64,{data}" alt="{_e(caption)}">'
        f"<figcaption>{_e(caption)}</figcaption></figure>"
    )


def _gallery(folder: Path) -> str:
    """Every PNG under ``folder`` (recursively); a frame sequence (``frame_NNNN.png``) by its first and last frame."""
    if not folder.is_dir():
        return ""
    figs = []
    by_dir: dict[Path, list[Path]] = {}
    for p in sorted(folder.rglob("*.png")):
        if any(part.startswith(".") for part in p.relative_to(folder).parts):
            continue
        by_dir.setdefault(p.parent, []).append(p)
    for pngs in by_dir.values():
        frames = [p for p in pngs if _FRAME_PNG.match(p.name)]
        for p in pngs:
            if p in frames:
                continue
            figs.append(_figure(p, p.relative_to(folder).as_posix()))
        if frames:
            shown = [frames[0], frames[-1]] if len(frames) > 1 else frames
            for p, what in zip(shown, ("first", "last"), strict=False):
                cap = f"{p.relative_to(folder).as_posix()} ({what} of {len(frames)} frames)"
                figs.append(_figure(p, cap))
    return f'<div class="gallery">{"".join(figs)}</div>' if figs else ""


def _csv_table(path: Path, red: Any, summary: str) -> str:
    """A CSV file as a collapsed table; a per-frame file shows its last frame only."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        return f'<p class="none">{_e(path.name)} could not be read: {_e(red(exc))}</p>'
    if not rows:
        return f'<p class="none">{_e(path.name)} is empty.</p>'
    header, body = rows[0], rows[1:]
    note = ""
    if "frame" in header:
        col = header.index("frame")
        frames = [r[col] for r in body if len(r) > col and r[col].strip().lstrip("-").isdigit()]
        if frames:
            last = max(frames, key=int)
            n_frames = len(set(frames))
            body = [r for r in body if len(r) > col and r[col] == last]
            note = f" — last frame ({last}) of {n_frames}"
    total = len(body)
    if total > MAX_TABLE_ROWS:
        body = body[:MAX_TABLE_ROWS]
        note += f" — first {MAX_TABLE_ROWS} of {total} rows"
    return (
        f"<details><summary>{_e(summary)} ({total} rows{_e(note)})</summary>{_table(header, body, red=red)}</details>"
    )


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


# ---------------------------------------------------------------- sections


def _header(run_doc: dict[str, Any]) -> str:
    plan = run_doc.get("plan") or {}
    status = str(run_doc.get("status", "unknown"))
    wall = run_doc.get("wall_s")
    wall_txt = f"{float(wall):.1f} s" if _is_num(wall) else "–"
    kinds = ", ".join(sorted(plan.get("inputs") or {})) or "–"
    qc_status = str((run_doc.get("qc") or {}).get("status", "–"))
    facts = [
        ("status", f'<span class="{"ok" if status == "ok" else "failed"}">{_e(status)}</span>'),
        ("route", f"<span>{_e(plan.get('route', '–'))}</span>"),
        (
            "accuracy class",
            f"<span>{_e((run_doc.get('qc') or {}).get('accuracy_class', plan.get('accuracy_class', '–')))}</span>",
        ),
        ("model checks", f'<span class="{_e(qc_status)}">{_e(qc_status)}</span>'),
        ("total wall time", f"<span>{_e(wall_txt)}</span>"),
        ("inputs", f"<span>{_e(kinds)}</span>"),
    ]
    return (
        "<h1>headmodel run report</h1>"
        f'<p class="sub">Route <b>{_e(plan.get("route", "–"))}</b> — {_e(plan.get("route_title", ""))}</p>'
        '<div class="facts">' + "".join(f'<div class="fact"><b>{_e(k)}</b>{v}</div>' for k, v in facts) + "</div>"
    )


QC_HEADLINES = {
    "pass": "The model passed its checks",
    "warn": "The model passed its checks, with warnings",
    "fail": "The model FAILED its checks: it is written to be inspected, not used",
}


def _qc(run_dir: Path, red: Any) -> str:
    """The model's checks (``model.json``'s ``qc``) as the report's first table, worst first."""
    doc = _read_json(run_dir / "model" / "model.json")
    qc = (doc or {}).get("qc")
    if not qc:
        return ""
    status = str(qc.get("status", "pass"))
    order = {"fail": 0, "warn": 1, "pass": 2, "skip": 3}
    checks = sorted(qc.get("checks", []), key=lambda c: order.get(str(c.get("status")), 4))
    rows = [(c.get("status"), c.get("name"), c.get("value"), c.get("limit"), c.get("why")) for c in checks]
    lowered = qc.get("accuracy_class") != qc.get("route_accuracy_class")
    note = (f" The route's accuracy class {_e(qc.get('route_accuracy_class'))} is lowered to "
            f"<b>{_e(qc.get('accuracy_class'))}</b> by the failed checks." if lowered else "")  # fmt: skip
    return (
        f'<section class="qc {_e(status)}" id="checks"><h2>{_e(QC_HEADLINES.get(status, status))}</h2>'
        f"<p>{sum(c.get('status') == 'fail' for c in checks)} failed, "
        f"{sum(c.get('status') == 'warn' for c in checks)} warned, "
        f"{sum(c.get('status') == 'pass' for c in checks)} passed.{note}</p>"
        + _table(("status", "check", "value", "limit", "why"), rows, [str(r[0]) for r in rows], red=red)
        + "</section>"
    )


def _failure(run_doc: dict[str, Any], red: Any) -> str:
    err = run_doc.get("error")
    if run_doc.get("status") not in ("failed", "interrupted") or not isinstance(err, dict):
        return ""
    recs = [s for s in run_doc.get("stages") or [] if isinstance(s, dict)]
    done = [str(s.get("stage")) for s in recs if s.get("cache") not in ("failed", None)]
    stage = err.get("stage")
    where = f"in stage <b>{_e(stage)}</b>" if stage else "before any stage ran"
    if run_doc.get("status") == "interrupted":
        head = f"&#9888; This run was interrupted {where}"
    else:
        head = f"&#9888; This run failed {where}"
    kind = str(err.get("kind") or err.get("type") or "error")
    message = str(err.get("message", ""))
    file = err.get("file")
    file_txt = f"<p>The file or folder at fault: <code>{_e(red(file))}</code>.</p>" if file else ""
    ran = ", ".join(done) if done else "none"
    return (
        f'<section class="failure" id="failure"><h2>{head}</h2>'
        f'<p class="msg"><b>{_e(kind[:1].upper() + kind[1:])}.</b> {_e(red(message))}</p>{file_txt}'
        f"<p>Stages that ran before it: {_e(ran)}. The previous output, if any, is untouched; this folder "
        "keeps only the log, run.json and this report.</p></section>"
    )


def _fallback(run_doc: dict[str, Any], red: Any) -> str:
    entries = run_doc.get("fallback")
    if not entries:
        return ""
    if not isinstance(entries, list):
        entries = [entries]
    dicts = [e for e in entries if isinstance(e, dict)]
    others = [e for e in entries if not isinstance(e, dict)]
    keys: list[str] = []
    for e in dicts:
        keys += [str(k) for k in e if str(k) not in keys]
    body = ""
    if dicts:
        body += _table(keys, ([e.get(k) for k in keys] for e in dicts), red=red)
    if others:
        body += "<ul>" + "".join(f"<li>{_e(red(_fmt(o)))}</li>" for o in others) + "</ul>"
    return (
        '<section class="fallback" id="fallback"><h2>&#9888; Fallback: this run did not take its first route</h2>'
        f"{body}</section>"
    )


def _route(run_doc: dict[str, Any], red: Any) -> str:
    plan = run_doc.get("plan") or {}
    rows = plan.get("routes") or []
    out = ["<h2>Route and why</h2>"]
    out.append(
        f"<p>Chosen route <b>{_e(plan.get('route', '–'))}</b> ({_e(plan.get('route_title', ''))}), "
        f"accuracy class <b>{_e(plan.get('accuracy_class', '–'))}</b>. "
        "The planner takes the most accurate route whose inputs exist:</p>"
    )
    failed_at = (run_doc.get("error") or {}).get("stage") if run_doc.get("status") != "ok" else None
    ended = "interrupted" if run_doc.get("status") == "interrupted" else "failed"

    def status(r: dict[str, Any]) -> Any:
        if run_doc.get("status") in ("failed", "interrupted") and r.get("status") == "CHOSEN":
            return f"chosen; the run {ended}" + (f" in stage {failed_at}" if failed_at else "")
        return r.get("status")

    if rows:
        out.append(
            _table(
                ("route", "needs", "missing", "status", "reason"),
                ([r.get("route"), r.get("needs"), r.get("missing"), status(r), r.get("reason")] for r in rows),
                row_class=["chosen" if r.get("route") == plan.get("route") else "" for r in rows],
                red=red,
            )
        )
    else:
        out.append('<p class="none">The run document has no route table.</p>')
    out.append(_series(run_doc, red))
    return "".join(out)


def _series(run_doc: dict[str, Any], red: Any) -> str:
    """Which series of the CT folder was read and why, and why not the others (``read_dicom``'s summary)."""
    for st in run_doc.get("stages") or []:
        lines = ((st.get("summary") or {}).get("ct_volume") or {}).get("series")
        if lines:
            items = "".join(f"<li>{_e(red(str(x)))}</li>" for x in lines)
            return f"<h3>The CT series</h3><ul>{items}</ul>"
    return ""


def _warnings(run_doc: dict[str, Any], red: Any) -> str:
    seen: dict[str, list[str]] = {}
    for w in run_doc.get("warnings") or []:  # the run's own (its cache, its run file's unused blocks)
        seen.setdefault(str(w), ["run"])
    for rec in run_doc.get("stages") or []:
        for w in rec.get("warnings") or []:
            stages = seen.setdefault(str(w), [])
            if rec.get("stage") not in stages:
                stages.append(str(rec.get("stage")))
    out = [f"<h2>Warnings ({len(seen)})</h2>"]
    if not seen:
        out.append('<p class="none">No stage reported a warning.</p>')
    else:
        out.append('<ul class="warnings">')
        out += [f"<li><code>{_e(', '.join(st))}</code> {_e(red(w))}</li>" for w, st in seen.items()]
        out.append("</ul>")
    return "".join(out)


def _stages(run_doc: dict[str, Any]) -> str:
    recs = run_doc.get("stages") or []
    out = ["<h2>Stages</h2>"]
    if not recs:
        return out[0] + '<p class="none">No stage ran.</p>'
    rows = []
    for r in recs:
        rows.append(
            [
                r.get("stage"),
                r.get("backend") or "–",
                r.get("cache", "–"),
                r.get("wall_s"),
                r.get("compute_wall_s") if r.get("cache") == "hit" else None,
                r.get("peak_rss_mib"),
            ]
        )
    total = sum(float(r.get("wall_s") or 0.0) for r in recs)
    rows.append(["all stages", "", "", round(total, 4), None, None])
    out.append(_table(("stage", "backend", "cache", "wall_s", "computed in (s, when cached)", "peak_rss_mib"), rows))
    wall = run_doc.get("wall_s")
    if _is_num(wall):
        out.append(f"<p>Whole run: {float(wall):.2f} s (planning, input hashing and all stages).</p>")
    return "".join(out)


def _model(run_dir: Path, red: Any) -> str:
    out = ["<h2>Model</h2>"]
    doc = _read_json(run_dir / "model" / "model.json")
    if doc is None:
        out.append('<p class="none">This run has no model/model.json.</p>')
    else:
        muscles = doc.get("muscles") or []
        names = [str(m.get("name")) for m in muscles if isinstance(m, dict)]
        missing = doc.get("missing") or {}
        rows = [
            ["route", doc.get("route")],
            ["accuracy class", doc.get("accuracy_class")],
            ["landmarks", len(doc.get("landmarks") or {})],
            ["muscles", len(muscles)],
        ]
        out.append(_table(("", "model.json"), rows, red=red))
        if names:
            out.append(f"<details><summary>Muscles ({len(names)})</summary><p>{_e(', '.join(names))}</p></details>")
        out.append("<h3>Missing from the model</h3>")
        if isinstance(missing, dict) and missing:
            out.append(_table(("what", "why"), ([k, v] for k, v in missing.items()), red=red))
        elif missing:
            out.append(f"<p>{_e(red(_fmt(missing)))}</p>")
        else:
            out.append('<p class="none">Nothing: every part of the layered model was built.</p>')
    lm = run_dir / "model" / "landmarks.csv"
    if lm.is_file():
        out.append(_csv_table(lm, red, "Landmarks (LPS, mm)"))
    out.append("<h3>Renders</h3>")
    out.append(_gallery(run_dir / "renders") or '<p class="none">No renders in this run.</p>')
    return "".join(out)


def _simulations(run_dir: Path, red: Any) -> str:
    root = run_dir / "simulation"
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")) if root.is_dir() else []
    if not folders:
        return ""
    out = ["<h2>Simulations</h2>"]
    for f in folders:
        out.append(f'<h3 id="sim-{_e(f.name)}">{_e(f.name)}</h3>')
        gallery = _gallery(f)
        out.append(gallery or '<p class="none">No images.</p>')
        for csv_path in sorted(f.glob("*.csv")):
            what = "Landmarks" if csv_path.name == "landmarks.csv" else csv_path.stem
            out.append(_csv_table(csv_path, red, f"{what} ({csv_path.name})"))
    return "".join(out)


# ---------------------------------------------------------------- public


def render_report(run_dir: Path, run_doc: dict[str, Any]) -> str:
    """The report's HTML text (what :func:`write_report` writes).

    Parameters
    ----------
    run_dir : Path
        The run folder (or its staging folder) holding ``model/``, ``renders/``, ``simulation/``.
    run_doc : dict
        The run document, as written to ``run.json``.

    Returns
    -------
    str
        A complete HTML document with inline CSS and embedded images.
    """
    run_dir = Path(run_dir)
    red = _redactor(run_doc, run_dir)
    plan = run_doc.get("plan") or {}
    title = f"headmodel report — route {plan.get('route', '?')}"
    body = "".join(
        [
            _header(run_doc),
            _qc(run_dir, red),
            _failure(run_doc, red),
            _fallback(run_doc, red),
            _route(run_doc, red),
            _warnings(run_doc, red),
            _stages(run_doc),
            _model(run_dir, red),
            _simulations(run_dir, red),
        ]
    )
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_e(title)}</title><style>{_CSS}</style></head>\n"
        f"<body><main>{body}</main></body></html>\n"
    )


def write_report(run_dir: Path, run_doc: dict[str, Any]) -> Path:
    """Write ``run_dir/report.html``, atomically (a temporary file in the same folder, then renamed).

    Parameters
    ----------
    run_dir : Path
        The run folder (the runner passes its staging folder); it must exist.
    run_doc : dict
        The run document (``run.json`` content): ``status``, ``wall_s``,
        ``plan`` (route, route_title, accuracy_class, inputs, routes),
        ``stages`` (provenance records) and, when the run fell back to
        another route, ``fallback`` (a list of dicts).

    Returns
    -------
    Path
        The path of the written report.

    Notes
    -----
    Inputs appear by kind only; paths in free text are replaced by
    placeholders, so no patient folder or file name reaches the report.
    """
    run_dir = Path(run_dir)
    text = render_report(run_dir, run_doc)
    dest = run_dir / REPORT_NAME
    return write_text_atomic(dest, text)
