"""DBoW2's text vocabulary as ORB-SLAM3 loads it, and where a trained one is cached.

The format, as ``TemplatedVocabulary::loadFromTextFile`` (ORB-SLAM3's
Thirdparty/DBoW2) reads it, whitespace-separated tokens:

- line 1: ``k L scoring weighting``; the loader refuses k > 20, L outside
  1..10, scoring > 5, weighting > 3. agrumi writes scoring 0 (L1_NORM) and
  weighting 0 (TF_IDF), ORBvoc.txt's;
- then one line per node but the root, whose id is its line number minus 1:
  ``parent is_leaf d0 ... d31 weight``, the 32 descriptor bytes as decimal
  integers (``FORB::fromString``), the weight a double. A node's line must come
  after its parent's (the loader appends the child to the parent as it reads);
  the words are the ``is_leaf`` lines, numbered in file order.

The loader reads lines until end of file, so a line break after the last node
would be read as one more node (an unset parent, no descriptor): the file
ends without one, and the reader refuses an empty line.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import FormatError
from .files import _json_default, _read_text, _show, write_text

if TYPE_CHECKING:
    from ..vocabulary import Vocabulary

#: scoring L1_NORM and weighting TF_IDF (DBoW2's enums ScoringType, WeightingType)
DBOW2_SCORING_L1 = 0
DBOW2_WEIGHTING_TF_IDF = 0
#: tokens of a node line: parent, is_leaf, 32 bytes, weight
_NODE_TOKENS = 35
_NODE_LAYOUT = "'parent is_leaf d0 ... d31 weight'"

#: part of every cache key: bump it when ``train_vocabulary`` gives another tree
#: for the same input, so that no older cached vocabulary is taken for the new one
VOCABULARY_CACHE_VERSION = 1


# -- writing ----------------------------------------------------------------------------
def _check_tree(vocab: "Vocabulary") -> None:
    """ValueError for a tree ORB-SLAM3 would mis-load or crash on."""
    m = len(vocab.parent)
    parent = np.asarray(vocab.parent)
    if m < 2 or np.asarray(vocab.is_leaf).shape != (m,) or np.asarray(vocab.descriptor).shape != (m, 32) \
            or np.asarray(vocab.weight).shape != (m,):
        raise ValueError("a vocabulary needs a root and at least one word, and arrays of one length "
                         "(parent, is_leaf, weight) and descriptor (M, 32)")
    if not 0 <= vocab.k <= 20 or not 1 <= vocab.levels <= 10:
        raise ValueError(f"k = {vocab.k}, L = {vocab.levels}: ORB-SLAM3's loader takes k 0..20 and L 1..10")
    ids = np.arange(1, m)
    if np.any(parent[1:] < 0) or np.any(parent[1:] >= ids):
        i = int(ids[(parent[1:] < 0) | (parent[1:] >= ids)][0])
        raise ValueError(f"node {i}'s parent is {parent[i]}: every node must come after its parent")
    has_children = np.bincount(parent[1:], minlength=m) > 0
    leaf = np.asarray(vocab.is_leaf, bool)
    bad = np.flatnonzero(leaf == has_children)
    bad = bad[bad > 0]
    if bad.size or not has_children[0]:
        i = int(bad[0]) if bad.size else 0
        raise ValueError(f"node {i}: is_leaf is {bool(leaf[i])} but it has {'' if has_children[i] else 'no '}children")
    if not np.isfinite(vocab.weight).all():
        raise ValueError("the weights must be finite")


def write_dbow2_text(path: str | Path, vocab: "Vocabulary") -> None:
    """``vocab`` as DBoW2's text file, which ORB-SLAM3 (``System``, and
    pyorbslam3's ``Slam``) loads as its vocabulary. Atomic; no final line break."""
    _check_tree(vocab)
    ints = np.column_stack([np.asarray(vocab.parent[1:], np.int64), np.asarray(vocab.is_leaf[1:], np.int64),
                            np.asarray(vocab.descriptor[1:], np.int64)])
    # repr: the shortest text that reads back as the same double
    weights = ["0" if w == 0 else repr(w) for w in np.asarray(vocab.weight[1:], float).tolist()]
    lines = [f"{vocab.k} {vocab.levels} {DBOW2_SCORING_L1} {DBOW2_WEIGHTING_TF_IDF}"]
    lines += [" ".join(map(str, row)) + " " + w for row, w in zip(ints.tolist(), weights)]
    write_text(path, "\n".join(lines))


