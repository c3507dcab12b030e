"""The ORB vocabulary trainer (DBoW2's algorithm) and its text file, which
ORB-SLAM3 must load and use."""

from __future__ import annotations

import functools
import importlib.util
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agrumi.errors import FormatError
from agrumi.io import cache_key, cached_vocabulary_path, read_dbow2_text, write_dbow2_text
from agrumi.vocabulary import (
    Vocabulary,
    _build_tree,
    _k_medians,
    _packed,
    bow_vector,
    hamming_assign,
    hamming_assign_numpy,
    l1_score,
    orb_descriptors,
    train_vocabulary,
    transform,
)

SRC = Path(__file__).resolve().parents[1] / "src"


def noisy_copies(centres: np.ndarray, per_cluster: int, flips: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """(copies (C * per, 32), each copy's cluster): each copy its centre with
    ``flips`` distinct bits flipped."""
    label = np.repeat(np.arange(len(centres)), per_cluster)
    bits = np.unpackbits(centres[label], axis=1)
    for row in bits:
        row[rng.choice(256, flips, replace=False)] ^= 1
    return np.packbits(bits, axis=1), label


def edit_token(lines: list[str], line: int, token: int, value: str) -> list[str]:
    """``lines`` with token ``token`` of ``lines[line]`` replaced."""
    parts = lines[line].split()
    parts[token] = value
    return lines[:line] + [" ".join(parts)] + lines[line + 1:]


def texture(rng, h: int, w: int, sigma: float) -> np.ndarray:
    """A blurred-noise grayscale image, equalised: corners everywhere."""
    return cv2.equalizeHist(cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (0, 0), sigma))


@pytest.fixture(scope="module")
def clusters():
    rng = np.random.default_rng(3)
    centres = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    copies, label = noisy_copies(centres, 200, 4, rng)
    image = rng.integers(0, 40, len(copies))  # 40 training images, the copies spread over them
    return centres, copies, label, image, train_vocabulary(copies, image, k=10, levels=5, seed=0)


