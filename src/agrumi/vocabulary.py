"""An ORB vocabulary for ORB-SLAM3, trained on the scene's own frames (issue 19).

ORB-SLAM3 ships ``ORBvoc.txt``, trained on street and indoor images; an orchard
of foliage is far from both. This module trains a vocabulary the way DBoW2's
``TemplatedVocabulary::create`` does, so that ORB-SLAM3 uses it unchanged
(``io.write_dbow2_text`` writes the text file it loads):

- hierarchical k-medians on Hamming distance: k-means++ seeding, assignment
  to the nearest centre (ties to the first), centres by a per-bit majority
  (DBoW2's ``FORB::meanValue``: a bit is 1 when at least ceil(n/2) of the n
  descriptors have it), until the assignment stops changing; a cluster of at
  most ``k`` descriptors makes each of them a leaf; ``levels`` deep at most;
- TF-IDF: a word's weight is ln(N / N_i), N the training images and N_i those
  with a descriptor that ``transform`` puts in the word (DBoW2's IDF part).

Arrays in, arrays out; the kernels are numba's (``cache=True``). Descriptors
are handled as 4 uint64 words, so a Hamming distance is 4 popcounts (LLVM
turns the bit trick below into the POPCNT instruction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

#: ORB-SLAM's ORBextractor pyramid and thresholds (its settings files' values)
ORB_SCALE_FACTOR = 1.2
ORB_LEVELS = 8
ORB_FAST_THRESHOLD = 20
ORB_EDGE_THRESHOLD = 19
ORB_PATCH_SIZE = 31

#: ORB-SLAM3 reads the FeatureVector's nodes ``levelsup = 4`` above the words
#: (Frame::ComputeBoW), at depth L - 4
ORBSLAM_LEVELS_UP = 4
#: what ORB-SLAM3's loader accepts (TemplatedVocabulary::loadFromTextFile)
MAX_K = 20
MAX_LEVELS = 10
#: the loader reserves room for k^(L+1) words and (k^(L+1) - 1) / (k - 1)
#: nodes (about 150 bytes each) whatever the file holds: ORBvoc.txt's 10^7
#: (k 10, L 6) costs about 250 MB; past that it is gigabytes
MAX_RESERVED_WORDS = 10**7

DESCRIPTOR_BYTES = 32


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """A DBoW2 vocabulary tree. Node 0 is the root; every node comes after its
    parent (a trained tree is breadth first, so siblings are consecutive); the
    leaves are the words, numbered in node order as ORB-SLAM3 numbers them."""

    parent: np.ndarray      # (M,) int32, the root's is -1
    is_leaf: np.ndarray     # (M,) bool
    descriptor: np.ndarray  # (M, 32) uint8, the root's is zeros
    weight: np.ndarray      # (M,) float64, ln(N / N_i) on leaves, 0 elsewhere
    k: int
    levels: int

    @property
    def n_nodes(self) -> int:
        return len(self.parent)

    @property
    def n_words(self) -> int:
        return int(self.is_leaf.sum())

    @property
    def word_nodes(self) -> np.ndarray:
        """The node of each word id."""
        return np.flatnonzero(self.is_leaf)

    def depth(self) -> np.ndarray:
        """(M,) each node's depth, the root's 0."""
        d = np.zeros(self.n_nodes, np.int64)
        for _ in range(self.n_nodes):  # each pass settles one more level
            new = np.concatenate([[0], d[self.parent[1:]] + 1])
            if np.array_equal(new, d):
                return d
            d = new
        return d


# -- ORB descriptors ----------------------------------------------------------------
def orb_descriptors(gray: np.ndarray, n_features: int = 1000, mask: np.ndarray | None = None) -> np.ndarray:
    """(N, 32) uint8 ORB descriptors of a grayscale uint8 image, with ORB-SLAM's
    pyramid (scale 1.2, 8 levels, FAST threshold 20, edge 19, patch 31).
    ``mask`` is agrumi's: uint8, 255 where to ignore (``segment.mask_image``)."""
    import cv2

    gray = np.asarray(gray)
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"expected a grayscale uint8 image (H, W), got {gray.dtype} {gray.shape}")
    cv_mask = None
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != gray.shape:
            raise ValueError(f"mask is {mask.shape}, the image {gray.shape}")
        cv_mask = np.where(mask > 0, 0, 255).astype(np.uint8)  # OpenCV detects where the mask is non-zero
    orb = cv2.ORB_create(nfeatures=int(n_features), scaleFactor=ORB_SCALE_FACTOR, nlevels=ORB_LEVELS,
                         edgeThreshold=ORB_EDGE_THRESHOLD, patchSize=ORB_PATCH_SIZE, fastThreshold=ORB_FAST_THRESHOLD)
    _, desc = orb.detectAndCompute(np.ascontiguousarray(gray), cv_mask)
    if desc is None:
        return np.empty((0, DESCRIPTOR_BYTES), np.uint8)
    return desc


