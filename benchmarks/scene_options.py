"""What the simulator's scene options (issue 19) do to the features a SLAM
system tracks, without running one: ORB keypoints on on-board frames.

For each seed, the quick preset's scene and motion as ``simulate`` draws them,
and on-board frames every ``--every`` seconds (full renders: blur, exposure,
noise), with the housing masked as ``session.yaml`` masks it:

- ``--wind``: the share of the view the swaying leaves cover, the share of
  the pixels that change between two consecutive frames of a camera held
  still (leaves only), and the share of ORB keypoints (1250 a frame, as
  ``agrumi slam``) that fall on the leaves: features that move against the
  scene;
- ``--repeating-foliage``: the trap a repeated texture sets. The camera is
  moved by one tile (0.5 m along the row) from where it is, and ORB
  keypoints matched from one view to the other (Lowe's 0.8 ratio, as
  ORB-SLAM3's initialiser and relocaliser do): the share of the first view's
  keypoints matched at the same pixel (within 3 px) -- matches that say the
  camera did not move, with and without the repeated texture -- and the share
  matched at all.

    python benchmarks/scene_options.py [--seeds 100 101 102] [--every 0.5] [--wind 3]

To read: the wind's leaves attract more keypoints than their share of the view
(their edges stand out against the wall behind them).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import cv2
import numpy as np

from agrumi.camera import UMI_GOPRO_2_7K, canonical_to_pixels
from agrumi.sim import scene as sc
from agrumi.sim.motion import generate_motion
from agrumi.sim.onboard import OnboardRenderer, add_sensor_noise
from agrumi.sim.presets import get_preset
from agrumi.sim.session import draw_timing
from agrumi.sim.wind import gripper_points, wind_leaves


def session_world(seed: int, repeating: bool = False):
    p = get_preset("quick")
    rng = np.random.default_rng(seed)
    scene = sc.build_scene(rng, p.n_tasks, p.external_size, p.n_external, p.external_distance_m, repeating)
    _, _, lead = draw_timing(rng, [r.name for r in scene.rigs])
    motion = generate_motion(rng, scene, p, lead_s=lead)
    return p, scene, motion


def orb_features(img: np.ndarray, mask: np.ndarray, n: int = 1250):
    orb = cv2.ORB_create(n, 1.2, 8)
    return orb.detectAndCompute(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), mask)


def still_matches(img_a: np.ndarray, img_b: np.ndarray, mask: np.ndarray, ratio: float = 0.8, px: float = 3.0) -> tuple[float, float]:
    """Share of img_a's keypoints matched in img_b (Lowe's ratio) at the same
    pixel (within ``px``), and matched at all."""
    kp_a, des_a = orb_features(img_a, mask)
    kp_b, des_b = orb_features(img_b, mask)
    if des_a is None or des_b is None or len(kp_b) < 2:
        return float("nan"), float("nan")
    good = [m for m, n in (x for x in cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(des_a, des_b, k=2) if len(x) == 2)
            if m.distance < ratio * n.distance]
    same = [m for m in good if np.hypot(*np.subtract(kp_a[m.queryIdx].pt, kp_b[m.trainIdx].pt)) < px]
    return len(same) / len(kp_a), len(good) / len(kp_a)


def noisy(r: OnboardRenderer, t: float, p: np.ndarray, R: np.ndarray, index: int) -> np.ndarray:
    """The world layer at a pose, with the frame's sensor noise (no blur: a still camera)."""
    img = r._world(t, p, R).color.astype(np.float32)
    return add_sensor_noise(img, np.random.default_rng([index, 7]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[100, 101, 102])
    ap.add_argument("--every", type=float, default=0.5)
    ap.add_argument("--wind", type=float, default=3.0)
    a = ap.parse_args()
    print("| seed | leaves | view covered by leaves | px changed, still camera, 1 frame | ORB keypoints on leaves "
          "| 'no motion' matches one tile apart, default / repeating | matched at all, default / repeating |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for seed in a.seeds:
        p, scene, motion = session_world(seed)
        t = np.arange(0.0, motion.duration, 1 / 30)
        pc, Rc = motion.camera_pose(t)
        leaves = wind_leaves(np.random.default_rng([seed, 1900]), scene, a.wind, gripper_points(pc, Rc), pc)
        cam = UMI_GOPRO_2_7K.scaled(*p.onboard_size)
        mask = np.full((cam.height, cam.width), 255, np.uint8)
        cv2.fillPoly(mask, [np.round(canonical_to_pixels(sc.HOUSING_POLYGON, cam.width, cam.height)).astype(np.int32)], 0)
        calm = OnboardRenderer(cam, scene, motion, p.onboard_fps, seed)
        windy = OnboardRenderer(cam, replace(scene, leaves=leaves), motion, p.onboard_fps, seed)
        _, rep_scene, _ = session_world(seed, repeating=True)
        rep = OnboardRenderer(cam, rep_scene, motion, p.onboard_fps, seed)
        cover, changed, on_leaves = [], [], []
        still = {"default": [], "repeating": []}
        matched = {"default": [], "repeating": []}
        step = int(round(a.every * p.onboard_fps))
        for i in range(0, int(motion.duration * p.onboard_fps), step):
            tt = i / p.onboard_fps
            pp, RR = motion.camera_pose(np.array([tt]))
            a0 = calm._world(tt, pp[0], RR[0]).color.copy()
            w0 = windy._world(tt, pp[0], RR[0]).color.copy()
            w1 = windy._world(tt + 1 / p.onboard_fps, pp[0], RR[0]).color.copy()  # the camera held still
            leaf = (a0 != w0).any(2) & (mask > 0)
            cover.append(leaf.mean())
            changed.append(((w0 != w1).any(2) & (mask > 0)).mean())
            kp, _ = orb_features(windy.render(i), mask)
            if kp:
                on_leaves.append(np.mean([leaf[min(int(k.pt[1]), leaf.shape[0] - 1), min(int(k.pt[0]), leaf.shape[1] - 1)] for k in kp]))
            shifted = pp[0] + [sc.FOLIAGE_TILE_M, 0.0, 0.0]  # one tile along the row
            for name, r in (("default", calm), ("repeating", rep)):
                s_, m_ = still_matches(noisy(r, tt, pp[0], RR[0], i), noisy(r, tt, shifted, RR[0], i + 1), mask)
                still[name].append(s_)
                matched[name].append(m_)
        row = [seed, leaves.n_leaves, np.mean(cover), np.mean(changed), np.mean(on_leaves),
               np.nanmean(still["default"]), np.nanmean(still["repeating"]), np.nanmean(matched["default"]), np.nanmean(matched["repeating"])]
        rows.append(row)
        print(f"| {seed} | {row[1]} | {row[2]:.0%} | {row[3]:.1%} | {row[4]:.0%} | {row[5]:.1%} / {row[6]:.1%} | {row[7]:.0%} / {row[8]:.0%} |", flush=True)
    m = np.array([r[2:] for r in rows], float).mean(0)
    print(f"| mean | | {m[0]:.0%} | {m[1]:.1%} | {m[2]:.0%} | {m[3]:.1%} / {m[4]:.1%} | {m[5]:.0%} / {m[6]:.0%} |")


if __name__ == "__main__":
    main()
