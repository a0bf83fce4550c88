"""The model on the CPU without torch: a checkpoint's weights read with NumPy, run by the C++ engine.

Stage: the model (beside `sne.nn`, which holds the torch modules). In: a weights file (None =
the shipped `sne/weights/default.pt`). Out: an `EngineModel`, called like the model on NumPy
patches, `(B, P, 3)` float32 local coordinates and `(B, P, k)` int64 in-patch graphs ->
`(B, P, 3)` float32 unit normals.

Why: `import torch` took 1.3-2.8 s of every `sne estimate` run on this 2-core machine (more
than the model itself on a 25k-point cloud) and a few hundred MB. With the whole forward in
`_core.ModelEngine` nothing else of torch is needed on the CPU. `sne.predict` takes this path
for the shipped model or a weights file when the engine serves the architecture (AVX2+FMA, the
plain SNEtransformer layout); anything this reader does not recognise -- another pickle layout,
a config or weights torch would reject, `SNE_MODEL_ENGINE=0` -- makes it step aside
(`load_engine_model` returns None), and the torch path loads the file and reports what is
wrong with it.

The reader understands `torch.save`'s zip format for what sne checkpoints hold (dicts of
float tensors and plain values), and like `torch.load(weights_only=True)` it resolves no
other class: unpickling a file runs no code from it.
"""
from __future__ import annotations

import collections
import os
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from . import _core
from .config import ModelConfig

__all__ = ["EngineModel", "load_engine_model", "read_checkpoint_arrays", "build_engine",
           "DEFAULT_WEIGHTS", "FORMAT"]

FORMAT = "sne-checkpoint"
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "default.pt"
ENGINE_ENV = "SNE_MODEL_ENGINE"  # "0": the op-by-op torch path (A/B timing)
EDGE_SLOPE = 0.2  # EdgeConv's LeakyReLU slope in SNETransformer (not a saved parameter)
NORM_EPS = 1e-5  # nn.LayerNorm's default eps, which SNETransformer uses


def engine_enabled() -> bool:
    """False when the environment variable SNE_MODEL_ENGINE is set to 0."""
    return os.environ.get(ENGINE_ENV, "1") != "0"


class _Unsupported(Exception):
    """Something in the file that this reader does not handle: the torch path takes over."""


class _StorageType:
    def __init__(self, dtype):
        self.dtype = np.dtype(dtype)


_STORAGES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
             "LongStorage": np.int64, "IntStorage": np.int32}


