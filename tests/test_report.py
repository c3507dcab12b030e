"""The HTML reports (agrumi.report): a session's report read back with
html.parser and checked against the session's own output files, number by
number; the sections of a session with missing outputs; warnings, failures
and escaping; and the run report over several sessions."""

from __future__ import annotations

import base64
import json
import shutil
from html.parser import HTMLParser
from pathlib import Path

import pytest

from agrumi.io import read_json, read_rig_json
from agrumi.report import (
    OFFSET_DECIMALS,
    POSITION_DECIMALS,
    run_report_html,
    session_report_html,
    write_run_report,
    write_session_report,
)

VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}


class Node:
    def __init__(self, tag: str, attrs: dict, parent: "Node | None"):
        self.tag, self.attrs, self.parent, self.children = tag, attrs, parent, []

    def text(self) -> str:
        return "".join(c if isinstance(c, str) else c.text() for c in self.children)

    def classes(self) -> set[str]:
        return set((self.attrs.get("class") or "").split())

    def find_all(self, tag: str | None = None, cls: str | None = None, **attrs) -> list["Node"]:
        out = []
        for c in self.children:
            if isinstance(c, Node):
                if ((tag is None or c.tag == tag) and (cls is None or cls in c.classes())
                        and all(c.attrs.get(k.replace("_", "-")) == v for k, v in attrs.items())):
                    out.append(c)
                out += c.find_all(tag, cls, **attrs)
        return out

    def one(self, tag: str | None = None, cls: str | None = None, **attrs) -> "Node":
        found = self.find_all(tag, cls, **attrs)
        assert len(found) == 1, (tag, cls, attrs, len(found))
        return found[0]


class Tree(HTMLParser):
    """The document as a tree of Nodes (the standard library's parser)."""

    def __init__(self, text: str):
        super().__init__(convert_charrefs=True)
        self.root = self.cur = Node("#document", {}, None)
        self.feed(text)
        self.close()

    def handle_starttag(self, tag, attrs):
        node = Node(tag, dict(attrs), self.cur)
        self.cur.children.append(node)
        if tag not in VOID:
            self.cur = node

    def handle_startendtag(self, tag, attrs):
        self.cur.children.append(Node(tag, dict(attrs), self.cur))

    def handle_endtag(self, tag):
        node = self.cur
        while node is not None and node.tag != tag:
            node = node.parent
        assert node is not None and node.parent is not None, f"unmatched </{tag}>"
        self.cur = node.parent

    def handle_data(self, data):
        self.cur.children.append(data)


def parse(text: str) -> Node:
    return Tree(text).root


def cells(row: Node) -> list[str]:
    return [td.text().strip() for td in row.find_all("td")]


def assert_self_contained(doc: Node, text: str) -> None:
    for s in doc.find_all("script"):
        assert "src" not in s.attrs
    for link in doc.find_all("link"):
        assert "href" not in link.attrs
    for img in doc.find_all("img"):
        assert img.attrs.get("src", "").startswith("data:image/png;base64,")
    for tag in doc.find_all():
        for k in ("src", "srcset", "poster", "data"):
            if k in tag.attrs and tag.tag != "img":
                raise AssertionError(f"<{tag.tag} {k}=...> loads something")
    assert "@import" not in text and "url(" not in text and "http://" not in text and "https://" not in text


def session_view(source: Path, dest: Path, outputs: list[str] | None = None) -> Path:
    """A session at ``dest`` sharing ``source``'s inputs (symbolic links) with
    its own output/: a copy of all of source's outputs, or of ``outputs`` only.
    The source is never written."""
    dest.mkdir()
    for p in source.iterdir():
        if p.name != "output":
            (dest / p.name).symlink_to(p.resolve(), target_is_directory=p.is_dir())
    src_out, out = source / "output", dest / "output"
    if outputs is None:
        shutil.copytree(src_out, out)
    else:
        out.mkdir()
        for name in outputs:
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src_out / name, out / name)
    return dest


