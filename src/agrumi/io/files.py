"""File primitives: atomic writes, text, JSON, YAML, CSV tables, and the
field checks every reader shares.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import shutil
import socket
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import yaml

from ..errors import FormatError, OutputError


# -- atomic writing -----------------------------------------------------------------
#: the owner tag of temporary and staging names: host and process, so that the
#: next run can tell a killed run's leftovers from a live run's files
OWNER_RE = re.compile(r"\.agrumi-(?P<host>.+)-(?P<pid>\d+)(\.|$)")


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname().split(".")[0]) or "host"


def owner_tag() -> str:
    return f"agrumi-{_host()}-{os.getpid()}"


def is_leftover(name: str, path: Path | None = None) -> bool:
    """Whether a temporary or staging name belongs to a run that is gone: a dead
    process on this host, or (a shared disk) another host's older than a day."""
    m = OWNER_RE.search(name)
    if m is None:
        return False
    if m["host"] != _host():
        try:
            return path is not None and time.time() - path.lstat().st_mtime > 86400
        except OSError:
            return False
    pid = int(m["pid"])
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def check_can_write(target: str | Path, what: str = "output", folder: bool = False) -> None:
    """An OutputError now, before any long work, if ``target`` (a file, or with
    ``folder`` a folder) cannot be written: a file in the way of a folder, a
    folder in the way of a file, no permission, a read-only disk."""
    target = Path(target)
    if target.exists():
        if folder and not target.is_dir():
            raise OutputError(f"{target}: the {what} folder is a file; expected a folder (remove it or choose another)")
        if not folder and target.is_dir():
            raise OutputError(f"{target}: the {what} is a folder; expected a file path")
    probe = target if folder and target.is_dir() else target.parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{target}: cannot write the {what}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        why = "read-only file system" if _read_only(probe) else "permission denied"
        raise OutputError(f"{target}: cannot write the {what} in {probe} ({why})")


