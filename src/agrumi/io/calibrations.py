"""Camera calibrations: OpenImuCameraCalibrator's fisheye JSON (UMI's
``gopro_intrinsics_2_7k.json``) and agrumi's pinhole YAML.
"""

from __future__ import annotations

from pathlib import Path


from ..camera import FisheyeCamera, PinholeCamera
from ..errors import FormatError
from .files import _field, _number, _number_field, read_json, write_json


# -- intrinsics ---------------------------------------------------------------------
def read_openicc_intrinsics(path: str | Path) -> FisheyeCamera:
    """OpenImuCameraCalibrator's camera JSON (``intrinsic_type: FISHEYE``), read as UMI
    does: Kannala-Brandt with 4 coefficients, fx = fy = focal_length."""
    path = Path(path)
    data = read_json(path)
    kind = _field(path, data, "intrinsic_type", str)
    if kind != "FISHEYE":
        raise FormatError(f"{path}: field 'intrinsic_type' must be 'FISHEYE' (Kannala-Brandt), got {kind!r}")
    intr = _field(path, data, "intrinsics", dict)
    f = _number_field(path, intr, "focal_length", positive=True)
    return FisheyeCamera(
        width=_number_field(path, data, "image_width", positive=True, integer=True),
        height=_number_field(path, data, "image_height", positive=True, integer=True),
        fx=f,
        fy=f,
        cx=_number_field(path, intr, "principal_pt_x"),
        cy=_number_field(path, intr, "principal_pt_y"),
        k=tuple(_number_field(path, intr, f"radial_distortion_{i}") for i in range(1, 5)),
    )


def write_openicc_intrinsics(path: str | Path, cam: FisheyeCamera, fps: float) -> None:
    write_json(
        path,
        {
            "final_reproj_error": 0.0,
            "fps": fps,
            "image_height": cam.height,
            "image_width": cam.width,
            "intrinsic_type": "FISHEYE",
            "intrinsics": {
                "aspect_ratio": cam.fy / cam.fx,
                "focal_length": cam.fx,
                "principal_pt_x": cam.cx,
                "principal_pt_y": cam.cy,
                **{f"radial_distortion_{i + 1}": cam.k[i] for i in range(4)},
                "skew": 0.0,
            },
            "nr_calib_images": 0,
            "stabelized": False,
        },
    )


def read_pinhole_intrinsics(path: str | Path) -> PinholeCamera:
    """agrumi's pinhole JSON: ``model: pinhole-opencv``, image size, fx fy cx cy and
    ``distortion`` [k1, k2, p1, p2, k3] (docs/session-format.md)."""
    path = Path(path)
    data = read_json(path)
    model = _field(path, data, "model", str)
    if model != "pinhole-opencv":
        raise FormatError(f"{path}: field 'model' must be 'pinhole-opencv', got {model!r}")
    dist = _field(path, data, "distortion", list)
    if len(dist) != 5:
        raise FormatError(f"{path}: field 'distortion' must be 5 numbers [k1, k2, p1, p2, k3], got {len(dist)} values")
    return PinholeCamera(
        width=_number_field(path, data, "image_width", positive=True, integer=True),
        height=_number_field(path, data, "image_height", positive=True, integer=True),
        fx=_number_field(path, data, "fx", positive=True),
        fy=_number_field(path, data, "fy", positive=True),
        cx=_number_field(path, data, "cx"),
        cy=_number_field(path, data, "cy"),
        dist=tuple(_number(path, f"field 'distortion' [{i}]", d) for i, d in enumerate(dist)),
    )


def write_pinhole_intrinsics(path: str | Path, cam: PinholeCamera) -> None:
    write_json(
        path,
        {
            "model": "pinhole-opencv",
            "image_width": cam.width,
            "image_height": cam.height,
            "fx": cam.fx,
            "fy": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "distortion": list(cam.dist),
        },
    )
