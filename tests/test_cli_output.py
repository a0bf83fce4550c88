"""`sne` refuses, before any work, what would fail after it: an output folder that cannot
be written or has no room, a missing optional package, more threads than CPUs; and
its errors name the user's file, never the hidden temporary one."""
from __future__ import annotations

import errno
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from sne import io as sio
from sne.cli import main
from sne.commands import _common

N = 400


@pytest.fixture
def cloud(tmp_path):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, size=(N, 2))
    path = tmp_path / "in.xyz"
    sio.write_cloud(path, np.column_stack([xy, 0.2 * xy[:, 0] ** 2]))
    return path


@pytest.fixture
def no_compute(monkeypatch):
    """Fail the test if the normals get computed: the checks must come first."""
    import sne.api

    calls = []

    def spy(*args, **kwargs):
        calls.append(kwargs)
        raise AssertionError("estimate_normals ran before the up-front checks refused the run")

    monkeypatch.setattr(sne.api, "estimate_normals", spy)
    return calls


def _unwritable_folder(tmp_path: Path) -> Path:
    if os.geteuid() != 0:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o555)
        return folder
    # root ignores permission bits; sysfs refuses new files even to root.
    if Path("/sys/kernel").is_dir():
        return Path("/sys/kernel")
    pytest.skip("no unwritable folder available to root")


def test_unwritable_output_folder_refused_before_work(tmp_path, cloud, no_compute, capsys):
    folder = _unwritable_folder(tmp_path)
    out = folder / "out.ply"
    try:
        rc = main(["estimate", str(cloud), "-o", str(out), "--method", "pca"])
    finally:
        if folder.parent == tmp_path:
            folder.chmod(0o755)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith(f"sne estimate: error: {out}: cannot write to the output folder {folder}")
    assert ".tmp" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_output_folder_is_a_file(tmp_path, cloud, no_compute, capsys):
    (tmp_path / "afile").write_text("x")
    out = tmp_path / "afile" / "out.ply"
    assert main(["estimate", str(cloud), "-o", str(out), "--method", "pca"]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_not_enough_space_refused_before_work(tmp_path, cloud, monkeypatch, no_compute, capsys):
    import shutil

    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=1000))
    out = tmp_path / "out.xyz"
    assert main(["estimate", str(cloud), "-o", str(out), "--method", "pca"]) == 2
    err = capsys.readouterr().err
    assert f"{out}: not enough free space" in err and "1,000 bytes free" in err
    assert not out.exists() and not list(tmp_path.glob(".*.tmp"))


def test_enough_space_is_not_refused(tmp_path, cloud, monkeypatch):
    """The size estimate is a lower bound: a folder with just the file's size free is accepted."""
    import shutil

    out = tmp_path / "out.xyz"
    assert main(["estimate", str(cloud), "-o", str(out), "--method", "pca", "-q"]) == 0
    size = out.stat().st_size
    out.unlink()
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=size))
    assert main(["estimate", str(cloud), "-o", str(out), "--method", "pca", "-q"]) == 0
    assert out.stat().st_size == size


def test_write_error_names_the_output_not_the_temp_file(tmp_path, cloud, monkeypatch, capsys):
    """A failure while writing (disk full) is reported against the user's path."""
    from sne._atomic import atomic_write

    def full_disk(path, *args, **kwargs):
        with atomic_write(path, "wb") as fh:
            fh.write(b"partial")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), fh.name)

    monkeypatch.setattr(sio, "write_cloud", full_disk)
    out = tmp_path / "out.ply"
    assert main(["estimate", str(cloud), "-o", str(out), "--method", "pca", "-q"]) == 2
    err = capsys.readouterr().err
    assert err == f"sne estimate: error: {out}: cannot write the output (no space left on device)\n"
    assert not out.exists() and not list(tmp_path.glob(".*.tmp"))


def test_user_path_translates_temp_names():
    assert _common.user_path("[Errno 13] Permission denied: '/a/b/.out.ply.k2x_9abc.tmp'") == \
        "[Errno 13] Permission denied: '/a/b/out.ply'"
    assert _common.user_path(".scan.v2.las.abcdefgh.tmp") == "scan.v2.las"
    assert _common.user_path("/data/keep.tmp") == "/data/keep.tmp"      # a user's own .tmp file stays
    err = PermissionError(errno.EACCES, "Permission denied", "/x/.o.xyz.abcd1234.tmp")
    assert _common.describe_error(err) == "/x/o.xyz: permission denied"


