"""The simulator's scene options (issue 19): leaves that sway in the wind, and
foliage whose texture repeats. Both off by default, and off they change no
byte of what the simulator renders. A handful of frames from the renderers
themselves, no whole session."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import pytest

from agrumi.camera import UMI_GOPRO_2_7K
from agrumi.errors import InputError
from agrumi.markers import aruco_detector, detect_aruco
from agrumi.sim import scene as sc
from agrumi.sim.external import ExternalRenderer
from agrumi.sim.motion import Keyframe, Motion, generate_motion
from agrumi.sim.onboard import OnboardRenderer
from agrumi.sim.presets import PRESETS, get_preset
from agrumi.sim.session import draw_timing, made_with
from agrumi.sim.wind import TYPICAL_WIND_M_S, gripper_points, wind_leaves

SEED = 7


@pytest.fixture(scope="module")
def world():
    """A quick-preset scene and motion as ``simulate`` draws them, and its
    leaves in the typical wind (drawn the way ``simulate`` draws them)."""
    p = get_preset("quick")
    rng = np.random.default_rng(SEED)
    scene = sc.build_scene(rng, p.n_tasks, p.external_size, p.n_external, p.external_distance_m)
    _, _, lead = draw_timing(rng, [r.name for r in scene.rigs])
    motion = generate_motion(rng, scene, p, lead_s=lead)
    t = np.arange(0.0, motion.duration, 1 / 30)
    pc, Rc = motion.camera_pose(t)
    leaves = wind_leaves(np.random.default_rng([SEED, 1900]), scene, TYPICAL_WIND_M_S, gripper_points(pc, Rc), pc)
    return p, scene, motion, leaves, (pc, Rc)


def still(motion: Motion, t: float) -> Motion:
    """The gripper held still where ``motion`` has it at ``t``."""
    k = motion.keys[0]
    p, R = motion.camera_pose(np.array([t]))
    keys = [Keyframe(0.0, p[0], R[0], k.width, "still"), Keyframe(60.0, p[0], R[0], k.width, "still")]
    tremor = {**motion.tremor, "A_p": 0 * motion.tremor["A_p"], "A_r": 0 * motion.tremor["A_r"]}
    return Motion(keys, [], 60.0, tremor)


def onboard(p, scene, motion, seed=SEED) -> OnboardRenderer:
    return OnboardRenderer(UMI_GOPRO_2_7K.scaled(*p.onboard_size), scene, motion, p.onboard_fps, seed)


def world_layer(r: OnboardRenderer, t: float) -> np.ndarray:
    """The on-board camera's view of the scene at session time t (before blur,
    exposure and sensor noise, which differ from frame to frame anyway)."""
    p, R = r.motion.camera_pose(np.array([t]))
    return r._world(t, p[0], R[0]).color.copy()


def test_wind_moves_leaves_and_nothing_else(world):
    """A camera held still before the trees: with no wind consecutive frames
    are the same; in the typical wind they differ, only where leaves are
    (in one of the two frames), and over a good part of the view."""
    p, scene, motion, leaves, _ = world
    m = still(motion, 0.0)
    calm = onboard(p, scene, m)
    windy = onboard(p, replace(scene, leaves=leaves), m)
    dt = 1 / p.onboard_fps
    for t in (0.5, 3.0):
        a, b = world_layer(calm, t), world_layer(calm, t + dt)
        assert np.array_equal(a, b)
        wa, wb = world_layer(windy, t), world_layer(windy, t + dt)
        leaf = (wa != a).any(2) | (wb != b).any(2)
        moved = (wa != wb).any(2)
        assert moved.mean() > 0.01, moved.mean()
        assert not (moved & ~leaf).any()  # the still scene does not move
        assert 0.05 < leaf.mean() < 0.5, leaf.mean()
        # over half a second the leaves move by more than a pixel's noise
        far = (world_layer(windy, t + 0.5) != wa).any(2)
        assert far.mean() > moved.mean()


def test_leaves_move_smoothly_and_with_the_wind(world):
    """Each panel of leaves sways a few centimetres at 3 m/s, smoothly (no
    jump between frames), more in a stronger wind, and not at all in a calm
    (no leaves at all)."""
    p, scene, motion, leaves, (pc, Rc) = world
    t = np.arange(0.0, 20.0, 1 / 60)
    c = np.array([[leaves.quad(i, tt).corners().mean(0) for i in range(len(leaves))] for tt in t])
    sway = np.linalg.norm(c - leaves.centre[None], axis=2)
    assert 0.005 < sway.max() < 0.04, sway.max()
    # at most ~0.2 m/s, and smooth: the step between frames changes little
    v = np.diff(c, axis=0)
    assert np.linalg.norm(v, axis=2).max() < 0.004
    assert np.linalg.norm(np.diff(v, axis=0), axis=2).max() < 0.0005
    d = np.array([leaves.displacement(tt) for tt in t[::6]])
    assert np.abs(d).max() > 1.0  # texture px: the leaves flutter against each other
    strong = wind_leaves(np.random.default_rng([SEED, 1900]), scene, 8.0, gripper_points(pc, Rc), pc)
    cs = np.array([[strong.quad(i, tt).corners().mean(0) for i in range(len(strong))] for tt in t[::6]])
    assert np.linalg.norm(cs - strong.centre[None], axis=2).max() > 1.5 * sway.max()
    assert wind_leaves(np.random.default_rng([SEED, 1900]), scene, 0.0) is None


def test_leaf_motion_is_deterministic(world):
    """Same seed, same leaves and same frames; another seed, other leaves."""
    p, scene, motion, leaves, (pc, Rc) = world
    again = wind_leaves(np.random.default_rng([SEED, 1900]), scene, TYPICAL_WIND_M_S, gripper_points(pc, Rc), pc)
    assert np.array_equal(again.centre, leaves.centre) and all(np.array_equal(a, b) for a, b in zip(again.textures, leaves.textures))
    a = onboard(p, replace(scene, leaves=leaves), motion).render(300)
    b = onboard(p, replace(scene, leaves=again), motion).render(300)
    assert np.array_equal(a, b)
    other = wind_leaves(np.random.default_rng([SEED + 1, 1900]), scene, TYPICAL_WIND_M_S, gripper_points(pc, Rc), pc)
    assert not np.array_equal(other.centre, leaves.centre)


def test_all_cameras_see_the_leaves_of_the_same_instant(world):
    """The leaves are a function of session time: an external camera whose
    clock runs 1 s ahead sees at its frame k what one on time sees at its frame
    k + 30 (same session time); its moving background is the leaves alone."""
    p, scene, motion, leaves, _ = world
    s = replace(scene, leaves=leaves)
    m = still(motion, 0.0)
    rig = scene.rigs[0]
    on_time = ExternalRenderer(rig, s, m, 0.0, SEED, [], p.external_fps)
    ahead = ExternalRenderer(rig, s, m, 1.0, SEED, [], p.external_fps)
    assert on_time.session_time(45) == ahead.session_time(15)
    pa = on_time._leaf_patches(on_time.session_time(45))
    pb = ahead._leaf_patches(ahead.session_time(15))
    assert len(pa) == len(pb) > 0
    for (da, xa), (db, xb) in zip(pa, pb):
        assert da == db and xa[:4] == xb[:4] and np.array_equal(xa[4], xb[4]) and np.array_equal(xa[5], xb[5])
    later = on_time._leaf_patches(on_time.session_time(46))
    assert any(not np.array_equal(a[1][5], b[1][5]) for a, b in zip(pa, later) if a[1][:4] == b[1][:4])


def test_leaves_hide_no_marker_the_pipeline_reads(world):
    """Over the session, the external cameras read the same body markers with
    the wind as without (the leaves keep off the lines of sight), and the
    on-board camera the same storage marker and finger markers."""
    p, scene, motion, leaves, _ = world
    windy = replace(scene, leaves=leaves)
    det = aruco_detector(sc.ARUCO_DICT)
    for rig in scene.rigs:
        counts = []
        for s in (scene, windy):
            r = ExternalRenderer(rig, s, motion, 0.0, SEED, [], p.external_fps)
            counts.append([set(detect_aruco(det, cv2.cvtColor(r.render(i), cv2.COLOR_RGB2GRAY))) for i in range(0, int(motion.duration * 30), 15)])
        calm, wind = counts
        assert sum(len(c) for c in calm) >= 10, rig.name
        assert sum(len(w & c) for c, w in zip(calm, wind)) >= 0.95 * sum(len(c) for c in calm), (rig.name, calm, wind)
    # the on-board camera, every quarter second
    seen = []
    for s in (scene, windy):
        r = onboard(p, s, motion)
        seen.append([set(detect_aruco(det, cv2.cvtColor(r.render(i), cv2.COLOR_RGB2GRAY))) for i in range(0, int(motion.duration * 60), 15)])
    calm, wind = seen
    for mid in (sc.STORAGE_ID, *sc.FINGER_IDS):
        n_calm = sum(mid in c for c in calm)
        assert n_calm > 0
        assert sum(mid in w for c, w in zip(calm, wind) if mid in c) >= 0.9 * n_calm, (mid, n_calm)


def test_repeating_foliage_repeats_a_tile_and_nothing_else_changes():
    """The wall's texture is one tile repeated (exactly: autocorrelation 1 at
    the tile's period), the usual texture is not (about 0 there); the rest of
    the scene is the one the same seed gives without the option."""
    p = get_preset("quick")
    plain = sc.build_scene(np.random.default_rng(SEED), p.n_tasks, p.external_size, p.n_external)
    rep = sc.build_scene(np.random.default_rng(SEED), p.n_tasks, p.external_size, p.n_external, repeating_foliage=True)
    tex = {s: next(q for q in scene.quads if q.name == "wall").texture for s, scene in (("plain", plain), ("rep", rep))}
    T = sc.FOLIAGE_TILE_PX
    assert tex["rep"].shape == tex["plain"].shape

    def corr(img, dx, dy):
        g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float64)
        a, b = g[: g.shape[0] - dy, : g.shape[1] - dx], g[dy:, dx:]
        return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])

    assert np.array_equal(tex["rep"][:, T:], tex["rep"][:, :-T]) and np.array_equal(tex["rep"][T:], tex["rep"][:-T])
    assert corr(tex["rep"], T, 0) == pytest.approx(1.0) and corr(tex["rep"], 0, T) == pytest.approx(1.0)
    assert abs(corr(tex["plain"], T, 0)) < 0.1 and abs(corr(tex["plain"], 0, T)) < 0.1
    assert corr(tex["rep"], T // 2, 0) < 0.5  # repeated at the tile, not finer: foliage, not a pattern
    # the tile has no seam: across a tile edge the texture is as smooth as inside it
    g = cv2.cvtColor(tex["rep"], cv2.COLOR_RGB2GRAY).astype(float)
    step = np.abs(np.diff(g, axis=1))
    assert step[:, T - 1].mean() < 1.5 * step.mean()
    # everything else as without the option
    for a, b in zip(plain.quads, rep.quads):
        assert a.name == b.name and np.array_equal(a.origin, b.origin)
        if not a.name.startswith("wall"):
            assert np.array_equal(a.texture, b.texture), a.name
    assert all(np.array_equal(a.T_S_cam, b.T_S_cam) for a, b in zip(plain.rigs, rep.rigs))
    assert all(np.array_equal(a.center, b.center) for a, b in zip(plain.apples, rep.apples))


def test_options_off_render_the_same_bytes_as_before(world):
    """The defaults and the options explicitly off are the same preset, the
    same scene and the same frames."""
    p, scene, motion, _, (pc, Rc) = world
    assert get_preset("quick") == get_preset("quick", wind=0.0, repeating_foliage=False) == PRESETS["quick"]
    assert PRESETS["quick"].wind == 0.0 and PRESETS["quick"].repeating_foliage is False
    off = sc.build_scene(np.random.default_rng(SEED), p.n_tasks, p.external_size, p.n_external, p.external_distance_m, False)
    assert off.leaves is None and scene.leaves is None
    assert wind_leaves(np.random.default_rng([SEED, 1900]), off, 0.0, gripper_points(pc, Rc), pc) is None
    for a, b in zip(scene.quads, off.quads):
        assert np.array_equal(a.texture, b.texture)
    for i in (0, 400):
        assert np.array_equal(onboard(p, scene, motion).render(i), onboard(p, off, motion).render(i))
    rig, rig_off = scene.rigs[1], off.rigs[1]
    assert np.array_equal(ExternalRenderer(rig, scene, motion, 0.0, SEED).render(100), ExternalRenderer(rig_off, off, motion, 0.0, SEED).render(100))
    # and the session says how it was made only when they are on
    assert made_with(p, 3) == "preset quick, seed 3"
    made = made_with(replace(p, wind=3.0, repeating_foliage=True), 3)
    assert "wind 3 m/s" in made and "repeating foliage" in made


@pytest.mark.parametrize("wind", [-1.0, float("nan"), 16.0])
def test_bad_wind_is_an_input_error(wind):
    with pytest.raises(InputError, match="--wind must be"):
        get_preset("quick", wind=wind)


def test_bad_wind_on_the_command_line_is_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "agrumi", "simulate", str(tmp_path / "x"), "--wind", "-2"], capture_output=True, text=True)
    assert p.returncode == 1 and p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "--wind must be" in lines[0] and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "x").exists()
