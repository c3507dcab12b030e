"""Task samples from the gripper width and the storage-marker distance (pure math; no I/O).

One session is one video with many harvesting repetitions. Per on-board frame we
have the gripper width (m, 0 = closed) and the camera's distance to the storage
marker (m); both are NaN where the markers were not detected. Task k starts
where task k-1 ended (task 0 at frame 0) and holds one grasp, one release and
the leave from the crate that ends it.

Reported frames (indices into the inputs; times are ``t_s`` of those frames), so
that each equals the ground truth's "first frame at or after the true crossing":

- grasp: the first frame with width < ``max_fruit_size_m`` of the closed state
  that was then confirmed;
- release: the first frame with width > ``max_fruit_size_m`` of the opening
  that went on to exceed the release width (``EventParams.release_width_m``)
  and was confirmed there, i.e. the frame after the last one at or below
  ``max_fruit_size_m`` before it; the release width only confirms;
- end: the first frame with distance > ``storage_leave_distance_m``, at or after
  the release, of the far state that was then confirmed (or the release frame
  itself if the camera is already far then).

Robustness (the frames above are those of the cleaned signals): a median of 3
over the measured samples removes single-frame outliers; NaN gaps whose
neighbouring samples are at most ``max_gap_s`` apart are filled linearly (the state
is held, and a crossing inside the gap lands where the line crosses); longer gaps
stay unseen. Each signal has two states with hysteresis (width: closed below
``max_fruit_size_m``, open above the release width; distance: near below
``storage_leave_distance_m - leave_hysteresis_m``, far above the leave distance),
and a change of state counts only if the new state lasts ``min_state_s`` or is
the last thing seen before the signal is lost. Distances only matter between a
release and the next grasp, so hovering near the crate splits nothing.

Fallbacks: if the storage marker is unseen for more than ``max_gap_s`` after a
release before any confirmed far state, the task ends at the first unseen frame
(the release frame if the gap already covers it) with ``end_inferred=True``; if
the next grasp comes before any leave, the task ends at that grasp, also
inferred. A grasp or release hidden in a width gap longer than ``max_gap_s`` is
reported at the first measured frame after the gap (never interpolated).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .errors import InputError

#: per-frame states of one signal: below the low threshold, above the high one, not measured
LOW, HIGH, UNSEEN = 0, 1, -1
#: fewest valid samples suggest_thresholds works from (per signal and per group)
MIN_SAMPLES = 30


@dataclass(frozen=True)
class EventParams:
    """Thresholds (m) and timings (s) of the event detector; see the module docstring."""

    max_gripper_width_m: float
    max_fruit_size_m: float
    storage_leave_distance_m: float
    release_fraction: float = 0.5
    min_state_s: float = 0.15
    max_gap_s: float = 0.5
    leave_hysteresis_m: float = 0.02

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not np.isfinite(v) or v <= 0:
                raise InputError(f"EventParams.{f.name}: expected a positive number, got {v!r}")
        if self.max_fruit_size_m >= self.max_gripper_width_m:
            raise InputError(
                f"EventParams.max_fruit_size_m ({self.max_fruit_size_m}) must be smaller than "
                f"max_gripper_width_m ({self.max_gripper_width_m})"
            )
        if not 0 < self.release_fraction < 1:
            raise InputError(f"EventParams.release_fraction: expected a value in (0, 1), got {self.release_fraction}")
        if self.leave_hysteresis_m >= self.storage_leave_distance_m:
            raise InputError(
                f"EventParams.leave_hysteresis_m ({self.leave_hysteresis_m}) must be smaller than "
                f"storage_leave_distance_m ({self.storage_leave_distance_m})"
            )

    @property
    def release_width_m(self) -> float:
        """Width (m) the jaw must exceed for an opening to count as a release."""
        return self.max_fruit_size_m + self.release_fraction * (self.max_gripper_width_m - self.max_fruit_size_m)


@dataclass(frozen=True)
class TaskSpan:
    """One task sample: frames index the inputs, times are their ``t_s`` (s).

    ``end_frame`` is the next task's ``start_frame``. ``complete=False`` marks a
    trailing task cut by the end of the video (``end_frame`` = last frame);
    ``end_inferred=True`` an end placed by a fallback, not by a seen leave.
    """

    index: int
    start_frame: int
    end_frame: int
    start_time: float
    end_time: float
    grasp_frame: int | None
    grasp_time: float | None
    release_frame: int | None
    release_time: float | None
    complete: bool
    end_inferred: bool = False


def _despike(x: np.ndarray) -> np.ndarray:
    """Median of 3 over the measured samples: drops single-frame outliers, keeps monotone ramps."""
    out = x.copy()
    idx = np.flatnonzero(np.isfinite(x))
    if len(idx) >= 3:
        v = x[idx]
        out[idx[1:-1]] = np.median(np.stack([v[:-2], v[1:-1], v[2:]]), axis=0)
    return out


def _bridge(t: np.ndarray, x: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Fill NaN gaps whose surrounding samples are at most ``max_gap_s`` apart, linearly; longer stay NaN."""
    ok = np.isfinite(x)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return np.full_like(x, np.nan)
    pos = np.searchsorted(idx, np.arange(len(x)))
    # the gap's span: from the sample before it (or the first frame) to the one after (or the last)
    t_prev = np.where(pos > 0, t[idx[np.maximum(pos - 1, 0)]], t[0])
    t_next = np.where(pos < len(idx), t[idx[np.minimum(pos, len(idx) - 1)]], t[-1])
    filled = np.interp(t, t[idx], x[idx])
    return np.where(ok, x, np.where(t_next - t_prev <= max_gap_s + 1e-9, filled, np.nan))


