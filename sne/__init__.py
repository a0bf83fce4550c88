"""sne: surface normals for real point clouds.

The learned SNEtransformer model, plus classical PCA and n-jet baselines, over a
compiled C++ core (kd-tree kNN, patches, graphs, classical fits).
"""
from __future__ import annotations

__version__ = "0.1.0"

# torch before the compiled core: _core's OpenMP runtime (libgomp.so.1) then
# resolves to the one torch loaded, so both share one thread pool.
import torch  # noqa: F401,E402

try:
    from . import _core  # noqa: F401
except ImportError as exc:  # pragma: no cover - only on a broken install
    raise ImportError(
        "sne's compiled core (sne._core) is missing. Install the package with "
        "`pip install .`, or for a checkout run `scripts/dev-build.sh`."
    ) from exc

from .knn import KDTree  # noqa: E402
from .api import estimate_normals  # noqa: E402

build_info = dict(_core.build_info)

__all__ = ["KDTree", "estimate_normals", "build_info", "__version__"]
