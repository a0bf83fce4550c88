"""The command line, one module per subcommand: `estimate`, `eval`, `make_benchmark`, `train`.

Each module provides `add_arguments(parser)` and `main(args) -> int` and holds only
argument handling and reporting; the work is in the library (`sne.api`, `sne.evaluate`,
`sne.data.benchmark`, `sne.train`). `sne.cli` dispatches to them and imports only the
one that runs. `_common` holds `CLIError` and the checks made before any work.
"""
