"""Command line entry point: `sne <command> ...`.

Each command lives in its own module, which provides `add_arguments(parser)` and
`main(args) -> int`. Modules are imported only when their command runs, so
`sne --help` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help)
COMMANDS = {
    "estimate": ("sne.estimate_cli", "estimate normals for a point cloud file"),
    "eval": ("sne.evaluate", "score a method or predicted normals with the PCPNet protocol"),
    "make-benchmark": ("sne.benchmark", "generate a PCPNet-layout benchmark from meshes and analytic shapes"),
    "train": ("sne.train", "train an SNEtransformer model"),
}


class CLIError(Exception):
    """A user-facing error: printed as `sne: error: ...`, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="sne",
        description="Surface normal estimation for noisy, unevenly sampled point clouds.",
    )
    parser.add_argument("--version", action="version", version=f"sne {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        importlib.import_module(module_name).add_arguments(p)
        p.set_defaults(_module=module_name)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    module = importlib.import_module(args._module)
    try:
        return int(module.main(args) or 0)
    except (CLIError, ValueError, FileNotFoundError, IsADirectoryError, PermissionError, OSError) as exc:
        print(f"sne {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sne: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
