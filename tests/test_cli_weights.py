"""`--weights` on a file that is not an sne model says what is wrong with the file, in one
line naming it, before the cloud is read (not torch's weights_only advice)."""
from __future__ import annotations

import collections
import pickle

import numpy as np
import pytest
import torch

from sne import io as sio
from sne.cli import main
from sne.nn.checkpoint import DEFAULT_WEIGHTS, load_model, read_checkpoint, save_checkpoint
from sne.nn.model import ModelConfig, SNETransformer


def _make(path, kind):
    if kind == "garbage":
        path.write_bytes(b"this is not a model\n" * 20)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        raw = DEFAULT_WEIGHTS.read_bytes()
        path.write_bytes(raw[: len(raw) // 2])
    elif kind == "tensor":
        torch.save(torch.zeros(3), path)
    elif kind == "other-dict":
        torch.save({"weights": torch.zeros(3), "counts": collections.Counter()}, path)
    elif kind == "pickle":
        with open(path, "wb") as fh:
            pickle.dump({"x": 1}, fh, protocol=2)
    elif kind == "npy":
        with open(path, "wb") as fh:
            np.save(fh, np.zeros(3))
    elif kind == "wrong-shapes":
        model = SNETransformer(ModelConfig(patch_size=48, k_graph=8, dim=16, layers=1, heads=2))
        save_checkpoint(path, model)
        ckpt = torch.load(path, weights_only=True)
        ckpt["config"]["dim"] = 32
        torch.save(ckpt, path)
    return path


CASES = [
    ("garbage", "not an sne checkpoint (not a PyTorch file"),
    ("empty", "empty file"),
    ("truncated", "truncated or damaged sne checkpoint"),
    ("tensor", "not an sne checkpoint (a PyTorch file, but not an sne model"),
    ("other-dict", "not an sne checkpoint (a PyTorch file, but not an sne model"),
    ("pickle", "not an sne checkpoint (a pickle"),
    ("npy", "not an sne checkpoint (not a PyTorch file"),
    ("wrong-shapes", "weights do not fit its model config"),
]


@pytest.mark.parametrize("kind,needle", CASES)
def test_bad_weights_file_says_what_is_wrong(tmp_path, kind, needle):
    path = _make(tmp_path / "w.pt", kind)
    with pytest.raises(ValueError) as e:
        load_model(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and needle in msg
    assert "weights_only" not in msg and "\n" not in msg and len(msg) < 300


@pytest.mark.parametrize("kind,needle", CASES[:3])
def test_cli_bad_weights_before_reading_the_cloud(tmp_path, monkeypatch, kind, needle, capsys):
    import sne.commands.estimate

    path = _make(tmp_path / "w.pt", kind)
    inp = tmp_path / "in.xyz"
    sio.write_cloud(inp, np.random.default_rng(0).normal(size=(300, 3)))
    monkeypatch.setattr(sne.commands.estimate, "_read", lambda *a: pytest.fail("read the cloud before the weights"))
    assert main(["estimate", str(inp), "-o", str(tmp_path / "out.ply"), "--weights", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"sne estimate: error: {path}: ") and needle in err
    assert "weights_only" not in err and len(err.strip().splitlines()) == 1


def test_good_checkpoints_still_load(tmp_path):
    ckpt = read_checkpoint(None)
    assert ckpt["format"] == "sne-checkpoint"
    model = SNETransformer(ModelConfig(patch_size=48, k_graph=8, dim=16, layers=1, heads=2))
    save_checkpoint(tmp_path / "tiny.pt", model, metadata={"note": "x"})
    back, meta = load_model(tmp_path / "tiny.pt")
    assert meta == {"note": "x"}
    for a, b in zip(model.state_dict().values(), back.state_dict().values()):
        assert torch.equal(a, b)
