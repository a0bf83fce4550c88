"""Start-up: `import sne` and `sne --help` load neither torch nor the compiled core, yet
torch and the core still share one OpenMP runtime. Each check runs in a fresh
interpreter (this test process has long imported everything)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import sne

# The folder holding the sne under test: the checkout (dev build) or site-packages (CI's -P run).
SNE_HOME = str(Path(sne.__file__).resolve().parents[1])


def run_py(code: str, timeout: float = 60) -> dict:
    """Run `code` in a fresh interpreter on the checkout; it prints one JSON line."""
    proc = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, timeout=timeout,
                          check=False, env={**os.environ, "PYTHONPATH": SNE_HOME})
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_import_sne_loads_no_torch_and_no_core():
    r = run_py("import json, sys, sne; "
               "print(json.dumps({'torch': 'torch' in sys.modules, 'core': 'sne._core' in sys.modules, "
               "'numpy': 'numpy' in sys.modules, 'version': sne.__version__}))")
    assert r == {"torch": False, "core": False, "numpy": False, "version": r["version"]}


def test_help_imports_no_torch():
    code = ("import json, sys, contextlib, io\n"
            "from sne.cli import main\n"
            "out = io.StringIO()\n"
            "with contextlib.redirect_stdout(out):\n"
            "    try:\n"
            "        main(['--help'])\n"
            "    except SystemExit as e:\n"
            "        code = e.code\n"
            "print(json.dumps({'code': code, 'usage': 'usage: sne' in out.getvalue(), "
            "'torch': 'torch' in sys.modules, 'numpy': 'numpy' in sys.modules}))")
    assert run_py(code) == {"code": 0, "usage": True, "torch": False, "numpy": False}


@pytest.mark.parametrize("command", ["estimate", "eval", "make-benchmark", "train"])
def test_command_help_imports_no_torch(command):
    code = ("import json, sys, contextlib, io\n"
            "from sne.cli import main\n"
            "out = io.StringIO()\n"
            "with contextlib.redirect_stdout(out):\n"
            "    try:\n"
            f"        main([{command!r}, '--help'])\n"
            "    except SystemExit as e:\n"
            "        code = e.code\n"
            f"print(json.dumps({{'code': code, 'usage': 'usage: sne {command}' in out.getvalue(), "
            "'torch': 'torch' in sys.modules}))")
    assert run_py(code) == {"code": 0, "usage": True, "torch": False}


def test_pca_api_imports_no_torch():
    r = run_py("import json, sys, numpy as np, sne\n"
               "pts = np.random.default_rng(0).normal(size=(500, 3)) * [1, 1, 0.01]\n"
               "n = sne.estimate_normals(pts, method='pca', k=16)\n"
               "tree = sne.KDTree(pts); d, i = tree.query(pts[:5], k=4)\n"
               "print(json.dumps({'torch': 'torch' in sys.modules, 'shape': list(n.shape), "
               "'nz': float(np.abs(n[:, 2]).min()), 'self': bool((i[:, 0] == np.arange(5)).all()), "
               "'info': sorted(sne.build_info)}))")
    assert r["torch"] is False
    assert r["shape"] == [500, 3] and r["nz"] > 0.9   # a flat slab: normals along z
    assert r["self"] is True
    assert "nanoflann_version" in r["info"] and "threads" in r["info"]


def _gomp_code(first: str, second: str) -> str:
    return (f"import json, sys\n{first}\n{second}\n"
            "libs = sorted({l.split()[-1] for l in open('/proc/self/maps') if 'libgomp' in l})\n"
            "import importlib.util, os\n"
            "torch_lib = os.path.join(importlib.util.find_spec('torch').submodule_search_locations[0], 'lib')\n"
            "print(json.dumps({'libs': libs, 'torch_lib': torch_lib}))")


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("order", [("import sne; sne.build_info", "import torch"),
                                   ("import torch", "import sne; sne.build_info"),
                                   ("import sne._core", "import torch")])
def test_one_openmp_runtime_shared_with_torch(order):
    """_core links libgomp.so.1; torch ships its own. Whatever the import order, only
    torch's copy may be mapped (two runtimes would fight over the cores)."""
    r = run_py(_gomp_code(*order))
    if not os.path.isfile(os.path.join(r["torch_lib"], "libgomp.so.1")):
        pytest.skip("this torch build does not ship libgomp.so.1")
    assert r["libs"] == [os.path.join(r["torch_lib"], "libgomp.so.1")], r["libs"]


