"""Is this Python "externally managed" (PEP 668), so that `pip install` outside a venv is refused?

Stock Debian/Ubuntu `python3` is: its stdlib folder holds an EXTERNALLY-MANAGED marker. A
virtual environment never is, whatever its base interpreter (PEP 668 applies only when
sys.prefix == sys.base_prefix). `scripts/setup.sh` runs this with the interpreter it is
about to install into: exit status 0 means managed (set up a .venv), 1 means not.
Standard library only: it runs before anything is installed.
"""
from __future__ import annotations

import os
import sys
import sysconfig


def externally_managed(stdlib: str, prefix: str, base_prefix: str) -> bool:
    """PEP 668's rule: the marker file in the stdlib folder, outside a virtual environment."""
    return prefix == base_prefix and os.path.isfile(os.path.join(stdlib, "EXTERNALLY-MANAGED"))


if __name__ == "__main__":
    sys.exit(0 if externally_managed(sysconfig.get_path("stdlib"), sys.prefix, sys.base_prefix) else 1)