def test_session_report_matches_the_outputs(quick_session):
    out = quick_session / "output"
    text = session_report_html(quick_session, stage_times={"track": 3.3, "segment": 12.5})
    doc = parse(text)
    assert_self_contained(doc, text)
    from agrumi.config import load_session

    assert doc.one(id="session-name").text() == load_session(quick_session).config.name
    assert doc.one(id="session-path").text() == str(quick_session.resolve())

    # tasks: one row per task of segments.json, with verdicts.json's verdict and reasons
    tasks = read_json(out / "segments.json")["tasks"]
    verdicts = {t["index"]: t for t in read_json(out / "verdicts.json")["tasks"]}
    rows = doc.one("table", "tasks").find_all("tr", "task")
    assert len(rows) == len(tasks) >= 2
    for row, task in zip(rows, tasks):
        c = cells(row)
        assert int(c[0]) == task["index"]
        assert float(c[1]) == pytest.approx(task["start_time"], abs=0.005)
        assert float(c[2]) == pytest.approx(task["end_time"], abs=0.005)
        assert c[4] == f"{task['start_frame']}–{task['end_frame']}"
        assert c[5] == ("yes" if task["complete"] else "no")
        v = verdicts[task["index"]]
        badge = row.one("span", "verdict")
        assert badge.text() == v["verdict"] and f"verdict-{v['verdict']}" in badge.classes()
        assert [li.text() for li in row.find_all("li")] == v["reasons"]

    # the figures: data URIs holding exactly the PNG files
    for key, name in [("segments", "segments.png"), ("trajectories", "figures/trajectories.png"), ("errors", "figures/errors.png")]:
        src = doc.one("figure", id=f"fig-{key}").one("img").attrs["src"]
        assert base64.b64decode(src.split(",", 1)[1], validate=True) == (out / name).read_bytes()

    # the rig: every camera of rig.json, its position as printed, its position std in mm
    rig, raw = read_rig_json(out / "rig.json"), read_json(out / "rig.json")["cameras"]
    rows = doc.one("table", "rig").find_all("tr", "camera")
    assert [cells(r)[0] for r in rows] == list(rig)
    for r in rows:
        c = cells(r)
        T = rig[c[0]][0]
        for i in range(3):
            assert c[1 + i] == f"{T[i, 3]:.{POSITION_DECIMALS}f}".replace("-0.0000", "0.0000")
            assert float(c[1 + i]) == pytest.approx(T[i, 3], abs=0.51 * 10 ** -POSITION_DECIMALS)
        assert float(c[4]) == pytest.approx(raw[c[0]]["position_std_m"] * 1000, abs=0.006)
        assert float(c[5]) == pytest.approx(raw[c[0]]["rotation_std_deg"], abs=0.0006)
    assert read_json(out / "rig.json")["method"] in doc.one("section", id="rig").text()

    # the clocks: the IMU's offset and each camera's
    offsets = read_json(out / "time_offsets.json")
    imu = doc.one(id="imu-offset").text()
    assert imu == f"{offsets['imu']['time_offset_s']:.{OFFSET_DECIMALS}f}"
    assert float(imu) == pytest.approx(offsets["imu"]["time_offset_s"], abs=0.51 * 10 ** -OFFSET_DECIMALS)
    rows = doc.one("table", "clocks").find_all("tr", "clock")
    assert [cells(r)[0] for r in rows] == list(offsets["cameras"])
    for r in rows:
        c, cam = cells(r), offsets["cameras"][cells(r)[0]]
        assert float(c[1]) == pytest.approx(cam["clock_offset_s"], abs=0.51 * 10 ** -OFFSET_DECIMALS)
        assert float(c[2]) == pytest.approx(cam["std_s"] * 1000, abs=0.006)
        assert c[4] == cam["method"]

    # the evaluation: ATE RMSE (mm) of every method on every task and the session
    ev = read_json(out / "evaluation.json")
    table = doc.one("table", "evaluation")
    assert [th.text() for th in table.find_all("th")][2:] == list(ev["methods"])
    rows = table.find_all("tr", "ate")
    assert len(rows) == len(ev["tasks"]) == len(tasks)
    for i, r in enumerate(rows):
        for j, m in enumerate(ev["methods"]):
            assert float(cells(r)[2 + j]) == pytest.approx(ev["methods"][m]["tasks"][i]["translation_m"]["rmse"] * 1000, abs=0.006)
    session_row = cells(table.one("tr", "total"))
    for j, m in enumerate(ev["methods"]):
        assert float(session_row[2 + j]) == pytest.approx(ev["methods"][m]["session"]["translation_m"]["rmse"] * 1000, abs=0.006)

    # the stage times given, in pipeline order, and their total
    rows = doc.one("table", "stages").find_all("tr")[1:]
    assert [cells(r) for r in rows] == [["segment", "12.5"], ["track", "3.3"], ["total", "15.8"]]

    # warnings: the clocks' and the rig's choice of method (this session's verdicts hold no bad task)
    from agrumi.rig import select_method

    assert not any(v["verdict"] == "bad" for v in verdicts.values())
    selection = read_json(out / "rig.json")["selection"]
    expected = offsets["warnings"] + read_json(out / "verdicts.json")["clock_warnings"] + [
        w for w in [select_method(selection, selection["tolerance"])[1]] if w]
    shown = [li.text() for li in doc.one("section", id="warnings").find_all("li")]
    assert shown == list(dict.fromkeys(expected))
    assert not doc.find_all(id="failure")


