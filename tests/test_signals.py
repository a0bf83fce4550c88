"""sne._signals: Ctrl-C held back around torch's import, the CLI's record of a swallowed
Ctrl-C, and CPython's exit-by-SIGINT note. Real signals, on the main thread."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading

import pytest

from sne import _atomic, _signals


@pytest.fixture
def restore_sigint():
    previous = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGINT, previous[0])
    signal.signal(signal.SIGTERM, previous[1])
    _signals._cli_interrupted = False


def test_held_interrupts_delivers_after_the_block(restore_sigint):
    signal.signal(signal.SIGINT, signal.default_int_handler)
    reached_end_of_block = False
    with pytest.raises(KeyboardInterrupt):
        with _signals.held_interrupts():
            signal.raise_signal(signal.SIGINT)
            signal.raise_signal(signal.SIGINT)  # twice: delivered once
            reached_end_of_block = True
    assert reached_end_of_block
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_held_interrupts_delivers_sigterm_to_its_handler(restore_sigint):
    seen = []
    signal.signal(signal.SIGTERM, lambda signum, frame: seen.append(signum))
    with _signals.held_interrupts():
        signal.raise_signal(signal.SIGTERM)
        assert seen == []
    assert seen == [signal.SIGTERM]


def test_held_interrupts_without_a_signal_is_transparent(restore_sigint):
    signal.signal(signal.SIGINT, signal.default_int_handler)
    with _signals.held_interrupts():
        pass
    with pytest.raises(ValueError, match="inside"), _signals.held_interrupts():
        raise ValueError("inside")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_held_interrupts_off_the_main_thread_holds_nothing(restore_sigint):
    signal.signal(signal.SIGINT, signal.default_int_handler)
    errors = []

    def work():
        try:
            with _signals.held_interrupts():  # signal.signal() would raise ValueError here
                pass
        except Exception as exc:  # pragma: no cover - the failure being tested for
            errors.append(exc)

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert errors == []


def test_swallowed_cli_interrupt_stops_the_commit(tmp_path, restore_sigint):
    """A Ctrl-C that some callback swallowed must not let the output be renamed into place."""
    # As an interactive run starts; a test run started in the background (`cmd &`) inherits
    # SIGINT ignored, and the CLI then rightly installs nothing.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    previous = _signals.install_cli_handler()
    assert previous is not None
    try:
        signal.raise_signal(signal.SIGINT)
    except KeyboardInterrupt:
        pass  # swallowed, as an "Exception ignored in ..." callback would
    target = tmp_path / "out.txt"
    with pytest.raises(KeyboardInterrupt), _atomic.atomic_write(target, "w") as fh:
        fh.write("data")
    assert list(tmp_path.iterdir()) == []
    # A new CLI run (the last one restored the handler it found) starts clean.
    signal.signal(signal.SIGINT, previous)
    _signals.install_cli_handler()
    with _atomic.atomic_write(target, "w") as fh:
        fh.write("data")
    assert target.read_text() == "data"


def test_library_use_is_not_affected_by_a_caught_interrupt(tmp_path, restore_sigint):
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        signal.raise_signal(signal.SIGINT)
    except KeyboardInterrupt:
        pass  # the caller caught it on purpose: not the CLI's business
    with _atomic.atomic_write(tmp_path / "out.txt", "w") as fh:
        fh.write("data")
    assert (tmp_path / "out.txt").read_text() == "data"


def _run_module(tmp_path, body: str) -> int:
    pkg = tmp_path / "kbmod"
    pkg.mkdir(exist_ok=True)
    (pkg / "__main__.py").write_text(body)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    return subprocess.run([sys.executable, "-m", "kbmod"], cwd=tmp_path, env=env, timeout=120).returncode


def test_clear_unhandled_interrupt_keeps_the_exit_code(tmp_path):
    """Under `python -m`, a KeyboardInterrupt that ended a string exec makes CPython kill
    itself with SIGINT at exit, even though it was caught."""
    caught = textwrap.dedent("""
        import sys
        try:
            exec("raise KeyboardInterrupt", {})
        except KeyboardInterrupt:
            pass
        """)
    control = _run_module(tmp_path, caught + "sys.exit(130)\n")
    if control != -signal.SIGINT:
        pytest.skip(f"this CPython returns the code ({control}); nothing to clear")
    fixed = _run_module(tmp_path, caught + "from sne import _signals\n_signals.clear_unhandled_interrupt()\nsys.exit(130)\n")
    assert fixed == 130
