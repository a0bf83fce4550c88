"""sne: surface normals for real point clouds.

The learned SNEtransformer model, plus classical PCA and n-jet baselines, over a
compiled C++ core (kd-tree kNN, patches, graphs, classical fits).

Importing `sne` is cheap: torch is loaded only when the model (or a torch input)
is used, and the compiled core on first use of `KDTree`, `estimate_normals` or
`build_info`.
"""
from __future__ import annotations

import ctypes
import importlib.util
import os

__version__ = "0.1.0"

__all__ = ["KDTree", "__version__", "build_info", "estimate_normals", "estimate_normals_file", "orient_normals"]


def _preload_torch_openmp() -> str | None:
    """Load torch's OpenMP runtime (torch/lib/libgomp.so.1) globally, without importing torch.

    `_core` needs `libgomp.so.1`. If that name is already loaded, the dynamic loader
    reuses it, so `_core` and torch (whenever it is imported) share one OpenMP runtime
    and one thread pool; two runtimes would each spin up a pool and fight for the
    cores. Returns the path loaded, or None (no torch, or a torch without its own
    libgomp: then `_core` gets the system's, as torch does).
    """
    try:
        spec = importlib.util.find_spec("torch")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        lib = os.path.join(folder, "lib", "libgomp.so.1")
        if os.path.isfile(lib):
            try:
                ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
            except OSError:
                return None
            return lib
    return None


# Before anything can import `_core` (every submodule that needs it goes through here).
_OPENMP_LIB = _preload_torch_openmp()


def _load_core():
    try:
        from . import _core
    except ImportError as exc:  # pragma: no cover - only on a broken install
        raise ImportError(
            "sne's compiled core (sne._core) is missing. Install the package with "
            "`pip install .`, or for a checkout run `scripts/dev-build.sh`."
        ) from exc
    return _core


def __getattr__(name: str):
    # Lazy public names (PEP 562): `import sne` stays cheap for `sne --help`.
    if name == "KDTree":
        _load_core()
        from .knn import KDTree as value
    elif name == "estimate_normals":
        _load_core()
        from .api import estimate_normals as value
    elif name == "estimate_normals_file":
        from .api import estimate_normals_file as value
    elif name == "orient_normals":
        from .orient import orient_normals as value
    elif name == "build_info":
        value = dict(_load_core().build_info)
    elif not name.startswith("__") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        # `import sne; sne.io.read_cloud(...)`: submodules load on first use too.
        from importlib import import_module

        value = import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module 'sne' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
