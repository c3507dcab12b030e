"""The video reader's orders: backwards is forwards reversed, frame for frame."""

import numpy as np
import pytest

from agrumi.video import VideoReader, VideoWriter


@pytest.mark.parametrize("n, gop", [(47, 10), (12, 250)])  # several keyframe ranges, the last one short; one range
def test_frames_reversed_are_the_frames_backwards_with_their_numbers(tmp_path, n, gop):
    rng = np.random.default_rng(n)
    path = tmp_path / "v.mp4"
    base = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    with VideoWriter(path, 64, 48, 30.0, gop=gop) as w:
        for i in range(n):
            w.write(np.roll(base, 3 * i, axis=1))  # each frame different, so a misplaced one shows
    with VideoReader(path) as r:
        keyframes = r.index().keyframes
        forwards = [np.array(f) for f in r.frames(gray=True, threads=1)]
    assert len(forwards) == n and (len(keyframes) > 1) == (gop < n)
    with VideoReader(path) as r:
        back = list(r.frames_reversed(gray=True, threads=1))
    assert [i for i, _ in back] == list(range(n - 1, -1, -1))
    for i, img in back:
        assert np.array_equal(img, forwards[i]), i
    assert not np.array_equal(forwards[0], forwards[1])
