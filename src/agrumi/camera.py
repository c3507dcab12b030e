"""Camera models (pure math: arrays in, arrays out).

Two models, both in the OpenCV optical frame (x right, y down, z forward):

- ``FisheyeCamera``: Kannala-Brandt with 4 coefficients, the model of OpenCV's
  ``cv2.fisheye`` and of OpenImuCameraCalibrator's ``FISHEYE`` type, which UMI
  uses for its GoPro. It is written on bearing vectors (theta = angle from the
  optical axis, up to 180 deg), so it stays correct past 90 deg where any
  pinhole-plane formulation (``x/z``) breaks. ``cv2.fisheye.undistortPoints``
  is such a formulation and silently returns wrong points there.
- ``PinholeCamera``: pinhole with OpenCV's radial-tangential distortion
  (k1, k2, p1, p2, k3), for the external cameras.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def canonical_to_pixels(points, width: int, height: int) -> np.ndarray:
    """UMI's canonical image coordinates (pixels / image height, origin at the
    image centre) to pixels, (N,2) -> (N,2): they hold at every resolution."""
    return np.asarray(points, float) * height + np.array([width / 2, height / 2])


def camera_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3,3) pinhole camera matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class FisheyeCamera:
    """Kannala-Brandt fisheye: r_d = theta (1 + k1 th^2 + k2 th^4 + k3 th^6 + k4 th^8).

    Pixels are ``u = fx * r_d * x/r + cx`` with r = |(x, y)| of the bearing.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float]
    #: largest theta (rad) the model is used for: the lens' image circle, or the
    #: end of the monotonic range of the polynomial if that comes first.
    theta_max: float = field(default=np.radians(100.0))

    def __post_init__(self) -> None:
        object.__setattr__(self, "theta_max", min(self.theta_max, self.monotonic_limit()))

    # -- parameters -------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """(3,3) camera matrix."""
        return camera_matrix(self.fx, self.fy, self.cx, self.cy)

    @property
    def D(self) -> np.ndarray:
        """(4,1) distortion vector in cv2.fisheye's layout."""
        return np.array(self.k, dtype=np.float64).reshape(4, 1)

    def monotonic_limit(self) -> float:
        """Largest theta (rad, <= pi) up to which r_d(theta) increases: past it the
        polynomial folds back and no pixel has a unique ray."""
        th = np.linspace(0.0, np.pi, 20001)
        slope = np.diff(self._distort(th))
        bad = np.nonzero(slope <= 0)[0]
        return float(th[bad[0]]) if len(bad) else float(np.pi)

    def scaled(self, width: int, height: int) -> "FisheyeCamera":
        """The same lens at another resolution, as UMI scales its calibration
        (``convert_fisheye_intrinsics_resolution``): the image is assumed not
        cropped vertically and only symmetrically cropped or padded horizontally."""
        s = height / self.height
        return FisheyeCamera(
            width=width,
            height=height,
            fx=self.fx * s,
            fy=self.fy * s,
            cx=(self.cx - self.width / 2) * s + width / 2,
            cy=self.cy * s,
            k=self.k,
            theta_max=self.theta_max,
        )

    # -- model ------------------------------------------------------------------
    def _distort(self, theta: np.ndarray) -> np.ndarray:
        k1, k2, k3, k4 = self.k
        t2 = theta * theta
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N,3) points in the camera frame.

        Returns (N,2) pixels and an (N,) bool mask of points inside the model's
        field of view (theta <= theta_max). Points behind the lens are projected
        correctly by the bearing formulation as long as theta <= theta_max.
        """
        p = np.asarray(points_cam, dtype=np.float64)
        r = np.hypot(p[:, 0], p[:, 1])
        theta = np.arctan2(r, p[:, 2])
        rd = self._distort(theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(r > 1e-12, rd / r, 1.0 / np.maximum(p[:, 2], 1e-12))
        uv = np.stack([self.fx * p[:, 0] * scale + self.cx, self.fy * p[:, 1] * scale + self.cy], axis=1)
        return uv, theta <= self.theta_max

    def unproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit bearing vectors (N,3) of (N,2) pixels, and a mask of pixels whose
        ray lies inside the model's field of view (Newton on r_d(theta))."""
        uv = np.asarray(pixels, dtype=np.float64)
        mx = (uv[:, 0] - self.cx) / self.fx
        my = (uv[:, 1] - self.cy) / self.fy
        rd = np.hypot(mx, my)
        valid = rd <= self._distort(np.array([self.theta_max]))[0]
        theta = np.clip(rd, 0.0, self.theta_max)
        k1, k2, k3, k4 = self.k
        for _ in range(12):
            t2 = theta * theta
            f = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - rd
            df = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            step = f / df
            theta = np.minimum(np.maximum(theta - step, 0.0), self.theta_max)
            if np.abs(step).max() < 1e-13:  # quadratic convergence: 3-5 steps in practice
                break
        s = np.sin(theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            ux = np.where(rd > 1e-12, mx / rd, 0.0)
            uy = np.where(rd > 1e-12, my / rd, 0.0)
        return np.stack([s * ux, s * uy, np.cos(theta)], axis=1), valid


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole with OpenCV's distortion (k1, k2, p1, p2, k3)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        """(3,3) camera matrix."""
        return camera_matrix(self.fx, self.fy, self.cx, self.cy)

    @property
    def D(self) -> np.ndarray:
        """(5,) distortion vector in OpenCV's layout."""
        return np.array(self.dist, dtype=np.float64)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,2) distorted pixels of (N,3) camera-frame points, and a mask of points
        in front of the camera (z > 1 cm)."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[:, 2]
        front = z > 1e-2
        zs = np.where(front, z, 1.0)
        xd, yd = self._distort_normalized(p[:, 0] / zs, p[:, 1] / zs)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1), front

    def _distort_normalized(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Unit bearing vectors (N,3) of (N,2) distorted pixels.

        Fixed-point iteration as in OpenCV's undistortPoints, but run to
        convergence here (OpenCV's default stops after 5 steps)."""
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        xd = (uv[:, 0] - self.cx) / self.fx
        yd = (uv[:, 1] - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        k1, k2, p1, p2, k3 = self.dist
        for _ in range(100):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x_new, y_new = (xd - dx) / radial, (yd - dy) / radial
            done = np.max(np.abs(x_new - x) + np.abs(y_new - y)) < 1e-12
            x, y = x_new, y_new
            if done:
                break
        b = np.stack([x, y, np.ones_like(x)], axis=1)
        return b / np.linalg.norm(b, axis=1, keepdims=True)


#: UMI's GoPro 9/10 fisheye calibration at 2704x2028 (OpenImuCameraCalibrator,
#: ``example/calibration/gopro_intrinsics_2_7k.json`` in
#: real-stanford/universal_manipulation_interface, MIT). fx = fy = focal_length,
#: as UMI's ``parse_fisheye_intrinsics`` does. The simulator's on-board camera
#: is this lens scaled to the preset's resolution.
UMI_GOPRO_2_7K = FisheyeCamera(
    width=2704,
    height=2028,
    fx=796.8544625226342,
    fy=796.8544625226342,
    cx=1354.4265245977356,
    cy=1011.4847310011687,
    k=(-0.02196117964405394, -0.018959717016668237, 0.001693880829392453, -0.00016807228608000285),
)