# -- the compiled kernels ----------------------------------------------------------------
_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)


@njit(cache=True)
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return (x * _H01) >> np.uint64(56)


@njit(cache=True)
def _hamming(a, i, b, j):
    """Hamming distance of row i of a and row j of b, (., 4) uint64 each."""
    return int(_popcount(a[i, 0] ^ b[j, 0]) + _popcount(a[i, 1] ^ b[j, 1])
               + _popcount(a[i, 2] ^ b[j, 2]) + _popcount(a[i, 3] ^ b[j, 3]))


@njit(cache=True)
def _uniform(state):
    """splitmix64: a uniform double in (0, 1]; ``state`` a (1,) uint64 array.
    Our own generator: the seeding is the same whatever numba's or numpy's."""
    state[0] += np.uint64(0x9E3779B97F4A7C15)
    z = state[0]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (float(z >> np.uint64(11)) + 1.0) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _k_medians(packed, idx, k, max_iter, state, centres, assign):
    """DBoW2's k-medians over the descriptors ``packed[idx]`` (more than k of
    them). Fills ``centres[:nc]`` and ``assign`` (each descriptor's centre, made
    against those very centres); returns nc, which is below k when there are
    fewer distinct descriptors."""
    n = len(idx)
    # k-means++: the first centre uniformly, each next one with probability D^2
    # (D the Hamming distance to the nearest centre; DBoW2's code draws by D
    # though its comment says D^2)
    first = min(int(_uniform(state) * n), n - 1)
    centres[0, :] = packed[idx[first], :]
    mind = np.empty(n, np.int64)
    for i in range(n):
        mind[i] = _hamming(packed, idx[i], centres, 0)
    nc = 1
    while nc < k:
        total = 0
        for i in range(n):
            total += mind[i] * mind[i]
        if total == 0:  # every descriptor is a centre already
            break
        cut = _uniform(state) * total  # > 0, so a descriptor with D = 0 is never drawn
        acc = 0.0
        pick = n - 1
        for i in range(n):
            acc += mind[i] * mind[i]
            if acc >= cut:
                pick = i
                break
        centres[nc, :] = packed[idx[pick], :]
        for i in range(n):
            if mind[i] > 0:
                d = _hamming(packed, idx[i], centres, nc)
                if d < mind[i]:
                    mind[i] = d
        nc += 1

    # the bit counts of each cluster, kept up to date as descriptors move, so
    # that an iteration costs 256 additions per moved descriptor, not per descriptor
    counts = np.zeros((nc, 4, 64), np.int32)
    sizes = np.zeros(nc, np.int64)
    assign[:] = -1
    for it in range(max_iter):
        changed = 0
        for i in range(n):
            best, best_d = 0, 257
            for c in range(nc):
                d = _hamming(packed, idx[i], centres, c)
                if d < best_d:
                    best, best_d = c, d
            old = assign[i]
            if old != best:
                changed += 1
                assign[i] = best
                sizes[best] += 1
                if old >= 0:
                    sizes[old] -= 1
                for w in range(4):
                    x = packed[idx[i], w]
                    for b in range(64):
                        bit = np.int32((x >> np.uint64(b)) & np.uint64(1))
                        counts[best, w, b] += bit
                        if old >= 0:
                            counts[old, w, b] -= bit
        if changed == 0 or it == max_iter - 1:
            break  # the assignment was made against the centres kept
        for c in range(nc):
            if sizes[c] == 0:
                continue  # an emptied cluster keeps its centre (and gets no node)
            half = (sizes[c] + 1) // 2
            for w in range(4):
                x = np.uint64(0)
                for b in range(64):
                    if counts[c, w, b] >= half:
                        x |= np.uint64(1) << np.uint64(b)
                centres[c, w] = x
    return nc