def test_main_module_catches_ctrl_c_during_imports(tmp_path):
    """A KeyboardInterrupt raised while `python -m sne` imports its modules: one line, exit 130."""
    hook = tmp_path / "sitecustomize.py"
    # Raise in the middle of the start-up imports, as a Ctrl-C would.
    hook.write_text("import sys\n"
                    "class _Interrupt:\n"
                    "    def find_spec(self, name, path=None, target=None):\n"
                    "        if name == 'sne.cli':\n"
                    "            raise KeyboardInterrupt\n"
                    "sys.meta_path.insert(0, _Interrupt())\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), SNE_HOME])}
    proc = subprocess.run([sys.executable, "-m", "sne", "--help"], cwd=tmp_path, capture_output=True, text=True,
                          env=env, timeout=60, check=False)
    assert proc.returncode == 130
    assert proc.stderr.strip() == "sne: interrupted"
    assert "Traceback" not in proc.stderr


def test_ctrl_c_while_a_command_module_loads(tmp_path):
    """The command's own imports (numpy, torch, ...) happen inside main(): one line, exit 130."""
    hook = tmp_path / "sitecustomize.py"
    hook.write_text("import sys\n"
                    "class _Interrupt:\n"
                    "    def find_spec(self, name, path=None, target=None):\n"
                    "        if name == 'sne.commands.estimate':\n"
                    "            raise KeyboardInterrupt\n"
                    "sys.meta_path.insert(0, _Interrupt())\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), SNE_HOME])}
    proc = subprocess.run([sys.executable, "-m", "sne", "estimate", "in.xyz", "-o", "out.xyz"], cwd=tmp_path,
                          capture_output=True, text=True, env=env, timeout=60, check=False)
    assert proc.returncode == 130
    assert proc.stderr.strip() == "sne: interrupted"


def test_estimate_pca_command_imports_no_torch(tmp_path):
    import numpy as np

    rng = np.random.default_rng(0)
    np.savetxt(tmp_path / "in.xyz", np.column_stack([rng.uniform(-1, 1, (400, 2)), np.zeros(400)]), fmt="%.6f")
    code = ("import json, sys\n"
            "from sne.cli import main\n"
            f"rc = main(['estimate', {str(tmp_path / 'in.xyz')!r}, '-o', {str(tmp_path / 'out.normals')!r}, "
            "'--method', 'pca', '-q'])\n"
            "print(json.dumps({'rc': rc, 'torch': 'torch' in sys.modules}))")
    assert run_py(code) == {"rc": 0, "torch": False}
    normals = np.loadtxt(tmp_path / "out.normals")
    assert normals.shape == (400, 3) and np.allclose(np.abs(normals[:, 2]), 1, atol=1e-5)


def test_submodules_load_on_first_use():
    r = run_py("import json, sys, sne\n"
               "reader = sne.io.read_cloud\n"
               "try:\n"
               "    sne.no_such_module\n"
               "    missing = 'no error'\n"
               "except AttributeError as e:\n"
               "    missing = str(e)\n"
               "print(json.dumps({'io': callable(reader), 'torch': 'torch' in sys.modules, 'missing': missing, "
               "'kdtree': sne.KDTree is sne.knn.KDTree}))")
    assert r == {"io": True, "torch": False, "missing": "module 'sne' has no attribute 'no_such_module'",
                 "kdtree": True}