# -- reading ----------------------------------------------------------------------------
def _header(path: Path, line: str) -> tuple[int, int]:
    parts = line.split()
    if len(parts) != 4 or not all(re.fullmatch(r"[+-]?\d+", p) for p in parts):
        raise FormatError(f"{path}: line 1: expected 4 integers 'k L scoring weighting' (DBoW2's text vocabulary), "
                          f"got {_show(line[:80])}")
    k, levels, scoring, weighting = (int(p) for p in parts)
    if not (0 <= k <= 20 and 1 <= levels <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise FormatError(f"{path}: line 1: k {k}, L {levels}, scoring {scoring}, weighting {weighting}: "
                          "ORB-SLAM3 takes k 0..20, L 1..10, scoring 0..5, weighting 0..3")
    if scoring != DBOW2_SCORING_L1 or weighting != DBOW2_WEIGHTING_TF_IDF:
        raise FormatError(f"{path}: line 1: scoring {scoring}, weighting {weighting}; expected 0 0 "
                          "(L1_NORM, TF_IDF: ORBvoc.txt's and the only ones agrumi reads)")
    return k, levels


def read_dbow2_header(path: str | Path) -> tuple[int, int]:
    """(k, L) from a vocabulary's first line, without reading its nodes (ORBvoc.txt
    is 139 MB): enough to refuse a wrong file before ORB-SLAM3 exit()s on it."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            first = f.readline(200).decode("utf-8", errors="replace").rstrip("\r\n")
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    except OSError as e:
        raise FormatError(f"{path}: not a readable file ({e.__class__.__name__})") from None
    k, levels = _header(path, first)
    if levels < 5:
        raise FormatError(f"{path}: line 1: L is {levels}; ORB-SLAM3 groups features at level L-4, expected L >= 5")
    return k, levels


def _bad_node_line(path: Path, lines: list[str]) -> FormatError:
    """The first node line that is not 35 numbers, as an error (the slow scan,
    only once the fast parse has failed)."""
    for n, line in enumerate(lines, start=2):
        parts = line.split()
        if len(parts) != _NODE_TOKENS:
            return FormatError(f"{path}: line {n}: expected {_NODE_TOKENS} values {_NODE_LAYOUT}, got {len(parts)}")
        for j, p in enumerate(parts):
            try:
                float(p)
            except ValueError:
                what = "parent" if j == 0 else "is_leaf" if j == 1 else "weight" if j == 34 else f"descriptor byte {j - 2}"
                return FormatError(f"{path}: line {n}: {what} is {_show(p)}, expected a number")
    return FormatError(f"{path}: not a DBoW2 text vocabulary (the node lines cannot be read as numbers)")


def read_dbow2_text(path: str | Path) -> "Vocabulary":
    """A DBoW2 text vocabulary (``write_dbow2_text``'s, or ORB-SLAM3's ORBvoc.txt)."""
    from ..vocabulary import Vocabulary

    path = Path(path)
    text = _read_text(path)
    lines = text.split("\n")
    k, levels = _header(path, lines[0])
    body = lines[1:]
    if not body:
        raise FormatError(f"{path}: no nodes after the header line")
    empty = next((n for n, line in enumerate(body, start=2) if not line.strip()), None)
    if empty is not None:
        where = "the file ends with a line break" if empty == len(lines) else "an empty line"
        raise FormatError(f"{path}: line {empty}: {where}; ORB-SLAM3 would read it as a node "
                          f"(expected {_NODE_TOKENS} values {_NODE_LAYOUT})")
    try:
        a = np.loadtxt(io.StringIO("\n".join(body)), dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        raise _bad_node_line(path, body) from None
    if a.shape[1] != _NODE_TOKENS:
        raise _bad_node_line(path, body)

    m = len(a) + 1
    ids = np.arange(1, m)
    ints = a[:, :34]
    checks = [
        ("parent", ~np.isfinite(ints[:, 0]) | (ints[:, 0] != np.round(ints[:, 0])) | (ints[:, 0] < 0) | (ints[:, 0] >= ids),
         "expected the id of an earlier node (a node's id is its line number - 1; the root's is 0)"),
        ("is_leaf", (ints[:, 1] != 0) & (ints[:, 1] != 1), "expected 0 or 1"),
    ]
    byte_bad = ~np.isfinite(ints[:, 2:]) | (ints[:, 2:] != np.round(ints[:, 2:])) | (ints[:, 2:] < 0) | (ints[:, 2:] > 255)
    checks.append(("descriptor byte", byte_bad.any(axis=1), "expected an integer from 0 to 255"))
    checks.append(("weight", ~np.isfinite(a[:, 34]), "expected a finite number"))
    first = {name: (np.flatnonzero(bad), expected) for name, bad, expected in checks}
    found = [(int(rows[0]), name, expected) for name, (rows, expected) in first.items() if rows.size]
    if found:
        row, name, expected = min(found)
        col = {"parent": 0, "is_leaf": 1, "weight": 34}.get(name)
        if col is None:
            j = int(np.flatnonzero(byte_bad[row])[0])
            name, col = f"descriptor byte {j}", j + 2
        v = float(a[row, col])
        shown = str(int(v)) if np.isfinite(v) and v == int(v) and abs(v) < 1e15 else _show(v)
        raise FormatError(f"{path}: line {row + 2}: {name} is {shown}, {expected}")

    parent = np.concatenate([[-1], ints[:, 0].astype(np.int32)]).astype(np.int32)
    is_leaf = np.concatenate([[False], ints[:, 1] == 1])
    has_children = np.bincount(parent[1:], minlength=m) > 0
    wrong = np.flatnonzero(is_leaf[1:] == has_children[1:])
    if wrong.size:
        i = int(wrong[0]) + 1
        if is_leaf[i]:
            child = int(np.flatnonzero(parent == i)[0])
            raise FormatError(f"{path}: line {child + 1}: the parent {i} (line {i + 1}) is a leaf; expected a node "
                              "with is_leaf 0")
        raise FormatError(f"{path}: line {i + 1}: node {i} has is_leaf 0 but no children (ORB-SLAM3 would descend "
                          "into it and find nothing); expected is_leaf 1")
    descriptor = np.zeros((m, 32), np.uint8)
    descriptor[1:] = ints[:, 2:].astype(np.uint8)
    weight = np.concatenate([[0.0], a[:, 34]])
    return Vocabulary(parent, is_leaf, descriptor, weight, k, levels)


# -- the cache --------------------------------------------------------------------------
def cache_key(video_hashes: list[str], params: dict[str, Any]) -> str:
    """sha256 (hex) of the canonical JSON of the training videos' hashes (in
    their order: it changes the tree), the training parameters and
    ``VOCABULARY_CACHE_VERSION``."""
    if isinstance(video_hashes, str) or not all(isinstance(h, str) for h in video_hashes):
        raise ValueError("video_hashes must be a list of strings (the sha256 of each training video)")
    payload = {"kind": "agrumi ORB vocabulary", "version": VOCABULARY_CACHE_VERSION,
               "videos": list(video_hashes), "params": params}
    try:
        canonical = json.dumps(payload, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False,
                               default=_json_default)
    except (TypeError, ValueError) as e:
        raise ValueError(f"the vocabulary parameters must be plain JSON values ({e})") from None
    return hashlib.sha256(canonical.encode()).hexdigest()


def vocabulary_cache_dir() -> Path:
    """``$AGRUMI_CACHE/vocabulary``, else ``$XDG_CACHE_HOME/agrumi/vocabulary``,
    else ``~/.cache/agrumi/vocabulary``."""
    root = os.environ.get("AGRUMI_CACHE")
    if not root:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "agrumi")
    return Path(root) / "vocabulary"


def cached_vocabulary_path(key: str) -> Path:
    """Where the vocabulary of ``cache_key``'s ``key`` is (or goes): ``<key>.txt``
    in ``vocabulary_cache_dir()``. Write it with ``write_dbow2_text`` (atomic, so
    a file there is whole)."""
    if not isinstance(key, str) or not re.fullmatch(r"[0-9a-f]{64}", key):
        raise ValueError(f"a vocabulary cache key is 64 lowercase hex digits (cache_key's), got {key!r}")
    return vocabulary_cache_dir() / f"{key}.txt"
