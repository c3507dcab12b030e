"""Training an ORB vocabulary for ORB-SLAM3 on a session's own on-board frames.

- Input: ``--frames`` frames spread evenly over the on-board video of a session
  (or over any video), decoded as luma, each giving up to ``--features`` ORB
  descriptors (``vocabulary.orb_descriptors``, ORB-SLAM's pyramid; a session's
  gripper mask applied). Default: a quick session simulated into a temporary
  folder.
- Training: ``train_vocabulary`` (k, L as given), the median wall time of
  ``--repeat`` runs on one core; before them, one run that compiles numba's
  kernels or loads them from its cache (reported apart).
- The compiled assignment step (every descriptor to its nearest of k
  centres, as the root's k-medians does once per iteration) against the same
  step in plain numpy (bits unpacked, the distances by BLAS), median of 5.
- What place recognition sees: DBoW2's L1 score between the bags of words of
  neighbouring sampled frames and of frames half the session apart (medians;
  the training frames themselves, so an upper bound of what new frames get).
- The file: ``write_dbow2_text`` and ``read_dbow2_text`` times and its size.

    python benchmarks/vocabulary.py [SESSION_OR_VIDEO] [--frames 300] [--features 1000] [--repeat 3] [--k 10] [--levels 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import timed  # noqa: E402

from agrumi.io import read_dbow2_text, write_dbow2_text  # noqa: E402
from agrumi.video import VideoReader  # noqa: E402
from agrumi.vocabulary import (  # noqa: E402
    hamming_assign,
    bow_vector,
    hamming_assign_numpy,
    l1_score,
    orb_descriptors,
    train_vocabulary,
)


def video_and_mask(path: Path):
    """(video, mask function (width, height) -> mask or None) of a session or a video."""
    if path.is_dir() or path.suffix in (".yaml", ".yml"):
        from agrumi.config import load_session
        from agrumi.segment import mask_image

        s = load_session(path, needs="onboard")
        polygons = s.config.onboard.mask_polygons
        return s.path(s.config.onboard.video), lambda w, h: mask_image(w, h, polygons)
    return path, lambda w, h: None


def frame_descriptors(video: Path, mask_fn, n_frames: int, n_features: int) -> tuple[np.ndarray, np.ndarray, float, int]:
    """(descriptors, image index, seconds for decoding and ORB, frames in the video)."""
    t0 = time.perf_counter()
    with VideoReader(video) as r:
        total = r.n_frames or len(r.index().pts)
        pick = set(np.linspace(0, total - 1, min(n_frames, total)).round().astype(int).tolist())
        mask = mask_fn(r.width, r.height)
        desc, image = [], []
        for j, f in enumerate(r.frames(gray=True)):
            if j in pick:  # the luma plane is a view of the decoder's buffer: ORB it now
                d = orb_descriptors(np.ascontiguousarray(f), n_features, mask=mask)
                desc.append(d)
                image.append(np.full(len(d), len(image)))
    return np.concatenate(desc), np.concatenate(image), time.perf_counter() - t0, total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("path", nargs="?", type=Path, help="a session folder or a video (default: simulate a quick session)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--features", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--levels", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0, help="the simulated session's seed and the training's")
    a = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        if a.path is None:
            from agrumi.sim.session import simulate

            t0 = time.perf_counter()
            a.path = simulate(Path(tmp) / "session", "quick", seed=a.seed, workers=1).path
            print(f"simulated a quick session (seed {a.seed}) in {time.perf_counter() - t0:.0f} s")
        video, mask_fn = video_and_mask(a.path)
        desc, image, t_orb, total = frame_descriptors(video, mask_fn, a.frames, a.features)
        n_img = len(np.unique(image))
        print(f"{video.name}: {n_img} of its {total} frames, {len(desc)} ORB descriptors "
              f"({len(desc) / n_img:.0f} per frame), decoded and extracted in {t_orb:.1f} s")

        t0 = time.perf_counter()
        train_vocabulary(desc[:2000], image[:2000], k=a.k, levels=a.levels)
        print(f"first call (numba compiles, or loads its cache): {time.perf_counter() - t0:.1f} s")
        t_train, vocab = timed(lambda: train_vocabulary(desc, image, k=a.k, levels=a.levels, seed=a.seed), a.repeat)
        depth = vocab.depth()[vocab.is_leaf]
        zero = np.mean(vocab.weight[vocab.is_leaf] == 0)
        print(f"training (k {a.k}, L {a.levels}), median of {a.repeat}: {t_train:.2f} s; {vocab.n_words} words "
              f"({vocab.n_nodes} nodes), mean word depth {depth.mean():.2f}, {100 * zero:.1f} % of words of weight 0")

        # what place recognition sees: neighbouring sampled frames against frames
        # half the session apart, by DBoW2's L1 score of their bags of words
        bows = [bow_vector(vocab, desc[image == i]) for i in range(n_img)]
        near = np.median([l1_score(bows[i], bows[i + 1]) for i in range(n_img - 1)])
        far = np.median([l1_score(bows[i], bows[(i + n_img // 2) % n_img]) for i in range(n_img)])
        print(f"L1 score of neighbouring sampled frames {near:.3f}, of frames half the session apart {far:.3f} (medians)")

        # one assignment step of the root's k-medians: every descriptor to k centres
        centres = desc[np.random.default_rng(0).choice(len(desc), a.k, replace=False)]
        hamming_assign(desc[:10], centres)
        t_nb, w_nb = timed(lambda: hamming_assign(desc, centres), 5)
        t_np, w_np = timed(lambda: hamming_assign_numpy(desc, centres), 5)
        assert np.array_equal(w_nb, w_np)
        print(f"one assignment step ({len(desc)} descriptors, {a.k} centres): numba {1e3 * t_nb:.1f} ms, "
              f"numpy {1e3 * t_np:.1f} ms ({t_np / t_nb:.0f}x)")

        path = Path(tmp) / "vocabulary.txt"
        t_w, _ = timed(lambda: write_dbow2_text(path, vocab), 1)
        t_r, _ = timed(lambda: read_dbow2_text(path), 1)
        print(f"DBoW2 text file: {os.path.getsize(path) / 1e6:.1f} MB, written in {t_w:.2f} s, read in {t_r:.2f} s")


if __name__ == "__main__":
    main()
