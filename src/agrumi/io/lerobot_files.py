"""A LeRobotDataset v3.0, written with pyarrow and PyAV.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..errors import FormatError
from .files import _umask, owner_tag, write_text


# -- LeRobotDataset v3.0 ------------------------------------------------------------------
# A LeRobotDataset in the v3.0 layout, written with pyarrow and PyAV.
#
# The ``lerobot`` package is not a dependency: it brings PyTorch, torchcodec and
# Hugging Face's hub client (several GB here) to write a few parquet files and
# one video. The layout follows lerobot 0.6 (``src/lerobot/datasets/``,
# codebase v3.0), read from its source:
#
# - ``meta/info.json``: the features (``timestamp``, ``frame_index``,
#   ``episode_index``, ``index``, ``task_index`` are float32 / int64 of shape
#   (1,)), ``fps`` an integer, ``splits``, the path templates;
# - ``meta/tasks.parquet``: the task string as the pandas index ``task``, and
#   ``task_index``;
# - ``meta/episodes/chunk-000/file-000.parquet``: one row per episode with its
#   data and video locations and ``stats/<feature>/<stat>``; agrumi's provenance
#   (source video, frame range, triggers, tracking quality) in ``agrumi/*``
#   columns, which lerobot keeps;
# - ``meta/stats.json``: min, max, mean, std, count and quantiles per feature,
#   images per channel in [0, 1] with shape (3, 1, 1);
# - ``data/chunk-000/file-000.parquet``: one row per frame, vectors as
#   fixed-size lists, one row group per episode; no image column (videos);
# - ``videos/observation.images.gripper/chunk-000/file-000.mp4``: every episode
#   in one AV1 stream (lerobot's default codec, g=2, crf 30), episode e from
#   ``from_timestamp`` to ``to_timestamp``.
LEROBOT_CODEBASE_VERSION = "v3.0"
LEROBOT_IMAGE_KEY = "observation.images.gripper"
LEROBOT_STATE_NAMES = ["x", "y", "z", "rx", "ry", "rz", "gripper_width"]
LEROBOT_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
LEROBOT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
LEROBOT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
#: lerobot's default encoder settings for RGB video
LEROBOT_VIDEO_CODEC, LEROBOT_VIDEO_G, LEROBOT_VIDEO_CRF, LEROBOT_VIDEO_PRESET = "libsvtav1", 2, 30, 12


def check_lerobot_target(out: Path) -> None:
    """A folder that exists must be a LeRobot dataset (it is replaced) or empty."""
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "meta" / "info.json").is_file())):
        raise FormatError(f"{out}: exists and is not a LeRobot dataset; choose a new or empty folder")


def lerobot_states(episodes) -> list[np.ndarray]:
    """observation.state per episode: TCP position, axis-angle, gripper width (float32)."""
    return [np.column_stack([e.tcp_pos, e.tcp_rotvec, e.width]).astype(np.float32) for e in episodes]


def lerobot_actions(state: np.ndarray) -> np.ndarray:
    """The next state; the last step holds its own (there is no next)."""
    return np.concatenate([state[1:], state[-1:]])


def lerobot_feature_stats(x: np.ndarray) -> dict:
    """lerobot's stats of (N, D) values: per dimension, count as [N]."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q in LEROBOT_QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(x, q, axis=0)
    return out


