"""Task segmentation (agrumi.events) on seeded synthetic sessions of 3 harvesting
repetitions at 60 fps, against grasp/release/leave frames known by construction."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from agrumi.errors import InputError
from agrumi.events import EventParams, TaskSpan, detect_tasks, suggest_thresholds

FPS = 60.0
OPEN_M, NEAR_M, FAR_M = 0.085, 0.42, 1.10
APPLES_M = (0.064, 0.068, 0.071)
#: the storage marker is only detected closer than this
VISIBLE_M = 0.9
PARAMS = EventParams(max_gripper_width_m=0.085, max_fruit_size_m=0.075, storage_leave_distance_m=0.60)


@dataclass
class Truth:
    grasp: int
    release: int
    end: int


@dataclass
class Session:
    t: np.ndarray
    width: np.ndarray  # true width, m
    dist: np.ndarray  # true distance, m (never NaN)
    truth: list[Truth]
    leave_s: list[float]  # when each leave ramp starts
    release_s: list[float]  # when each opening ramp starts

    def measured(self, seed: int = 0, width_noise: float = 0.0, dist_noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(width, distance) as measured: noise added, distance NaN beyond VISIBLE_M."""
        rng = np.random.default_rng(seed)
        w = self.width + rng.normal(0, width_noise, len(self.t))
        d = self.dist + rng.normal(0, dist_noise, len(self.t))
        return w, np.where(self.dist < VISIBLE_M, d, np.nan)


def min_jerk(t: np.ndarray, keys: list[tuple[float, float]]) -> np.ndarray:
    """Minimum-jerk profile through (time, value) keyframes, constant outside them."""
    out = np.full(len(t), float(keys[0][1]))
    for (t0, v0), (t1, v1) in zip(keys[:-1], keys[1:]):
        s = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
        m = t >= t0
        out[m] = (v0 + (v1 - v0) * s**3 * (10 - 15 * s + 6 * s * s))[m]
    return out


def make_session(
    seed: int = 0, hover_before_release: bool = False, come_back_after_leave: bool = False, hesitate_at_leave: bool = False
) -> Session:
    """3 repetitions: close on the apple, carry to the crate, open, leave; seeded jitter
    on every phase. Truth is searched frame by frame on the true signals, as the
    ground truth defines it (first frame past each threshold)."""
    rng = np.random.default_rng(seed)
    jit = lambda: float(rng.uniform(-0.15, 0.15))  # noqa: E731
    wk, dk, leaves, releases = [(0.0, OPEN_M)], [(0.0, FAR_M)], [], []
    start = 0.3
    for apple in APPLES_M:
        close = start + 1.5 + jit()
        wk += [(close, OPEN_M), (close + 0.4, apple)]
        arrive = close + 1.0 + jit()
        dk.append((arrive, FAR_M))
        if hover_before_release:  # dips to 0.52 m (below 0.60 - 0.02) and back out to 0.75 m
            dk += [(arrive + 0.8, 0.52), (arrive + 1.4, 0.75)]
            arrive += 1.4
        dk.append((arrive + 1.5, NEAR_M))
        release = arrive + 2.3 + jit()
        wk += [(release, apple), (release + 0.3, OPEN_M)]
        leave = release + 0.5 + jit()
        dk.append((leave, NEAR_M))
        if hesitate_at_leave:  # just past the leave distance, back to 0.59 m (above 0.60 - 0.02) for 0.3 s
            dk += [(leave + 0.25, 0.608), (leave + 0.4, 0.59), (leave + 0.7, 0.59)]
            leave += 0.7
        dk.append((leave + 1.0, FAR_M))
        start = leave + 1.0
        if come_back_after_leave:  # back over the crate without a grasp, then away again
            dk += [(start + 1.0, 0.45), (start + 1.6, 0.45), (start + 2.6, FAR_M)]
            start += 2.6
        leaves.append(leave)
        releases.append(release)
        start += 0.3
    t = np.arange(0.0, start + 1.5, 1 / FPS)
    w, d = min_jerk(t, wk), min_jerk(t, dk)
    truth, i = [], 0
    for _ in APPLES_M:
        g = i + int(np.argmax(w[i:] < PARAMS.max_fruit_size_m))
        r = g + int(np.argmax(w[g:] > PARAMS.max_fruit_size_m))
        e = r + int(np.argmax(d[r:] > PARAMS.storage_leave_distance_m))
        truth.append(Truth(g, r, e))
        i = e
    return Session(t, w, d, truth, leaves, releases)


