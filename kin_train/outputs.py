"""Output files: checked before the work, replaced atomically (alone or together), cleaned up
after a killed write, and JSON that strict parsers accept.

Every tool checks where it will write before it starts (`prepare_output`): a folder it cannot
create or write into ends the tool in one line (`OutputError`, exit status 2) before any
episode runs, instead of a traceback after all of them. A write goes to a temporary file
`.NAME.PID.XXXXXXXX.tmp` beside its target and is renamed over it; a temporary left by a
process that no longer runs (killed during the write) is removed at the next start.
`replace_together` writes the files that belong together (an evaluation's .npz and .json)
as temporaries first and renames them only once all are written, so a failed write leaves
the old pair as it was.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np


class OutputError(OSError):
    """An output cannot be written (no permission, read-only or full disk, file-size limit):
    its message is one line naming the file; `errno` is the cause's."""

    def __init__(self, message: str, code: int | None = None):
        super().__init__(message)
        self.errno = code


def _reason(exc: OSError) -> str:
    if exc.errno == errno.ENOSPC:
        return "no space left on the device"
    if exc.errno == errno.EFBIG:
        return "file too large (a file-size limit, e.g. ulimit -f)"
    return exc.strerror or str(exc) or type(exc).__name__


def output_error(path: Path | str, exc: OSError, action: str = "cannot write") -> OutputError:
    """A one-line OutputError for `exc` raised while writing `path`."""
    if isinstance(exc, OutputError):
        return exc
    return OutputError(f"{action} {path}: {_reason(exc)}", exc.errno)


# --- temporaries ----------------------------------------------------------------------------
#: `.NAME.PID.XXXXXXXX.tmp` (this module's) and `.NAME.XXXXXXXX.tmp` (writers without the pid)
_TMP_PID = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[A-Za-z0-9_]{8}\.tmp$")
_TMP_OLD = re.compile(r"^\.(?P<name>.+)\.[A-Za-z0-9_]{8}\.tmp$")


def temporary_file(path: Path) -> tuple[int, str]:
    """`(fd, name)` of a new private temporary file beside `path`, named after it and this
    process (so that a later start can tell a killed writer's leftover from a live one's)."""
    return tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp",
                            dir=path.parent)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    except OSError:
        return False
    return True


def stale_temporaries(folder: Path | str, names: Iterable[str] | None = None) -> list[Path]:
    """Temporaries in `folder` left by writes that were killed: those of a process that no
    longer runs, and those without a pid in their name. With `names`, only the temporaries of
    those targets."""
    folder = Path(folder)
    wanted = None if names is None else set(names)
    out = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return out
    for p in entries:
        m = _TMP_PID.match(p.name)
        if m is not None:
            if _alive(int(m["pid"])):
                continue
        else:
            m = _TMP_OLD.match(p.name)
            if m is None:
                continue
        if (wanted is None or m["name"] in wanted) and p.is_file():
            out.append(p)
    return sorted(out)


def remove_stale_temporaries(folder: Path | str, names: Iterable[str] | None = None,
                             quiet: bool = False) -> list[Path]:
    """Remove `stale_temporaries(folder, names)`; says so on stderr unless `quiet`."""
    removed = []
    for p in stale_temporaries(folder, names):
        try:
            p.unlink()
        except FileNotFoundError:
            continue
        except OSError as exc:
            raise output_error(p, exc, "cannot remove the stale temporary") from exc
        removed.append(p)
    if removed and not quiet:
        print(f"note: removed {len(removed)} stale temporary file(s) left by an interrupted "
              f"write: {', '.join(str(p) for p in removed)}", file=sys.stderr)
    return removed


# --- checking a location --------------------------------------------------------------------
def prepare_output(folder: Path | str, what: str = "output", names: Iterable[str] | None = None,
                   quiet: bool = False) -> Path:
    """Make sure `folder` exists (creating it) and that this process can create files in it,
    then remove the stale temporaries of `names` (all with None). Raises OutputError in one
    line otherwise. Returns the folder."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        blocker = next((p for p in (folder, *folder.parents) if p.exists()), folder)
        raise OutputError(f"{what}: cannot create the folder {folder}: {blocker} is a file",
                          exc.errno) from exc
    except OSError as exc:
        raise output_error(folder, exc, f"{what}: cannot create the folder") from exc
    if not folder.is_dir():
        raise OutputError(f"{what}: {folder} is not a folder", errno.ENOTDIR)
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-check.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise output_error(folder, exc, f"{what}: cannot write into the folder") from exc
    os.close(fd)
    os.unlink(probe)
    remove_stale_temporaries(folder, names, quiet=quiet)
    return folder


def prepare_prefix(prefix: Path | str, suffixes: Iterable[str], what: str = "--out",
                   quiet: bool = False) -> Path:
    """`prepare_output` for the files PREFIX + suffix (e.g. '.npz', '.json'): their folder is
    checked and their stale temporaries removed. An existing output that is not a regular
    file (a folder) is refused too."""
    prefix = Path(prefix)
    names = [prefix.name + s for s in suffixes]
    prepare_output(prefix.parent, what, names, quiet=quiet)
    for name in names:
        target = prefix.parent / name
        if target.exists() and not target.is_file():
            raise OutputError(f"{what}: {target} exists and is not a file", errno.EISDIR)
    return prefix


# --- writing --------------------------------------------------------------------------------
def _write_temporary(path: Path, data: bytes) -> str:
    fd, tmp = temporary_file(path)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp makes the file private (0600); give it the mode a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return tmp


@contextlib.contextmanager
def _folders_locked(folders: list[Path]):
    """An exclusive flock on each folder (sorted), so that two processes replacing files of
    the same folders rename their sets one after the other, never interleaved."""
    fds = []
    try:
        for folder in sorted(set(folders)):
            try:
                fd = os.open(folder, os.O_RDONLY)
            except OSError:
                continue
            fds.append(fd)
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        for fd in fds:
            os.close(fd)  # releases the lock


def replace_together(files: dict[Path | str, bytes]) -> None:
    """Write every `path: data` of `files` to a temporary beside it, and only when all are
    written rename them over their targets (under a lock of their folders when there are
    several, so that two writers of the same pair never leave a mix of both). A failed write
    (full disk, a size limit, Ctrl-C) removes the temporaries and leaves every target as it
    was. Raises OutputError."""
    done: list[tuple[str, Path]] = []
    try:
        for path, data in files.items():
            path = Path(path)
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                done.append((_write_temporary(path, data), path))
            except OSError as exc:
                raise output_error(path, exc) from exc
        folders = [p.parent for _, p in done] if len(done) > 1 else []
        with _folders_locked(folders):
            for tmp, path in done:
                try:
                    os.replace(tmp, path)
                except OSError as exc:
                    raise output_error(path, exc) from exc
    except BaseException:
        for tmp, _ in done:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise


# --- strict JSON ----------------------------------------------------------------------------
def jsonable(x: Any) -> Any:
    """`x` with numpy scalars and arrays as Python values, tuples as lists and every
    non-finite float (NaN, inf) as None: what `json.dumps(..., allow_nan=False)` accepts."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def strict_json(obj: Any, **kw) -> str:
    """JSON text of `obj` without NaN/Infinity tokens (non-finite floats become null)."""
    return json.dumps(jsonable(obj), allow_nan=False, **kw)