def _hysteresis(x: np.ndarray, lo: float, hi: float, initial: int) -> np.ndarray:
    """Per-frame state: LOW below ``lo``, HIGH above ``hi``, the last of these in between, UNSEEN where NaN."""
    cls = np.full(len(x), UNSEEN)
    cls[x < lo] = LOW
    cls[x > hi] = HIGH
    last = np.maximum.accumulate(np.where(cls != UNSEEN, np.arange(len(x)), -1))
    state = np.where(last >= 0, cls[np.maximum(last, 0)], initial)
    state[np.isnan(x)] = UNSEEN
    return state


def _runs(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of the runs of equal values; ``ends`` are exclusive."""
    edges = np.flatnonzero(np.diff(state)) + 1
    return np.r_[0, edges], np.r_[edges, len(state)]


def _confirm(state: np.ndarray, t: np.ndarray, min_state_s: float, initial: int) -> np.ndarray:
    """Keep a change of state only if the new state lasts ``min_state_s`` or runs
    into an unseen stretch; shorter runs take the confirmed state."""
    conf = state.copy()
    current = initial
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    for s, e in zip(*_runs(state)):
        v = state[s]
        if v in (UNSEEN, current):
            continue
        t_end = t[e] if e < len(t) else t[-1] + dt
        if t_end - t[s] >= min_state_s - 1e-9 or (e < len(t) and state[e] == UNSEEN):
            current = v
        else:
            conf[s:e] = current
    return conf


def _changes(conf: np.ndarray, initial: int, to: int) -> np.ndarray:
    """Frames where the confirmed state changes to ``to`` (unseen stretches skipped)."""
    idx = np.flatnonzero(conf != UNSEEN)
    v = conf[idx]
    prev = np.r_[initial, v[:-1]]
    return idx[(v != prev) & (v == to)]


def _release_frame(w: np.ndarray, grasp: int, opened: int, fruit_m: float) -> int:
    """First measured frame after the last one at or below ``fruit_m`` before the confirmed opening."""
    below = np.flatnonzero(w[grasp:opened] <= fruit_m)
    if len(below) == 0:
        return opened
    j = grasp + int(below[-1])
    return j + 1 + int(np.flatnonzero(np.isfinite(w[j + 1 : opened + 1]))[0])


def _leave_frame(d_conf: np.ndarray, t: np.ndarray, release: int, horizon: int, max_gap_s: float) -> tuple[int | None, bool]:
    """(end frame, inferred) of the task released at ``release``, searched before ``horizon``."""
    for s, e in zip(*_runs(d_conf)):
        if e <= release:
            continue
        if s >= horizon:
            break
        s0 = max(int(s), release)
        if d_conf[s] == HIGH:
            return s0, False
        # an unseen run is a gap > max_gap_s; one that began before the release must last that long after it
        if d_conf[s] == UNSEEN and (s >= release or t[min(e, len(t) - 1)] - t[release] > max_gap_s):
            return s0, True
    return (horizon, True) if horizon < len(t) else (None, False)


def detect_tasks(t_s: np.ndarray, width_m: np.ndarray, storage_dist_m: np.ndarray, params: EventParams) -> list[TaskSpan]:
    """Split a session into task samples.

    Parameters
    ----------
    t_s : (N,) strictly increasing frame times (s); frame i is at ``t_s[i]``.
    width_m : (N,) gripper width per frame (m), NaN where not measured.
    storage_dist_m : (N,) camera-to-storage-marker distance per frame (m), NaN where not measured.
    params : the thresholds and timings.

    Returns
    -------
    The tasks in order (see the module docstring for which frame each field
    reports). A trailing stretch without a grasp is not a task.

    Raises
    ------
    InputError : on arrays of different shapes or non-increasing ``t_s``.
    """
    t, w, d = (np.array(a, dtype=float) for a in (t_s, width_m, storage_dist_m))  # copies
    if t.ndim != 1 or w.shape != t.shape or d.shape != t.shape:
        raise InputError(
            f"detect_tasks: t_s, width_m and storage_dist_m must be (N,) arrays of one length, got {t.shape}, {w.shape}, {d.shape}"
        )
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError("detect_tasks: t_s must be finite and strictly increasing")
    n, p = len(t), params
    if n == 0:
        return []
    w = _bridge(t, _despike(w), p.max_gap_s)
    d = _bridge(t, _despike(d), p.max_gap_s)
    # the jaw counts as open and the camera as away from the crate before frame 0
    w_conf = _confirm(_hysteresis(w, p.max_fruit_size_m, p.release_width_m, HIGH), t, p.min_state_s, HIGH)
    lo_d = p.storage_leave_distance_m - p.leave_hysteresis_m
    d_conf = _confirm(_hysteresis(d, lo_d, p.storage_leave_distance_m, HIGH), t, p.min_state_s, HIGH)
    grasps, opens = _changes(w_conf, HIGH, LOW), _changes(w_conf, HIGH, HIGH)

    def span(start: int, end: int, grasp: int, release: int | None, complete: bool, inferred: bool = False) -> TaskSpan:
        rel_t = None if release is None else float(t[release])
        times = float(t[start]), float(t[end])
        return TaskSpan(len(tasks), start, end, *times, grasp, float(t[grasp]), release, rel_t, complete, inferred)

    tasks: list[TaskSpan] = []
    start = 0
    while True:
        later = grasps[grasps >= start]
        if len(later) == 0:
            break
        grasp = int(later[0])
        opened = opens[opens > grasp]
        if len(opened) == 0:
            tasks.append(span(start, n - 1, grasp, None, complete=False))
            break
        release = _release_frame(w, grasp, int(opened[0]), p.max_fruit_size_m)
        nxt = grasps[grasps > opened[0]]
        end, inferred = _leave_frame(d_conf, t, release, int(nxt[0]) if len(nxt) else n, p.max_gap_s)
        if end is None:
            tasks.append(span(start, n - 1, grasp, release, complete=False))
            break
        tasks.append(span(start, end, grasp, release, complete=True, inferred=inferred))
        start = end
    return tasks


def _split(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Otsu's split of values into a low and a high group: (low, high, boundary)."""
    v = np.sort(v)
    k = np.arange(1, len(v))
    c = np.cumsum(v)[:-1]
    score = k * (len(v) - k) * ((v.sum() - c) / (len(v) - k) - c / k) ** 2  # between-group variance
    i = int(np.argmax(score)) + 1
    return v[:i], v[i:], float(0.5 * (v[i - 1] + v[i]))


def suggest_thresholds(width_m: np.ndarray, storage_dist_m: np.ndarray) -> tuple[dict[str, float], list[str]]:
    """Propose the three thresholds of :class:`EventParams` from a session's signals.

    Parameters
    ----------
    width_m : (N,) gripper widths (m), NaN where not measured.
    storage_dist_m : (M,) storage-marker distances (m), NaN where not measured.

    Returns
    -------
    ``{"max_gripper_width_m", "max_fruit_size_m", "storage_leave_distance_m"}``
    (m), and one sentence per value, in that order, saying how it was found.

    Raises
    ------
    InputError : if a signal, or one of the groups it is split into, has fewer
        than ``MIN_SAMPLES`` valid samples.
    """
    w, d = (np.asarray(a, dtype=float).ravel() for a in (width_m, storage_dist_m))
    w, d = w[np.isfinite(w)], d[np.isfinite(d)]
    for name, v in (("width_m", w), ("storage_dist_m", d)):
        if len(v) < MIN_SAMPLES:
            raise InputError(f"suggest_thresholds: {name} has {len(v)} valid samples, at least {MIN_SAMPLES} are needed")
    open_w = float(np.percentile(w, 95))
    # empty closings (near 0) are not fruit; fruit sits well above half the open jaw
    fruit, _, w_split = _split(w[w > 0.5 * open_w])
    near, far, d_split = _split(d)
    if len(far) < MIN_SAMPLES:
        # A storage marker seen only near the crate (the usual case with a
        # fisheye looking into it): everything measured is "near".
        near, far = d, np.empty(0)
    for name, v in (("closed-on-fruit widths", fruit), ("distances near the crate", near)):
        if len(v) < MIN_SAMPLES:
            raise InputError(f"suggest_thresholds: only {len(v)} {name}, at least {MIN_SAMPLES} are needed")
    # the closing and opening ramps put a few per cent of the low group above the largest fruit
    fruit_hi = float(np.percentile(fruit, 90))
    max_fruit = fruit_hi + (open_w - fruit_hi) / 3
    if len(far):
        near_hi, far_lo = float(np.percentile(near, 95)), float(np.percentile(far, 5))
        leave = 0.5 * (near_hi + far_lo)
        leave_why = (f"halfway between {near_hi:.3f} m (95th percentile of the {len(near)} distances near the crate) and "
                     f"{far_lo:.3f} m (5th percentile of the {len(far)} beyond the {d_split:.3f} m split).")
    else:
        # the picker stays close over the crate: dropping happens below the median
        # distance; leaving is well past it
        settled = float(np.median(near))
        leave = 1.4 * settled
        leave_why = (f"1.4 times {settled:.3f} m, the median of the {len(near)} distances measured (the marker is seen "
                     f"almost only near the crate, {len(d)} samples in all).")
    values = {"max_gripper_width_m": open_w, "max_fruit_size_m": max_fruit, "storage_leave_distance_m": leave}
    why = [
        f"max_gripper_width_m = {open_w:.4f} m: the 95th percentile of {len(w)} measured widths (the jaw fully open).",
        f"max_fruit_size_m = {max_fruit:.4f} m: a third of the way from the largest fruit width {fruit_hi:.4f} m "
        f"(90th percentile of the {len(fruit)} widths below the {w_split:.4f} m split from the open jaw) "
        f"to the open width {open_w:.4f} m.",
        f"storage_leave_distance_m = {leave:.3f} m: {leave_why}",
    ]
    return values, why
