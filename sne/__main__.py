"""`python -m sne`: the `sne` command. A Ctrl-C while the modules load gives one line, no traceback."""
import sys

try:
    from .cli import main
except KeyboardInterrupt:
    sys.stderr.write("sne: interrupted\n")
    sys.exit(130)

sys.exit(main())