class LerobotImageStats:
    """Per-channel image statistics in [0, 1], accumulated frame by frame; the
    quantiles from per-channel histograms of the 8-bit values (exact, and
    nothing held but 3 x 256 counts)."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), np.int64)
        self.frames = 0

    def add(self, img: np.ndarray) -> None:
        for c in range(3):
            self.hist[c] += np.bincount(img[..., c].ravel(), minlength=256)
        self.frames += 1

    def result(self) -> dict:
        v = np.arange(256) / 255.0
        n = self.hist.sum(axis=1)
        mean = self.hist @ v / n
        std = np.sqrt(np.maximum(self.hist @ (v * v) / n - mean ** 2, 0))
        seen = self.hist > 0
        lo = np.array([v[np.argmax(r)] for r in seen])
        hi = np.array([v[255 - np.argmax(r[::-1])] for r in seen])
        out = {k: x.reshape(3, 1, 1) for k, x in (("min", lo), ("max", hi), ("mean", mean), ("std", std))}
        out["count"] = np.array([self.frames])
        cdf = np.cumsum(self.hist, axis=1) / n[:, None]
        for q in LEROBOT_QUANTILES:
            out[f"q{int(round(q * 100)):02d}"] = np.array([v[np.searchsorted(r, q)] for r in cdf]).reshape(3, 1, 1)
        return out


def _tolist(d: dict) -> dict:
    return {k: v.tolist() for k, v in d.items()}


def _pandas_index_metadata(n_rows: int) -> bytes:
    """The pandas metadata that makes ``pd.read_parquet`` put ``task`` in the
    index, as lerobot's ``to_parquet`` of its tasks frame does (lerobot reads a
    task's string as the row's index name); without pandas as a dependency."""
    meta = {"index_columns": ["task"], "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                                           "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                         "metadata": None},
                        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                         "metadata": None}],
            "creator": {"library": "pyarrow", "version": "agrumi"}, "pandas_version": "2.2.0"}
    return json.dumps(meta).encode()


def _hf_features(features: dict) -> bytes:
    """Hugging Face ``datasets``' schema metadata for the data parquet's columns."""
    f = {}
    for k, v in features.items():
        if v["dtype"] == "video":
            continue
        value = {"dtype": v["dtype"], "_type": "Value"}
        f[k] = value if v["shape"] == [1] else {"feature": value, "length": v["shape"][0], "_type": "Sequence"}
    return json.dumps({"info": {"features": f}}).encode()


def write_lerobot(out: str | Path, episodes: list, frames: Iterable[tuple[int, np.ndarray]], options) -> None:
    """The dataset in ``out``, built in a folder beside it and renamed into place."""
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ..video import VideoWriter  # video imports agrumi.io: here, not at the top

    out = Path(out)
    check_lerobot_target(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.{owner_tag()}.", suffix=".tmp", dir=out.parent))
    try:
        fps = int(round(1.0 / float(np.median(np.diff(episodes[0].t)))))
        tasks = sorted({e.session.config.task for e in episodes})
        task_of = {t: i for i, t in enumerate(tasks)}
        w, h = options.out_res
        st = lerobot_states(episodes)
        lengths = [e.length for e in episodes]
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
        features = {
            "observation.state": {"dtype": "float32", "shape": [7], "names": LEROBOT_STATE_NAMES},
            "action": {"dtype": "float32", "shape": [7], "names": LEROBOT_STATE_NAMES},
            LEROBOT_IMAGE_KEY: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"], "info": {}},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        }
        # the data: one row group per episode, as lerobot writes it
        cols = {}
        data_path = tmp / LEROBOT_DATA_PATH.format(chunk_index=0, file_index=0)
        data_path.parent.mkdir(parents=True)
        schema = pa.schema([("observation.state", pa.list_(pa.float32(), 7)), ("action", pa.list_(pa.float32(), 7)),
                            ("timestamp", pa.float32()), ("frame_index", pa.int64()), ("episode_index", pa.int64()),
                            ("index", pa.int64()), ("task_index", pa.int64())], metadata={"huggingface": _hf_features(features)})
        per_ep = []
        with pq.ParquetWriter(data_path, schema) as pw:
            for k, (e, s) in enumerate(zip(episodes, st)):
                T = len(s)
                a = lerobot_actions(s)
                c = {"observation.state": s, "action": a, "timestamp": (np.arange(T) / fps).astype(np.float32),
                     "frame_index": np.arange(T, dtype=np.int64), "episode_index": np.full(T, k, np.int64),
                     "index": starts[k] + np.arange(T, dtype=np.int64), "task_index": np.full(T, task_of[e.session.config.task], np.int64)}
                arrays = [pa.FixedSizeListArray.from_arrays(pa.array(c[n].reshape(-1)), 7) if n in ("observation.state", "action")
                          else pa.array(c[n]) for n in schema.names]
                pw.write_table(pa.Table.from_arrays(arrays, schema=schema))
                per_ep.append({n: lerobot_feature_stats(v) for n, v in c.items()})
                for n, v in c.items():
                    cols.setdefault(n, []).append(v)
        # the video, streamed; image stats per episode
        # lerobot's default encoder (SVT-AV1), or H.264 when PyAV was built without it
        av1 = LEROBOT_VIDEO_CODEC in av.codecs_available
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
        video_path = tmp / LEROBOT_VIDEO_PATH.format(video_key=LEROBOT_IMAGE_KEY, chunk_index=0, file_index=0)
        video = VideoWriter(video_path, w, h, fps, *((LEROBOT_VIDEO_CRF, LEROBOT_VIDEO_PRESET, LEROBOT_VIDEO_CODEC) if av1
                                                    else (18, "superfast", "libx264")), gop=LEROBOT_VIDEO_G, faststart=True)
        ends = np.cumsum(lengths)
        img_stats = [LerobotImageStats() for _ in episodes]
        all_img = LerobotImageStats()
        try:
            for i, img in _in_order(frames):
                k = int(np.searchsorted(ends, i, side="right"))
                video.write(img)
                img_stats[k].add(img)
                all_img.add(img)
        except BaseException:
            video.abort()
            raise
        video.close()
        if video.frames_written != int(ends[-1]):
            raise FormatError(f"{out}: the video gave {video.frames_written} frames for {int(ends[-1])} steps")
        features[LEROBOT_IMAGE_KEY]["info"] = {"video.height": h, "video.width": w, "video.codec": "av1" if av1 else "h264",
                                       "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                       "video.channels": 3, "has_audio": False, "video.g": LEROBOT_VIDEO_G,
                                       "video.crf": LEROBOT_VIDEO_CRF, "video.preset": LEROBOT_VIDEO_PRESET}
        # episodes, with their stats and agrumi's provenance
        ep_cols: dict[str, list] = {"episode_index": [], "tasks": [], "length": [], "data/chunk_index": [],
                                    "data/file_index": [], "dataset_from_index": [], "dataset_to_index": [],
                                    f"videos/{LEROBOT_IMAGE_KEY}/chunk_index": [], f"videos/{LEROBOT_IMAGE_KEY}/file_index": [],
                                    f"videos/{LEROBOT_IMAGE_KEY}/from_timestamp": [], f"videos/{LEROBOT_IMAGE_KEY}/to_timestamp": []}
        stat_cols: dict[str, list] = {}
        prov: dict[str, list] = {}
        for k, e in enumerate(episodes):
            for key, v in (("episode_index", k), ("tasks", [e.session.config.task]), ("length", e.length),
                           ("data/chunk_index", 0), ("data/file_index", 0), ("dataset_from_index", int(starts[k])),
                           ("dataset_to_index", int(starts[k] + e.length)), (f"videos/{LEROBOT_IMAGE_KEY}/chunk_index", 0),
                           (f"videos/{LEROBOT_IMAGE_KEY}/file_index", 0), (f"videos/{LEROBOT_IMAGE_KEY}/from_timestamp", starts[k] / fps),
                           (f"videos/{LEROBOT_IMAGE_KEY}/to_timestamp", (starts[k] + e.length) / fps)):
                ep_cols[key].append(v)
            stats_k = {**per_ep[k], LEROBOT_IMAGE_KEY: img_stats[k].result()}
            for feat, sd in stats_k.items():
                for stat, v in sd.items():
                    stat_cols.setdefault(f"stats/{feat}/{stat}", []).append(np.asarray(v).tolist())
            for key, v in lerobot_provenance(e).items():
                prov.setdefault(f"agrumi/{key}", []).append(v)
        ep_cols.update(stat_cols)
        ep_cols["meta/episodes/chunk_index"] = [0] * len(episodes)
        ep_cols["meta/episodes/file_index"] = [0] * len(episodes)
        ep_cols.update(prov)
        ep_path = tmp / "meta/episodes/chunk-000/file-000.parquet"
        ep_path.parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pydict(ep_cols), ep_path)
        tasks_table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
        pq.write_table(tasks_table.replace_schema_metadata({"pandas": _pandas_index_metadata(len(tasks))}), tmp / "meta/tasks.parquet")
        stats = {n: _tolist(lerobot_feature_stats(np.concatenate(v))) for n, v in cols.items()}
        stats[LEROBOT_IMAGE_KEY] = _tolist(all_img.result())
        (tmp / "meta/stats.json").write_text(json.dumps(stats, indent=2) + "\n")
        info = {"codebase_version": LEROBOT_CODEBASE_VERSION, "robot_type": "umi_gripper", "total_episodes": len(episodes),
                "total_frames": int(ends[-1]), "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
                "data_path": LEROBOT_DATA_PATH, "video_path": LEROBOT_VIDEO_PATH, "features": features}
        (tmp / "meta/info.json").write_text(json.dumps(info, indent=4) + "\n")
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def lerobot_provenance(e) -> dict:
    """Where an episode came from: the session, its video and frame range, the
    segmentation's triggers and the tracking quality."""
    s, t = e.session, e.task
    seg = {k: t.get(k) for k in ("grasp_frame", "release_frame", "grasp_time", "release_time", "end_inferred")}
    return {"session": str(s.root), "source_video": str(s.path(s.config.onboard.video)), "task_in_session": int(t["index"]),
            "frame_start": e.start, "frame_end": e.stop, "triggers": json.dumps(seg),
            "segment_quality": json.dumps(t.get("quality", {})), "tracking_quality": json.dumps(e.quality)}


def _in_order(frames: Iterable[tuple[int, np.ndarray]]) -> Iterator[tuple[int, np.ndarray]]:
    expect = 0
    for i, img in frames:
        if i != expect:
            raise FormatError(f"export: frame {i} came where {expect} was expected")
        expect += 1
        yield i, img


def _replace_dir(new: Path, target: Path) -> None:
    """``new`` renamed onto ``target``; an old dataset there is moved aside first
    and deleted only after the rename."""
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.{owner_tag()}.", dir=target.parent))
        old.rmdir()
        target.rename(old)
    new.rename(target)
    target.chmod(0o777 & ~_umask())  # mkdtemp made it private
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