def errors(tasks: list[TaskSpan], truth: list[Truth]) -> np.ndarray:
    """(n_tasks, 3) signed frame errors of grasp, release, end; checks the task chain."""
    assert len(tasks) == len(truth), f"{len(tasks)} tasks found, {len(truth)} expected"
    assert tasks[0].start_frame == 0
    for a, b in zip(tasks[:-1], tasks[1:]):
        assert b.start_frame == a.end_frame
    assert all(task.complete for task in tasks)
    return np.array([[k.grasp_frame - x.grasp, k.release_frame - x.release, k.end_frame - x.end] for k, x in zip(tasks, truth)])


def test_clean_session_gives_every_boundary_exactly():
    """Noise-free signals: 3 tasks, grasp/release/end on the truth frames, times are t_s of those frames."""
    s = make_session(0)
    w, d = s.measured()
    tasks = detect_tasks(s.t, w, d, PARAMS)
    assert np.all(errors(tasks, s.truth) == 0)
    for k in tasks:
        assert (k.start_time, k.grasp_time, k.release_time, k.end_time) == tuple(
            float(s.t[f]) for f in (k.start_frame, k.grasp_frame, k.release_frame, k.end_frame)
        )
        assert not k.end_inferred
    # the idle stretch after the last leave is not a task
    assert tasks[-1].end_frame < len(s.t) - 60


@pytest.mark.parametrize("seed", range(5))
def test_noisy_signals_keep_boundaries_within_2_frames(seed):
    """1 mm width noise and 5 mm distance noise: still 3 tasks, every boundary within 2 frames."""
    s = make_session(seed)
    w, d = s.measured(seed, width_noise=0.001, dist_noise=0.005)
    assert np.abs(errors(detect_tasks(s.t, w, d, PARAMS), s.truth)).max() <= 2


@pytest.mark.parametrize("seed", range(5))
def test_random_width_dropouts_and_an_occlusion_do_not_split_tasks(seed):
    """20 % random NaN in the width plus a 0.3 s width occlusion while holding an apple: 3 tasks, within 2 frames."""
    s = make_session(seed)
    w, d = s.measured(seed, width_noise=0.001, dist_noise=0.005)
    rng = np.random.default_rng(100 + seed)
    w[rng.random(len(w)) < 0.2] = np.nan
    g1 = s.truth[1].grasp
    w[g1 + 60 : g1 + 78] = np.nan
    assert np.abs(errors(detect_tasks(s.t, w, d, PARAMS), s.truth)).max() <= 2


@pytest.mark.parametrize("seed", range(5))
def test_storage_marker_occluded_around_the_leave(seed):
    """The storage marker NaN for 0.2 s centred on each leave crossing: ends within 2 frames, not inferred."""
    s = make_session(seed)
    w, d = s.measured(seed, width_noise=0.001, dist_noise=0.005)
    for x in s.truth:
        d[x.end - 6 : x.end + 6] = np.nan
    tasks = detect_tasks(s.t, w, d, PARAMS)
    assert np.abs(errors(tasks, s.truth)).max() <= 2
    assert not any(k.end_inferred for k in tasks)


@pytest.mark.parametrize("seed", range(3))
def test_hovering_near_the_crate_neither_splits_nor_adds_tasks(seed):
    """Dipping under the leave distance before the release and coming back over the crate after the leave: still 3 tasks."""
    s = make_session(seed, hover_before_release=True, come_back_after_leave=True)
    w, d = s.measured(seed, width_noise=0.001, dist_noise=0.005)
    # the dip before each release really crosses both thresholds, and so does the return
    for x in s.truth:
        before = d[x.grasp : x.release]
        assert np.nanmin(before) < 0.58 and np.any(np.diff((before > 0.6).astype(int)) == 1)
    tasks = detect_tasks(s.t, w, d, PARAMS)
    assert np.abs(errors(tasks, s.truth)).max() <= 2


