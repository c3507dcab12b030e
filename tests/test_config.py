"""session.yaml validation: a bad field gives one line that names the file and the field."""

import copy

import numpy as np
import pytest
import yaml

from agrumi.config import load_session, validate_config
from agrumi.errors import ConfigError
from agrumi.imu import UMI_GOPRO_T_IMU_CAM

from builders import minimal_session_config


def make_session(root, **overrides) -> dict:
    """A minimal valid session folder (placeholder media files, real calibrations)."""
    cfg = minimal_session_config(root)
    for path, value in overrides.items():
        node = cfg
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node[k]
        if value is KeyError:
            del node[keys[-1]]
        elif isinstance(node, list):
            node[int(keys[-1])] = value
        else:
            node[keys[-1]] = value
    (root / "session.yaml").write_text(yaml.safe_dump(cfg))
    return cfg


def error_of(root) -> str:
    with pytest.raises(ConfigError) as e:
        load_session(root)
    msg = str(e.value)
    assert "\n" not in msg
    assert "session.yaml" in msg
    return msg


def test_minimal_session_loads_with_umi_defaults(tmp_path):
    """Defaults are UMI's: DICT_4X4_50, fingers 0 and 1 of 16 mm, nominal depth 72 mm."""
    make_session(tmp_path)
    s = load_session(tmp_path)
    g = s.config.gripper
    assert g.dictionary == "DICT_4X4_50"
    assert (g.left_finger.id, g.right_finger.id, g.left_finger.size_m) == (0, 1, 0.016)
    assert g.finger_nominal_depth_m == 0.072
    np.testing.assert_allclose(s.config.onboard.imu.T_imu_cam.as_matrix(), UMI_GOPRO_T_IMU_CAM)
    cam = s.onboard_camera(960, 720)
    assert cam.fx == pytest.approx(282.906909765, abs=1e-8)


@pytest.mark.parametrize(
    "override, field, words",
    [
        ({"onboard.colour": 3}, "onboard.colour", "unknown key"),
        ({"onboard.video": "onboard/missing.mp4"}, "onboard.video", "file not found"),
        ({"thresholds.max_fruit_size_m": KeyError}, "thresholds.max_fruit_size_m", "missing"),
        ({"thresholds.max_fruit_size_m": 0.09}, "thresholds", "must be smaller than max_gripper_width_m"),
        ({"gripper.dictionary": "DICT_4X4_51"}, "gripper.dictionary", "DICT_4X4_50"),
        ({"gripper.tcp_offset_m": [0, 0.1]}, "gripper.tcp_offset_m", ""),
        ({"onboard.imu.T_imu_cam": {"matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}}, "onboard.imu.T_imu_cam", "4x4"),
        ({"external_cameras.cam1.tag.T_tag_cam": {"translation": [0, 0, 0], "rotation_xyzw": [0, 0, 0.5, 0.5]}}, "external_cameras.cam1.tag.T_tag_cam", "unit quaternion"),
        ({"external_cameras.cam1.intrinsics": KeyError}, "external_cameras.cam1.intrinsics", "missing"),
        ({"storage_marker.id": 2}, "(top level)", "ArUco id 2 is used twice"),
        ({"onboard.imu.source": "gopro"}, "onboard.imu.source", "'json' or 'gpmf'"),
        ({"storage_marker.size_m": -0.16}, "storage_marker.size_m", "greater than 0"),
    ],
)
def test_bad_field_is_named(tmp_path, override, field, words):
    """Each kind of mistake gives one line naming the field and what was expected."""
    make_session(tmp_path, **override)
    msg = error_of(tmp_path)
    assert f": {field}:" in msg, msg
    assert words in msg, msg


def test_world_frame_needs_cam0(tmp_path):
    """The tag under cam0 defines the world frame, so cam0 must exist."""
    cfg = make_session(tmp_path)
    cams = copy.deepcopy(cfg["external_cameras"])
    cams["cam5"] = cams.pop("cam0")
    cfg["external_cameras"] = cams
    with pytest.raises(ConfigError, match="external_cameras: needs a camera named 'cam0'"):
        validate_config(cfg, tmp_path)


def test_bad_calibration_file_names_file_and_field(tmp_path):
    """A calibration file with a missing field names that file and field."""
    make_session(tmp_path)
    (tmp_path / "calibration/cam1.json").write_text('{"model": "pinhole-opencv", "image_width": 1280}')
    with pytest.raises(Exception) as e:
        load_session(tmp_path)
    assert "cam1.json" in str(e.value) and "field 'distortion' is missing" in str(e.value)


def test_no_session_yaml(tmp_path):
    """A folder without session.yaml says so and how to make one."""
    with pytest.raises(ConfigError, match="no session.yaml found"):
        load_session(tmp_path)


PH = "PLACEHOLDER: fill me in"


def test_a_stage_loads_past_placeholders_it_does_not_read(tmp_path):
    """load_session(needs="onboard") (segment) takes a session whose cameras, body
    marker and TCP are placeholders: they are named in Session.placeholders and
    stood in for; the full load still stops at the first with its one line."""
    make_session(tmp_path, **{"external_cameras.cam0.intrinsics": PH, "external_cameras.cam1.tag.size_m": PH,
                              "external_cameras.cam1.tag.T_tag_cam": PH, "gripper.body_markers.0.T_cam_marker": PH,
                              "gripper.tcp_offset_m": PH})
    s = load_session(tmp_path, needs="onboard")
    assert s.placeholders == ("gripper.body_markers.0.T_cam_marker", "gripper.tcp_offset_m", "external_cameras.cam0.intrinsics",
                              "external_cameras.cam1.tag.size_m", "external_cameras.cam1.tag.T_tag_cam")
    assert s.config.storage_marker.size_m == 0.16 and s.config.gripper.tcp_offset_m == pytest.approx((0.0, 0.086, 0.21965))
    msg = error_of(tmp_path)
    assert "gripper.body_markers.0.T_cam_marker: still a placeholder: fill me in (and 4 more problems)" in msg, msg
    assert load_session(tmp_path, needs="markers").placeholders == s.placeholders


@pytest.mark.parametrize(
    "override, field, words",
    [
        # a placeholder in what the stage reads
        ({"storage_marker.size_m": PH}, "storage_marker.size_m", "still a placeholder"),
        ({"onboard.video": PH}, "onboard.video", "still a placeholder"),
        # the TCP is read when the storage distance is measured from it
        ({"gripper.tcp_offset_m": PH, "segmentation": {"distance_from": "tcp"}}, "gripper.tcp_offset_m", "still a placeholder"),
        # a real mistake, even where the stage does not read
        ({"external_cameras.cam1.tag.T_tag_cam": {"translation": [0, 0, 0], "rotation_xyzw": [0, 0, 0.5, 0.5]},
          "external_cameras.cam0.intrinsics": PH}, "external_cameras.cam1.tag.T_tag_cam", "unit quaternion"),
        ({"storage_marker.id": 2, "gripper.tcp_offset_m": PH}, "(top level)", "ArUco id 2 is used twice"),
    ],
)
def test_a_stage_still_stops_at_what_it_needs_and_at_real_mistakes(tmp_path, override, field, words):
    make_session(tmp_path, **override)
    with pytest.raises(ConfigError) as e:
        load_session(tmp_path, needs="onboard")
    assert f": {field}:" in str(e.value) and words in str(e.value) and "\n" not in str(e.value), str(e.value)