@njit(cache=True)
def _build_tree(packed, k, levels, min_leaf_depth, max_iter, seed, capacity):
    """The tree, breadth first: each node owns a contiguous range of ``order``
    (its descriptors), a FIFO of nodes gives the children their ids in order.
    Returns (parent, packed descriptors, depth) of the nodes made."""
    n_desc = packed.shape[0]
    order = np.arange(n_desc)
    start = np.zeros(capacity, np.int64)
    stop = np.zeros(capacity, np.int64)
    depth = np.zeros(capacity, np.int32)
    parent = np.full(capacity, -1, np.int32)
    desc = np.zeros((capacity, 4), np.uint64)
    state = np.array([np.uint64(seed) * np.uint64(0x2545F4914F6CDD1D) + np.uint64(1)])
    centres = np.zeros((k, 4), np.uint64)
    assign_buf = np.empty(n_desc, np.int64)
    sorted_buf = np.empty(n_desc, np.int64)
    count = np.zeros(k + 1, np.int64)
    stop[0] = n_desc
    n_nodes = 1
    head = 0
    while head < n_nodes:
        p = head
        head += 1
        s, e, d = start[p], stop[p], depth[p]
        n = e - s
        # DBoW2 splits a cluster of 2 or more; one of 1 is split too while it is
        # shallower than L - 4: a word above that depth would leave ORB-SLAM3's
        # FeatureVector node of its features unset
        if d >= levels or (n <= 1 and d >= min_leaf_depth):
            continue
        if n <= k:  # each descriptor a child (a leaf, or a chain down to L - 4)
            for i in range(s, e):
                c = n_nodes
                n_nodes += 1
                parent[c] = p
                desc[c, :] = packed[order[i], :]
                start[c], stop[c], depth[c] = i, i + 1, d + 1
            continue
        idx = order[s:e]
        assign = assign_buf[:n]
        nc = _k_medians(packed, idx, k, max_iter, state, centres, assign)
        # the node's range, sorted by cluster (stable: training order kept)
        count[:] = 0
        for i in range(n):
            count[assign[i] + 1] += 1
        for c in range(nc):
            count[c + 1] += count[c]
        first = count[:nc].copy()
        for i in range(n):
            a = assign[i]
            sorted_buf[count[a]] = idx[i]
            count[a] += 1
        order[s:e] = sorted_buf[:n]
        for c in range(nc):
            lo, hi = first[c], count[c]
            if hi == lo:
                continue
            child = n_nodes
            n_nodes += 1
            parent[child] = p
            desc[child, :] = centres[c, :]
            start[child], stop[child], depth[child] = s + lo, s + hi, d + 1
    return parent[:n_nodes].copy(), desc[:n_nodes].copy(), depth[:n_nodes].copy()


@njit(cache=True)
def _descend(packed, node_desc, child_start, child_stop, children, word_of_node):
    """Each descriptor's word: from the root to the nearest child (ties to the
    first) until a node without children, as DBoW2's transform."""
    out = np.empty(packed.shape[0], np.int64)
    for i in range(packed.shape[0]):
        node = 0
        while child_stop[node] > child_start[node]:
            best, best_d = -1, 257
            for j in range(child_start[node], child_stop[node]):
                c = children[j]
                dist = _hamming(packed, i, node_desc, c)
                if dist < best_d:
                    best, best_d = c, dist
            node = best
        out[i] = word_of_node[node]
    return out


