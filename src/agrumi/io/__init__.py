"""Every file format agrumi reads or writes, in one package, a module per concern:

- ``files``: the primitives (atomic writes, text, JSON, YAML, CSV tables);
- ``calibrations``: OpenImuCameraCalibrator fisheye JSON and pinhole YAML;
- ``imu_files``: gopro-telemetry JSON (UMI's ``imu_data.json``) and the IMU CSV;
- ``trajectories``: TUM, EuRoC, Motive, UMI's CSV and the pose CSV;
- ``stage_files``: the stage outputs (``tag_detection.pkl``, ``rig.json``,
  ``marker_poses.csv``, ``segments.json``);
- ``umi_files``: UMI's replay buffer and dataset plan;
- ``slam_files``: ORB-SLAM3's settings YAML and ``agrumi slam``'s per-frame record;
- ``lerobot_files``: LeRobotDataset v3.0;
- ``vocabulary_files``: DBoW2's text vocabulary (ORB-SLAM3's) and its cache path;
- ``staging``: a stage's outputs all-or-nothing (a staging folder, then renames).

Readers raise ``FormatError`` (an ``AgrumiError``) with one line naming the file,
the field (or the line) and what was expected, and nothing else, whatever the
bytes. Writers are atomic: they write a temporary file beside the target and
rename it, so a crash never leaves a partial output. The public names are
re-exported here: ``from agrumi.io import read_tum``.
"""

from __future__ import annotations

from .files import (  # noqa: F401
    check_can_write,
    make_dirs,
    remove_leftovers,
    atomic_path,
    read_csv,
    read_if_present,
    read_json,
    read_yaml,
    sha256_file,
    write_csv,
    write_json,
    write_text,
    write_yaml,
)
from .calibrations import (  # noqa: F401
    read_openicc_intrinsics,
    read_pinhole_intrinsics,
    write_openicc_intrinsics,
    write_pinhole_intrinsics,
)
from .imu_files import (  # noqa: F401
    IMU_CSV_COLUMNS,
    read_imu_csv,
    read_imu_json,
    write_imu_json,
)
from .trajectories import (  # noqa: F401
    MotiveTake,
    POSE_COV_COLUMNS,
    POSE_CSV_COLUMNS,
    POSE_STD_COLUMNS,
    QUAT_NORM_TOL,
    TRAJECTORY_FORMATS,
    UMI_TRAJECTORY_COLUMNS,
    check_unit_quaternions,
    read_euroc_groundtruth,
    read_motive_csv,
    read_pose_file,
    read_trajectory,
    read_tum,
    read_umi_camera_trajectory,
    write_tum,
    write_umi_camera_trajectory,
)
from .stage_files import (  # noqa: F401
    MARKER_POSE_COLUMNS,
    position_std_m,
    read_marker_poses,
    read_rig_covariances,
    read_rig_json,
    read_segments,
    read_tag_detection_pkl,
    write_marker_poses,
    write_rig_json,
    write_tag_detection_pkl,
)
from .umi_files import (  # noqa: F401
    UMI_JPEGXL_KEYS,
    UmiReplayBufferWriter,
    umi_jpegxl,
    write_umi_dataset_plan,
)
from .lerobot_files import (  # noqa: F401
    LEROBOT_CODEBASE_VERSION,
    LEROBOT_DATA_PATH,
    LEROBOT_IMAGE_KEY,
    LEROBOT_QUANTILES,
    LEROBOT_STATE_NAMES,
    LEROBOT_VIDEO_CODEC,
    LEROBOT_VIDEO_CRF,
    LEROBOT_VIDEO_G,
    LEROBOT_VIDEO_PATH,
    LEROBOT_VIDEO_PRESET,
    LerobotImageStats,
    check_lerobot_target,
    lerobot_actions,
    lerobot_feature_stats,
    lerobot_provenance,
    lerobot_states,
    write_lerobot,
)
from .slam_files import (  # noqa: F401
    SLAM_FRAME_COLUMNS,
    read_slam_frames,
    write_orbslam_settings,
    write_slam_frames,
)
from .vocabulary_files import (  # noqa: F401
    VOCABULARY_CACHE_VERSION,
    cache_key,
    cached_vocabulary_path,
    read_dbow2_header,
    read_dbow2_text,
    vocabulary_cache_dir,
    write_dbow2_text,
)
from .staging import (  # noqa: F401
    final_paths,
    recover_outputs,
    staged_outputs,
)