def test_single_frame_outliers_are_ignored():
    """One-frame outliers in width (shut while open or closing, open while closed) and distance (far while over the crate) change nothing."""
    s = make_session(1)
    w, d = s.measured()
    for x in s.truth:
        w[x.grasp - 30] = 0.0  # the jaw reads shut for one frame while open
        # ... and while closing, between the release width and max_fruit_size: a bare
        # hysteresis would take the grasp from here
        closing = np.flatnonzero(s.width[: x.grasp] > PARAMS.max_fruit_size_m)[-1]
        closing = np.flatnonzero(s.width[: closing + 1] > PARAMS.release_width_m)[-1] + 1
        assert x.grasp - closing >= 2
        w[closing] = 0.0
        w[x.grasp + 40] = 0.085  # open for one frame while holding the apple
        d[x.release + 5] = 1.5  # a far reading just after the drop, before the leave
        d[x.release - 20] = 0.2
    assert np.all(np.abs(errors(detect_tasks(s.t, w, d, PARAMS), s.truth)) <= 1)


def test_glitches_shorter_than_min_state_are_ignored():
    """4-frame (< min_state_s) glitches: the jaw reading shut while open, the camera far while over the crate."""
    s = make_session(1)
    w, d = s.measured()
    for x in s.truth:
        w[x.grasp - 40 : x.grasp - 36] = 0.03
        w[x.grasp + 40 : x.grasp + 44] = 0.085
        d[x.release + 3 : x.release + 7] = 0.8
    assert np.all(errors(detect_tasks(s.t, w, d, PARAMS), s.truth) == 0)
    w[s.truth[1].grasp + 40 : s.truth[1].grasp + 60] = 0.085  # 20 frames is a real opening: a 4th task
    assert len(detect_tasks(s.t, w, d, PARAMS)) == 4


def test_hesitating_at_the_leave_distance_ends_at_the_first_crossing():
    """Just past the leave distance for < min_state_s, then back to 0.59 m (within the hysteresis) before leaving:
    the end is the first crossing, as the ground truth defines it."""
    s = make_session(4, hesitate_at_leave=True)
    w, d = s.measured()
    lim = PARAMS.storage_leave_distance_m
    for x in s.truth:
        after = s.dist[x.end :]
        first_run = int(np.argmax(after <= lim))
        assert 0 < first_run < PARAMS.min_state_s * FPS  # the first excursion is brief
        back = after[first_run : first_run + int(np.argmax(after[first_run:] > lim))]
        assert len(back) > PARAMS.min_state_s * FPS and back.min() > lim - PARAMS.leave_hysteresis_m
    assert np.all(errors(detect_tasks(s.t, w, d, PARAMS), s.truth) == 0)


def test_trailing_grasp_without_release_is_an_incomplete_task():
    """The video cut between the 3rd grasp and its release: task 3 is complete=False, ends on the last frame, no release."""
    s = make_session(2)
    w, d = s.measured()
    x = s.truth[2]
    n = x.grasp + 60
    tasks = detect_tasks(s.t[:n], w[:n], d[:n], PARAMS)
    assert len(tasks) == 3 and [k.complete for k in tasks] == [True, True, False]
    last = tasks[2]
    assert (last.start_frame, last.grasp_frame, last.end_frame) == (s.truth[1].end, x.grasp, n - 1)
    assert last.release_frame is None and last.release_time is None
    assert last.end_time == float(s.t[n - 1])


def test_trailing_release_without_leave_is_an_incomplete_task():
    """The video cut over the crate after the 3rd release: complete=False, release kept, end = last frame."""
    s = make_session(2)
    w, d = s.measured()
    x = s.truth[2]
    n = x.end - 5
    tasks = detect_tasks(s.t[:n], w[:n], d[:n], PARAMS)
    assert len(tasks) == 3 and not tasks[2].complete
    assert (tasks[2].release_frame, tasks[2].end_frame) == (x.release, n - 1)


