"""Figures (matplotlib, written atomically as PNG)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .formats import atomic_path  # noqa: E402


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
        a0.plot(res["t"], res["translation_m"] * 1e3, lw=0.8, label=name)
        a1.plot(res["t"], res["rotation_deg"], lw=0.8, label=name)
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
