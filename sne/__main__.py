"""`python -m sne`: the `sne` command. A Ctrl-C while the modules load gives one line, no traceback."""
import sys

try:
    from . import _signals

    # Before the other imports: a Ctrl-C swallowed during them (an ignored callback) is still on record.
    _signals.install_cli_handler()
    from .cli import main
except KeyboardInterrupt:
    sys.stderr.write("sne: interrupted\n")
    exec("", {})  # as _signals.clear_unhandled_interrupt(), which may not be imported yet
    sys.exit(130)

sys.exit(main())
