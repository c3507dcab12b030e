"""What ``agrumi track --refine-rig`` gains: the smoother's error and the
refined cameras' poses, with and without the refinement, against the truth.

Give sessions that went through segment, calibrate-rig (with or without
--refine) and localize; without arguments the script makes two from the
paper preset (seed 0): one calibrated by Nelder-Mead alone, one with the
bundle adjustment. The clock offsets are estimated, as ``agrumi track`` does.

    python benchmarks/refine_rig.py [SESSION ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from agrumi import io
from agrumi.pipeline import track_errors
from agrumi.track import (
    apply_extrinsics,
    clock_offsets,
    load_track_inputs,
    refine_extrinsics,
    track_with,
)


def prepare(root: Path, refine: bool) -> Path:
    from agrumi.localize import run_localize
    from agrumi.rig import run_calibrate_rig
    from agrumi.segment import run_segment
    from agrumi.sim.session import simulate

    simulate(root, preset="paper", seed=0)
    run_segment(root)
    run_calibrate_rig(root, refine=refine)
    run_localize(root)
    return root


def pose_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    D = np.linalg.inv(T_true) @ T
    return float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])), float(np.degrees(np.linalg.norm(Rotation.from_matrix(D[:3, :3]).as_rotvec())))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="*", type=Path)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        roots = a.sessions or [prepare(Path(tmp) / "nelder-mead", False), prepare(Path(tmp) / "bundle-adjusted", True)]
        print("| session | rig | smoother pos RMSE (mm) | rot RMSE (deg) | with --refine-rig (mm) | (deg) | "
              "camera | its pose error (mm / deg) | after (mm / deg) |")
        print("|---" * 9 + "|")
        for root in roots:
            inputs = load_track_inputs(root)
            off = clock_offsets(inputs)
            corr = refine_extrinsics(inputs, off)
            refined = dataclasses.replace(inputs, cameras=apply_extrinsics(inputs.cameras, corr))
            e0 = track_errors(inputs.session, track_with(inputs, off, "smoother"))
            e1 = track_errors(inputs.session, track_with(refined, off, "smoother"))
            rig = io.read_json(root / "output/rig.json")["method"]
            est, gt = io.read_rig_json(root / "output/rig.json"), io.read_rig_json(root / "groundtruth/rig.json")
            for cam, c in corr.items():
                b = pose_error(est[cam][0], gt[cam][0])
                f = pose_error(c["T_correction"] @ est[cam][0], gt[cam][0])
                print(f"| {root.name} | {rig} | {e0[0] * 1e3:.2f} | {e0[2]:.3f} | {e1[0] * 1e3:.2f} | {e1[2]:.3f} | {cam} | "
                      f"{b[0] * 1e3:.2f} / {b[1]:.3f} | {f[0] * 1e3:.2f} / {f[1]:.3f} |")


if __name__ == "__main__":
    main()
