"""SIGTERM and Ctrl-C (SIGINT) on a running `python -m sne estimate`: the exit code says
which, and no output and no hidden temporary file is left behind. Real subprocesses,
real signals."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import sne

# The folder holding the sne under test: the checkout (dev build) or site-packages (CI's -P run).
SNE_HOME = str(Path(sne.__file__).resolve().parents[1])


def _cloud(path: Path, n: int) -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, size=(n, 2))
    np.save(path, np.column_stack([xy, 0.1 * np.sin(3 * xy[:, 0])]))


# A job started in the background by a non-interactive shell (as CI may start pytest) inherits
# SIGINT ignored, and Python then never installs its Ctrl-C handler: restore the default
# before exec, as an interactive terminal would have it.
_EXEC_WITH_SIGINT = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
                     "os.execv(sys.executable, [sys.executable, '-m', 'sne', 'estimate', *sys.argv[1:]])")


def _start(tmp_path: Path, *argv) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": SNE_HOME}
    return subprocess.Popen([sys.executable, "-c", _EXEC_WITH_SIGINT, *map(str, argv)], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 30) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail("sne estimate did not stop after the signal")
    return proc.returncode, err


def _filled_temp_exists(folder: Path) -> bool:
    """A temp file with data in it. The writer may rename it between listing and stat."""
    for p in folder.iterdir():
        if p.name.endswith(".tmp"):
            try:
                if p.stat().st_size > 0:
                    return True
            except FileNotFoundError:
                pass
    return False


def _leftovers(folder: Path, out: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp") or p == out)


@pytest.mark.parametrize("sig,code,word", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")])
def test_signal_while_writing_removes_the_temp_file(tmp_path, sig, code, word):
    """The signal arrives while the output's temporary file is being filled."""
    inp, out = tmp_path / "in.npy", tmp_path / "out.xyz"
    _cloud(inp, 400_000)   # a text output big enough to take a while to write
    proc = _start(tmp_path, inp, "-o", out, "--method", "pca", "-q")
    deadline = time.monotonic() + 30
    sent = False
    while proc.poll() is None and time.monotonic() < deadline:
        # Not the empty probe the up-front writability check makes: a temp file with data.
        if _filled_temp_exists(tmp_path):
            proc.send_signal(sig)
            sent = True
            break
        time.sleep(0.002)
    rc, err = _finish(proc)
    if not sent:
        pytest.skip(f"the write finished before the temp file was seen (rc {rc})")
    assert rc == code, err
    assert err.strip().splitlines()[-1] == f"sne: {word}"
    assert "Traceback" not in err
    assert _leftovers(tmp_path, out) == []


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_while_computing(tmp_path, sig, code):
    """The signal arrives during start-up or the model run (the shipped model on 30k points)."""
    inp, out = tmp_path / "in.npy", tmp_path / "out.ply"
    _cloud(inp, 30_000)
    proc = _start(tmp_path, inp, "-o", out, "-q", "--threads", "1")
    time.sleep(1.5)
    if proc.poll() is not None:
        pytest.fail(f"sne estimate finished before the signal: {proc.returncode}")
    proc.send_signal(sig)
    rc, err = _finish(proc)
    assert rc == code, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert _leftovers(tmp_path, out) == []


@pytest.mark.parametrize("delay", [0.6, 0.75, 0.9, 1.05, 1.2, 1.35, 1.5, 1.7])
def test_sigint_at_any_moment_of_start_up(tmp_path, delay):
    """Ctrl-C during start-up lands in torch's import, a dataclass's string exec or the
    model run, depending on the moment: each once gave an abort (rc -6) or a death by
    SIGINT at exit (rc -2) instead of 130 (see sne._signals)."""
    inp, out = tmp_path / "in.npy", tmp_path / "out.ply"
    _cloud(inp, 30_000)
    proc = _start(tmp_path, inp, "-o", out, "-q", "--threads", "1")
    time.sleep(delay)
    if proc.poll() is not None:
        pytest.fail(f"sne estimate finished before the signal: {proc.returncode}")
    proc.send_signal(signal.SIGINT)
    rc, err = _finish(proc)
    assert rc == 130, err
    assert err.strip().splitlines() == ["sne: interrupted"]
    assert _leftovers(tmp_path, out) == []
