"""Figures (matplotlib, written atomically as PNG)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .io import atomic_path  # noqa: E402


def plot_segments(path: Path, t: np.ndarray, width_m: np.ndarray, dist_m: np.ndarray, tasks, thresholds: dict) -> None:
    """The paper's Fig. 2a: gripper width and storage distance over time, with the
    thresholds drawn and each task's span shaded and numbered."""
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(11, 5.5), sharex=True, constrained_layout=True)
    a0.plot(t, width_m * 100, lw=1, color="tab:blue")
    a0.axhline(thresholds["max_fruit_size_m"] * 100, ls="--", color="tab:red", lw=1, label="max fruit size")
    a0.axhline(thresholds["max_gripper_width_m"] * 100, ls=":", color="k", lw=1, label="max gripper width")
    a0.set_ylabel("gripper width (cm)")
    a1.plot(t, dist_m, ".", ms=2, color="tab:green")
    a1.axhline(thresholds["storage_leave_distance_m"], ls="--", color="tab:red", lw=1, label="leave distance")
    a1.set_ylabel("storage distance (m)")
    a1.set_xlabel("session time (s)")
    for k, task in enumerate(tasks):
        color = "tab:orange" if k % 2 else "tab:purple"
        for ax in (a0, a1):
            ax.axvspan(task.start_time, task.end_time, color=color, alpha=0.12 if task.complete else 0.05)
        a0.text((task.start_time + task.end_time) / 2, 0.95, f"{k}" + ("" if task.complete else " (incomplete)"),
                transform=a0.get_xaxis_transform(), ha="center", va="top")
        for ev in (task.grasp_time, task.release_time):
            if ev is not None:
                a0.axvline(ev, color="grey", lw=0.6)
    a0.legend(loc="lower right", fontsize=8)
    a1.legend(loc="upper right", fontsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def _shade_tasks(ax, tasks) -> None:
    for k, task in enumerate(tasks):
        ax.axvspan(task["start_time"], task["end_time"], color="tab:orange" if k % 2 else "tab:purple", alpha=0.1)


def plot_task_trajectories(path: Path, ref, series: dict, tasks) -> None:
    """The paper's Fig. 2b: each task's trajectory against the reference, in 3D
    (the estimates as compared: aligned when they were)."""
    n = max(len(tasks), 1)
    fig = plt.figure(figsize=(4.2 * n, 4.4), constrained_layout=True)
    for k, task in enumerate(tasks):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        m = (ref.t >= task["start_time"]) & (ref.t <= task["end_time"])
        ax.plot(*ref.p[m].T, color="k", lw=2, label="reference")
        for name, res in series.items():
            mm = (res["t"] >= task["start_time"]) & (res["t"] <= task["end_time"])
            if mm.any():
                ax.plot(*res["p_aligned"][mm].T, lw=1, label=name)
        ax.set_title(f"task {task['index']}" + ("" if task.get("complete", True) else " (incomplete)"))
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        if k == 0:
            ax.legend(fontsize=7, loc="upper left")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def plot_errors_over_time(path: Path, series: dict, tasks) -> None:
    """The paper's Fig. 2c: position and orientation error over time for each
    method, with the task spans shaded."""
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(11, 5.5), sharex=True, constrained_layout=True)
    for name, res in series.items():
        # floored for the log axis: an exact pose (a copy, a test) has zero error
        a0.plot(res["t"], np.maximum(res["translation_m"] * 1e3, 1e-4), lw=0.8, label=name)
        a1.plot(res["t"], np.maximum(res["rotation_deg"], 1e-5), lw=0.8, label=name)
    for ax in (a0, a1):
        _shade_tasks(ax, tasks)
        ax.set_yscale("log")
    a0.set_ylabel("position error (mm)")
    a1.set_ylabel("orientation error (deg)")
    a1.set_xlabel("session time (s)")
    if series:  # none when ORB-SLAM3 tracked too little to align and nothing else was run
        a0.legend(fontsize=8, ncol=len(series))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


A4_MM = (210.0, 297.0)
A3_MM = (297.0, 420.0)
SHEET_MARGIN_MM = 15.0
#: white quiet zone around each marker (the detectors need one), mm
QUIET_MM = 6.0
#: between a quiet zone and its label, and between neighbouring cells, mm
GAP_MM = 2.0
LABEL_PT = 6.0
NOTE_PT = 7.0


@lru_cache(maxsize=None)
def _text_size_mm(text: str, fontsize: float) -> tuple[float, float]:
    """(width, height) in mm of ``text`` as matplotlib lays it out."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1, 1), dpi=72)
    bb = fig.text(0, 0, text, fontsize=fontsize).get_window_extent(FigureCanvasAgg(fig).get_renderer())
    return bb.width / 72 * 25.4, bb.height / 72 * 25.4


def sheet_size(size_mm: float) -> tuple[float, float]:
    """A4 if the marker with its quiet zone fits A4's width inside the margins, else A3."""
    for page in (A4_MM, A3_MM):
        if size_mm + 2 * (SHEET_MARGIN_MM + QUIET_MM) <= page[0]:
            return page
    from .errors import InputError

    raise InputError(f"a {size_mm:g} mm marker does not fit on an A3 sheet (at most "
                     f"{A3_MM[0] - 2 * (SHEET_MARGIN_MM + QUIET_MM):g} mm with its margins)")