def _rebuild_tensor_v2(storage, offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    """torch._utils._rebuild_tensor_v2 for NumPy: a strided view of the storage, copied."""
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if size and (min(size) < 0 or min(stride) < 0):
        raise _Unsupported("negative size or stride")
    last = int(offset) + sum((n - 1) * s for n, s in zip(size, stride)) if all(size) else int(offset)
    if last >= storage.size and all(size):
        raise _Unsupported("a tensor reaches past its storage")
    item = storage.itemsize
    view = np.lib.stride_tricks.as_strided(storage[int(offset):], shape=size, strides=[s * item for s in stride])
    return np.array(view)


class _Unpickler(pickle.Unpickler):
    def __init__(self, fh, archive: zipfile.ZipFile, prefix: str):
        super().__init__(fh)
        self._archive, self._prefix, self._storages = archive, prefix, {}

    def find_class(self, module, name):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor_v2
        if module == "torch" and name in _STORAGES:
            return _StorageType(_STORAGES[name])
        raise _Unsupported(f"{module}.{name}")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage" and isinstance(pid[1], _StorageType)):
            raise _Unsupported("persistent id")
        _, stype, key, _location, numel = pid
        if key not in self._storages:
            raw = self._archive.read(f"{self._prefix}data/{key}")
            arr = np.frombuffer(raw, dtype=stype.dtype.newbyteorder("<"))
            if arr.size < int(numel):
                raise _Unsupported("short storage")
            self._storages[key] = arr[: int(numel)]
        return self._storages[key]


def read_checkpoint_arrays(path: str | os.PathLike) -> dict:
    """A `torch.save` archive's contents with every tensor as a NumPy array (no torch).
    Raises (any exception) when the file is not one this reader handles."""
    with zipfile.ZipFile(path) as archive:
        pkl = [n for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pkl) != 1:
            raise _Unsupported("not one data.pkl")
        prefix = pkl[0][: -len("data.pkl")]
        if f"{prefix}byteorder" in archive.namelist() and archive.read(f"{prefix}byteorder") != b"little":
            raise _Unsupported("big-endian archive")
        with archive.open(pkl[0]) as fh:
            return _Unpickler(fh, archive, prefix).load()


def _f32(a) -> np.ndarray:
    if not isinstance(a, np.ndarray) or a.dtype.kind != "f":
        raise _Unsupported("a weight that is not a float array")
    return np.ascontiguousarray(a, dtype=np.float32)


def _expected_keys(layers: int) -> set[str]:
    keys = set()
    for i in range(layers):
        names = [f"convs.{i}.linear", f"conv_norms.{i}"] + [
            f"blocks.{i}.{m}" for m in ("norm1", "qkv", "proj", "norm2", "ffn.0", "ffn.2")]
        keys |= {f"{n}.{p}" for n in names for p in ("weight", "bias")}
    return keys | {f"head.{j}.{p}" for j in (0, 2) for p in ("weight", "bias")}


def build_engine(config: ModelConfig, state: Mapping[str, np.ndarray], *, slopes=None, norm_eps=None):
    """`_core.ModelEngine` for an SNETransformer's state dict as NumPy arrays.

    slopes: the graph convs' LeakyReLU slopes (default EDGE_SLOPE each); norm_eps: a mapping
    from a LayerNorm's state-dict prefix ("conv_norms.0", "blocks.0.norm1", ...) to its eps
    (default NORM_EPS). The graph conv's linear `W (C, 9 + 2F)` is split into the per-point terms
    the engine gathers: `[a | centre] = [x | f] W2^T + b2`, as `sne.nn.edgeconv` does."""
    if set(state) != _expected_keys(config.layers):
        raise _Unsupported("state dict names")
    eps_of = dict(norm_eps or {})

    def eps(name: str) -> float:
        return float(eps_of.get(name, NORM_EPS))

    layers = []
    for i in range(config.layers):
        W, b = _f32(state[f"convs.{i}.linear.weight"]), _f32(state[f"convs.{i}.linear.bias"])
        F = 3 if i == 0 else config.dim
        if W.shape != (config.dim, 9 + 2 * F):
            raise _Unsupported("graph conv shape")
        Wa, Wb, Wc, Wd, We = W[:, 0:3], W[:, 3:6], W[:, 6:9], W[:, 9:9 + F], W[:, 9 + F:]
        W2 = np.concatenate([np.concatenate([Wa + Wc, Wd + We], axis=1), np.concatenate([Wb - Wa, -We], axis=1)])
        blk = f"blocks.{i}"
        layers.append({
            "edge_weight": np.ascontiguousarray(W2), "edge_bias": np.concatenate([np.zeros_like(b), b]),
            "slope": float(EDGE_SLOPE if slopes is None else slopes[i]),
            "conv_norm_weight": _f32(state[f"conv_norms.{i}.weight"]), "conv_norm_bias": _f32(state[f"conv_norms.{i}.bias"]),
            "conv_norm_eps": eps(f"conv_norms.{i}"),
            **{f"{m}_{p}": _f32(state[f"{blk}.{src}.{p}"]) for m, src in
               (("norm1", "norm1"), ("qkv", "qkv"), ("proj", "proj"), ("norm2", "norm2"), ("ffn1", "ffn.0"),
                ("ffn2", "ffn.2")) for p in ("weight", "bias")},
            "norm1_eps": eps(f"{blk}.norm1"), "norm2_eps": eps(f"{blk}.norm2"),
        })
    head = {f"head{j}_{p}": _f32(state[f"head.{k}.{p}"]) for j, k in ((1, 0), (2, 2)) for p in ("weight", "bias")}
    hidden = int(np.shape(state["blocks.0.ffn.0.weight"])[0])
    return _core.ModelEngine(config.dim, config.heads, hidden, layers, head)


class EngineModel:
    """A checkpoint's model on the C++ engine, without torch.

    config: the checkpoint's `ModelConfig`; metadata: its metadata dict.
    `model(local, graph, workers)`: local `(B, P, 3)` float32, graph `(B, P, k)` int64 ->
    `(B, P, 3)` float32 unit normals in each patch's frame, on `workers` threads.
    """

    training = False  # inference only, like a torch model in eval mode

    def __init__(self, config: ModelConfig, engine, metadata: dict | None = None):
        self.config, self.engine, self.metadata = config, engine, dict(metadata or {})

    def __call__(self, local: np.ndarray, graph: np.ndarray, workers: int = 1) -> np.ndarray:
        return self.engine.forward(local, graph, workers)


def load_engine_model(weights: str | os.PathLike | None = None) -> EngineModel | None:
    """The weights file (None: the shipped model) as an `EngineModel`, or None when the torch
    path must load it instead: the engine is off or cannot serve this CPU or architecture, or
    the file is anything but a well-formed sne checkpoint (the torch path then names the problem)."""
    if not engine_enabled():
        return None
    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    try:
        ckpt = read_checkpoint_arrays(path)
        if not (isinstance(ckpt, dict) and ckpt.get("format") == FORMAT and isinstance(ckpt.get("config"), dict)
                and isinstance(ckpt.get("state_dict"), dict)):
            return None
        config = ModelConfig.from_dict(ckpt["config"])
        config.validate()
        hidden = np.shape(ckpt["state_dict"].get("blocks.0.ffn.0.weight"))
        if len(hidden) != 2 or not _core.ModelEngine.supported(config.dim, config.heads, int(hidden[0])):
            return None
        engine = build_engine(config, ckpt["state_dict"])
    except Exception:  # anything unusual: the torch path loads it and says what is wrong
        return None
    meta = ckpt.get("metadata")
    return EngineModel(config, engine, meta if isinstance(meta, dict) else {})
