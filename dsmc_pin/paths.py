"""Paths a user gives (files to read, folders to write), checked before they are used.

Two checks that the operating system would otherwise answer with a bare ``OSError``:

* :func:`check_path_length`: a file or folder name longer than the filesystem allows
  (``NAME_MAX``, 255 bytes on Linux filesystems) or a whole path longer than
  ``PATH_MAX`` (4096 bytes) fails every call with ``ENAMETOOLONG``; it is refused up
  front, the message naming the name (shortened) and the limit.
* :func:`check_input_file`: a file to read that is missing, or that exists but is not a
  regular file (a folder, ``/dev/null``, a FIFO), is refused with what it is and what
  was expected, instead of "file not found".

:func:`default_out` is the one default of every ``--out``: ``out/<name>``.

Each check raises the error class its caller passes (a :class:`~dsmc_pin.errors.DsmcError`
subclass: :class:`~dsmc_pin.errors.ScenarioError` for a scenario file, ...), so the
command line exits 2 with one line.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

from .errors import DsmcError

__all__ = ["check_input_file", "check_path_length", "default_out", "path_kind"]

#: The limits used where ``os.pathconf`` cannot tell (bytes, Linux's).
NAME_MAX = 255
PATH_MAX = 4096


def _pathconf(path: Path, name: str, default: int) -> int:
    """``os.pathconf(name)`` of the nearest existing folder on ``path``'s way (the
    filesystem the path would be created on), or ``default``."""
    for p in (path, *path.parents):
        try:
            return int(os.pathconf(p, name))
        except (OSError, ValueError):      # missing, too long itself, or no such limit
            continue
    return default


def _shown(name: str) -> str:
    return name if len(name) <= 40 else f"{name[:20]}...{name[-12:]}"


def check_path_length(path: str | os.PathLike, what: str, error: type[DsmcError] = DsmcError) -> Path:
    """``path`` as a :class:`~pathlib.Path`, or ``error`` if a name in it, or the whole
    path, is longer than the filesystem allows (bytes of the file-system encoding)."""
    raw = os.fspath(path)
    p = Path(raw)
    absolute = Path(os.path.abspath(raw)) if raw else Path.cwd()
    name_max = _pathconf(absolute.parent, "PC_NAME_MAX", NAME_MAX)
    for part in p.parts:
        size = len(os.fsencode(part))
        if size > name_max:
            raise error(f"{what} {_shown(str(raw))!r}: the name {_shown(part)!r} is {size} bytes long; a file or "
                        f"folder name may have at most {name_max} bytes on this filesystem")
    size = len(os.fsencode(str(absolute)))
    path_max = _pathconf(absolute.parent, "PC_PATH_MAX", PATH_MAX)
    if size >= path_max:
        raise error(f"{what} {_shown(str(raw))!r} is {size} bytes long as an absolute path; a path may have at most "
                    f"{path_max - 1} bytes on this system")
    return p


def path_kind(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, for people ("a folder", "a character device")."""
    for test, kind in ((stat.S_ISREG, "a file"), (stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a named pipe (FIFO)"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a regular file"


def check_input_file(path: str | os.PathLike, what: str, error: type[DsmcError], expected: str) -> Path:
    """``path`` if it is a regular file we may read, else ``error``.

    ``what`` names the input in the message ("result file", "--urdf"; "file" for a
    file of no particular kind, which the message then names by its path alone);
    ``expected`` says what should be there ("a TOML file", "a result.npz written by
    dsmc-pin simulate").  A missing file keeps the words "not found".
    """
    p = check_path_length(path, what, error)
    raw = os.fspath(path)
    try:
        st = os.stat(p)
    except (FileNotFoundError, NotADirectoryError):
        raise error(f"{what} not found: {raw!r}") from None
    except OSError as exc:
        raise error(f"cannot read {what} {raw!r}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        label = repr(raw) if what == "file" else f"{what} {raw!r}"
        raise error(f"{label} is {path_kind(st.st_mode)}, not a file; expected {expected}")
    return p


def default_out(name: str) -> Path:
    """``out/<name>``, the default ``--out`` of a run or campaign called ``name``; characters
    other than letters, digits, ``.``, ``_`` and ``-`` become ``-`` (a name is not a path)."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "-", str(name)).strip(".-") or "run"
    return Path("out") / safe
