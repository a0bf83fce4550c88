"""Command line entry point: `sne <command> ...`.

Each command lives in its own module, which provides `add_arguments(parser)` and
`main(args) -> int`. Only the module of the command being run is imported (none for
`sne --help`), so start-up stays fast and torch is loaded only by the commands
that run the model.

Exit codes: 0 success, 2 bad input or arguments (one `sne <command>: error: ...`
line), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM). Interrupts and SIGTERM
unwind normally, so an output being written is removed, never left half-written.
This module imports only the standard library at the top: the console script
imports it before `main` can catch a Ctrl-C.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import signal
import sys
import tempfile
from pathlib import Path

# command -> (module, one-line help)
COMMANDS = {
    "estimate": ("sne.estimate_cli", "estimate normals for a point cloud file"),
    "eval": ("sne.evaluate", "score a method or predicted normals with the PCPNet protocol"),
    "make-benchmark": ("sne.benchmark", "generate a PCPNet-layout benchmark from meshes and analytic shapes"),
    "train": ("sne.train", "train an SNEtransformer model"),
}

EXIT_INPUT = 2
EXIT_INTERRUPTED = 128 + signal.SIGINT   # 130
EXIT_TERMINATED = 128 + signal.SIGTERM   # 143


class CLIError(Exception):
    """A user-facing error: printed as `sne <command>: error: ...`, exit code 2."""


class Terminated(BaseException):
    """Raised by the SIGTERM handler. A BaseException, like KeyboardInterrupt, so that
    `except Exception` in library code cannot swallow it and `atomic_write` removes
    its temporary file on the way out."""


def _raise_terminated(signum, frame):
    raise Terminated()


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
    if path.is_dir():
        raise CLIError(f"{path}: {what} path is a directory")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise CLIError(f"{path}: {what} folder {parent} does not exist")
    if not parent.is_dir():
        raise CLIError(f"{path}: {what} folder {parent} is not a folder")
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
    from ._validate import available_cpus

    n = available_cpus()
    if value > n:
        print(f"sne {command}: warning: {option} {value} is more than the {n} available CPU(s); using {n}",
              file=sys.stderr)
        return n
    return value


# --------------------------------------------------------------------------- dispatch

def _command_in(argv: list[str]) -> str | None:
    """The command named in argv (the top-level options take no values)."""
    for arg in argv:
        if not arg.startswith("-"):
            return arg if arg in COMMANDS else None
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the command named in `argv` gets its arguments (and its module
    imported). `argv=None` builds every command's arguments."""
    import importlib

    from . import __version__

    wanted = _command_in(argv) if argv is not None else None
    parser = argparse.ArgumentParser(
        prog="sne",
        description="Surface normal estimation for noisy, unevenly sampled point clouds.",
        epilog="exit codes: 0 done, 2 bad input or arguments, 130 interrupted, 143 terminated (SIGTERM)",
    )
    parser.add_argument("--version", action="version", version=f"sne {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if argv is None or name == wanted:
            importlib.import_module(module_name).add_arguments(p)
        p.set_defaults(_module=module_name)
    return parser


def _run(argv: list[str]) -> int:
    import importlib

    args = build_parser(argv).parse_args(argv)
    try:
        module = importlib.import_module(args._module)
        return int(module.main(args) or 0)
    except (CLIError, ValueError, OSError, ImportError) as exc:
        print(f"sne {args.command}: error: {describe_error(exc)}", file=sys.stderr)
        return EXIT_INPUT


def main(argv: list[str] | None = None) -> int:
    """Run `sne` with `argv` (default sys.argv[1:]); returns the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    previous = None
    with contextlib.suppress(ValueError):  # not the main thread: leave SIGTERM alone
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return _run(argv)
    except KeyboardInterrupt:
        print("sne: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Terminated:
        print("sne: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