def word_labels(vocab: Vocabulary, copies: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Each word's cluster: the one most of its training descriptors come from (-1 for none)."""
    words = transform(vocab, copies)
    out = np.full(vocab.n_words, -1)
    for w in np.unique(words):
        out[w] = np.bincount(label[words == w]).argmax()
    return out


def test_noisy_copies_reach_their_own_clusters_words(clusters):
    centres, copies, label, _, vocab = clusters
    words = transform(vocab, copies)
    owner = word_labels(vocab, copies, label)
    # the words are pure: each holds one cluster's copies
    assert np.mean(owner[words] == label) >= 0.99
    # new copies (not trained on) and the centres themselves go to their own cluster's words
    fresh, fresh_label = noisy_copies(centres, 40, 4, np.random.default_rng(99))
    assert np.mean(owner[transform(vocab, fresh)] == fresh_label) >= 0.99
    assert np.mean(owner[transform(vocab, centres)] == np.arange(50)) >= 0.98
    # and different clusters share (almost) no word
    shared = [w for w in np.unique(words) if len(np.unique(label[words == w])) > 1]
    assert len(shared) <= 0.01 * len(np.unique(words))


def test_the_tree_is_breadth_first_at_most_k_wide_and_levels_deep(clusters):
    _, copies, _, _, vocab = clusters
    parent = vocab.parent
    assert parent.dtype == np.int32 and vocab.is_leaf.dtype == bool and vocab.descriptor.dtype == np.uint8
    assert vocab.weight.dtype == np.float64 and parent[0] == -1 and not vocab.is_leaf[0]
    assert np.all(np.diff(parent[1:]) >= 0)  # breadth first: siblings together, parents in order
    assert np.all(parent[1:] < np.arange(1, vocab.n_nodes))
    n_children = np.bincount(parent[1:], minlength=vocab.n_nodes)
    assert np.array_equal(n_children == 0, vocab.is_leaf)
    assert n_children.max() <= 10 and n_children[~vocab.is_leaf].min() >= 1
    depth = vocab.depth()
    assert depth.max() <= 5 and depth[vocab.is_leaf].min() >= 1
    assert np.all(vocab.weight[~vocab.is_leaf] == 0)
    # finer than the 50 clusters (a cluster of more than k is split again), at
    # most a word per descriptor
    assert 50 * 10 < vocab.n_words <= len(copies)


def test_leaf_weights_are_dbow2s_idf(clusters):
    _, copies, _, image, vocab = clusters
    words = transform(vocab, copies)
    n_img = len(set(image.tolist()))
    images: dict[int, set] = {}
    for i, w in zip(image.tolist(), words.tolist()):
        images.setdefault(w, set()).add(i)
    leaves = vocab.word_nodes
    for w in range(vocab.n_words):
        expected = math.log(n_img / len(images[w])) if w in images else 0.0
        assert vocab.weight[leaves[w]] == pytest.approx(expected, abs=1e-12), w
    assert 0 < np.mean(vocab.weight[leaves] > 0)


def test_n_images_counts_training_images_without_descriptors():
    rng = np.random.default_rng(0)
    d = rng.integers(0, 256, (500, 32), dtype=np.uint8)
    img = rng.integers(0, 5, 500)
    a = train_vocabulary(d, img)
    b = train_vocabulary(d, img, n_images=10)
    assert np.array_equal(a.descriptor, b.descriptor)
    leaf = a.is_leaf & (a.weight > 0)
    # ln(10 / n) = ln(5 / n) + ln 2
    assert np.allclose(b.weight[leaf], a.weight[leaf] + math.log(2))


def test_training_is_deterministic_in_the_seed():
    rng = np.random.default_rng(1)
    d = rng.integers(0, 256, (3000, 32), dtype=np.uint8)
    img = np.arange(3000) // 100
    a, b, c = (train_vocabulary(d, img, seed=s) for s in (7, 7, 8))
    assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("parent", "is_leaf", "descriptor", "weight"))
    assert a.n_nodes != c.n_nodes or not np.array_equal(a.descriptor, c.descriptor)


