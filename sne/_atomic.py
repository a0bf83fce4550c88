"""Atomic file writes, shared by every module that writes a file.

In: a target path and an open mode. Out: a file object for a temporary file in the
target's folder (`atomic_write`), or the temporary file's name for writers that take
a path (`atomic_path`, e.g. Open3D's mesh writer); on success it is renamed onto the
target, on any exception it is removed and the target is left untouched.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from ._signals import raise_if_interrupted


def output_folder(path: str | os.PathLike, what: str = "output") -> Path:
    """The folder an output file `path` goes in, after checking that `path` is not a folder
    and the folder exists (IsADirectoryError, FileNotFoundError, NotADirectoryError)."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: {what} path is a directory")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise FileNotFoundError(f"{path}: {what} folder {parent} does not exist")
    if not parent.is_dir():
        raise NotADirectoryError(f"{path}: {what} folder {parent} is not a folder")
    return parent


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[str]:
    """A temporary file name next to `path` (ending in `suffix`, for writers that pick the
    format from it); renamed onto `path` when the block succeeds, removed otherwise."""
    path = Path(path)
    parent = output_folder(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=parent)
    os.close(fd)
    try:
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        yield tmp
        raise_if_interrupted()  # a Ctrl-C that something swallowed still stops the commit
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator:
    """Open a temporary file next to `path`; rename it onto `path` on success (after an
    fsync). On any exception the temporary file is removed and `path` is untouched."""
    with atomic_path(path) as tmp, open(tmp, mode) as fh:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())
