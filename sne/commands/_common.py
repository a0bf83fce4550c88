"""What every command shares: the user-facing error type and the checks made before any work.

A leaf module (standard library only, and `sne._validate` inside `cap_threads`), so the
commands and the dispatcher (`sne.cli`) import it without a cycle.
"""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

from .._atomic import output_folder

__all__ = ["CLIError", "user_path", "describe_error", "check_output_file", "check_free_space",
           "check_package", "cap_threads"]


class CLIError(Exception):
    """A user-facing error: printed as `sne <command>: error: ...`, exit code 2."""



# --------------------------------------------------------------------------- output checks

# atomic_write's temporary file: "<folder>/.<name>.<8 random chars>.tmp" (tempfile.mkstemp).
_TMP_NAME = re.compile(r"(?<![\w.-])\.([^/\\'\"\s]+?)\.[a-z0-9_]{8}\.tmp(?![\w.-])")


def user_path(text: str) -> str:
    """`text` with any atomic-write temporary file name replaced by the file it stands for."""
    return _TMP_NAME.sub(r"\1", str(text))


def describe_error(exc: BaseException) -> str:
    """One line for an error: `path: reason` for OS errors, naming the user's file, never a
    hidden temporary file."""
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        text = f"{exc.filename}: {exc.strerror[:1].lower()}{exc.strerror[1:]}"
    elif isinstance(exc, ModuleNotFoundError) and exc.name:
        top = exc.name.split(".")[0]
        text = f"needs the Python package {top!r}, which is not installed: pip install {top}"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(user_path(text).split())


def check_output_file(path: str | os.PathLike, *, expected_bytes: int | None = None, what: str = "output") -> Path:
    """Refuse early, before any work, an output file that could not be written.

    Checks that the folder exists and is a folder, that a file can be created in it
    (by creating and removing the same kind of temporary file `atomic_write` uses, so
    read-only folders and file systems are caught whoever runs it), and, when
    `expected_bytes` is given and the free space is known, that it fits. Raises
    CLIError naming `path`.
    """
    path = Path(path)
    try:
        parent = output_folder(path, what)
    except OSError as exc:
        raise CLIError(str(exc)) from None
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    except OSError as exc:
        reason = (exc.strerror or str(exc)).lower()
        raise CLIError(f"{path}: cannot write to the {what} folder {parent} ({reason})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    if expected_bytes is not None:
        check_free_space(path, expected_bytes, what=what)
    return path


def check_free_space(path: str | os.PathLike, expected_bytes: int, *, what: str = "output") -> None:
    """CLIError when the folder of `path` has less free space than `expected_bytes` (a rough
    estimate of the file's size); nothing when the free space cannot be known."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    try:
        free = shutil.disk_usage(parent).free
    except OSError:
        return
    if expected_bytes > free:
        raise CLIError(f"{path}: not enough free space in {parent} for the {what} "
                       f"(about {_mb(expected_bytes)} needed, {_mb(free)} free)")


def _mb(n: int) -> str:
    return f"{n / 1e6:,.1f} MB" if n >= 1e5 else f"{n:,} bytes"


def gib(n: int) -> str:
    """Bytes as GiB (MiB below one GiB), as --memory-limit counts them."""
    return f"{n / 1024**3:.1f} GiB" if n >= 1024**3 else f"{n / 1024**2:.0f} MiB"


def check_package(module: str | tuple[str, ...], purpose: str, install: str | None = None) -> None:
    """CLIError up front, before any work, when an optional package is not installed.

    `module` may be a tuple of alternatives (any one will do); `install` is what to
    pip install (default: the first module)."""
    import importlib.util

    names = (module,) if isinstance(module, str) else tuple(module)
    for name in names:
        try:
            if importlib.util.find_spec(name) is not None:
                return
        except (ImportError, ValueError):
            pass
    either = " or ".join(repr(n) for n in names)
    raise CLIError(f"{purpose} needs the Python package {either}: pip install {install or names[0]}")


def cap_threads(value: int | None, option: str, command: str) -> int | None:
    """`value` capped at the CPUs this process may use (affinity and cgroup quota), with a
    one-line warning when it was larger; more threads than CPUs only slows the run down."""
    if value is None or value < 1:
        return value
    from .._validate import available_cpus

    n = available_cpus()
    if value > n:
        print(f"sne {command}: warning: {option} {value} is more than the {n} available CPU(s); using {n}",
              file=sys.stderr)
        return n
    return value
