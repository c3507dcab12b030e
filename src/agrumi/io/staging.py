"""A stage's outputs all-or-nothing.

A stage writes its files into a staging folder inside ``output/``
(``.staging.<stage>.<owner>``) and moves them into place only when it
succeeds:

1. the files are written in the staging folder (a kill here leaves the last
   complete set untouched; the folder is a leftover the next run deletes);
2. ``COMMIT``, the list of names, is written there atomically: from this
   moment the new set is the truth;
3. each name is renamed onto ``output/`` (a folder such as ``clips/`` replaces
   the old one whole);
4. the staging folder is removed.

A kill inside step 3 (a few renames, microseconds) leaves ``COMMIT``; the next
agrumi command on the session (``recover_outputs``, run by ``load_session``
and by every stage before it reads or writes) finishes the renames before
anything reads the folder. So a reader through agrumi sees the previous
complete set or the new one, never a mix.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from typing import Iterator

from ..errors import OutputError
from .files import check_can_write, is_leftover, make_dirs, owner_tag, read_json, remove_leftovers, write_json

STAGING_PREFIX = ".staging."
COMMIT = "COMMIT"
#: test hook: ``AGRUMI_KILL_AT=staged`` or ``commit:K`` SIGKILLs the process
#: there (after the files are staged; after K renames); ``work:F`` when a
#: progress report first reaches the fraction F of its total (``killing_progress``),
#: in the middle of a stage's work whatever the machine's speed. For the kill tests
KILL_ENV = "AGRUMI_KILL_AT"


def _fault_point(name: str) -> None:
    if os.environ.get(KILL_ENV) == name:
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def killing_progress(progress):
    """``progress`` itself, or with ``AGRUMI_KILL_AT=work:F`` a wrapper that
    SIGKILLs the process at the first report at or past F of its total."""
    point = os.environ.get(KILL_ENV, "")
    if not point.startswith("work:"):
        return progress
    fraction = float(point.split(":", 1)[1])

    def report(label: str, done: int, total: int) -> None:
        progress(label, done, total)
        if total > 0 and done > 0 and done >= fraction * total:
            import signal

            # the stage's worker processes die with it, as with a kill of the job
            # (only when it leads its own process group, as the tests start it)
            if os.getpgrp() == os.getpid():
                os.killpg(os.getpid(), signal.SIGKILL)
            os.kill(os.getpid(), signal.SIGKILL)

    return report


def recover_outputs(output: Path) -> list[str]:
    """Finish or discard what killed runs left in ``output/``: a staging folder
    with ``COMMIT`` is moved into place, one without is deleted, and stale
    temporary files are removed. Returns what was done, one line each."""
    done: list[str] = []
    if not output.is_dir():
        return done
    try:
        entries = sorted(output.iterdir())
    except OSError:
        return done
    for p in entries:
        if not (p.name.startswith(STAGING_PREFIX) and p.is_dir() and is_leftover(p.name, path=p)):
            continue
        names = None
        if (p / COMMIT).is_file():
            try:
                names = read_json(p / COMMIT)["names"]
            except Exception:  # COMMIT is written atomically: an unreadable one is not ours
                names = None
        if isinstance(names, list):
            _move_into_place(p, output, [n for n in names if isinstance(n, str)])
            _remove(output, [n for n in read_json(p / COMMIT).get("remove", []) if isinstance(n, str)])
            done.append(f"{output}: finished moving the outputs of a killed '{_stage_of(p)}' run into place")
        else:
            done.append(f"{output}: removed the partial outputs of a killed '{_stage_of(p)}' run")
        shutil.rmtree(p, ignore_errors=True)
    for sub in [output] + [d for d in entries if d.is_dir() and not d.name.startswith(".")]:
        done += [f"{q}: removed a killed run's temporary file" for q in remove_leftovers(sub)]
    return done


def _stage_of(p: Path) -> str:
    return p.name[len(STAGING_PREFIX):].split(".agrumi-")[0]


def _remove(output: Path, names: list[str]) -> None:
    for name in names:
        q = output / name
        if "/" in name or name.startswith("."):
            continue  # only the stage's own top-level names
        if q.is_dir() and not q.is_symlink():
            shutil.rmtree(q, ignore_errors=True)
        else:
            q.unlink(missing_ok=True)


def _move_into_place(staging: Path, output: Path, names: list[str]) -> None:
    for k, name in enumerate(names):
        src, dst = staging / name, output / name
        if not src.exists() and not src.is_symlink():
            continue  # moved before a kill
        if src.is_dir() and not src.is_symlink():
            if dst.exists() or dst.is_symlink():
                old = staging / f".old.{name}"
                shutil.rmtree(old, ignore_errors=True)
                os.replace(dst, old)  # the old folder goes with the staging folder
            os.replace(src, dst)
        else:
            if dst.is_dir() and not dst.is_symlink():
                shutil.rmtree(dst)
            os.replace(src, dst)
        _fault_point(f"commit:{k + 1}")


@contextlib.contextmanager
def staged_outputs(output: Path, stage: str, owned: tuple[str, ...] = ()) -> Iterator[Path]:
    """Yield a staging folder inside ``output``; write the stage's files there.
    On success they replace the previous ones together, and any name in
    ``owned`` that this run did not write (``clips/`` of an earlier
    ``--clips`` run) is removed with them, so no file of an older run is left
    beside the new set. On an error (or a kill) the previous set stays.
    ``output`` is checked writable first: enter this before the long work."""
    output = Path(output)
    check_can_write(output, "output", folder=True)
    make_dirs(output)
    recover_outputs(output)
    staging = output / f"{STAGING_PREFIX}{stage}.{owner_tag()}"
    shutil.rmtree(staging, ignore_errors=True)
    make_dirs(staging)
    try:
        yield staging
        _fault_point("staged")
        names = sorted(p.name for p in staging.iterdir() if p.name != COMMIT and not p.name.startswith("."))
        stale = sorted(set(owned) - set(names))
        write_json(staging / COMMIT, {"stage": stage, "names": names, "remove": stale})
        try:
            _move_into_place(staging, output, names)
            _remove(output, stale)
        except OSError as e:
            raise OutputError(f"{output}: could not move the '{stage}' outputs into place ({e.strerror or e}); "
                              "the next agrumi command on this session finishes it") from None
    except BaseException:
        if not (staging / COMMIT).is_file():
            shutil.rmtree(staging, ignore_errors=True)
        raise
    shutil.rmtree(staging, ignore_errors=True)


def final_paths(staging: Path, output: Path, paths: list[Path]) -> list[Path]:
    """The paths the staged files have once in place."""
    return [output / Path(p).relative_to(staging) for p in paths]
