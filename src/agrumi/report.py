"""Self-contained HTML reports: one page per session, and one over many sessions.

``session_report_html`` reads what the stages left in a session's ``output/``
(``segments.json``, ``verdicts.json``, ``rig.json``, ``time_offsets.json``,
``evaluation.json``, the figures, ``records/<stage>.json``) through
``agrumi.io`` and returns one HTML page; each section says "not run yet" when
its files are not there, and a file that cannot be read is a warning, not an
error. Everything is inline (a small <style>, figures as base64 PNG data URIs),
so the page works offline and can be mailed around. ``run_report_html`` is a
table of many sessions, one row each, linking to their reports.

Library code: it prints nothing; ``write_*`` write atomically with
``agrumi.io.write_text``.
"""

from __future__ import annotations

import base64
import math
import os
from datetime import datetime, timezone
from html import escape
from pathlib import Path
from typing import Any
from urllib.parse import quote

from . import __version__
from .errors import AgrumiError
from .io import read_if_present, read_json, read_rig_json, read_segments, write_text

REPORT_NAME = "report.html"
#: the stages in pipeline order (a stage not named here comes after them)
def _stage_order() -> tuple[str, ...]:
    from .stages import ORDER  # the one pipeline definition

    return ("simulate", *ORDER, "export")
VERDICTS = ("ok", "suspect", "bad")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: the figures of a session report: (key, file in output/, caption)
FIGURES = (
    ("segments", "segments.png", "Task samples (the paper's Fig. 2a): gripper width and distance to the storage marker "
                                 "over time, each task's span shaded"),
    ("trajectories", "figures/trajectories.png", "Each task's trajectory, every method against the reference"),
    ("errors", "figures/errors.png", "Position and orientation error against the reference over time, task spans shaded"),
)
#: decimals of the printed numbers (the tests read them back)
POSITION_DECIMALS = 4  # m
OFFSET_DECIMALS = 5  # s
TIME_DECIMALS = 2  # s of a task's start and end

_STYLE = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, Helvetica, Arial, sans-serif; color: #222;
       margin: 0 auto; padding: 1em 2em 3em; max-width: 1150px; background: #fff; }
