"""File primitives: atomic writes, text, JSON, YAML, CSV tables, and the
field checks every reader shares.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import yaml

from ..errors import FormatError


# -- atomic writing -----------------------------------------------------------------
@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` when the
    block succeeds, delete it when it fails."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes the file private (0600); an output gets the mode any new
        # file would (0666 less the umask), so that a lab's shared disk can read it
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, target)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    except (IsADirectoryError, UnicodeDecodeError) as e:
        raise FormatError(f"{path}: not a text file ({e.__class__.__name__})") from None


def read_json(path: str | Path) -> Any:
    path = Path(path)
    text = _read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: line {e.lineno}: not valid JSON ({e.msg})") from None


def read_yaml(path: str | Path) -> Any:
    path = Path(path)
    text = _read_text(path)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        raise FormatError(f"{path}: {where}not valid YAML ({getattr(e, 'problem', e)})") from None


def write_yaml(path: str | Path, obj: Any, header: str = "") -> None:
    write_text(path, header + yaml.safe_dump(obj, sort_keys=False, default_flow_style=None, width=120))


def _field(path: Path, data: dict, key: str, kind: type | tuple = (int, float)) -> Any:
    if not isinstance(data, dict) or key not in data:
        raise FormatError(f"{path}: field '{key}' is missing")
    value = data[key]
    if kind is not None and (not isinstance(value, kind) or isinstance(value, bool)):
        raise FormatError(f"{path}: field '{key}' must be {_kind_name(kind)}, got {value!r}")
    return value


def _kind_name(kind: type | tuple) -> str:
    return "a number" if kind == (int, float) else getattr(kind, "__name__", str(kind))


def _csv_rows(path: Path, header: list[str], expected: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every data row of a CSV that must start with
    ``header`` exactly and have as many fields on every line."""
    import csv

    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    if not rows or rows[0] != header:
        raise FormatError(f"{path}: line 1: expected {expected}")
    for k, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise FormatError(f"{path}: line {k}: {len(r)} fields, expected {len(header)}")
    return list(enumerate(rows[1:], start=2))


def write_csv(path: str | Path, header: list[str], rows: np.ndarray, fmt: str = "%.9g") -> None:
    with atomic_path(path) as tmp:
        np.savetxt(tmp, rows, delimiter=",", header=",".join(header), comments="", fmt=fmt)


def read_csv(path: str | Path, required: list[str]) -> dict[str, np.ndarray]:
    """A numeric CSV with a header line, as a dict of columns."""
    path = Path(path)
    try:
        with open(path) as f:
            header = f.readline().strip().split(",")
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    missing = [c for c in required if c not in header]
    if missing:
        raise FormatError(f"{path}: line 1: missing column(s) {missing}, header is {header}")
    try:
        a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as e:
        raise FormatError(f"{path}: not a numeric CSV ({e})") from None
    return {name: a[:, i] for i, name in enumerate(header)}


def _numeric_table(path: Path, header: list[str], rows: list[tuple[int, list[str]]]) -> np.ndarray:
    out = np.empty((len(rows), len(header)))
    for k, (line, r) in enumerate(rows):
        try:
            out[k] = [float(v) for v in r]
        except ValueError:
            bad = next(name for name, v in zip(header, r) if not _is_float(v))
            raise FormatError(f"{path}: line {line}: field '{bad}' is not a number") from None
    return out


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False