@dataclass(frozen=True)
class Placement:
    page: int
    x: float  # the marker's lower-left corner, mm from the page's lower-left
    y: float
    size: float
    label_box: tuple[float, float, float, float]  # x0, y0, x1, y1 mm; the label's top-left is (x0, y1)


def layout_markers(sizes_mm: list[float], labels: list[str], notes_mm: float = 0.0) -> tuple[list[tuple[float, float]], list[Placement]]:
    """(page sizes, each marker's placement): markers in rows from the top of
    each page in the given order, each cell as wide as its marker's quiet zone or
    its label, whichever is wider, the label below the quiet zone; A4 pages for
    every marker that fits A4, then A3 pages for the rest. ``notes_mm`` is kept
    free at the top of the first page."""
    pages: list[tuple[float, float]] = []
    out: list[Placement | None] = [None] * len(sizes_mm)
    by_page = [(sheet_size(s), i) for i, s in enumerate(sizes_mm)]
    for page_mm in (A4_MM, A3_MM):
        todo = [i for p, i in by_page if p == page_mm]
        if not todo:
            continue
        W, H = page_mm
        pages.append(page_mm)
        x, y_top, row_h = SHEET_MARGIN_MM, H - SHEET_MARGIN_MM - (notes_mm if len(pages) == 1 else 0.0), 0.0
        for i in todo:
            s = sizes_mm[i]
            lw, lh = _text_size_mm(labels[i], LABEL_PT)
            w, h = max(s + 2 * QUIET_MM, lw), s + 2 * QUIET_MM + GAP_MM + lh
            if x + w > W - SHEET_MARGIN_MM:  # next row
                x, y_top, row_h = SHEET_MARGIN_MM, y_top - row_h, 0.0
            if y_top - h < SHEET_MARGIN_MM:  # next page
                pages.append(page_mm)
                x, y_top, row_h = SHEET_MARGIN_MM, H - SHEET_MARGIN_MM, 0.0
            label_top = y_top - s - 2 * QUIET_MM - GAP_MM
            out[i] = Placement(len(pages) - 1, x + QUIET_MM, y_top - QUIET_MM - s, s, (x, label_top - lh, x + lw, label_top))
            x += w + GAP_MM
            row_h = max(row_h, h + GAP_MM)
    return pages, out


def marker_figures(items: list[tuple[np.ndarray, float, str]], title: str = "", notes: list[str] = ()) -> tuple[list, list[Placement]]:
    """The pages of ``marker_sheets`` as matplotlib figures (1 figure unit = 1 mm
    on paper), with each marker's placement; ``notes`` are printed at the top of
    the first page."""
    note_h = (_text_size_mm("\n".join(notes), NOTE_PT)[1] + GAP_MM) if notes else 0.0
    pages, places = layout_markers([s for _, s, _ in items], [lbl for _, _, lbl in items], note_h)
    figs = []
    for page, (W, H) in enumerate(pages):
        fig = plt.figure(figsize=(W / 25.4, H / 25.4))
        ax = fig.add_axes([0, 0, 1, 1])
        ax.set_xlim(0, W)
        ax.set_ylim(0, H)
        ax.axis("off")
        # 100 mm scale bar and the title along the bottom margin
        ax.plot([SHEET_MARGIN_MM, SHEET_MARGIN_MM + 100], [6, 6], color="k", lw=1)
        ax.text(SHEET_MARGIN_MM, 8, "100 mm: print at 100 %, then measure", fontsize=7)
        paper = "A4" if (W, H) == A4_MM else "A3"
        ax.text(W - SHEET_MARGIN_MM, 8, f"{title}  page {page + 1}/{len(pages)}, {paper}", fontsize=7, ha="right")
        if page == 0 and notes:
            ax.text(SHEET_MARGIN_MM, H - SHEET_MARGIN_MM, "\n".join(notes), fontsize=NOTE_PT, va="top")
        for (img, s, label), pl in zip(items, places):
            if pl.page == page:
                ax.imshow(img, cmap="gray", vmin=0, vmax=255, extent=(pl.x, pl.x + s, pl.y, pl.y + s), interpolation="nearest")
                ax.text(pl.label_box[0], pl.label_box[3], label, fontsize=LABEL_PT, va="top", ha="left")
        figs.append(fig)
    return figs, places


def marker_sheets(path: Path, items: list[tuple[np.ndarray, float, str]], title: str = "", fmt: str = "pdf", dpi: int = 300,
                  notes: list[str] = ()) -> int:
    """Printable pages of markers at true size: items are (image, edge length
    in mm of the image's outer black square, label). Returns the page count.
    Print at 100 % (no "fit to page") and check the 100 mm scale bar."""
    from matplotlib.backends.backend_pdf import PdfPages

    figs, _ = marker_figures(items, title, notes)
    with atomic_path(path) as tmp:
        if fmt == "pdf":
            with PdfPages(tmp) as pdf:
                for fig in figs:
                    pdf.savefig(fig)
        else:  # one page as an image (for checking the scale)
            figs[0].savefig(tmp, dpi=dpi, format=fmt)
    for fig in figs:
        plt.close(fig)
    return len(figs)