def test_storage_marker_lost_after_release_infers_the_end():
    """Marker unseen from 0.3 s after the 2nd release for 1.5 s: task 2 ends at the first unseen frame, end_inferred."""
    s = make_session(3)
    w, d = s.measured(3, width_noise=0.001, dist_noise=0.005)
    lost = s.truth[1].release + 18
    assert lost < s.truth[1].end - 10  # lost well before the true leave
    d[lost : lost + 90] = np.nan
    tasks = detect_tasks(s.t, w, d, PARAMS)
    assert len(tasks) == 3
    assert (tasks[1].end_frame, tasks[1].end_inferred, tasks[1].complete) == (lost, True, True)
    assert tasks[2].start_frame == lost
    assert not tasks[0].end_inferred and not tasks[2].end_inferred
    assert abs(tasks[2].grasp_frame - s.truth[2].grasp) <= 2


def test_storage_gap_covering_the_release_infers_the_end_at_the_release():
    """Marker unseen from 0.5 s before the 2nd release to 1 s after it: task 2 ends on its release frame, end_inferred."""
    s = make_session(3)
    w, d = s.measured()
    r = s.truth[1].release
    d[r - 30 : r + 60] = np.nan
    tasks = detect_tasks(s.t, w, d, PARAMS)
    assert len(tasks) == 3
    assert (tasks[1].release_frame, tasks[1].end_frame, tasks[1].end_inferred) == (r, r, True)


@pytest.mark.parametrize("seed", range(3))
def test_short_storage_gap_over_the_release_is_bridged(seed):
    """A 0.4 s (< max_gap_s) storage gap centred on each release, before the leave starts, is bridged: ends stay exact."""
    s = make_session(seed)
    w, d = s.measured()
    for x, leave_s in zip(s.truth, s.leave_s):
        assert x.release + 12 <= np.searchsorted(s.t, leave_s) < x.end
        d[x.release - 12 : x.release + 12] = np.nan
    tasks = detect_tasks(s.t, w, d, PARAMS)
    assert np.all(errors(tasks, s.truth) == 0)
    assert not any(k.end_inferred for k in tasks)


def test_marker_lost_just_after_the_leave_crossing_still_ends_there():
    """The marker lost 4 frames (< min_state_s) after each leave crossing: the brief far run is kept, ends exact, not inferred."""
    s = make_session(2)
    w, d = s.measured()
    for x in s.truth:
        d[x.end + 4 : x.end + 70] = np.nan
    tasks = detect_tasks(s.t, w, d, PARAMS)
    assert np.all(errors(tasks, s.truth) == 0)
    assert not any(k.end_inferred for k in tasks)


def test_next_grasp_before_any_leave_ends_the_task_there():
    """The camera stays by the crate (0.45 m, seen) from the 2nd release to past the 3rd grasp:
    task 2 ends at the 3rd grasp with end_inferred, and nothing merges."""
    s = make_session(2)
    w, d = s.measured()
    d[s.truth[1].release : s.truth[2].grasp + 30] = 0.45
    tasks = detect_tasks(s.t, w, d, PARAMS)
    assert len(tasks) == 3
    assert (tasks[1].end_frame, tasks[1].end_inferred) == (s.truth[2].grasp, True)
    assert (tasks[2].start_frame, tasks[2].grasp_frame) == (s.truth[2].grasp, s.truth[2].grasp)
    assert (tasks[2].release_frame, tasks[2].end_frame) == (s.truth[2].release, s.truth[2].end)


