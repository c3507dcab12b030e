"""The ``agrumi`` command line. It only parses arguments, calls library
functions and prints their results; no algorithm lives here."""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import typer
import typer.core

try:  # typer 0.2x carries its own copy of click; older typer uses click itself
    from typer._click import exceptions as click_errors
except ImportError:  # pragma: no cover
    from click import exceptions as click_errors
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from . import __version__
from .errors import AgrumiError, InputError
from .progress import ProgressFn, no_progress
from .io.staging import killing_progress

class _OneLineErrors(typer.core.TyperGroup):
    """Usage errors (a bad option value, a missing argument) as one line on
    stderr and exit 1, like every other agrumi error, instead of click's
    multi-line panel; ``AGRUMI_DEBUG=1`` shows click's own report."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        if not standalone_mode or os.environ.get("AGRUMI_DEBUG"):
            return super().main(*args, standalone_mode=standalone_mode, **kwargs)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except click_errors.NoArgsIsHelpError as e:
            e.show()
            sys.exit(e.exit_code)
        except click_errors.ClickException as e:
            _configure_consoles()
            err.print(f"[bold red]agrumi: error:[/] {_usage_line(e)}", highlight=False, soft_wrap=True, markup=True)
            sys.exit(1)
        except (typer.Abort, KeyboardInterrupt):
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


def _usage_line(e: click_errors.ClickException) -> str:
    from rich.markup import escape

    msg = " ".join(e.format_message().split())
    ctx = getattr(e, "ctx", None)
    where = f" (see 'agrumi {ctx.info_name} --help')" if ctx is not None and ctx.parent is not None else " (see 'agrumi --help')"
    return escape(msg + where)


app = typer.Typer(
    name="agrumi",
    help="Task samples and 6-DoF trajectories from one continuous hand-held-gripper demonstration.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=_OneLineErrors,
)
out = Console()
err = Console(stderr=True)


def _configure_consoles() -> None:
    """Output that is not a terminal (a pipe, a log) gets whole lines: no
    wrapping at 80 columns, tables at their natural width, no progress bars."""
    for c in (out, err):
        if not c.is_terminal:
            c.soft_wrap = True
            c.width = 10_000


QuietOpt = typer.Option(False, "--quiet", "-q", help="Print nothing but errors.")


@contextmanager
def _progress(quiet: bool) -> Iterator[ProgressFn]:
    """A rich progress bar per label, unless quiet or stderr is not a terminal
    (a log would fill with the bars' redraws)."""
    if quiet or not err.is_terminal:
        yield no_progress
        return
    bars = Progress(TextColumn("{task.description:<16}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=err, transient=False)
    tasks: dict[str, int] = {}

    def update(label: str, done: int, total: int) -> None:
        if label not in tasks:
            tasks[label] = bars.add_task(label, total=total)
        bars.update(tasks[label], completed=done, total=total)

    with bars:
        yield update


def _warn(text: str, style: str = "yellow") -> None:
    """One warning, one line on stderr (never wrapped; the text's brackets are not markup)."""
    from rich.markup import escape

    err.print(f"[{style}]warning:[/] {escape(text)}", highlight=False, soft_wrap=True)


def _fail(e: Exception) -> None:
    from rich.markup import escape

    err.print(f"[bold red]agrumi: error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
    raise typer.Exit(1)


def _run(quiet: bool, fn, *args, **kwargs):
    """Call a library function with progress bars; a known error becomes one
    line and exit 1 (``AGRUMI_DEBUG=1``: the traceback too)."""
    try:
        with _progress(quiet) as progress:
            return fn(*args, progress=killing_progress(progress), **kwargs)
    except AgrumiError as e:
        if os.environ.get("AGRUMI_DEBUG"):
            raise
        _fail(e)
    except OSError as e:
        # the library turns its own file handling's errors into AgrumiError;
        # this is the boundary for the rest (a file vanishing under a reader)
        if os.environ.get("AGRUMI_DEBUG"):
            raise
        where = f"{e.filename}: " if e.filename else ""
        _fail(OSError(f"{where}{e.strerror or e} (set AGRUMI_DEBUG=1 for the traceback)"))


def _version(value: bool) -> None:
    if value:
        out.print(f"agrumi {__version__}")
        raise typer.Exit()


def _positive(value: float | None) -> float | None:
    """A typer callback: a number that must be above zero (typer's ``min`` is inclusive)."""
    if value is not None and not value > 0:
        raise typer.BadParameter(f"{value:g} is not above 0")
    return value


@app.callback()
def main(version: Optional[bool] = typer.Option(None, "--version", callback=_version, is_eager=True, help="Show the version.")) -> None:
    """agrumi: from one continuous on-board video to training-ready task samples."""
    _configure_consoles()


@app.command()
def simulate(
    out_dir: Path = typer.Argument(..., help="Folder to write the session into."),
    preset: str = typer.Option("quick", help="quick (tests, ~15 s), paper (the paper's experiment) or occlusion (paper, every external camera blind 1 s in every 5 s)."),
    seed: int = typer.Option(0, help="Random seed: the same seed gives the same session."),
    tasks: Optional[int] = typer.Option(None, min=1, help="Number of apples to harvest (default: the preset's)."),
    cameras: Optional[int] = typer.Option(None, min=2, max=4, help="Number of external cameras (default 2, at most 4)."),
    finger_dropout: Optional[float] = typer.Option(None, min=0.0, max=1.0, help="Fraction of frames with unreadable finger markers."),
    storage_occluded: bool = typer.Option(False, "--storage-occluded", help="A leaf sways in front of the storage marker."),
    wind: float = typer.Option(0.0, help="Wind speed at the canopy (m/s, 0-15; 3 is a gentle breeze): leaves in front of the trees sway in it. 0: a still scene."),
    repeating_foliage: bool = typer.Option(False, "--repeating-foliage", help="The trees' foliage is one 0.5 m tile repeated, as a real row looks alike everywhere."),
    onboard_size: Optional[str] = typer.Option(None, help="On-board video size WIDTHxHEIGHT (default: the preset's; 960x720 is what UMI runs ORB-SLAM3 at)."),
    onboard_only: bool = typer.Option(False, "--onboard-only", help="Record no external camera, as UMI records (the GoPro alone): for segment and agrumi slam; the same session otherwise."),
    overwrite: bool = typer.Option(False, help="Replace OUT_DIR if it is not empty."),
    quiet: bool = QuietOpt,
) -> None:
    """Render a complete simulated session with ground truth."""
    from .sim.presets import parse_size
    from .sim.session import simulate as run

    try:
        size = None if onboard_size is None else parse_size(onboard_size)
    except AgrumiError as e:
        _fail(e)
    r = _run(quiet, run, out_dir, preset, seed=seed, n_tasks=tasks, n_external=cameras, finger_dropout=finger_dropout,
             storage_occluded=storage_occluded or None, wind=wind, repeating_foliage=repeating_foliage or None,
             onboard_size=size, onboard_only=onboard_only or None, overwrite=overwrite)
    if not quiet:
        ext = ", ".join(f"{k} {v}" for k, v in r.external_frames.items())
        out.print(f"Wrote {r.path}: {r.duration_s:.1f} s, {r.n_tasks} tasks, on-board {r.onboard_frames} frames, "
                  + (f"{ext} frames." if ext else "no external camera."))


@app.command()
def segment(
    session: Path = typer.Argument(..., help="Session folder (or its session.yaml)."),
    suggest: bool = typer.Option(False, "--suggest", help="Also propose thresholds from the signals, and say why."),
    clips: bool = typer.Option(False, "--clips", help="Also write one MP4 per task to output/clips/."),
    quiet: bool = QuietOpt,
) -> None:
    """Split the continuous on-board video into task samples."""
    from .stages import run_stage

    r = _run(quiet, run_stage, "segment", session, clips=clips, suggest=suggest)
    for w in r.warnings:  # on stderr, --quiet or not
        _warn(w)
    if quiet:
        return
    _print_tasks(r)
    if r.suggestions:
        values, why = r.suggestions
        out.print("[bold]Suggested thresholds[/] (session.yaml 'thresholds'):")
        for line in why:
            out.print(f"  - {line}")
    out.print("Wrote " + ", ".join(str(p) for p in r.outputs[:4]) + (f" and {len(r.outputs) - 4} clips" if len(r.outputs) > 4 else ""))


def _print_tasks(r) -> None:
    table = Table(title=f"Task samples (width calibrated from the {r.calibration.source})")
    for col in ("task", "start (s)", "grasp (s)", "release (s)", "end (s)", "frames", "complete"):
        table.add_column(col, justify="right")
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    for t in r.tasks:
        table.add_row(str(t.index), fmt(t.start_time), fmt(t.grasp_time), fmt(t.release_time), fmt(t.end_time),
                      f"{t.start_frame}-{t.end_frame}", "yes" if t.complete else "[yellow]no[/]")
    out.print(table)
    out.print("Detection rates: " + ", ".join(f"{k} {v:.0%}" for k, v in r.detection_rates.items()))


@app.command("calibrate-rig")
def calibrate_rig(
    session: Path = typer.Argument(..., help="Session folder (or its session.yaml)."),
    refine: bool = typer.Option(False, "--refine", help="Then a bundle adjustment over tag and body-marker corners."),
    frames: int = typer.Option(60, min=1, help="Frames per external camera to read the tags in."),
    quiet: bool = QuietOpt,
) -> None:
    """Put the external cameras in one frame from the AprilTags under them (output/rig.json)."""
    from .stages import run_stage

    r = _run(quiet, run_stage, "calibrate-rig", session, refine=refine, n_frames=frames)
    # e.g. a rejected bundle adjustment: on stderr, --quiet or not
    for w in r.warnings:
        _warn(w)
    if quiet:
        return
    from .rig import covariance_stds

    table = Table(title="External camera rig (world = the tag under cam0)")
    for col in ("camera", "position (m)", "1 sigma (mm / deg)", "tag views", "position only", "flipped", "inconsistency (mm / deg)",
                "tag reprojection (px)"):
        table.add_column(col, justify="right")
    for name, T in r.rig.items():
        res = r.residuals[name]
        pos, rot = res["position_inconsistency_m_median"], res["rotation_inconsistency_deg_median"]
        inc = f"{'-' if pos is None else f'{pos * 1e3:.1f}'} / {'-' if rot is None else f'{rot:.2f}'}"
        rms = "-" if res["tag_reprojection_px_rms"] is None else f"{res['tag_reprojection_px_rms']:.2f}"
        ps, rs = covariance_stds(r.covariances.get(name))
        std = "-" if ps is None else f"{ps * 1e3:.1f} / {rs:.2f}"
        table.add_row(name, " ".join(f"{v:+.3f}" for v in T[:3, 3]), std, str(res["tag_views"]),
                      str(res["position_only_views"]), str(res["rejected"]["flipped"]), inc, rms)
    out.print(table)
    if r.refine:
        out.print(f"Bundle adjustment: tag corners {r.refine['tag_reprojection_px_rms']:.2f} px RMS"
                  + (f", body markers {r.refine['body_reprojection_px_rms']:.2f} px RMS at {r.refine['body_instants']} instants"
                     if r.refine["body_reprojection_px_rms"] is not None else ", no shared body-marker views"))
    if r.selection:
        fmt = lambda v: "-" if v is None else f"{v:.3f} px"  # noqa: E731
        scores = r.selection["heldout_px_rms"]
        out.print(f"Held-out tag views ({r.selection['heldout_views']}): Nelder-Mead {fmt(scores['nelder-mead'])}, "
                  f"bundle adjustment {fmt(scores['bundle adjustment'])} RMS; kept: {r.method}")
    out.print(f"Wrote {r.outputs[0]}")


@app.command()
def localize(
    session: Path = typer.Argument(..., help="Session folder (or its session.yaml)."),
    quiet: bool = QuietOpt,
) -> None:
    """The on-board camera's pose in every external frame, from the body markers (output/marker_poses.csv)."""
    from .stages import run_stage

    r = _run(quiet, run_stage, "localize", session)
    if quiet:
        return
    table = Table(title="Poses from the body markers")
    for col in ("camera", "frames", "posed", "1 marker", "2 markers", "3+ markers", "ambiguous", "corner noise (px)"):
        table.add_column(col, justify="right")
    for name, rows in r.rows.items():
        n = [x["n_markers"] for x in rows]
        table.add_row(name, str(len(rows)), str(sum(k > 0 for k in n)), str(n.count(1)), str(n.count(2)), str(sum(k >= 3 for k in n)),
                      str(sum(x["ambiguous"] for x in rows)), f"{r.sigma_px[name]:.2f}")
    out.print(table)
    out.print(f"Wrote {r.outputs[0]}")


@app.command()
def track(
    session: Path = typer.Argument(..., help="Session folder (or its session.yaml)."),
    method: str = typer.Option("smoother", help="smoother (ESKF + RTS, the default), eskf (forward only), rl (robot_localization's EKF, the paper's method) or markers (interpolated marker poses)."),
    max_imu_gap: float = typer.Option(0.1, callback=_positive, help="Longest IMU gap (s) accepted; a longer one is an error."),
    refine_rig: bool = typer.Option(False, "--refine-rig", help="Re-pose each camera but the first against the IMU and the other cameras' fused trajectory (helps a rig without calibrate-rig --refine); writes output/rig_refined.json."),
    quiet: bool = QuietOpt,
) -> None:
    """The on-board camera's trajectory from the IMU and the marker poses (output/trajectory.tum and more)."""
    from .stages import run_stage

    r = _run(quiet, run_stage, "track", session, method=method, max_imu_gap_s=max_imu_gap, refine_rig=refine_rig)
    # what cannot be trusted is said on stderr, --quiet or not
    for w in r.offsets.get("warnings", []):
        _warn(w)
    for v in (r.verdicts or {}).get("tasks", []):
        if v["verdict"] == "bad":
            _warn(f"task {v['index']} trajectory bad: {'; '.join(v['reasons'])}", "red")
    if quiet:
        return
    o = r.offsets
    imu = o["imu"]
    std = f" +- {imu['std_s'] * 1e3:.1f} ms" if imu["std_s"] is not None else ""
    out.print(f"IMU time offset {imu['time_offset_s'] * 1e3:.1f} ms{std} ({imu['method']})")
    for cam, c in o["cameras"].items():
        if c["clock_offset_s"] is None:
            out.print(f"[yellow]{cam}: {c['dropped']}[/]")
            continue
        sd = f" +- {c['std_s'] * 1e3:.1f} ms" if c["std_s"] is not None else ""
        out.print(f"{cam} clock offset {c['clock_offset_s']:.4f} s{sd} (to the IMU's clock {c['relative_to_imu_s']:.4f} s "
                  f"+- {c['relative_std_s'] * 1e3:.1f} ms, {c['method']})")
    for cam, c in (r.rig_corrections or {}).items():
        out.print(f"{cam} re-posed by {c['shift_m'] * 1e3:.1f} mm, {c['rotation_deg']:.3f} deg: its poses "
                  f"{c['rms_before_m'] * 1e3:.1f} -> {c['rms_after_m'] * 1e3:.1f} mm RMS from the others' trajectory")
    if r.gravity is not None:
        out.print(f"Gravity in the world frame {np.round(r.gravity, 3).tolist()} m/s^2; pose measurements used {r.accepted}, "
                  f"gated out {r.rejected}")
    out.print(f"{len(r.t)} frames, {int(r.lost.sum())} outside the marker poses' span (lost). Wrote " + ", ".join(str(x.name) for x in r.outputs))
    if r.verdicts:
        out.print(verdict_table(r.verdicts))
        for v in r.verdicts["tasks"]:
            for why in v["reasons"]:
                out.print(f"  task {'-' if v['index'] is None else v['index']}: {why}")


def verdict_table(verdicts: dict) -> Table:
    """output/verdicts.json as a table: one row per task."""
    table = Table(title=f"Trajectory verdicts (session: {verdicts['session']})")
    for col in ("task", "s", "verdict", "poses", "cover", "gap s", "chi2", "storage mm", "video lag ms"):
        table.add_column(col)
    colour = {"ok": "green", "suspect": "yellow", "bad": "red"}
    for v in verdicts["tasks"]:
        f = v["figures"]
        table.add_row("-" if v["index"] is None else str(v["index"]), f"{v['start_time']:.1f}-{v['end_time']:.1f}",
                      f"[{colour[v['verdict']]}]{v['verdict']}[/]", str(f.get("poses")), f"{f.get('coverage', 0):.0%}",
                      f"{f.get('longest_gap_s', float('nan')):.2f}", f"{f.get('median_pose_chi2', float('nan')):.2f}",
                      f"{f.get('storage_spread_m', float('nan')) * 1e3:.1f}", f"{f.get('video_lag_s', float('nan')) * 1e3:+.1f}")
    return table


def _pose7(text: str, option: str) -> np.ndarray:
    """'x,y,z,qx,qy,qz,qw' as a 4x4 transform."""
    from .geometry import transform_from_pose

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 7:
        raise AgrumiError(f"{option}: expected 7 comma-separated numbers x,y,z,qx,qy,qz,qw, got '{text}'")
    q = np.asarray(v[3:])
    if abs(np.linalg.norm(q) - 1) > 1e-3:
        raise AgrumiError(f"{option}: the quaternion qx,qy,qz,qw has norm {np.linalg.norm(q):.6g}, expected 1")
    return transform_from_pose(np.asarray(v[:3]), q / np.linalg.norm(q))


@app.command()
def fuse(
    imu: Path = typer.Option(..., help="IMU: a CSV with t,wx,wy,wz,ax,ay,az (s, rad/s, m/s^2) or an imu_data.json."),
    poses: Path = typer.Option(..., help="Poses: a CSV with t,x,y,z,qx,qy,qz,qw (+ std_* or cov_ij columns) or a TUM file."),
    output: Path = typer.Option(..., "--output", "-o", help="Fused poses of the measured body (TUM)."),
    method: str = typer.Option("smoother", help="smoother, eskf, rl or markers (as in 'agrumi track')."),
    imu_extrinsic: Optional[str] = typer.Option(None, help="The IMU's pose in the body frame: x,y,z,qx,qy,qz,qw (default identity)."),
    time_offset: float = typer.Option(0.0, help="IMU time minus pose time (s); with --estimate-time-offset, the starting guess."),
    estimate_time_offset: bool = typer.Option(False, "--estimate-time-offset", help="Find the offset from the gyro against the poses' rotation."),
    offset_search: float = typer.Option(1.0, callback=_positive, help="With --estimate-time-offset: search +- this many seconds around --time-offset."),
    gyro_noise: Optional[float] = typer.Option(None, callback=_positive, help="Gyro noise density (rad/s/sqrt(Hz)); default UMI's GoPro value, 1.5e-3."),
    accel_noise: Optional[float] = typer.Option(None, callback=_positive, help="Accelerometer noise density (m/s^2/sqrt(Hz)); default 1.7e-2."),
    gyro_walk: Optional[float] = typer.Option(None, callback=_positive, help="Gyro bias random walk (rad/s^2/sqrt(Hz)); default 5e-5."),
    accel_walk: Optional[float] = typer.Option(None, callback=_positive, help="Accelerometer bias random walk (m/s^3/sqrt(Hz)); default 5.5e-3."),
    pos_std: float = typer.Option(0.002, callback=_positive, help="Position std (m) of poses without covariance columns."),
    rot_std: float = typer.Option(0.2, callback=_positive, help="Rotation std (deg) of poses without covariance columns."),
    rate: Optional[float] = typer.Option(None, callback=_positive, help="Output at this rate (Hz) over the poses' span instead of at the pose timestamps."),
    max_imu_gap: float = typer.Option(0.1, callback=_positive, help="Longest IMU gap (s) accepted; a longer one is an error."),
    quality: Optional[Path] = typer.Option(None, help="Also write t,pos_std_m,rot_std_deg,since_update_s to this CSV."),
    quiet: bool = QuietOpt,
) -> None:
    """Fuse any IMU with any 6-DoF pose source (the fusion of 'agrumi track', for your own data)."""
    from .track import noise_model, run_fuse

    try:
        T_body_imu = _pose7(imu_extrinsic, "--imu-extrinsic") if imu_extrinsic else None
        noise = noise_model(gyro_noise_density=gyro_noise, accel_noise_density=accel_noise, gyro_random_walk=gyro_walk,
                            accel_random_walk=accel_walk)
    except AgrumiError as e:
        _fail(e)
    r = _run(quiet, run_fuse, imu, poses, output, method=method, T_body_imu=T_body_imu, time_offset_s=time_offset,
             estimate_offset=estimate_time_offset, offset_search_s=offset_search, noise=noise, rate_hz=rate,
             max_imu_gap_s=max_imu_gap, pos_std_m=pos_std, rot_std_deg=rot_std, quality_path=quality)
    if quiet:
        return
    sd = f" +- {r.time_offset_std_s * 1e3:.2f} ms (estimated)" if r.time_offset_std_s is not None else " (given)"
    out.print(f"{r.n_poses} poses, {r.n_imu} IMU samples; IMU time - pose time {r.time_offset_s * 1e3:.2f} ms{sd}")
    f = r.fused
    if f.gravity is not None:
        out.print(f"Gravity in the poses' frame {np.round(f.gravity, 3).tolist()} m/s^2; poses used {f.accepted}, gated out {f.rejected}")
    out.print(f"Wrote {len(r.t)} poses to " + ", ".join(str(p) for p in r.outputs))


def _stats_table(title: str, res: dict) -> Table:
    table = Table(title=title)
    for col in ("", "rmse", "mean", "median", "std", "min", "max"):
        table.add_column(col, justify="right")
    for key, label, scale in (("translation_m", "translation (mm)", 1e3), ("rotation_deg", "rotation (deg)", 1.0)):
        st = res[key]
        table.add_row(label, *(f"{st[k] * scale:.4f}" for k in ("rmse", "mean", "median", "std", "min", "max")))
    return table


@app.command()
def ape(
    ref: Path = typer.Argument(..., help="Reference trajectory (motion capture, ground truth)."),
    est: Path = typer.Argument(..., help="Estimated trajectory."),
    format: str = typer.Option("tum", "--format", help="tum, euroc, umi (camera_trajectory.csv) or motive (OptiTrack CSV)."),
    est_format: Optional[str] = typer.Option(None, help="The estimate's format, if it differs from --format."),
    align: str = typer.Option("se3", help="se3 (Umeyama), sim3 (with scale, monocular SLAM) or none."),
    max_diff: float = typer.Option(0.01, callback=_positive, help="Largest time difference (s) of associated poses."),
    sync: str = typer.Option("nearest", help="nearest (evo's association) or interpolate (the reference read at the estimate's instants)."),
    offset: Optional[float] = typer.Option(0.0, help="Added to the estimate's times (s)."),
    estimate_offset: bool = typer.Option(False, "--estimate-offset", help="Estimate the offset from the angular speeds instead."),
    body: Optional[str] = typer.Option(None, help="Motive: the rigid body's name (needed when the file has several)."),
    json: Optional[Path] = typer.Option(None, "--json", help="Also write the figures to this JSON file."),
    quiet: bool = QuietOpt,
) -> None:
    """Absolute pose error of one trajectory against another (evo's numbers)."""
    from .evaluate import run_ape

    r = _run(quiet, run_ape, ref, est, ref_format=format, est_format=est_format, alignment=align, max_diff=max_diff,
             offset=None if estimate_offset else offset, body=body, sync=sync, json_path=json)
    if quiet:
        return
    out.print(f"{r['matched']} of {r['estimate_poses']} estimated poses matched {r['reference_poses']} reference poses "
              f"(max diff {r['max_diff_s']:g} s, offset {r['offset_s']:.4f} s); alignment {r['alignment']}"
              + (f", scale {r['scale']:.4f}" if r["alignment"] == "sim3" else ""))
    out.print(_stats_table("APE", r))
    if "rpe_1s" in r:
        out.print(_stats_table("RPE over 1 s", r["rpe_1s"]))


@app.command()
def evaluate(
    session: Path = typer.Argument(..., help="Session folder (or its session.yaml)."),
    gt: Optional[Path] = typer.Option(None, help="Reference trajectory (default: the session's groundtruth.trajectory)."),
    gt_format: str = typer.Option("tum", help="tum, euroc, motive or umi."),
    gt_body: Optional[str] = typer.Option(None, help="Motive: the gripper's rigid body."),
    gt_offset: float = typer.Option(0.0, help="Added to the reference's times to put them on the session clock (s)."),
    hand_eye: Optional[str] = typer.Option(None, help="The on-board camera's pose in the mocap rigid body: x,y,z,qx,qy,qz,qw, or 'estimate'."),
    orbslam: Optional[Path] = typer.Option(None, help="UMI's ORB-SLAM3 camera_trajectory.csv of the on-board video."),
    orbslam_offset: Optional[float] = typer.Option(0.0, help="Added to its timestamps (s); see --estimate-orbslam-offset."),
    estimate_orbslam_offset: bool = typer.Option(False, "--estimate-orbslam-offset", help="Estimate it from the angular speeds."),
    estimate: list[str] = typer.Option([], help="Another estimate: NAME=FILE or NAME=FILE:FORMAT (repeatable)."),
    align: str = typer.Option("se3", help="Alignment of ORB-SLAM3 and the other estimates (agrumi's own: none)."),
    max_diff: float = typer.Option(0.01, callback=_positive, help="Largest time difference (s) of associated poses."),
    quiet: bool = QuietOpt,
) -> None:
    """Every method per task and over the session against the reference: output/evaluation.json and output/figures/."""
    from .evaluate import markdown_table
    from .stages import run_stage

    extra = {}
    try:
        T = (hand_eye if hand_eye == "estimate" else _pose7(hand_eye, "--hand-eye")) if hand_eye else None
        for e in estimate:
            name, sep, rest = e.partition("=")
            if not sep or not name or not rest:
                raise AgrumiError(f"--estimate: expected NAME=FILE or NAME=FILE:FORMAT, got '{e}'")
            path, _, fmt = rest.rpartition(":") if rest.rsplit(":", 1)[-1] in ("tum", "euroc", "umi", "motive") else (rest, "", "tum")
            extra[name] = (path, fmt or "tum")
    except AgrumiError as e:
        _fail(e)
    r = _run(quiet, run_stage, "evaluate", session, gt=gt, gt_format=gt_format, gt_body=gt_body, T_body_cam=T, gt_offset=gt_offset,
             orbslam=orbslam, orbslam_offset=None if estimate_orbslam_offset else orbslam_offset, estimates=extra,
             alignment=align, max_diff=max_diff)
    if quiet:
        return
    out.print(markdown_table(r), markup=False, highlight=False, soft_wrap=True)
    out.print("Wrote " + ", ".join(str(p) for p in r.outputs))


@app.command()
def slam(
    session: Path = typer.Argument(..., help="Session folder (or its session.yaml)."),
    mode: str = typer.Option("mono-inertial", help="mono-inertial (UMI's mode) or mono."),
    vocabulary: Optional[Path] = typer.Option(None, help="An ORB vocabulary in DBoW2's text format (ORB-SLAM3's ORBvoc.txt, or one from 'agrumi vocabulary'); default: ORBvoc.txt if pyorbslam3 has it, else one trained on this session (optimistic)."),
    features: int = typer.Option(1250, min=100, help="ORB features per frame."),
    map_first: bool = typer.Option(True, "--map-first/--no-map-first", help="As UMI, a map first: feed the video twice, the first lap building the map (in mono played backwards), the second tracked against it."),
    pace: float = typer.Option(3.0, min=0.0, help="Feed frames no faster than this many times the video's frame period (1: real time, what ORB-SLAM3 is built for on a machine with cores to spare; 0: as fast as it goes). On 2 cores, 1 let its mapping fall behind."),
    quiet: bool = QuietOpt,
) -> None:
    """ORB-SLAM3 over the on-board video (optional extra agrumi[slam], GPL): output/slam-MODE/camera_trajectory.csv and more."""
    from .slam import run_slam

    r = _run(quiet, run_slam, session, mode=mode, vocabulary=vocabulary, features=features, map_first=map_first, pace=pace)
    for w in r.warnings:
        _warn(w)
    if quiet:
        return
    for name, p in r.passes.items():
        imu = "" if p.get("imu_initializations") is None else \
            f", IMU initialised {p['imu_initializations']} time(s) ({p['imu_initialized_fraction']:.0%} of frames)"
        out.print(f"{name} lap: {p['tracked']} of {p['frames']} frames tracked ({p['tracked_fraction']:.0%}), "
                  f"{p['maps']} map(s){imu}, {p['ms_per_frame_median']:.0f} ms a frame (median)")
    out.print("Wrote " + ", ".join(str(x.name) for x in r.outputs))


@app.command()
def vocabulary(
    sessions: list[Path] = typer.Argument(..., help="Session folders whose on-board videos to train on (not the one you will track, if you can)."),
    output: Path = typer.Option(..., "-o", "--output", help="The vocabulary file to write (DBoW2 text, for 'agrumi slam --vocabulary')."),
    every: float = typer.Option(0.1, callback=_positive, help="Seconds between the frames whose features are used."),
    quiet: bool = QuietOpt,
) -> None:
    """Train an ORB vocabulary for ORB-SLAM3 from sessions' on-board videos (cached by content)."""
    from .slam import train_session_vocabulary

    path, info = _run(quiet, train_session_vocabulary, sessions, output, every_s=every)
    if not quiet:
        out.print(f"Wrote {output} (cached as {path})")


@app.command()
def imu(
    video: Path = typer.Argument(..., help="A GoPro MP4 with its GPMF telemetry."),
    output: Path = typer.Option(Path("imu_data.json"), "--output", "-o", help="UMI's imu_data.json."),
    csv: Optional[Path] = typer.Option(None, "--csv", help="Also a CSV t,wx,wy,wz,ax,ay,az (what 'agrumi fuse' reads)."),
    axes: str = typer.Option("umi", help="umi (the axis order UMI's imu_data.json and ORB-SLAM3 settings use) or gpmf (GoPro's parser's)."),
    quiet: bool = QuietOpt,
) -> None:
    """The GoPro's accelerometer and gyroscope on the video clock (t = 0 at the first frame)."""
    from .gopro import run_imu

    g = _run(quiet, run_imu, video, output, csv, axes)
    if quiet:
        return
    out.print(f"{g.camera}, serial {g.serial or 'unknown'}, start {g.start_time.isoformat() if g.start_time else 'unknown'}; "
              f"video {g.fps:.3f} fps; timing from {'STMP' if g.timing == 'stmp' else 'a linear fit of the payload times'}")
    for key, name in (("ACCL", "accelerometer"), ("GYRO", "gyroscope")):
        s = g.imu.accel if key == "ACCL" else g.imu.gyro
        out.print(f"{name}: {g.n_samples[key]} samples, {g.rates_hz[key]:.3f} Hz, {s.t_s[0]:.4f} to {s.t_s[-1]:.4f} s")
    out.print(f"Wrote {output}" + (f" and {csv}" if csv else ""))


@app.command()
def markers(
    pdf: Path = typer.Option(..., "--pdf", help="The PDF to write."),
    session: Optional[Path] = typer.Option(None, help="Print this session's markers (default: the simulator's layout, UMI's ids and sizes)."),
    quiet: bool = QuietOpt,
) -> None:
    """Printable sheets of every marker at true size: fingers, cube, lateral, storage and the cameras' AprilTags."""
    from .pipeline import run_markers

    notes: list[str] = []
    n = _run(quiet, run_markers, pdf, session, notes=notes)
    for w in notes:  # markers left out (placeholders): on stderr, --quiet or not
        _warn(w)
    if not quiet:
        out.print(f"Wrote {pdf}: {n} pages. Print at 100 % (no 'fit to page') and measure the 100 mm bar.")


@app.command()
def init(
    session: Path = typer.Argument(..., help="The session folder to make."),
    onboard: Optional[Path] = typer.Option(None, help="The gripper's GoPro MP4 (its GPMF telemetry gives the IMU)."),
    external: list[str] = typer.Option([], help="NAME=VIDEO of an external camera (two or more)."),
    from_umi: Optional[Path] = typer.Option(None, help="A UMI session folder: one agrumi session per demo video."),
    gripper_calibration: Optional[Path] = typer.Option(None, help="The GoPro clip of the gripper opening and closing."),
    aruco_config: Optional[Path] = typer.Option(None, help="UMI's aruco_config.yaml (marker ids and sizes)."),
    intrinsics: Optional[Path] = typer.Option(None, help="The GoPro's OpenImuCameraCalibrator JSON (default: UMI's 2.7K calibration)."),
    quiet: bool = QuietOpt,
) -> None:
    """Make a session folder around your own videos; then 'agrumi check' lists what to fill in."""
    from .realdata import run_init, run_init_from_umi

    if from_umi is not None:
        notes: list[str] = []
        paths = _run(quiet, run_init_from_umi, session, from_umi, notes=notes)
        for line in notes:
            _warn(line)
        if not quiet:
            out.print(f"Wrote {len(paths)} sessions under {session}, one per UMI demo: " + ", ".join(p.parent.name for p in paths))
        return
    if onboard is None:
        _fail(AgrumiError("--onboard: the gripper's GoPro MP4 is needed (or --from-umi UMI_SESSION_DIR)"))
    ext = {}
    for e in external:
        name, sep, path = e.partition("=")
        if not sep or not name or not path:
            _fail(AgrumiError(f"--external: expected NAME=VIDEO, got '{e}'"))
        ext[name] = Path(path)
    p = _run(quiet, run_init, session, onboard, ext, gripper_calibration=gripper_calibration, aruco_config=aruco_config,
             intrinsics=intrinsics)
    if not quiet:
        out.print(f"Wrote {p}. Next: 'agrumi check {session}' lists the values to fill in.")


@app.command()
def check(
    session: Path = typer.Argument(..., help="Session folder (or its session.yaml)."),
    quiet: bool = QuietOpt,
) -> None:
    """Every missing or implausible value of a session, before any stage runs (exit code 1 if any)."""
    from .realdata import run_check

    r = _run(quiet, run_check, session)
    if not quiet:
        for line in r.info:
            out.print(line, highlight=False)
    for line in r.warnings:
        _warn(line)
    for line in r.problems:
        err.print(f"[bold red]problem:[/] {line}", highlight=False, soft_wrap=True)
    if not r.ok:
        raise typer.Exit(1)
    if not quiet:
        out.print("[green]No problems found.[/]")


@app.command("calibrate-camera")
def calibrate_camera(
    video: Path = typer.Argument(..., help="A video of a ChArUco board moved in front of the camera."),
    output: Path = typer.Option(..., "--output", "-o", help="The pinhole intrinsics JSON (what session.yaml points to)."),
    board: str = typer.Option("charuco", help="The board type (charuco)."),
    squares: str = typer.Option("7x5", help="Squares across x down, e.g. 7x5."),
    square: float = typer.Option(0.04, callback=_positive, help="Square edge (m)."),
    marker: float = typer.Option(0.03, callback=_positive, help="Marker edge (m)."),
    dictionary: str = typer.Option("DICT_5X5_100", help="The board's ArUco dictionary."),
    step: int = typer.Option(5, min=1, help="Use every STEP-th frame."),
    k3: bool = typer.Option(False, "--k3", help="Also fit k3 (strong distortion)."),
    quiet: bool = QuietOpt,
) -> None:
    """An external camera's intrinsics from a ChArUco board video (OpenCV)."""
    from .calibrate import BoardSpec, run_calibrate_camera

    try:
        if board != "charuco":
            raise AgrumiError(f"--board: '{board}' is not supported; expected charuco")
        cols, _, rows = squares.lower().partition("x")
        spec = BoardSpec((int(cols), int(rows)), square, marker, dictionary)
    except ValueError:
        _fail(AgrumiError(f"--squares: expected COLUMNSxROWS such as 7x5, got '{squares}'"))
    except AgrumiError as e:
        _fail(e)
    r = _run(quiet, run_calibrate_camera, video, output, spec, step, k3)
    if not quiet:
        c = r.camera
        out.print(f"{c.width}x{c.height}: fx {c.fx:.2f}, fy {c.fy:.2f}, cx {c.cx:.2f}, cy {c.cy:.2f}, distortion "
                  f"{[round(d, 5) for d in c.dist]}; RMS {r.rms_px:.3f} px over {r.views_used} views "
                  f"(of {r.frames_sampled} frames searched, 1 in {step} of the {r.frames_decoded} decoded). Wrote {output}")


@app.command()
def export(
    sessions: list[Path] = typer.Argument(..., help="Session folders (each segmented and tracked)."),
    output: Path = typer.Option(..., "--output", "-o", help="umi: the replay buffer, e.g. dataset.zarr.zip; lerobot: a folder."),
    format: str = typer.Option("umi", "--format", help="umi (UMI's zarr replay buffer) or lerobot (LeRobotDataset v3.0)."),
    max_pos_std: float = typer.Option(0.01, callback=_positive, help="Drop a task whose fused position std exceeds this anywhere (m)."),
    max_gap: float = typer.Option(2.0, callback=_positive, help="Drop a task that goes longer than this without a marker pose (s)."),
    max_lost: int = typer.Option(10, min=0, help="Drop a task with more frames outside the marker poses' span (UMI: 10)."),
    min_frames: int = typer.Option(24, min=1, help="Drop a task shorter than this (frames; UMI's min_episode_length)."),
    out_res: str = typer.Option("224,224", help="Image width,height."),
    compression_level: int = typer.Option(99, help="JPEG XL level of the umi images (UMI: 99, lossy)."),
    mirror: str = typer.Option("keep", help="keep, mask (UMI's --no_mirror) or swap (UMI's --mirror_swap) the gripper's mirrors."),
    accept: str = typer.Option("suspect", help="The worst trajectory verdict (output/verdicts.json) exported: ok, suspect (the default: bad tasks are dropped) or bad (every task)."),
    quiet: bool = QuietOpt,
) -> None:
    """Each complete task of the sessions as one training episode."""
    from .export import ExportOptions, run_export

    try:
        w, h = (int(v) for v in out_res.split(","))
        if w <= 0 or h <= 0:
            raise ValueError
    except ValueError:
        _fail(AgrumiError(f"--out-res: expected two positive integers 'width,height', got '{out_res}'"))
    if accept not in ("ok", "suspect", "bad"):
        _fail(AgrumiError(f"--accept: '{accept}' is not one of ok, suspect, bad"))
    opts = ExportOptions(max_pos_std_m=max_pos_std, max_since_update_s=max_gap, max_lost_frames=max_lost,
                         min_episode_frames=min_frames, out_res=(w, h), compression_level=compression_level, mirror=mirror,
                         accept_verdict=accept)
    r = _run(quiet, run_export, sessions, output, format, opts)
    if quiet:
        return
    for u in r.usage:
        out.print(f"{u.name}: {u.episodes} episodes, {u.used_s:.1f} of {u.available_s:.1f} s used")
        for k, why in u.dropped:
            out.print(f"  [yellow]task {k} dropped: {why}[/]")
    out.print(f"{int(r.used_ratio * 100)}% of raw data are used.")
    rate = r.frames / r.seconds_images if r.seconds_images > 0 else 0.0
    out.print(f"Wrote {r.path}: {r.episodes} episodes, {r.frames} steps ({rate:.0f} images/s)"
              + "".join(f"; UMI plan {p}" for p in r.plans))


@app.command()
def view(
    session: Path = typer.Argument(..., help="Session folder (or its session.yaml), at any stage."),
    save: Optional[Path] = typer.Option(None, "--save", help="The .rrd to write (default: output/session.rrd)."),
    spawn: bool = typer.Option(False, "--spawn", help="Then open it in the Rerun viewer (where a display is)."),
    every: int = typer.Option(2, min=1, help="Log every Nth frame of each video (1: full rate)."),
    max_res: int = typer.Option(640, min=0, help="Longest image side in pixels (0: full size)."),
    quiet: bool = QuietOpt,
) -> None:
    """A Rerun recording of the session: videos with detections, signals, task spans, rig, trajectories (optional extra agrumi[view])."""
    from .view import write_recording

    r = _run(quiet, write_recording, session, save, every=every, max_res=max_res or None, spawn=spawn)
    if quiet:
        return
    for note in r.notes:
        out.print(f"  {note}", markup=False, highlight=False, soft_wrap=True)
    out.print(f"Wrote {r.path} ({r.path.stat().st_size / 1e6:.1f} MB, {r.seconds:.1f} s)")


@app.command()
def run(
    paths: list[Path] = typer.Argument(..., help="Sessions, or folders searched for session.yaml (a field day)."),
    until: Optional[str] = typer.Option(None, help="Stop after this stage: segment, calibrate-rig, localize, track or evaluate."),
    only: Optional[str] = typer.Option(None, help="Run only this stage (its inputs must be up to date)."),
    force: bool = typer.Option(False, "--force", help="Rerun stages that are up to date."),
    jobs: int = typer.Option(1, min=1, help="Sessions at once on this machine (they share its cores)."),
    ray: bool = typer.Option(False, "--ray", help="Run the sessions as Ray tasks: on the cluster at --ray-address or RAY_ADDRESS, "
                                                   "else on a local Ray instance it starts."),
    ray_address: Optional[str] = typer.Option(None, help="With --ray: the cluster to join, e.g. ray://head:10001 or auto."),
    export: Optional[Path] = typer.Option(None, "--export", help="Then export every session's usable tasks to this dataset."),
    format: str = typer.Option("umi", "--format", help="The export's format: umi or lerobot."),
    report: Optional[Path] = typer.Option(None, "--report", help="The run's HTML report (default: agrumi-run-report.html in the first PATH's folder)."),
    quiet: bool = QuietOpt,
) -> None:
    """The whole pipeline on each session: every stage it can run, skipped when up to date; one row per session at the end."""
    from .batch import run_and_report

    r = _run(quiet, run_and_report, paths, until=until, only=only, force=force, jobs=jobs,
             ray_address=ray_address, use_ray=ray, export=export, export_format=format,
             report=report)
    for s in r.sessions:  # what cannot be trusted, and failures: on stderr, --quiet or not
        for w in s.warnings:
            _warn(f"{s.name}: {w}")
        if s.failure:
            err.print(f"[bold red]agrumi: error:[/] {s.name}: {s.failure}", highlight=False, soft_wrap=True, markup=True)
    if not quiet:
        out.print(run_table(r.sessions))
        if r.export is not None:
            out.print(f"Exported {r.export.episodes} episodes ({r.export.frames} steps) to {r.export.path}")
        if r.report:
            out.print(f"Report: {r.report}")
    if r.export_failure:
        err.print(f"[bold red]agrumi: error:[/] export: {r.export_failure}", highlight=False, soft_wrap=True)
    if any(s.failure for s in r.sessions) or r.export_failure:
        raise typer.Exit(1)


def run_table(sessions) -> Table:
    """agrumi run's summary: one row per session."""
    from .stages import ORDER

    table = Table(title="agrumi run")
    for col in ("session", "tasks", "complete", "task verdicts", *ORDER, "result"):
        table.add_column(col)
    colour = {"ok": "green", "suspect": "yellow", "bad": "red"}
    for s in sessions:
        ver = " ".join(f"[{colour.get(v, 'white')}]{v}[/]" for v in s.task_verdicts) or "-"  # each task's, in order
        times = [f"{s.stage_times[n]:.0f} s" + ("" if n in s.ran else " (kept)") if n in s.stage_times
                 else ("[red]failed[/]" if s.failed_stage == n else ("-" if n not in s.skipped else "skip")) for n in ORDER]
        result = f"[red]{s.failure}[/]" if s.failure else "ok"
        table.add_row(s.name, "-" if s.tasks is None else str(s.tasks), "-" if s.complete is None else str(s.complete), ver, *times,
                      result)
    return table


@app.command()
def demo(
    out_dir: Path = typer.Argument(Path("agrumi-demo"), help="Folder for the demo session."),
    preset: str = typer.Option("paper", help="Simulator preset."),
    seed: int = typer.Option(0, help="Random seed."),
    slam: bool = typer.Option(False, "--slam", help="Also run ORB-SLAM3 in both modes (agrumi slam; needs the optional extra agrumi[slam], GPL) and compare it per task."),
    slam_pace: Optional[float] = typer.Option(None, "--slam-pace", min=0.0, help="With --slam: agrumi slam's --pace (default 3: a third of the video's rate; 1 real time, on a machine with cores to spare)."),
    fresh: bool = typer.Option(False, "--fresh", help="Render the session again even when the folder holds the same one, untouched."),
    quiet: bool = QuietOpt,
) -> None:
    """Simulate a session and run every pipeline stage on it. A folder that
    holds the session these options make, untouched, is not rendered again."""
    from .pipeline import run_demo

    if slam:
        import importlib.util

        if importlib.util.find_spec("pyorbslam3") is None:
            _fail(InputError("--slam needs ORB-SLAM3's Python bindings (GPL-3.0): pip install 'agrumi[slam]'"))
    r = _run(quiet, run_demo, out_dir, preset=preset, seed=seed, slam=slam, slam_pace=slam_pace, fresh=fresh)
    for mode, sr in r.slam.items():
        for w in [sr] if isinstance(sr, str) else sr.warnings:
            _warn(f"ORB-SLAM3 {mode}: {w}")
    if quiet:
        return
    s = r.simulation
    out.print(f"[bold]Session[/] {r.session} ({preset} preset, seed {seed}): {s.duration_s:.1f} s, on-board {s.onboard_frames} frames, "
              + ", ".join(f"{k} {v}" for k, v in s.external_frames.items()) + " frames")
    table = Table(title="Ground-truth task samples")
    for col in ("task", "start (s)", "grasp (s)", "release (s)", "end (s)", "frames"):
        table.add_column(col, justify="right")
    for t in r.tasks:
        table.add_row(str(t["index"]), f"{t['start_time']:.2f}", f"{t['grasp_time']:.2f}", f"{t['release_time']:.2f}",
                      f"{t['end_time']:.2f}", f"{t['start_frame']}-{t['end_frame']}")
    out.print(table)
    if r.segments is not None:
        _print_tasks(r.segments)
        if r.segment_errors:
            out.print("Against the ground truth: " + r.segment_errors)
    if r.rig_errors:
        out.print(f"Rig against the ground truth: {r.rig_errors}")
    if r.localize_errors:
        out.print(f"Localization against the ground truth: {r.localize_errors}")
    if r.track_errors:
        table = Table(title="Trajectory against the ground truth (world frame, no alignment)")
        for col in ("method", "position RMSE (mm)", "max (mm)", "rotation RMSE (deg)", "max (deg)"):
            table.add_column(col, justify="right")
        for m, (pr, pm, rr, rm) in r.track_errors.items():
            table.add_row(m, f"{pr * 1e3:.1f}", f"{pm * 1e3:.1f}", f"{rr:.2f}", f"{rm:.2f}")
        out.print(table)
    if r.evaluation is not None:
        from .evaluate import markdown_table

        out.print("Per task (agrumi evaluate; figures in output/figures/):")
        out.print(markdown_table(r.evaluation), markup=False, highlight=False, soft_wrap=True)
    out.print("Stages run: " + ", ".join(r.stages))
    if r.timings:
        table = Table(title="Time per step (CPU: this process and its finished workers)")
        for col in ("step", "wall (s)", "CPU (s)"):
            table.add_column(col, justify="right" if col != "step" else "left")
        for step, wall, cpu in r.timings:
            table.add_row(step, f"{wall:.1f}", f"{cpu:.1f}")
        table.add_row("total", f"{sum(w for _, w, _ in r.timings):.1f}", f"{sum(c for _, _, c in r.timings):.1f}")
        out.print(table)
