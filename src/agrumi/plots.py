"""Figures (matplotlib, written atomically as PNG)."""

from __future__ import annotations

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
    a0.legend(fontsize=8, ncol=len(series))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


A4_MM = (210.0, 297.0)
A3_MM = (297.0, 420.0)
SHEET_MARGIN_MM = 15.0
#: white quiet zone around each marker (the detectors need one), mm
QUIET_MM = 6.0


def sheet_size(sizes_mm: list[float]) -> tuple[float, float]:
    """A4, or A3 when the largest marker and its quiet zone do not fit A4's width."""
    return A4_MM if max(sizes_mm, default=0) + 2 * (SHEET_MARGIN_MM + QUIET_MM) <= A4_MM[0] else A3_MM


def layout_markers(sizes_mm: list[float], page_mm: tuple[float, float] = A4_MM) -> list[tuple[int, float, float]]:
    """(page, x, y) of each square's lower-left corner in mm, packed in rows from
    the top of each page, with a quiet zone and room for a label below each."""
    W, H = page_mm
    out, page, x, y_top, row_h = [], 0, SHEET_MARGIN_MM, H - SHEET_MARGIN_MM, 0.0
    for s in sizes_mm:
        cell_w, cell_h = s + 2 * QUIET_MM, s + 2 * QUIET_MM + 6.0  # 6 mm for the label
        if s + 2 * SHEET_MARGIN_MM > min(W, H):
            raise ValueError(f"a {s:g} mm marker does not fit on a {W:g}x{H:g} mm page")
        if x + cell_w > W - SHEET_MARGIN_MM:  # next row
            x, y_top, row_h = SHEET_MARGIN_MM, y_top - row_h, 0.0
        if y_top - cell_h < SHEET_MARGIN_MM:  # next page
            page, x, y_top, row_h = page + 1, SHEET_MARGIN_MM, H - SHEET_MARGIN_MM, 0.0
        out.append((page, x + QUIET_MM, y_top - QUIET_MM - s))
        x += cell_w
        row_h = max(row_h, cell_h)
    return out


def marker_sheets(path: Path, items: list[tuple[np.ndarray, float, str]], title: str = "", fmt: str = "pdf", dpi: int = 300) -> int:
    """Printable pages of markers at true size: items are (image, edge length
    in mm of the image's outer black square, label). Returns the page count.
    Print at 100 % (no "fit to page") and check the 100 mm scale bar."""
    from matplotlib.backends.backend_pdf import PdfPages

    sizes = [s for _, s, _ in items]
    W, H = sheet_size(sizes)
    places = layout_markers(sizes, (W, H))
    n_pages = max(p for p, _, _ in places) + 1 if places else 0
    figs = []
    for page in range(n_pages):
        fig = plt.figure(figsize=(W / 25.4, H / 25.4))
        ax = fig.add_axes([0, 0, 1, 1])
        ax.set_xlim(0, W)
        ax.set_ylim(0, H)
        ax.axis("off")
        # 100 mm scale bar and the title along the bottom margin
        ax.plot([SHEET_MARGIN_MM, SHEET_MARGIN_MM + 100], [6, 6], color="k", lw=1)
        ax.text(SHEET_MARGIN_MM, 8, "100 mm: print at 100 %, then measure", fontsize=7)
        ax.text(W - SHEET_MARGIN_MM, 8, f"{title}  page {page + 1}/{n_pages}", fontsize=7, ha="right")
        for (img, s, label), (p, x, y) in zip(items, places):
            if p == page:
                ax.imshow(img, cmap="gray", vmin=0, vmax=255, extent=(x, x + s, y, y + s), interpolation="nearest")
                ax.text(x, y - QUIET_MM - 0.5, label, fontsize=6, va="top")
        figs.append(fig)
    with atomic_path(path) as tmp:
        if fmt == "pdf":
            with PdfPages(tmp) as pdf:
                for fig in figs:
                    pdf.savefig(fig)
        else:  # one page as an image (for checking the scale)
            figs[0].savefig(tmp, dpi=dpi, format=fmt)
    for fig in figs:
        plt.close(fig)
    return n_pages
