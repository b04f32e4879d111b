"""The package's one way of writing a file: atomically, durably, never half a file.

Every output of dsmc-pin (result ``.npz``, ``metrics.json``, HTML replays, campaign
tables and summaries) goes through :func:`atomic_write`: the bytes go to a temporary
file with a *unique* name in the destination folder, are flushed and ``fsync``'ed, and
the file is renamed over the destination (``os.replace``, atomic on POSIX), then the
folder is ``fsync``'ed.  Two writers of the same path therefore never interleave: the
last rename wins and the file is always one writer's whole output.  On any error
(full disk, read-only filesystem) the temporary file is removed and an
:class:`OutputError` names the destination and the cause.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

from .errors import OutputError

__all__ = ["atomic_write", "atomic_write_text", "atomic_write_bytes", "fsync_dir", "check_output_dir", "with_umask"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def with_umask(mode: int) -> int:
    """``mode`` (0o666 for a file, 0o777 for a folder) as the process's umask leaves it:
    what ``open`` and ``mkdir`` would give.  ``mkstemp`` and ``mkdtemp`` give 0600 and
    0700 whatever the umask; what they made for a user is chmod'ed to this."""
    return mode & ~_umask()


def fsync_dir(path: Path) -> None:
    """fsync a directory so that a rename inside it is durable (best effort)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], object]) -> Path:
    """Call ``write(fh)`` on a binary temporary file, then rename it to ``path``.

    Returns the destination path.  Raises :class:`OutputError` (and leaves nothing
    behind) if the folder cannot be created or written.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from None
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, with_umask(0o666))      # mkstemp makes 0600; a written file follows the umask
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise OutputError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from None
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def check_output_dir(path: str | os.PathLike, what: str = "--out") -> Path:
    """A usable output folder, created if missing, or an :class:`OutputError` naming it.

    Refuses an empty path, a name longer than the filesystem allows, a path that is a
    file or lies under a file, and a folder that cannot be written (read-only
    filesystem, ``/proc``).
    """
    from .paths import check_path_length, path_kind

    raw = os.fspath(path)
    if not str(raw).strip():
        raise OutputError(f"{what} must name a folder, got an empty path")
    p = check_path_length(raw, what, OutputError)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {raw!r} is {path_kind(p.stat().st_mode)}, not a folder")
    for parent in p.parents:
        if parent.exists() and not parent.is_dir():
            raise OutputError(f"{what} {raw!r} lies under {str(parent)!r}, which is {path_kind(parent.stat().st_mode)}")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test.", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{what} {raw!r} cannot be written: {exc.strerror or exc}") from None
    return p