def test_session_report_says_what_has_not_run_and_reads_records(tmp_path, quick_session):
    s = session_view(quick_session, tmp_path / "s", ["segments.json", "segments.png"])
    (s / "output/records").mkdir()
    (s / "output/records/segment.json").write_text(json.dumps({"stage": "segment", "seconds": 41.234}))
    doc = parse(session_report_html(s))
    assert len(doc.one("table", "tasks").find_all("tr", "task")) == len(read_json(s / "output/segments.json")["tasks"])
    assert doc.one("table", "tasks").one("tr", "task", data_index="0").find_all("span", "verdict") == []
    assert "no trajectory verdicts yet" in doc.one("section", id="tasks").text()
    for section, missing in [("rig", "rig.json"), ("clocks", "time_offsets.json"), ("evaluation", "evaluation.json")]:
        p = doc.one("section", id=section).one("p", "missing")
        assert p.text() == f"not run yet (no output/{missing})"
    assert not doc.find_all("figure", id="fig-errors") and doc.find_all("figure", id="fig-segments")
    assert [cells(r) for r in doc.one("table", "stages").find_all("tr")[1:]] == [["segment", "41.2"], ["total", "41.2"]]

    # nothing at all yet: every section says so, and writing puts report.html in output/
    empty = session_view(quick_session, tmp_path / "empty", [])
    path = write_session_report(empty)
    assert path == empty / "output" / "report.html"
    doc = parse(path.read_text())
    assert doc.one("section", id="tasks").one("p", "missing").text() == "not run yet (no output/segments.json)"
    assert not doc.find_all("img")
    assert [p.name for p in (empty / "output").iterdir()] == ["report.html"]  # no temporary left beside it


def test_session_report_warnings_failure_and_escaping(tmp_path, quick_session):
    s = session_view(quick_session, tmp_path / "s")
    v = read_json(s / "output/verdicts.json")
    v["tasks"][1]["verdict"], v["tasks"][1]["reasons"] = "bad", ["<script>alert(1)</script> & gap"]
    (s / "output/verdicts.json").write_text(json.dumps(v))
    t = read_json(s / "output/time_offsets.json")
    t["warnings"] = ["cam1: clock offset ambiguous <b>"]
    (s / "output/time_offsets.json").write_text(json.dumps(t))
    (s / "output/rig.json").write_text("{not json")
    text = session_report_html(s, warnings=["calibrate-rig: something to know"], failure="track: InputError: <x> broke")
    doc = parse(text)
    assert not doc.find_all("script") and not doc.find_all("x") and "<script>alert" not in text
    assert doc.one(id="failure").text() == "failed: track: InputError: <x> broke"
    idx = v["tasks"][1]["index"]
    row = doc.one("table", "tasks").one("tr", "task", data_index=str(idx))
    assert "verdict-bad" in row.one("span", "verdict").classes()
    assert row.one("li").text() == "<script>alert(1)</script> & gap"
    shown = [li.text() for li in doc.one("section", id="warnings").find_all("li")]
    assert "cam1: clock offset ambiguous <b>" in shown
    assert "calibrate-rig: something to know" in shown
    assert f"task {idx}: trajectory verdict bad: <script>alert(1)</script> & gap" in shown
    assert any(w.startswith("output/rig.json could not be read: ") for w in shown)
    assert doc.one("section", id="rig").one("p", "error").text().startswith("output/rig.json could not be read")
    # the rest of the report is still there
    assert len(doc.one("table", "clocks").find_all("tr", "clock")) == len(t["cameras"])