def test_centres_are_dbow2s_bitwise_majority():
    # FORB::meanValue: a bit is set when at least ceil(n/2) of the n descriptors have it
    rng = np.random.default_rng(5)
    for n in (4, 5, 12, 13):
        d = rng.integers(0, 256, (n, 32), dtype=np.uint8)
        d[: (n + 1) // 2, 0] |= 0x80   # exactly ceil(n/2) with the first bit: set
        d[(n + 1) // 2:, 0] &= 0x7F
        d[: (n + 1) // 2 - 1, 1] |= 0x01  # one fewer: clear
        d[(n + 1) // 2 - 1:, 1] &= 0xFE
        centres, assign = np.zeros((1, 4), np.uint64), np.empty(n, np.int64)
        nc = _k_medians(_packed(d), np.arange(n), 1, 20, np.array([np.uint64(1)]), centres, assign)
        bits = np.unpackbits(d, axis=1).sum(0)
        expected = np.packbits(bits >= (n + 1) // 2)
        assert nc == 1 and np.array_equal(centres.view(np.uint8).ravel(), expected), n
        assert centres.view(np.uint8)[0, 0] & 0x80 and not centres.view(np.uint8)[0, 1] & 0x01


def test_the_compiled_assignment_is_numpys():
    rng = np.random.default_rng(2)
    d = rng.integers(0, 256, (5000, 32), dtype=np.uint8)
    c = rng.integers(0, 256, (10, 32), dtype=np.uint8)
    c[3] = c[1]  # a tie goes to the first, in both
    assert np.array_equal(hamming_assign(d, c), hamming_assign_numpy(d, c))


def test_a_single_descriptor_above_level_l_minus_4_is_chained_down():
    # ORB-SLAM3 takes each feature's node at depth L-4; a word above it would
    # leave that node unset, so a lone descriptor goes on down to L-4
    rng = np.random.default_rng(0)
    base = np.zeros((1, 32), np.uint8)
    d, _ = noisy_copies(base, 2000, 2, rng)  # a tight crowd
    d[0] = 0xF0  # and one far away, which k-means++ takes as a seed
    vocab = train_vocabulary(d, np.arange(2000) // 100, k=10, levels=6)  # ORBvoc.txt's k and L
    depth = vocab.depth()
    assert depth[vocab.is_leaf].min() >= 6 - 4
    n_children = np.bincount(vocab.parent[1:], minlength=vocab.n_nodes)
    assert np.any((n_children == 1) & (depth == 1))  # the chain
    # DBoW2's rule alone (no chain) leaves a word at depth 1 here
    parent, _, plain_depth = _build_tree(_packed(d), 10, 6, 0, 20, 0, 20000)
    leaves = np.bincount(parent[1:], minlength=len(parent)) == 0
    assert plain_depth[leaves].min() == 1


def test_bad_training_input_is_refused():
    d = np.zeros((100, 32), np.uint8)
    img = np.zeros(100, int)
    with pytest.raises(ValueError, match=r"L-4"):
        train_vocabulary(d, img, levels=4)
    with pytest.raises(ValueError, match="branching"):
        train_vocabulary(d, img, k=1)
    with pytest.raises(ValueError, match="loader refuses"):
        train_vocabulary(d, img, k=21)
    with pytest.raises(ValueError, match="reserves memory"):
        train_vocabulary(d, img, k=20, levels=6)
    with pytest.raises(ValueError, match=r"\(N, 32\) uint8"):
        train_vocabulary(d.astype(np.int16), img)
    with pytest.raises(ValueError, match=r"\(N, 32\) uint8"):
        train_vocabulary(d[:, :31], img)
    with pytest.raises(ValueError, match="one per descriptor"):
        train_vocabulary(d, img[:99])
    with pytest.raises(ValueError, match="no descriptors"):
        train_vocabulary(d[:0], img[:0])


def test_identical_descriptors_make_one_word_per_level():
    # k-means++ finds one distinct descriptor: one child, down to the last level
    vocab = train_vocabulary(np.full((50, 32), 7, np.uint8), np.arange(50) // 5)
    assert vocab.n_words == 1 and vocab.n_nodes == 6 and vocab.weight[vocab.is_leaf][0] == 0.0


# -- the text file -------------------------------------------------------------------
def test_the_text_file_round_trip_is_exact(clusters, tmp_path):
    vocab = clusters[-1]
    path = tmp_path / "voc.txt"
    write_dbow2_text(path, vocab)
    data = path.read_bytes()
    assert not data.endswith(b"\n")
    lines = data.decode().split("\n")
    assert lines[0] == "10 5 0 0" and len(lines) == vocab.n_nodes
    assert all(len(line.split()) == 35 for line in lines[1:])
    # ORB-SLAM3's layout: parent is_leaf d0..d31 weight
    first = lines[1].split()
    assert int(first[0]) == vocab.parent[1] and int(first[1]) == vocab.is_leaf[1]
    assert [int(t) for t in first[2:34]] == vocab.descriptor[1].tolist() and float(first[34]) == vocab.weight[1]
    back = read_dbow2_text(path)
    for f in ("parent", "is_leaf", "descriptor", "weight"):
        a, b = getattr(vocab, f), getattr(back, f)
        assert a.dtype == b.dtype and np.array_equal(a, b), f
    assert (back.k, back.levels) == (10, 5)
    assert np.array_equal(transform(back, clusters[1]), transform(vocab, clusters[1]))


def _corrupt(tmp_path, vocab, edit) -> Path:
    path = tmp_path / "voc.txt"
    write_dbow2_text(path, vocab)
    lines = path.read_text().split("\n")
    path.write_text(edit(lines))
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda ls: "\n".join(edit_token(ls, 6, 5, "300")), "line 7: descriptor byte 3 is 300"),
    (lambda ls: "\n".join(ls[:4] + [" ".join(ls[4].split()[:30])] + ls[5:]), "line 5: expected 35 values"),
    (lambda ls: "\n".join(edit_token(ls, 3, 34, "abc")), "line 4: weight is 'abc'"),
    (lambda ls: "\n".join(edit_token(ls, 3, 1, "2")), "line 4: is_leaf is 2"),
    (lambda ls: "\n".join(ls) + "\n", "the file ends with a line break"),
    (lambda ls: "\n".join(["10 5 0"] + ls[1:]), "line 1: expected 4 integers"),
    (lambda ls: "\n".join(["10 5 0 1"] + ls[1:]), "line 1: .*expected 0 0"),
    (lambda ls: "\n".join(["30 5 0 0"] + ls[1:]), "line 1: .*k 0..20"),
    (lambda ls: "\n".join(edit_token(ls, 2, 0, "999999")), "line 3: parent is 999999"),
    (lambda ls: "\n".join(ls[:1]), "no nodes"),
])
def test_a_corrupt_file_is_one_error_naming_the_file_and_line(clusters, tmp_path, edit, message):
    path = _corrupt(tmp_path, clusters[-1], edit)
    with pytest.raises(FormatError, match=message) as e:
        read_dbow2_text(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_a_node_marked_inner_without_children_is_refused(tmp_path):
    # ORB-SLAM3 would descend into it and read past an empty child list
    vocab = train_vocabulary(np.random.default_rng(0).integers(0, 256, (30, 32), dtype=np.uint8), np.arange(30))
    leaf = int(vocab.word_nodes[-1])
    path = _corrupt(tmp_path, vocab, lambda ls: "\n".join(edit_token(ls, leaf, 1, "0")))
    with pytest.raises(FormatError, match=f"line {leaf + 1}: node {leaf} has is_leaf 0 but no children"):
        read_dbow2_text(path)
    with pytest.raises(ValueError, match="is_leaf"):
        write_dbow2_text(tmp_path / "w.txt", Vocabulary(vocab.parent, vocab.is_leaf & (np.arange(vocab.n_nodes) != leaf),
                                                         vocab.descriptor, vocab.weight, 10, 5))


@functools.cache
def small_vocabulary_file() -> bytes:
    vocab = train_vocabulary(np.random.default_rng(0).integers(0, 256, (40, 32), dtype=np.uint8), np.arange(40) // 4)
    with tempfile.TemporaryDirectory() as d:
        write_dbow2_text(Path(d) / "v.txt", vocab)
        return (Path(d) / "v.txt").read_bytes()


@settings(max_examples=300, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(["flip", "delete", "insert", "cut"]), st.integers(0, 10**6),
                          st.binary(min_size=1, max_size=8)), min_size=1, max_size=4))
def test_whatever_the_bytes_the_reader_returns_or_raises_one_line(tmp_path, edits):
    path = tmp_path / "fuzz.txt"
    data = bytearray(small_vocabulary_file())
    for kind, at, extra in edits:
        i = at % (len(data) + 1)
        if kind == "flip" and data:
            data[i % len(data)] ^= extra[0] or 1
        elif kind == "delete":
            del data[i:i + len(extra)]
        elif kind == "insert":
            data[i:i] = extra
        else:
            del data[i:]
    path.write_bytes(bytes(data))
    try:
        vocab = read_dbow2_text(path)
    except FormatError as e:
        assert str(path) in str(e) and "\n" not in str(e), str(e)
        return
    # what reads back is a tree the writer takes (one ORB-SLAM3 can descend), unchanged
    write_dbow2_text(tmp_path / "again.txt", vocab)
    again = read_dbow2_text(tmp_path / "again.txt")
    assert all(np.array_equal(getattr(again, f), getattr(vocab, f)) for f in ("parent", "is_leaf", "descriptor", "weight"))


def test_the_cache_key_and_path(tmp_path, monkeypatch):
    params = {"k": 10, "levels": 5, "seed": 0, "n_features": 1000}
    key = cache_key(["a" * 64, "b" * 64], params)
    assert len(key) == 64 and key == cache_key(["a" * 64, "b" * 64], dict(reversed(params.items())))
    assert key != cache_key(["b" * 64, "a" * 64], params)  # the order changes the tree
    assert key != cache_key(["a" * 64, "b" * 64], {**params, "seed": 1})
    assert key == cache_key(["a" * 64, "b" * 64], {**params, "k": np.int64(10)})
    monkeypatch.setenv("AGRUMI_CACHE", str(tmp_path))
    assert cached_vocabulary_path(key) == tmp_path / "vocabulary" / f"{key}.txt"
    monkeypatch.delenv("AGRUMI_CACHE")
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert cached_vocabulary_path(key) == Path.home() / ".cache" / "agrumi" / "vocabulary" / f"{key}.txt"
    with pytest.raises(ValueError, match="64 lowercase hex"):
        cached_vocabulary_path("../../etc/passwd")
    with pytest.raises(ValueError, match="plain JSON"):
        cache_key(["a"], {"x": object()})


# -- ORB descriptors, real images, ORB-SLAM3 ---------------------------------------------
def test_orb_descriptors_honour_agrumis_mask():
    img = texture(np.random.default_rng(0), 480, 640, 1.5)
    full = orb_descriptors(img, 1000)
    assert full.shape == (1000, 32) and full.dtype == np.uint8
    assert np.array_equal(orb_descriptors(img, 1000, mask=np.zeros_like(img)), full)  # 0 = keep
    assert len(orb_descriptors(img, 1000, mask=np.full_like(img, 255))) == 0  # 255 = ignore
    half = np.zeros_like(img)
    half[:, :320] = 255
    assert 0 < len(orb_descriptors(img, 1000, mask=half)) <= 1000
    assert orb_descriptors(np.zeros((100, 100), np.uint8)).shape == (0, 32)
    with pytest.raises(ValueError, match="grayscale uint8"):
        orb_descriptors(np.zeros((10, 10, 3), np.uint8))


def _warp(img: np.ndarray, rng) -> np.ndarray:
    h, w = img.shape
    M = cv2.getRotationMatrix2D((w / 2 + rng.uniform(-40, 40), h / 2 + rng.uniform(-40, 40)), rng.uniform(-15, 15),
                                rng.uniform(0.8, 1.2))
    return cv2.warpAffine(img, M, (w, h), borderMode=cv2.BORDER_REFLECT)


def test_a_vocabulary_of_other_real_photos_recognises_a_scene(shared_data):
    folder = shared_data / "markers" / "aruco"
    photos = {p.stem: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(folder.glob("*original.*"))}
    assert {"choriginal", "chocclusion_original", "gboriginal", "singlemarkersoriginal"} <= set(photos)
    rng = np.random.default_rng(0)
    # trained on 30 views of two other scenes: the ChArUco photos are never seen
    desc, image = [], []
    for name in ("gboriginal", "singlemarkersoriginal"):
        for _ in range(15):
            d = orb_descriptors(_warp(photos[name], rng))
            desc.append(d)
            image.append(np.full(len(d), len(image)))
    assert all(len(d) >= 900 for d in desc)
    vocab = train_vocabulary(np.concatenate(desc), np.concatenate(image))
    bow = {name: bow_vector(vocab, orb_descriptors(img)) for name, img in photos.items()}
    bow["choriginal, moved"] = bow_vector(vocab, orb_descriptors(_warp(photos["choriginal"], rng)))
    ref = bow["choriginal"]
    same = [l1_score(ref, bow[n]) for n in ("chocclusion_original", "choriginal, moved")]
    other = [l1_score(ref, bow[n]) for n in ("gboriginal", "singlemarkersoriginal")]
    # measured 0.27 and 0.26 against 0.03 and 0.04
    assert min(same) > 0.15 and min(same) > 3 * max(other), (same, other)


ORBSLAM_SETTINGS = """\
%YAML:1.0
File.version: "1.0"
Camera.type: "PinHole"
Camera1.fx: 500.0
Camera1.fy: 500.0
Camera1.cx: 320.0
Camera1.cy: 240.0
Camera1.k1: 0.0
Camera1.k2: 0.0
Camera1.p1: 0.0
Camera1.p2: 0.0
Camera.width: 640
Camera.height: 480
Camera.fps: 30
Camera.RGB: 0
ORBextractor.nFeatures: 1000
ORBextractor.scaleFactor: 1.2
ORBextractor.nLevels: 8
ORBextractor.iniThFAST: 20
ORBextractor.minThFAST: 7
Viewer.KeyFrameSize: 0.05
Viewer.KeyFrameLineWidth: 1.0
Viewer.GraphLineWidth: 0.9
Viewer.PointSize: 2.0
Viewer.CameraSize: 0.08
Viewer.CameraLineWidth: 3.0
Viewer.ViewpointX: 0.0
Viewer.ViewpointY: -0.7
Viewer.ViewpointZ: -1.8
Viewer.ViewpointF: 500.0
"""

# a camera sliding along a textured wall; ORB-SLAM3 prints "Vocabulary loaded!"
# once loadFromTextFile succeeds (it calls exit(-1) otherwise)
ORBSLAM_SCRIPT = """\
import sys
import cv2
import numpy as np
import pyorbslam3

slam = pyorbslam3.Slam(sys.argv[1], sys.argv[2], pyorbslam3.Sensor.MONOCULAR)
rng = np.random.default_rng(1)
wall = cv2.equalizeHist(cv2.GaussianBlur((rng.random((700, 900)) * 255).astype(np.uint8), (0, 0), 2.0))
states = []
for i in range(20):
    states.append(int(slam.track_monocular(np.ascontiguousarray(wall[100:580, 100 + 3 * i:740 + 3 * i]), i / 30).state))
slam.shutdown()
print("STATES", " ".join(map(str, states)), flush=True)
"""


def test_orbslam3_loads_the_vocabulary_and_tracks_with_it(tmp_path):
    # not pytest.importorskip: the check must not load ORB-SLAM3's library into
    # this process (ORB-SLAM3 calls exit() on a vocabulary it cannot read)
    if importlib.util.find_spec("pyorbslam3") is None:
        pytest.skip("pyorbslam3 is not installed")
    rng = np.random.default_rng(7)
    desc, image = [], []
    for i in range(20):  # other images than the ones tracked
        d = orb_descriptors(texture(rng, 480, 640, 1.5 + 0.1 * i))
        desc.append(d)
        image.append(np.full(len(d), i))
    vocab = train_vocabulary(np.concatenate(desc), np.concatenate(image))
    write_dbow2_text(tmp_path / "voc.txt", vocab)
    (tmp_path / "settings.yaml").write_text(ORBSLAM_SETTINGS)
    (tmp_path / "run.py").write_text(ORBSLAM_SCRIPT)
    r = subprocess.run([sys.executable, "run.py", "voc.txt", "settings.yaml"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "Vocabulary loaded!" in r.stdout
    states = [int(s) for s in r.stdout.split("STATES", 1)[1].split()]
    # 2 = OK; the first frame after the map is made is tracked against the
    # key frame by SearchByBoW, so tracking needs the vocabulary's words
    assert states.count(2) >= 5, states


def test_the_vocabulary_does_no_io_and_agrumi_never_imports_orbslam3():
    text = (SRC / "agrumi" / "vocabulary.py").read_text()
    assert "open(" not in text and ".read_text(" not in text and "import pyorbslam3" not in text
    code = "import sys, agrumi, agrumi.io, agrumi.vocabulary; assert 'pyorbslam3' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
