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
import signal
import sys

# command -> (module, one-line help)
COMMANDS = {
    "estimate": ("sne.commands.estimate", "estimate normals for a point cloud file"),
    "eval": ("sne.commands.eval", "score a method or predicted normals with the PCPNet protocol"),
    "make-benchmark": ("sne.commands.make_benchmark", "generate a PCPNet-layout benchmark from meshes and analytic shapes"),
    "train": ("sne.commands.train", "train an SNEtransformer model"),
    "reconstruct": ("sne.commands.reconstruct", "estimate and orient normals, then mesh the cloud (screened Poisson)"),
}

EXIT_INPUT = 2
EXIT_INTERRUPTED = 128 + signal.SIGINT   # 130
EXIT_TERMINATED = 128 + signal.SIGTERM   # 143


class Terminated(BaseException):
    """Raised by the SIGTERM handler. A BaseException, like KeyboardInterrupt, so that
    `except Exception` in library code cannot swallow it and `atomic_write` removes
    its temporary file on the way out."""


def _raise_terminated(signum, frame):
    raise Terminated()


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

    from ._signals import held_interrupts
    from .commands._common import CLIError, describe_error

    # The command's imports (numpy's C init turns a KeyboardInterrupt into an ImportError)
    # run with Ctrl-C held back; it is delivered when they are done. build_parser imports
    # the command's module (for its arguments), so the import below only looks it up.
    with held_interrupts():
        args = build_parser(argv).parse_args(argv)
    try:
        module = importlib.import_module(args._module)
        return int(module.main(args) or 0)
    except (CLIError, ValueError, OSError, ImportError) as exc:
        print(f"sne {args.command}: error: {describe_error(exc)}", file=sys.stderr)
        return EXIT_INPUT


def main(argv: list[str] | None = None) -> int:
    """Run `sne` with `argv` (default sys.argv[1:]); returns the exit code."""
    from . import _signals

    argv = sys.argv[1:] if argv is None else list(argv)
    previous = None
    with contextlib.suppress(ValueError):  # not the main thread: leave SIGTERM alone
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
    previous_sigint = _signals.install_cli_handler()
    try:
        _signals.raise_if_interrupted()  # one swallowed while `python -m sne` imported this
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
        if previous_sigint is not None:
            signal.signal(signal.SIGINT, previous_sigint)
        # Else `python -m sne` could die of SIGINT at exit, not return 130 (see sne._signals).
        _signals.clear_unhandled_interrupt()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