# -- the public functions ----------------------------------------------------------------
def _packed(descriptors: np.ndarray) -> np.ndarray:
    """(N, 4) uint64 view of (N, 32) uint8 descriptors: bitwise operations on
    the words are the same on the bytes, in any byte order."""
    return np.ascontiguousarray(descriptors).view(np.uint64).reshape(-1, 4)


def _check_descriptors(descriptors: np.ndarray, what: str = "descriptors") -> np.ndarray:
    d = np.asarray(descriptors)
    if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(f"{what} must be an (N, 32) uint8 array of ORB descriptors, got {d.dtype} {d.shape}")
    return d


def check_tree_parameters(k: int, levels: int) -> None:
    """ValueError unless ORB-SLAM3 can use a vocabulary of branching ``k`` and
    depth ``levels``."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 2 <= k <= MAX_K:
        raise ValueError(f"k (the branching factor) is {k!r}, expected an integer from 2 to {MAX_K} "
                         "(ORB-SLAM3's loader refuses more)")
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or not 5 <= levels <= MAX_LEVELS:
        raise ValueError(f"levels is {levels!r}, expected an integer from 5 to {MAX_LEVELS}: ORB-SLAM3 groups a "
                         f"frame's features by their node at level L-{ORBSLAM_LEVELS_UP} (Frame::ComputeBoW), "
                         f"which must be below the root, and its loader refuses L > {MAX_LEVELS}")
    if k ** (levels + 1) > MAX_RESERVED_WORDS:
        raise ValueError(f"k^(levels+1) = {k}^{levels + 1} is above {MAX_RESERVED_WORDS:.0e}: ORB-SLAM3's loader "
                         "reserves memory for that many words whatever the file holds; choose a smaller k or levels")


def train_vocabulary(descriptors: np.ndarray, image_index: np.ndarray, k: int = 10, levels: int = 5, seed: int = 0,
                     n_images: int | None = None, max_iterations: int = 20) -> Vocabulary:
    """DBoW2's vocabulary of ``descriptors`` ((N, 32) uint8), ``image_index``
    ((N,) int) saying which training image each comes from. ``n_images`` is
    the number of training images, those without a descriptor included
    (default: the distinct values of ``image_index``). Deterministic in
    ``seed``; ``max_iterations`` caps each k-medians (DBoW2 has no cap)."""
    d = _check_descriptors(descriptors)
    check_tree_parameters(k, levels)
    img = np.asarray(image_index)
    if img.shape != (len(d),) or not np.issubdtype(img.dtype, np.integer):
        raise ValueError(f"image_index must be an (N,) integer array with N = {len(d)} (one per descriptor), "
                         f"got {img.dtype} {img.shape}")
    if len(d) == 0:
        raise ValueError("no descriptors to train on")
    images, img_rank = np.unique(img, return_inverse=True)
    n_img = len(images) if n_images is None else int(n_images)
    if n_img < len(images):
        raise ValueError(f"n_images is {n_images}, but image_index has {len(images)} distinct images")
    if max_iterations < 1:
        raise ValueError(f"max_iterations is {max_iterations}, expected at least 1")
    if not 0 <= int(seed) < 2**63:
        raise ValueError(f"seed is {seed}, expected an integer from 0 to 2^63 - 1")

    packed = _packed(d)
    # at most min(N, k^l) nodes at depth l: each holds a descriptor of its own
    capacity = 1 + sum(min(len(d), k**lv) for lv in range(1, levels + 1))
    parent, node_desc, _ = _build_tree(packed, int(k), int(levels), int(levels) - ORBSLAM_LEVELS_UP, int(max_iterations),
                                       int(seed), capacity)
    n_children = np.bincount(parent[1:], minlength=len(parent))
    is_leaf = n_children == 0
    is_leaf[0] = False
    descriptor = node_desc.view(np.uint8).reshape(-1, DESCRIPTOR_BYTES).copy()
    vocab = Vocabulary(parent, is_leaf, descriptor, np.zeros(len(parent)), int(k), int(levels))

    # IDF as DBoW2's setNodeWeights: each training descriptor through transform
    words = transform(vocab, d)
    pairs = np.unique(words * n_img + img_rank)
    n_i = np.bincount(pairs // n_img, minlength=vocab.n_words)
    weight = np.zeros(len(parent))
    seen = n_i > 0  # a word no image reaches keeps 0: ORB-SLAM3 then ignores it
    weight[vocab.word_nodes[seen]] = np.log(n_img / n_i[seen])
    return Vocabulary(parent, is_leaf, descriptor, weight, int(k), int(levels))


def _children(parent: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start, stop, children): node p's children, in node order, are
    ``children[start[p]:stop[p]]``."""
    m = len(parent)
    children = np.argsort(parent[1:], kind="stable").astype(np.int64) + 1
    n = np.bincount(parent[1:], minlength=m)
    stop = np.cumsum(n)
    return stop - n, stop, children