def test_inputs_are_not_mutated():
    """detect_tasks leaves its arrays untouched (NaN, outliers and all)."""
    s = make_session(0)
    w, d = s.measured(0, width_noise=0.001)
    w[::7] = np.nan
    w0, d0 = w.copy(), d.copy()
    detect_tasks(s.t, w, d, PARAMS)
    np.testing.assert_array_equal(w, w0)
    np.testing.assert_array_equal(d, d0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"max_fruit_size_m": 0.085}, "smaller than max_gripper_width_m"),
        ({"max_fruit_size_m": 0.09}, "smaller than max_gripper_width_m"),
        ({"storage_leave_distance_m": 0.0}, "storage_leave_distance_m"),
        ({"max_gripper_width_m": -0.085}, "max_gripper_width_m"),
        ({"min_state_s": 0.0}, "min_state_s"),
        ({"max_gap_s": -1.0}, "max_gap_s"),
        ({"release_fraction": 1.0}, "release_fraction"),
        ({"release_fraction": 0.0}, "release_fraction"),
        ({"max_fruit_size_m": float("nan")}, "max_fruit_size_m"),
    ],
)
def test_bad_parameters_raise_one_line(kwargs, match):
    """Each invalid EventParams raises InputError, one line naming the field."""
    base = dict(max_gripper_width_m=0.085, max_fruit_size_m=0.075, storage_leave_distance_m=0.6)
    with pytest.raises(InputError, match=match) as e:
        EventParams(**(base | kwargs))
    assert "\n" not in str(e.value)


def test_release_width_is_the_fraction_between_fruit_and_open():
    """release_width_m = max_fruit + fraction * (max_gripper - max_fruit)."""
    assert PARAMS.release_width_m == pytest.approx(0.080)
    assert EventParams(0.1, 0.06, 0.6, release_fraction=0.25).release_width_m == pytest.approx(0.07)


def test_bad_arrays_raise():
    """Shape mismatch and non-increasing times raise InputError."""
    t = np.arange(10) / FPS
    with pytest.raises(InputError, match="one length"):
        detect_tasks(t, np.zeros(9), np.zeros(10), PARAMS)
    with pytest.raises(InputError, match="strictly increasing"):
        detect_tasks(t[::-1], np.zeros(10), np.zeros(10), PARAMS)
    t2 = t.copy()
    t2[5] = t2[4]
    with pytest.raises(InputError, match="strictly increasing"):
        detect_tasks(t2, np.zeros(10), np.zeros(10), PARAMS)


def test_no_grasp_means_no_task():
    """A session where the jaw never closes has no task."""
    s = make_session(0)
    _, d = s.measured()
    assert detect_tasks(s.t, np.full(len(s.t), OPEN_M), d, PARAMS) == []


@pytest.mark.parametrize("seed", range(3))
def test_suggest_thresholds_recovers_sensible_values(seed):
    """On a noisy session with dropouts: open width within 2 mm, max fruit between the largest apple
    and the open jaw, leave distance between the crate and the far readings; they find the 3 tasks."""
    s = make_session(seed, come_back_after_leave=True)
    w, d = s.measured(seed, width_noise=0.001, dist_noise=0.005)
    w[np.random.default_rng(seed).random(len(w)) < 0.2] = np.nan
    values, why = suggest_thresholds(w, d)
    assert values["max_gripper_width_m"] == pytest.approx(OPEN_M, abs=0.002)
    assert max(APPLES_M) + 0.002 < values["max_fruit_size_m"] < OPEN_M - 0.004
    assert NEAR_M + 0.05 < values["storage_leave_distance_m"] < VISIBLE_M - 0.1
    assert len(why) == 3
    for sentence, key in zip(why, ("max_gripper_width_m", "max_fruit_size_m", "storage_leave_distance_m")):
        assert sentence.startswith(key)
        assert float(sentence.split("=")[1].split()[0]) == pytest.approx(values[key], abs=5e-4)
    tasks = detect_tasks(s.t, w, d, EventParams(**values))
    assert len(tasks) == 3 and all(k.complete for k in tasks)


def test_suggest_thresholds_needs_enough_samples():
    """Too few valid samples (or no fruit group) raise InputError naming the signal."""
    w = np.full(100, np.nan)
    w[:10] = 0.085
    with pytest.raises(InputError, match="width_m has 10 valid samples"):
        suggest_thresholds(w, np.linspace(0.4, 1.0, 100))
    with pytest.raises(InputError, match="storage_dist_m"):
        suggest_thresholds(np.linspace(0.06, 0.085, 100), np.full(100, np.nan))
    with pytest.raises(InputError, match="closed-on-fruit"):
        suggest_thresholds(np.r_[np.full(200, 0.085), np.full(5, 0.066)], np.linspace(0.4, 1.0, 100))