def _read_only(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def make_dirs(path: Path, what: str = "output") -> None:
    """``mkdir -p`` whose failure is one line naming the folder."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        blocker = next((a for a in [path, *path.parents] if a.exists() and not a.is_dir()), None)
        why = f"{blocker} is a file, not a folder" if blocker is not None else (e.strerror or str(e))
        raise OutputError(f"{path}: cannot create the {what} folder ({why})") from None


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` when the
    block succeeds, delete it when it fails. An OSError on the way is an
    OutputError naming ``target``. The temporary name carries the owner tag,
    so a killed run's leftover is recognised and removed by the next run."""
    target = Path(target)
    make_dirs(target.parent)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.{owner_tag()}.", suffix=".tmp", dir=target.parent)
    except OSError as e:
        raise OutputError(f"{target}: cannot write ({e.strerror or e})") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        try:
            yield tmp_path
            # mkstemp makes the file private (0600); an output gets the mode any new
            # file would (0666 less the umask), so that a lab's shared disk can read it
            os.chmod(tmp_path, 0o666 & ~_umask())
            os.replace(tmp_path, target)
        except OSError as e:
            raise OutputError(f"{target}: writing failed ({e.strerror or e})") from None
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def remove_leftovers(folder: Path) -> list[Path]:
    """Delete the temporary files and staging folders that killed runs left in
    ``folder`` (hidden names with a dead owner); returns what was removed."""
    gone = []
    try:
        entries = list(folder.iterdir()) if folder.is_dir() else []
    except OSError:
        return gone
    for p in entries:
        if p.name.startswith(".") and is_leftover(p.name, path=p) and (p.name.endswith(".tmp") or ".old." in p.name):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            gone.append(p)
    return gone


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sha256_file(path: Path, cache: dict | None = None) -> str:
    """A file's sha256; ``cache`` {path: [size, mtime_ns, sha]} skips rereading
    an unchanged multi-GB video."""
    st = path.stat()
    key = str(path)
    if cache is not None and key in cache and cache[key][:2] == [st.st_size, st.st_mtime_ns]:
        return cache[key][2]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    if cache is not None:
        cache[key] = [st.st_size, st.st_mtime_ns, h.hexdigest()]
    return h.hexdigest()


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
    except UnicodeDecodeError as e:
        data = path.read_bytes()
        try:  # the place in the whole file (the error's may be in a chunk of it)
            data.decode(e.encoding)
        except UnicodeDecodeError as whole:
            e = whole
        line = data[:e.start].count(b"\n") + 1
        raise FormatError(f"{path}: line {line}: not a text file (byte 0x{data[e.start]:02x} at offset {e.start} "
                          f"is not {e.encoding})") from None
    except OSError as e:  # a directory, no permission
        raise FormatError(f"{path}: not a text file ({e.__class__.__name__})") from None


def read_if_present(path: str | Path, reader) -> tuple[Any, str | None]:
    """``reader(path)`` for an output that may not exist yet: (contents, None),
    (None, None) when the file is absent, or (None, the error's first line)
    when it cannot be read. For what shows whatever a session has (the
    reports, ``agrumi view``): an unreadable file is said, never a traceback."""
    from ..errors import AgrumiError

    path = Path(path)
    if not path.is_file():
        return None, None
    try:
        return reader(path), None
    except (AgrumiError, OSError, ValueError, TypeError) as e:
        return None, (str(e).splitlines()[0] if str(e) else type(e).__name__)


def read_json(path: str | Path) -> Any:
    path = Path(path)
    text = _read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: line {e.lineno}: not valid JSON ({e.msg})") from None
    except (ValueError, RecursionError) as e:  # an integer past Python's 4300 digits; nesting past the stack
        raise FormatError(f"{path}: not valid JSON ({_one_line(e)})") from None


def read_yaml(path: str | Path) -> Any:
    path = Path(path)
    text = _read_text(path)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        raise FormatError(f"{path}: {where}not valid YAML ({_one_line(getattr(e, 'problem', None) or e)})") from None
    except (ValueError, TypeError, OverflowError, RecursionError) as e:  # e.g. a timestamp 2026-13-01, a 5000-digit int
        raise FormatError(f"{path}: not valid YAML ({_one_line(e)})") from None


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


def _one_line(text: Any) -> str:
    """``text`` with each run of white space (line breaks too) as one space."""
    return " ".join(str(text).split())


def _printable(name: Any) -> str:
    """A key for a message: as it is when printable, else its repr (no line break gets in)."""
    return name if isinstance(name, str) and name.isprintable() else repr(name)


def _show(value: Any) -> str:
    """A value for a message: NaN and inf by name, anything else as its repr, cut to 40 characters."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if value != value else ("inf" if value > 0 else "-inf")
    r = repr(value)
    return r if len(r) <= 40 else f"{r[:30]}... ({len(r)} characters)"


def _number(path: Path, where: str, value: Any, *, positive: bool = False, integer: bool = False) -> Any:
    """``value`` as a finite float (an int with ``integer``), or an error naming ``where``:
    NaN, inf and integers too large for a float are not numbers a reader can use."""
    f = math.nan
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            f = float(value)
        except OverflowError:
            f = math.inf
    if not math.isfinite(f) or (positive and f <= 0) or (integer and not f.is_integer()):
        expected = ("a positive " if positive else "an " if integer else "a ") + ("integer" if integer else "finite number")
        raise FormatError(f"{path}: {where} is {_show(value)}, expected {expected}")
    return int(f) if integer else f


def _number_field(path: Path, data: dict, key: str, **kind: bool) -> Any:
    """The field ``key`` of ``data`` as ``_number`` checks it."""
    return _number(path, f"field '{key}'", _field(path, data, key, None), **kind)


def _csv_rows(path: Path, header: list[str], expected: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every data row of a CSV that must start with
    ``header`` exactly and have as many fields on every line."""
    import csv
    import io

    reader = csv.reader(io.StringIO(_read_text(path), newline=""))
    try:
        rows = list(reader)
    except csv.Error as e:  # a field past the csv module's size limit
        raise FormatError(f"{path}: line {reader.line_num}: not CSV ({_one_line(e)})") from None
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
    text = _read_text(path)
    header = text.split("\n", 1)[0].strip().split(",")
    missing = [c for c in required if c not in header]
    if missing:
        raise FormatError(f"{path}: line 1: missing column(s) {missing}, header is {_show(header)}")
    import io

    try:
        a = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, ndmin=2)
    except ValueError as e:
        raise FormatError(f"{path}: not a numeric CSV ({_one_line(e)})") from None
    if a.size and a.shape[1] != len(header):
        raise FormatError(f"{path}: {a.shape[1]} columns of numbers, expected {len(header)} as the header has")
    a = a.reshape(-1, len(header))
    return {name: a[:, i] for i, name in enumerate(header)}


def _numeric_table(path: Path, header: list[str], rows: list[tuple[int, list[str]]], finite: bool = False) -> np.ndarray:
    """The rows as numbers; with ``finite``, NaN and inf are errors too."""
    out = np.empty((len(rows), len(header)))
    for k, (line, r) in enumerate(rows):
        try:
            out[k] = [float(v) for v in r]
        except ValueError:
            bad = next(name for name, v in zip(header, r) if not _is_float(v))
            raise FormatError(f"{path}: line {line}: field '{bad}' is not a number") from None
    if finite and not np.isfinite(out).all():
        k, j = np.argwhere(~np.isfinite(out))[0]
        raise FormatError(f"{path}: line {rows[k][0]}: field '{header[j]}' is {_show(out[k, j])}, expected a finite number")
    return out


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False