def transform(vocab: Vocabulary, descriptors: np.ndarray) -> np.ndarray:
    """(N,) int64 word id of each descriptor, as DBoW2's (and ORB-SLAM3's)
    ``transform``: down the tree to the nearest child, ties to the first."""
    d = _check_descriptors(descriptors)
    start, stop, children = _children(np.asarray(vocab.parent, np.int64))
    word_of_node = np.cumsum(vocab.is_leaf) - 1
    node_desc = _packed(np.asarray(vocab.descriptor, np.uint8))
    return _descend(_packed(d), node_desc, start, stop, children, word_of_node.astype(np.int64))


def bow_vector(vocab: Vocabulary, descriptors: np.ndarray) -> dict[int, float]:
    """An image's bag of words as DBoW2 makes it for TF-IDF and L1 scoring:
    each word's weight summed over the descriptors in it (words of weight 0 are
    left out, as ORB-SLAM3 leaves them), normalised to sum 1."""
    words = transform(vocab, descriptors)
    w = np.asarray(vocab.weight)[vocab.word_nodes[words]]
    keep = w > 0
    ids, inverse = np.unique(words[keep], return_inverse=True)
    values = np.bincount(inverse, weights=w[keep], minlength=len(ids))
    total = values.sum()
    return {int(i): float(v / total) for i, v in zip(ids, values)} if total > 0 else {}


def l1_score(a: dict[int, float], b: dict[int, float]) -> float:
    """DBoW2's L1 score of two normalised bags of words: 1 - |a - b|_1 / 2, in
    [0, 1], 1 for the same bag (ORB-SLAM3's place-recognition score)."""
    words = set(a) | set(b)
    return 1.0 - 0.5 * sum(abs(a.get(w, 0.0) - b.get(w, 0.0)) for w in words)


def hamming_assign_numpy(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """The nearest centre of each descriptor in plain numpy (unpacked bits): the
    benchmark's baseline for the compiled assignment step."""
    a = np.unpackbits(_check_descriptors(descriptors), axis=1).astype(np.float32)
    c = np.unpackbits(_check_descriptors(centres, "centres"), axis=1).astype(np.float32)
    # sum over bits of |a - c| = a.1 + c.1 - 2 a.c, the product by BLAS (exact in float32)
    dist = a.sum(1)[:, None] + c.sum(1)[None, :] - 2 * (a @ c.T)
    return np.argmin(dist, axis=1)


@njit(cache=True)
def _assign(packed, centres):
    out = np.empty(packed.shape[0], np.int64)
    for i in range(packed.shape[0]):
        best, best_d = 0, 257
        for c in range(centres.shape[0]):
            d = _hamming(packed, i, centres, c)
            if d < best_d:
                best, best_d = c, d
        out[i] = best
    return out


def hamming_assign(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """The nearest centre of each descriptor (ties to the first): the compiled
    assignment step of the training."""
    return _assign(_packed(_check_descriptors(descriptors)), _packed(_check_descriptors(centres, "centres")))
