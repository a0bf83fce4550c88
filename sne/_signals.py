"""Ctrl-C (SIGINT) handling that holds up under any timing.

Three ways a Ctrl-C went wrong in `python -m sne`, each reproduced by sending SIGINT at
random moments of a run (tests/test_cli_signals.py):

- A KeyboardInterrupt raised inside torch's C++ extension initialisation is thrown as a
  C++ exception where none may pass, and the process aborts (std::terminate, a core
  dump); so would the CLI's SIGTERM exception. `held_interrupts()` around the first
  `import torch` (`import_torch`) holds both signals back until the import is done, then
  delivers them.
- CPython notes a KeyboardInterrupt that ends any string `exec` (dataclasses and
  namedtuple build their methods that way, so every import can) as "unhandled", even
  when a caller catches it; under `python -m` the interpreter then kills itself with
  SIGINT at exit instead of returning exit code 130. `clear_unhandled_interrupt()`
  resets that note (a later string `exec` does, by CPython's design).
- A KeyboardInterrupt raised inside a callback whose exceptions Python ignores (a weakref
  callback of the import machinery) is printed as "Exception ignored" and lost, and the
  run would go on to write its output. The CLI's handler (`install_cli_handler`) also
  records the interrupt, and `raise_if_interrupted()` (called before an output file is
  renamed into place) turns a lost one back into a KeyboardInterrupt.

Only the main thread handles signals, so the functions do nothing on other threads.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

_cli_interrupted = False  # set by the CLI's handler; library use never sets it


def _on_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _cli_handler(signum, frame):
    global _cli_interrupted
    _cli_interrupted = True
    raise KeyboardInterrupt


def install_cli_handler():
    """Install the CLI's SIGINT handler (raise KeyboardInterrupt, and remember it); returns
    the previous handler for `signal.signal` to restore, or None off the main thread or
    where SIGINT is ignored (a background job: Ctrl-C is not meant for it)."""
    global _cli_interrupted
    if not _on_main_thread() or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return None
    if signal.getsignal(signal.SIGINT) is _cli_handler:
        return _cli_handler  # installed by `python -m sne` before the imports: same run, keep its record
    _cli_interrupted = False
    return signal.signal(signal.SIGINT, _cli_handler)


def raise_if_interrupted() -> None:
    """Raise KeyboardInterrupt if the CLI saw a Ctrl-C that something swallowed."""
    if _cli_interrupted:
        raise KeyboardInterrupt


_HELD = (signal.SIGINT, signal.SIGTERM)  # the CLI raises on SIGTERM too (cli.Terminated)


@contextlib.contextmanager
def held_interrupts() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back during the block and deliver them, in arrival order, to
    the handlers that were installed, once the block has finished. Nothing is held off the
    main thread, nor a signal whose handler is not a Python function (SIG_DFL kills and
    SIG_IGN ignores, as they would anyway)."""
    previous = {}
    if _on_main_thread():
        previous = {s: h for s in _HELD if callable(h := signal.getsignal(s))}
    held: list[int] = []
    for signum in previous:
        signal.signal(signum, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    for signum in dict.fromkeys(held):
        previous[signum](signum, None)


def import_torch():
    """`import torch`, with SIGINT and SIGTERM held back the first time (see the module docstring)."""
    import sys

    if "torch" not in sys.modules:
        with held_interrupts():
            import torch  # noqa: F401
    return sys.modules["torch"]


def clear_unhandled_interrupt() -> None:
    """Reset CPython's "KeyboardInterrupt went unhandled" note: every string `exec` starts
    by resetting it. Call it once a Ctrl-C has been handled, before exiting."""
    exec("", {})