# ----------------------------------------------------------------------------- optional packages


@pytest.mark.parametrize("ext,missing,needle", [(".las", ("laspy",), "'laspy'"),
                                                (".laz", ("lazrs", "laszip"), "'lazrs'")])
def test_las_without_package_refused_before_work(tmp_path, cloud, monkeypatch, no_compute, ext, missing, needle,
                                                  capsys):
    for name in missing:
        monkeypatch.setitem(sys.modules, name, None)   # as if not installed
    out = tmp_path / f"out{ext}"
    assert main(["estimate", str(cloud), "-o", str(out), "--method", "pca"]) == 2
    err = capsys.readouterr().err
    assert needle in err and "pip install" in err and str(out) in err
    assert not out.exists()


def _tiny_benchmark(folder: Path) -> None:
    rng = np.random.default_rng(1)
    xy = rng.uniform(-1, 1, size=(300, 2))
    pts = np.column_stack([xy, np.zeros(300)])
    np.savetxt(folder / "flat.xyz", pts, fmt="%.6f")
    np.savetxt(folder / "flat.normals", np.tile([0.0, 0.0, 1.0], (300, 1)), fmt="%.6f")
    np.savetxt(folder / "flat.pidx", np.arange(0, 300, 3), fmt="%d")
    (folder / "testset_no_noise.txt").write_text("flat\n")


def test_eval_plot_without_matplotlib_fails_up_front(tmp_path, monkeypatch, capsys):
    import sne.evaluate

    _tiny_benchmark(tmp_path)
    ran = []
    monkeypatch.setattr(sne.evaluate, "evaluate", lambda *a, **k: ran.append(1) or pytest.fail("evaluated"))
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    rc = main(["eval", "--data", str(tmp_path), "--method", "pca", "--json", "--plot", str(tmp_path / "pgp.png")])
    out, err = capsys.readouterr()
    assert rc == 2 and not ran and out == ""
    assert "'matplotlib'" in err and "pip install matplotlib" in err


def test_eval_plot_folder_checked_up_front(tmp_path, monkeypatch, capsys):
    import sne.evaluate

    _tiny_benchmark(tmp_path)
    monkeypatch.setattr(sne.evaluate, "evaluate", lambda *a, **k: pytest.fail("evaluated"))
    plot = tmp_path / "missing" / "pgp.png"
    assert main(["eval", "--data", str(tmp_path), "--method", "pca", "--plot", str(plot)]) == 2
    assert f"{plot}: --plot folder" in capsys.readouterr().err


def test_eval_plot_still_works(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    _tiny_benchmark(tmp_path)
    plot = tmp_path / "pgp.png"
    assert main(["eval", "--data", str(tmp_path), "--method", "pca", "--k", "16", "--json", "--plot", str(plot)]) == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert '"average"' in capsys.readouterr().out


# ----------------------------------------------------------------------------- threads


def test_threads_above_cpus_capped_with_warning(tmp_path, cloud, monkeypatch, capsys):
    import sne.api
    from sne._validate import available_cpus

    seen = []
    real = sne.api.estimate_normals

    def spy(*args, **kwargs):
        seen.append(kwargs.get("threads"))
        return real(*args, **kwargs)

    monkeypatch.setattr(sne.api, "estimate_normals", spy)
    n = available_cpus()
    out = tmp_path / "out.xyz"
    assert main(["estimate", str(cloud), "-o", str(out), "--method", "pca", "--threads", "1000", "-q"]) == 0
    err = capsys.readouterr().err
    assert err == (f"sne estimate: warning: --threads 1000 is more than the {n} available CPU(s); "
                   f"using {n}\n")
    assert seen == [n]
    assert main(["estimate", str(cloud), "-o", str(out), "--method", "pca", "--threads", "1", "-q"]) == 0
    assert capsys.readouterr().err == "" and seen == [n, 1]


def test_eval_workers_capped_with_warning(tmp_path, monkeypatch, capsys):
    import sne.evaluate
    from sne._validate import available_cpus

    _tiny_benchmark(tmp_path)
    seen = []
    real = sne.evaluate.evaluate
    monkeypatch.setattr(sne.evaluate, "evaluate", lambda *a, **k: seen.append(k.get("workers")) or real(*a, **k))
    assert main(["eval", "--data", str(tmp_path), "--method", "pca", "--k", "16", "--workers", "999"]) == 0
    n = available_cpus()
    assert f"--workers 999 is more than the {n} available CPU(s); using {n}" in capsys.readouterr().err
    assert seen == [n]