def test_run_report_one_row_per_session_with_links_totals_and_failures(tmp_path):
    reports = []
    for n in ("a", "b"):
        p = tmp_path / "sessions" / n / "output" / "report.html"
        p.parent.mkdir(parents=True)
        p.write_text("<html></html>")
        reports.append(p)
    rows = [
        {"session": str(tmp_path / "sessions/a"), "name": "apples-1", "tasks": 3, "complete": 3,
         "verdicts": {"ok": 2, "suspect": 1}, "stage_times": {"track": 4.0, "segment": 20.0, "evaluate": 6.5},
         "skipped": {}, "failure": None, "report": str(reports[0])},
        {"session": str(tmp_path / "sessions/b"), "name": "apples-2 <b>", "tasks": 2, "complete": 1,
         "verdicts": {"bad": 1}, "stage_times": {"segment": 18.0}, "skipped": {"evaluate": "no ground truth"},
         "failure": "calibrate-rig: InputError: cam1 cannot be linked to cam0", "report": str(reports[1])},
    ]
    path = write_run_report(tmp_path / "run" / "report.html", rows)
    assert path == tmp_path / "run" / "report.html"
    text = path.read_text()
    doc = parse(text)
    assert_self_contained(doc, text.replace(f"file://{tmp_path}", ""))
    table = doc.one("table", "run")
    head = [th.text() for th in table.find_all("th")]
    assert head == ["session", "tasks", "complete", "ok", "suspect", "bad", "segment", "track", "evaluate", "total", "status"]
    trs = table.find_all("tr", "session")
    assert len(trs) == 2
    links = [a.attrs["href"] for a in doc.find_all("a")]
    assert links == ["../sessions/a/output/report.html", "../sessions/b/output/report.html"]
    assert [(path.parent / h).resolve() for h in links] == reports
    assert [a.text() for a in doc.find_all("a")] == ["apples-1", "apples-2 <b>"]
    assert [tr.one("div", "path").text() for tr in trs] == [r["session"] for r in rows]
    a, b = (cells(r) for r in trs)
    assert a[1:] == ["3", "3", "2", "1", "—", "20.0", "4.0", "6.5", "30.5", "done"]
    assert b[1:] == ["2", "1", "—", "—", "1", "18.0", "—", "skipped", "18.0", "failed"]
    assert "verdict-bad" in trs[1].find_all("td")[5].classes() and "verdict-ok" in trs[0].find_all("td")[3].classes()
    # the failed session is highlighted, its failure and skipped stage on the line below it
    assert "failed" not in trs[0].classes() and "failed" in trs[1].classes()
    notes = table.one("tr", "notes")
    assert "failed" in notes.classes() and notes.one("td").attrs["colspan"] == str(len(head))
    assert [d.text() for d in notes.find_all("div")] == ["failed: calibrate-rig: InputError: cam1 cannot be linked to cam0",
                                                        "evaluate skipped: no ground truth"]
    assert cells(table.one("tr", "total"))[1:] == ["5", "4", "2", "1", "1", "38.0", "4.0", "6.5", "48.5", "1 failed"]
    assert doc.one(id="failure").text() == "1 of 2 sessions failed"

    # run_report_html alone links an absolute path as a file URI, and a row without a report is plain text
    doc = parse(run_report_html([dict(rows[0], report=None), rows[1]]))
    assert [a.attrs["href"] for a in doc.find_all("a")] == [reports[1].as_uri()]
    assert cells(doc.one("table", "run").find_all("tr", "session")[0])[0].startswith("apples-1")
