"""A short seeded run of bench/fuzz_io.py (the long run's counts are in bench/RESULTS.md)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

FUZZ = Path(__file__).resolve().parents[1] / "bench" / "fuzz_io.py"


def _load():
    spec = importlib.util.spec_from_file_location("fuzz_io", FUZZ)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_short_seeded_fuzz_run(tmp_path):
    fz = _load()
    res = fz.fuzz(300, seed=7, workdir=tmp_path)
    assert res["inputs"] == 300
    bad = {k: res[k] for k in ("crashes", "hangs", "over_allocations", "leaks", "misreads")}
    assert bad == dict.fromkeys(bad, 0), res["examples"]
    # The run exercised both outcomes: mutated files that still read and ones that are refused.
    assert res["read_ok"] > 20 and res["errors"] > 100


def test_oracle_counts_what_the_structure_declares():
    fz = _load()
    assert fz.declared_count("a.xyz", b"1 2 3\n# c\n\n4 5 6\x0b7 8 9\n") == 2
    assert fz.declared_count("a.ply", b"ply\nformat ascii 1.0\nelement vertex 12\nend_header\n") == 12
    assert fz.declared_count("a.pcd", b"FIELDS x\nWIDTH 4\nHEIGHT 2\nDATA ascii\n") == 8


def test_the_worker_catches_a_crash(tmp_path):
    fz = _load()
    w = fz.Worker()
    try:
        w.start()
        w.proc.kill()  # a dead worker must read as a crash, then restart for the next input
        w.proc.wait()
        assert w.run(str(tmp_path / "x.xyz"))["status"] == "crash"
        assert w.run(str(tmp_path / "missing.xyz"))["status"] == "error"
    finally:
        w.kill()