h1 { margin: 0.2em 0 0; font-size: 1.7em; }
h2 { margin: 1.6em 0 0.5em; font-size: 1.25em; border-bottom: 2px solid #e3e3e3; padding-bottom: 0.2em; }
h3 { margin: 1.2em 0 0.4em; font-size: 1.05em; }
.path { color: #666; font-family: ui-monospace, Menlo, Consolas, monospace; font-size: 0.9em; word-break: break-all; margin: 0.2em 0; }
.meta { color: #666; margin: 0.2em 0; }
table { border-collapse: collapse; margin: 0.4em 0 0.8em; }
th, td { border: 1px solid #ddd; padding: 0.25em 0.6em; vertical-align: top; }
th { background: #f4f4f4; text-align: left; font-weight: 600; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
tr.total td { font-weight: 600; background: #f8f8f8; }
.verdict { display: inline-block; padding: 0 0.5em; border-radius: 3px; font-weight: 600; }
.verdict-ok { background: #d9f2dc; color: #17622a; }
.verdict-suspect { background: #fff0c2; color: #7a5800; }
.verdict-bad { background: #f9d2d2; color: #9b1c1c; }
.reasons { margin: 0; padding-left: 1.1em; }
.missing { color: #888; font-style: italic; }
.error { color: #9b1c1c; }
.failure { background: #f9d2d2; color: #7a1010; border: 1px solid #e4a0a0; border-radius: 4px; padding: 0.6em 1em;
           margin: 1em 0; font-weight: 600; }
ul.warnings { background: #fff7dd; border: 1px solid #ecd68c; border-radius: 4px; padding: 0.5em 1em 0.5em 2em; }
ul.warnings li { margin: 0.2em 0; }
tr.failed td { background: #fbe3e3; }
tr.failed td.verdict-ok { background: #d9f2dc; }
tr.failed td.verdict-suspect { background: #fff0c2; }
tr.failed td.verdict-bad { background: #f9d2d2; }
tr.notes td { border-top: none; }
td.name a { white-space: nowrap; }
td.name .path { word-break: normal; overflow-wrap: anywhere; }
figure { margin: 0.6em 0 1.2em; }
figure img { max-width: 100%; height: auto; border: 1px solid #e3e3e3; }
figcaption { color: #555; font-size: 0.92em; margin-top: 0.2em; }
.small { color: #666; font-size: 0.88em; }
footer { margin-top: 3em; color: #888; font-size: 0.85em; }
"""


# -- formatting ----------------------------------------------------------------------------
def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def fmt(v: Any, decimals: int, scale: float = 1.0) -> str:
    """A number with ``decimals`` decimals (times ``scale``), "—" for None,
    NaN or anything not a number; never "-0.00"."""
    if not _finite(v):
        return "—"
    s = f"{v * scale:.{decimals}f}"
    return s[1:] if s.startswith("-") and float(s) == 0 else s


def _e(v: Any) -> str:
    return escape(str(v))


def _verdict(v: Any) -> str:
    if v in VERDICTS:
        return f'<span class="verdict verdict-{v}">{_e(v)}</span>'
    return '<span class="missing">—</span>' if v is None else _e(v)


def _missing(what: str) -> str:
    return f'<p class="missing">not run yet (no {_e(what)})</p>'


def _table(head: list[str], rows: list[str], cls: str = "", num: range | set[int] = range(0)) -> str:
    """A table: ``head`` the header texts (escaped here; the columns in
    ``num`` are right-aligned), ``rows`` finished <tr> strings."""
    ths = "".join(f'<th{" class=num" if i in num else ""}>{_e(h)}</th>' for i, h in enumerate(head))
    return f'<table{f" class={cls!r}" if cls else ""}><thead><tr>{ths}</tr></thead><tbody>{"".join(rows)}</tbody></table>'


def _num_td(text: str) -> str:
    return f'<td class="num">{_e(text)}</td>'


# -- reading -------------------------------------------------------------------------------
class _Reader:
    """Reads output files, turning an unreadable one into a warning."""

    def __init__(self, output: Path):
        self.output = output
        self.problems: list[str] = []

    def get(self, name: str, reader=read_json) -> tuple[Any, str | None]:
        """(contents, None), (None, None) when the file is absent, or (None, the
        error) when it cannot be read."""
        data, msg = read_if_present(self.output / name, reader)
        if msg is not None:
            self.problems.append(f"output/{name} could not be read: {msg}")
        return data, msg


def _session_location(session_path: str | Path) -> tuple[Path, Path, str, str | None, str | None]:
    """(root, output folder, name, task, problem) of a session; a session.yaml
    that does not load still gives a report of its folder's output/."""
    from .config import load_session

    p = Path(session_path)
    root = p.parent if p.name == "session.yaml" else p
    try:
        # only what the report needs must be filled in: placeholders elsewhere are fine
        s = load_session(root, needs=("format_version", "name", "output_dir"))
        return s.root, s.output, s.config.name, s.config.task, None
    except AgrumiError as e:
        return root, root / "output", root.resolve().name, None, str(e).splitlines()[0]


def _data_uri(path: Path) -> str | None:
    data = path.read_bytes()
    if not data.startswith(PNG_SIGNATURE):
        return None
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _figure(output: Path, key: str, name: str, caption: str, reader: _Reader) -> str:
    p = output / name
    if not p.is_file():
        return ""
    try:
        uri = _data_uri(p)
    except OSError as e:
        reader.problems.append(f"output/{name} could not be read: {e.strerror or e}")
        return f'<p class="error">output/{_e(name)} could not be read</p>'
    if uri is None:
        reader.problems.append(f"output/{name} is not a PNG file")
        return f'<p class="error">output/{_e(name)} is not a PNG file</p>'
    return (f'<figure id="fig-{key}"><img src="{uri}" alt="{_e(caption)}">'
            f'<figcaption>{_e(caption)} (output/{_e(name)})</figcaption></figure>')


def _ordered_stages(names) -> list[str]:
    """Unique stage names in pipeline order; unknown ones after, as they came."""
    names = list(dict.fromkeys(names))
    order = _stage_order()
    rank = {n: order.index(n) if n in order else len(order) for n in names}
    return sorted(names, key=lambda n: (rank[n], names.index(n)))


def recorded_stage_times(output: Path) -> dict[str, float]:
    """{stage: seconds} from ``output/records/<stage>.json`` (a record that
    cannot be read, or has no number of seconds, is left out)."""
    folder = output / "records"
    times = {}
    if folder.is_dir():
        for p in sorted(folder.glob("*.json")):
            if p.name.startswith("."):
                continue
            try:
                rec = read_json(p)
            except (AgrumiError, OSError):
                continue
            if isinstance(rec, dict) and _finite(rec.get("seconds")):
                times[str(rec.get("stage") or p.stem)] = float(rec["seconds"])
    return {k: times[k] for k in _ordered_stages(times)}


# -- the session report -----------------------------------------------------------------------
def _tasks_section(segments: dict | None, seg_error: str | None, verdicts: dict | None) -> str:
    vtasks = verdicts.get("tasks") if isinstance(verdicts, dict) and isinstance(verdicts.get("tasks"), list) else []
    by_index = {t.get("index"): t for t in vtasks if isinstance(t, dict)}
    if segments is not None:
        tasks = segments["tasks"]
        source = "output/segments.json"
    elif by_index:
        tasks = vtasks  # track ran without segment: its verdicts' spans
        source = "output/verdicts.json (no output/segments.json)"
    else:
        return (f'<p class="error">output/segments.json could not be read: {_e(seg_error)}</p>' if seg_error
                else _missing("output/segments.json"))
    rows = []
    for t in tasks:
        v = by_index.get(t.get("index"), {})
        reasons = v.get("reasons") if isinstance(v.get("reasons"), list) else []
        reasons_html = ('<ul class="reasons">' + "".join(f"<li>{_e(r)}</li>" for r in reasons) + "</ul>") if reasons else ""
        index = t.get("index")
        complete = t.get("complete")
        duration = t["end_time"] - t["start_time"] if _finite(t.get("end_time")) and _finite(t.get("start_time")) else None
        frames = (f"{t['start_frame']}–{t['end_frame']}" if "start_frame" in t and "end_frame" in t else "—")
        rows.append(
            f'<tr class="task" data-index="{_e(index)}">'
            f'<td class="num">{_e("session" if index is None else index)}</td>'
            + _num_td(fmt(t.get("start_time"), TIME_DECIMALS)) + _num_td(fmt(t.get("end_time"), TIME_DECIMALS))
            + _num_td(fmt(duration, TIME_DECIMALS)) + _num_td(frames)
            + f'<td class="complete">{"yes" if complete is True else "no" if complete is False else "—"}</td>'
            f'<td class="verdict-cell">{_verdict(v.get("verdict"))}</td><td class="reasons-cell">{reasons_html}</td></tr>')
    n_complete = sum(1 for t in tasks if t.get("complete") is True)
    counts = _verdict_counts(vtasks)
    summary = (f'<p>{len(tasks)} task{"s" * (len(tasks) != 1)} in {_e(source)}, {n_complete} complete'
               + (f'; trajectory verdicts: {_counts_html(counts)}' if vtasks else "; no trajectory verdicts yet "
                  "(output/verdicts.json: run track)")
               + (f'; method {_e(verdicts.get("method"))}' if isinstance(verdicts, dict) and verdicts.get("method") else "")
               + "</p>")
    head = ["task", "start (s)", "end (s)", "duration (s)", "frames", "complete", "verdict", "reasons"]
    return summary + _table(head, rows, "tasks", num=range(5))


def _verdict_counts(vtasks: list) -> dict[str, int]:
    counts: dict[str, int] = {}
    for t in vtasks:
        if isinstance(t, dict) and t.get("verdict") is not None:
            counts[str(t["verdict"])] = counts.get(str(t["verdict"]), 0) + 1
    return counts


def _counts_html(counts: dict) -> str:
    keys = [k for k in VERDICTS if k in counts] + [k for k in counts if k not in VERDICTS]
    return ", ".join(f"{_e(counts[k])} {_verdict(k)}" for k in keys) or "none"


def _rig_section(rig: dict | None, error: str | None, reader: _Reader) -> str:
    if rig is None:
        return f'<p class="error">output/rig.json could not be read: {_e(error)}</p>' if error else _missing("output/rig.json")
    poses, _ = reader.get("rig.json", read_rig_json)  # checked poses; the rest as written
    if poses is None:
        return '<p class="error">output/rig.json could not be read</p>'
    cams = rig.get("cameras", {})
    rows = []
    for name, (T, _off) in poses.items():
        c = cams.get(name, {}) if isinstance(cams.get(name), dict) else {}
        rows.append(f'<tr class="camera" data-camera="{_e(name)}"><td>{_e(name)}</td>'
                    + "".join(_num_td(fmt(T[i, 3], POSITION_DECIMALS)) for i in range(3))
                    + _num_td(fmt(c.get("position_std_m"), 2, 1000.0)) + _num_td(fmt(c.get("rotation_std_deg"), 3))
                    + "</tr>")
    out = f'<p>method: <b>{_e(rig.get("method", "—"))}</b>; world = the frame of the AprilTag under {_e(next(iter(poses)))}</p>'
    out += _table(["camera", "x (m)", "y (m)", "z (m)", "position σ (mm)", "rotation σ (deg)"], rows, "rig", num=range(1, 6))
    sel = rig.get("selection")
    if isinstance(sel, dict):
        held = sel.get("heldout_px_rms") if isinstance(sel.get("heldout_px_rms"), dict) else {}
        items = "".join(f"<li>{_e(m)}: {_e(fmt(v, 3))} px held-out tag-corner RMS</li>" for m, v in held.items())
        out += (f'<h3>Method selection</h3><p id="rig-selection">kept: <b>{_e(sel.get("kept", "—"))}</b> '
                f'({_e(sel.get("rule", ""))}); {_e(sel.get("heldout_views", "—"))} held-out views in '
                f'{_e(sel.get("folds_fitted", "—"))} of {_e(sel.get("folds", "—"))} folds</p><ul>{items}</ul>')
    return out


def _rig_warnings(rig: dict | None) -> list[str]:
    """calibrate-rig's warning about its method choice, from rig.json's selection."""
    sel = rig.get("selection") if isinstance(rig, dict) else None
    if not isinstance(sel, dict) or not isinstance(sel.get("heldout_px_rms"), dict):
        return []
    try:
        from .rig import select_method

        _, warning = select_method(sel, sel.get("tolerance", 0.05))
    except (KeyError, TypeError, ValueError, ImportError):
        return []
    return [warning] if warning else []


def _clock_section(offsets: dict | None, error: str | None) -> str:
    if offsets is None:
        return (f'<p class="error">output/time_offsets.json could not be read: {_e(error)}</p>' if error
                else _missing("output/time_offsets.json"))
    imu = offsets.get("imu") if isinstance(offsets.get("imu"), dict) else {}
    out = (f'<p>IMU: t_imu = t_session + <b id="imu-offset">{_e(fmt(imu.get("time_offset_s"), OFFSET_DECIMALS))}</b> s '
           f'(σ {_e(fmt(imu.get("std_s"), 2, 1000.0))} ms; {_e(imu.get("method", "—"))}; margin '
           f'{_e(fmt(imu.get("margin"), 2))}; nominal {_e(fmt(imu.get("nominal_s"), OFFSET_DECIMALS))} s)</p>')
    rows = []
    cams = offsets.get("cameras") if isinstance(offsets.get("cameras"), dict) else {}
    for name, c in cams.items():
        c = c if isinstance(c, dict) else {}
        dropped = c.get("dropped")
        rows.append(f'<tr class="clock" data-camera="{_e(name)}"><td>{_e(name)}</td>'
                    + _num_td(fmt(c.get("clock_offset_s"), OFFSET_DECIMALS)) + _num_td(fmt(c.get("std_s"), 2, 1000.0))
                    + _num_td(fmt(c.get("margin"), 2))
                    + f'<td>{_e(c.get("method") or "—")}{f"<br><span class=error>not used: {_e(dropped)}</span>" if dropped else ""}'
                    + "</td></tr>")
    out += _table(["camera", "clock offset (s)", "σ (ms)", "margin", "method"], rows, "clocks", num=range(1, 4))
    out += '<p class="small">session time = camera time + clock offset; margin: the runner-up\'s cost over the chosen one\'s</p>'
    return out


def _evaluation_section(evaluation: dict | None, error: str | None, figures: str) -> str:
    if evaluation is None:
        return ((f'<p class="error">output/evaluation.json could not be read: {_e(error)}</p>' if error
                 else _missing("output/evaluation.json")) + figures)
    methods = evaluation.get("methods") if isinstance(evaluation.get("methods"), dict) else {}
    tasks = evaluation.get("tasks") if isinstance(evaluation.get("tasks"), list) else []
    names = list(methods)

    def stat(s: Any, *keys: str) -> Any:
        for k in keys:
            s = s.get(k) if isinstance(s, dict) else None
        return s

    rows = []
    for i, t in enumerate(tasks):
        t = t if isinstance(t, dict) else {}
        cells = ""
        for m in names:
            per = methods[m].get("tasks") if isinstance(methods[m], dict) else None
            s = per[i] if isinstance(per, list) and i < len(per) else None
            cells += _num_td(fmt(stat(s, "translation_m", "rmse"), 2, 1000.0))
        rows.append(f'<tr class="ate" data-index="{_e(t.get("index"))}"><td class="num">{_e(t.get("index", i))}</td>'
                    + _num_td(f'{fmt(t.get("start_time"), TIME_DECIMALS)}–{fmt(t.get("end_time"), TIME_DECIMALS)}')
                    + cells + "</tr>")
    rows.append('<tr class="total"><td>session</td><td></td>'
                + "".join(_num_td(fmt(stat(methods[m], "session", "translation_m", "rmse"), 2, 1000.0)) for m in names)
                + "</tr>")
    ref = evaluation.get("reference")
    out = f'<p>against {_e(ref) if ref else "the reference"}</p>' if ref else ""
    out += "<h3>ATE RMSE per task (mm)</h3>" + _table(["task", "span (s)"] + names, rows, "evaluation", num=range(len(names) + 2))
    srows = []
    for m in names:
        d = methods[m] if isinstance(methods[m], dict) else {}
        s = d.get("session")
        srows.append(f"<tr><td>{_e(m)}</td><td>{_e(d.get('alignment', '—'))}</td>"
                     + _num_td(fmt(stat(s, "translation_m", "rmse"), 2, 1000.0))
                     + _num_td(fmt(stat(s, "translation_m", "max"), 2, 1000.0))
                     + _num_td(fmt(stat(s, "rotation_deg", "rmse"), 3))
                     + _num_td(fmt(stat(s, "rpe_1s", "translation_m", "rmse"), 2, 1000.0)) + "</tr>")
    out += "<h3>Over the session</h3>" + _table(
        ["method", "alignment", "ATE RMSE (mm)", "ATE max (mm)", "rotation RMSE (deg)", "RPE 1 s RMSE (mm)"], srows,
        "evaluation-session", num=range(2, 6))
    return out + figures


def _stages_section(times: dict[str, float], source: str) -> str:
    if not times:
        return '<p class="missing">no stage times recorded (none given, none in output/records/)</p>'
    rows = [f'<tr class="stage"><td>{_e(k)}</td>{_num_td(fmt(v, 1))}</tr>' for k, v in times.items()]
    rows.append(f'<tr class="total"><td>total</td>{_num_td(fmt(sum(times.values()), 1))}</tr>')
    return f'<p class="small">{_e(source)}</p>' + _table(["stage", "seconds"], rows, "stages", num={1})


def _page(title: str, body: str) -> str:
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
            f"<title>{_e(title)}</title>\n<style>{_STYLE}</style>\n</head>\n<body>\n{body}\n"
            f"<footer>written by agrumi {_e(__version__)} on {_e(stamp)}</footer>\n</body>\n</html>\n")


def session_report_html(session_path: str | Path, stage_times: dict[str, float] | None = None,
                        warnings: list[str] | None = None, failure: str | None = None) -> str:
    """The HTML report of one session (module docstring). ``stage_times``
    {stage: s} (else the records' seconds), ``warnings`` to add to the
    session's own, ``failure`` one line shown at the top."""
    return _session_html(_session_location(session_path), stage_times, warnings, failure)


def _session_html(location: tuple, stage_times: dict[str, float] | None, warnings: list[str] | None,
                  failure: str | None) -> str:
    root, output, name, task, config_problem = location
    reader = _Reader(output)
    segments, seg_error = reader.get("segments.json", read_segments)
    verdicts, _ = reader.get("verdicts.json")
    verdicts = verdicts if isinstance(verdicts, dict) else None
    rig, rig_error = reader.get("rig.json")
    rig = rig if isinstance(rig, dict) else None
    offsets, off_error = reader.get("time_offsets.json")
    offsets = offsets if isinstance(offsets, dict) else None
    evaluation, eval_error = reader.get("evaluation.json")
    evaluation = evaluation if isinstance(evaluation, dict) else None

    tasks_html = _tasks_section(segments, seg_error, verdicts)
    rig_html = _rig_section(rig, rig_error, reader)
    clock_html = _clock_section(offsets, off_error)
    figs = {key: _figure(output, key, file, caption, reader) for key, file, caption in FIGURES}
    eval_html = _evaluation_section(evaluation, eval_error, figs["trajectories"] + figs["errors"])
    if stage_times is not None:
        times, source = {k: float(stage_times[k]) for k in _ordered_stages(stage_times)}, "this run's stage times"
    else:
        times, source = recorded_stage_times(output), "from output/records/<stage>.json (each stage's last run)"

    found: list[str] = []
    if config_problem:
        found.append(config_problem)
    found += [str(w) for w in (offsets or {}).get("warnings") or []]
    found += [str(w) for w in (verdicts or {}).get("clock_warnings") or []]
    found += _rig_warnings(rig)
    found += [str(w) for w in warnings or []]
    for t in (verdicts or {}).get("tasks") or []:
        if isinstance(t, dict) and t.get("verdict") == "bad":
            which = "the session" if t.get("index") is None else f"task {t.get('index')}"
            why = "; ".join(map(str, t.get("reasons") or [])) or "no reason given"
            found.append(f"{which}: trajectory verdict bad: {why}")
    found += reader.problems
    found = list(dict.fromkeys(found))

    session_verdict = verdicts.get("session") if verdicts else None
    head = (f'<header><h1 id="session-name">{_e(name)}</h1><p class="path" id="session-path">{_e(root.resolve())}</p>'
            + (f'<p class="meta">task: {_e(task)}</p>' if task else "")
            + (f'<p class="meta">session verdict: {_verdict(session_verdict)}</p>' if session_verdict else "")
            + "</header>")
    body = head
    if failure:
        body += f'<div class="failure" id="failure">failed: {_e(failure)}</div>'
    body += '<section id="warnings"><h2>Warnings</h2>'
    body += ('<ul class="warnings">' + "".join(f"<li>{_e(w)}</li>" for w in found) + "</ul>") if found else "<p>none</p>"
    body += "</section>"
    body += f'<section id="tasks"><h2>Task samples</h2>{tasks_html}{figs["segments"]}</section>'
    body += f'<section id="evaluation"><h2>Trajectories against the reference</h2>{eval_html}</section>'
    body += f'<section id="rig"><h2>Camera rig</h2>{rig_html}</section>'
    body += f'<section id="clocks"><h2>Clock offsets</h2>{clock_html}</section>'
    body += f'<section id="stage-times"><h2>Stage times</h2>{_stages_section(times, source)}</section>'
    return _page(f"agrumi report: {name}", body)


def write_session_report(session_path: str | Path, stage_times: dict[str, float] | None = None,
                         warnings: list[str] | None = None, failure: str | None = None) -> Path:
    """``session_report_html`` written atomically to ``<session>/output/report.html``."""
    location = _session_location(session_path)
    out = location[1] / REPORT_NAME
    write_text(out, _session_html(location, stage_times, warnings, failure))
    return out


# -- the run report ------------------------------------------------------------------------------
def _href(report: str) -> str:
    """A link to ``report``: a relative path as a relative URL, an absolute one as file:// URI."""
    p = Path(report)
    if p.is_absolute():
        return p.as_uri()
    return quote(p.as_posix())


def _int_or_none(v: Any) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def run_report_html(rows: list[dict]) -> str:
    """One table over many sessions (keys of each row: session, name, tasks,
    complete, verdicts, stage_times, skipped, failure, report), with totals;
    a failed session's row is highlighted, its failure and any skipped stage
    on a full-width line below it. A relative ``report`` is linked as it is
    (relative to where the page is written: ``write_run_report`` makes them
    so), an absolute one as a file:// URI."""
    stages = _ordered_stages(k for r in rows for k in [*(r.get("stage_times") or {}), *(r.get("skipped") or {})])
    head = ["session", "tasks", "complete"] + list(VERDICTS) + stages + ["total", "status"]
    trs = []
    tot_tasks = tot_complete = failed = 0
    tot_verdicts = dict.fromkeys(VERDICTS, 0)
    tot_stage = dict.fromkeys(stages, 0.0)
    for r in rows:
        name = r.get("name") or Path(str(r.get("session", ""))).name or "session"
        report = r.get("report")
        link = f'<a href="{_e(_href(str(report)))}">{_e(name)}</a>' if report else _e(name)
        times = r.get("stage_times") or {}
        skipped = r.get("skipped") or {}
        verdicts = r.get("verdicts") or {}
        failure = r.get("failure")
        n_tasks, n_complete = _int_or_none(r.get("tasks")), _int_or_none(r.get("complete"))
        tot_tasks += n_tasks or 0
        tot_complete += n_complete or 0
        cells = f'<td class="name">{link}<div class="path">{_e(r.get("session", ""))}</div></td>'
        cells += _num_td("—" if n_tasks is None else str(n_tasks)) + _num_td("—" if n_complete is None else str(n_complete))
        for v in VERDICTS:
            n = _int_or_none(verdicts.get(v))
            tot_verdicts[v] += n or 0
            cells += f'<td class="num{f" verdict-{v}" if n else ""}">{"—" if n is None else n}</td>'
        for st in stages:
            if _finite(times.get(st)):
                tot_stage[st] += float(times[st])
                cells += _num_td(fmt(times[st], 1))
            elif st in skipped:
                cells += '<td class="num small">skipped</td>'
            else:
                cells += _num_td("—")
        cells += _num_td(fmt(sum(float(t) for t in times.values() if _finite(t)), 1))
        failed += bool(failure)
        cells += '<td class="status error">failed</td>' if failure else '<td class="status">done</td>'
        cls = "failed" if failure else ""
        trs.append(f'<tr class="session {cls}">{cells}</tr>')
        notes = ([f'<div class="error">failed: {_e(failure)}</div>'] if failure else []) + [
            f'<div class="small">{_e(st)} skipped: {_e(why)}</div>' for st, why in skipped.items()]
        if notes:
            trs.append(f'<tr class="notes {cls}"><td colspan="{len(head)}">{"".join(notes)}</td></tr>')
    tot = (f'<td>total: {len(rows)} session{"s" * (len(rows) != 1)}</td>' + _num_td(str(tot_tasks)) + _num_td(str(tot_complete))
           + "".join(_num_td(str(tot_verdicts[v])) for v in VERDICTS)
           + "".join(_num_td(fmt(tot_stage[st], 1)) for st in stages) + _num_td(fmt(sum(tot_stage.values()), 1))
           + (f'<td class="error">{failed} failed</td>' if failed else "<td>none failed</td>"))
    trs.append(f'<tr class="total">{tot}</tr>')
    summary = (f'<p>{len(rows)} session{"s" * (len(rows) != 1)}, {tot_tasks} tasks ({tot_complete} complete); '
               f'trajectory verdicts: {_counts_html({v: tot_verdicts[v] for v in VERDICTS if tot_verdicts[v]})}'
               + (f'; <span class="error">{failed} failed</span>' if failed else "") + "</p>")
    table = _table(head, trs, "run", num=range(1, len(head) - 1))
    banner = f'<div class="failure" id="failure">{failed} of {len(rows)} sessions failed</div>' if failed else ""
    note = '<p class="small">stage times and totals in seconds; each session\'s name links to its report</p>'
    body = f"<header><h1>agrumi run</h1></header>{banner}{summary}{table}{note}"
    return _page("agrumi run report", body)


def write_run_report(path: str | Path, rows: list[dict]) -> Path:
    """``run_report_html`` written atomically to ``path``, each session's
    report linked relative to it where a relative path exists."""
    path = Path(path)
    base = path.resolve().parent
    linked = []
    for r in rows:
        r = dict(r)
        if r.get("report"):
            target = Path(str(r["report"])).resolve()
            try:
                r["report"] = os.path.relpath(target, base)
            except ValueError:  # another drive (Windows): no relative path
                r["report"] = str(target)
        linked.append(r)
    write_text(path, run_report_html(linked))
    return path
