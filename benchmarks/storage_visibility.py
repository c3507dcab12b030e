"""Where can a fisheye read the storage marker? (the figure in docs/simulator.md)

Renders the simulated 16 cm storage marker from distances of 25-70 cm, at
0-75 deg off the optical axis (4 view directions each), through the on-board
fisheye, and counts how often OpenCV's ArucoDetector reads it.

    python benchmarks/storage_visibility.py [--width 960 --height 720]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from agrumi.camera import UMI_GOPRO_2_7K
from agrumi.geometry import look_at, rotation_about
from agrumi.markers import aruco_detector, detect_aruco
from agrumi.sim.motion import generate_motion
from agrumi.sim.onboard import OnboardRenderer, add_sensor_noise
from agrumi.sim.presets import PRESETS
from agrumi.sim.scene import STORAGE_ID, build_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=720)
    a = ap.parse_args()
    rng = np.random.default_rng(3)
    scene = build_scene(rng, 2, (800, 450), 2)
    motion = generate_motion(rng, scene, PRESETS["quick"])
    r = OnboardRenderer(UMI_GOPRO_2_7K.scaled(a.width, a.height), scene, motion, 60, 3)
    det = aruco_detector("DICT_4X4_50")
    c, n = scene.T_S_storage[:3, 3], scene.T_S_storage[:3, 2]
    offs = [0, 15, 30, 45, 60, 75]
    print(f"# storage marker read (of 4 views), {a.width}x{a.height} fisheye\n")
    print("| distance (m) | " + " | ".join(f"{o} deg off axis" for o in offs) + " |")
    print("|---|" + "---|" * len(offs))
    for dist in (0.25, 0.35, 0.45, 0.55, 0.70):
        row = []
        for off in offs:
            ok = 0
            for k in range(4):
                eye = c + n * dist
                R = look_at(eye, c, np.array([0, 0, 1.0]))[:3, :3] @ rotation_about([np.cos(k * 1.6), np.sin(k * 1.6), 0], np.radians(off))
                canvas = r._world(0.0, eye, R)
                img = add_sensor_noise(canvas.color.astype(np.float32), np.random.default_rng(k))
                ok += STORAGE_ID in detect_aruco(det, cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
            row.append(str(ok))
        print(f"| {dist:.2f} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
