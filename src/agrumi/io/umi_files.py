"""UMI's replay buffer (``dataset.zarr.zip``) and ``dataset_plan.pkl``, as UMI's
scripts write and read them.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .files import atomic_path


# -- UMI's replay buffer (dataset.zarr.zip) and dataset_plan.pkl -----------------------------
#: the keyword arguments UMI's own JPEG XL codec class takes
#: (diffusion_policy/codecs/imagecodecs_numcodecs.py). UMI registers it under
#: imagecodecs' id, so a stored config with a key it lacks (newer imagecodecs
#: add "bitspersample" and "squeeze") would stop UMI from opening the array.
UMI_JPEGXL_KEYS = ("level", "effort", "distance", "lossless", "decodingspeed", "photometric", "planar",
                   "usecontainer", "index", "keeporientation", "numthreads")


def umi_jpegxl(level: int = 99):
    """imagecodecs' JPEG XL numcodecs codec as UMI's step 07 configures it:
    lossy (UMI's class turns lossless=None into False; imagecodecs' into True),
    one thread, and a stored config that UMI's class accepts."""
    from imagecodecs.numcodecs import Jpegxl

    class UmiJpegxl(Jpegxl):
        def get_config(self) -> dict:
            c = super().get_config()
            return {"id": c["id"], **{k: c.get(k) for k in UMI_JPEGXL_KEYS}}

    return UmiJpegxl(level=level, lossless=False, numthreads=1)


class UmiReplayBufferWriter:
    """UMI's replay buffer as ``07_generate_replay_buffer.py`` saves it: zarr v2
    in a zip store, ``meta/episode_ends`` (int64, cumulative), the low-dimensional
    ``data/*`` arrays uncompressed and chunked by the first episode's length
    (what UMI's ``get_optimal_chunks`` gives for them), and the images one
    JPEG XL chunk per frame. The low-dimensional data is written whole at
    the start; images stream in with ``write_image``. The zip appears under
    its name only when ``close`` succeeds."""

    def __init__(self, path: str | Path, episode_lengths: list[int], lowdim: dict[str, np.ndarray],
                 image_shape: tuple[int, int, int] | None, level: int = 99, camera: str = "camera0_rgb"):
        import zarr

        self._atomic = atomic_path(path)
        tmp = self._atomic.__enter__()
        try:
            tmp.unlink()  # the zip store makes the file itself
            self._store = zarr.storage.ZipStore(tmp, mode="w")
            root = zarr.open_group(self._store, mode="w", zarr_format=2)
            ends = np.cumsum(np.asarray(episode_lengths, np.int64))
            meta, data = root.create_group("meta"), root.create_group("data")
            meta.create_array("episode_ends", data=ends, chunks=(max(len(ends), 1),), compressors=None)
            first = int(episode_lengths[0]) if episode_lengths else 1
            for name, arr in lowdim.items():
                data.create_array(name, data=arr, chunks=(first,) + arr.shape[1:], compressors=None)
            self._images, self._buf, self._buf_start = None, [], 0
            self._pool, self._pending = ThreadPoolExecutor(max_workers=1), None
            if image_shape is not None:
                self._images = data.create_array(camera, shape=(int(ends[-1]) if len(ends) else 0,) + tuple(image_shape), chunks=(1,) + tuple(image_shape),
                                                 dtype=np.uint8, compressors=umi_jpegxl(level), fill_value=0)
        except BaseException:
            self.abort()
            raise

    #: images written at once: zarr encodes a slice's chunks concurrently
    BATCH = 16

    def write_image(self, i: int, img: np.ndarray) -> None:
        if self._buf and i != self._buf_start + len(self._buf):
            self._flush()
        if not self._buf:
            self._buf_start = i
        self._buf.append(img)
        if len(self._buf) >= self.BATCH:
            self._flush()

    def _flush(self) -> None:
        """The buffered images written in the background, so that decoding the
        next ones overlaps their encoding; one batch in flight at most, so the
        memory stays two batches."""
        if self._buf:
            if self._pending is not None:
                self._pending.result()
            a, batch = self._buf_start, np.stack(self._buf)
            self._pending = self._pool.submit(self._images.__setitem__, slice(a, a + len(batch)), batch)
            self._buf = []

    def close(self) -> None:
        self._flush()
        if self._pending is not None:
            self._pending.result()
        self._pool.shutdown()
        self._store.close()
        self._atomic.__exit__(None, None, None)

    def abort(self) -> None:
        try:
            if getattr(self, "_pool", None) is not None:
                self._pool.shutdown(cancel_futures=True)
            if getattr(self, "_store", None) is not None:
                self._store.close()
        finally:
            self._atomic.__exit__(RuntimeError, RuntimeError("aborted"), None)


def write_umi_dataset_plan(path: str | Path, plan: list[dict]) -> None:
    """UMI's ``dataset_plan.pkl`` (``06_generate_dataset_plan.py``): one dict per
    episode, ``{"episode_timestamps": (T,), "grippers": [{"tcp_pose": (T,6),
    "gripper_width": (T,), "demo_start_pose": (6,), "demo_end_pose": (6,)}],
    "cameras": [{"video_path": str, "video_start_end": (start, end)}]}``."""
    import pickle

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        pickle.dump(plan, fh)
