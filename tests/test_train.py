"""`sne train` end to end on analytic shapes: logs, checkpoints, resume, config errors."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from sne import cli
from sne.checkpoint import load_model, read_checkpoint
from sne.train import load_config

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny-test.toml"


def test_shipped_configs_parse():
    for name in ("cpu-default", "paper", "tiny-test"):
        mcfg, tcfg = load_config(ROOT / "configs" / f"{name}.toml")
        mcfg.validate()
        assert tcfg.batch_size > 0
    mcfg, tcfg = load_config(ROOT / "configs" / "paper.toml")
    assert (mcfg.patch_size, tcfg.batch_size, tcfg.epochs, tcfg.patches_per_epoch, tcfg.lr) == (700, 32, 250, 100_000, 2e-4)


def test_config_errors_name_the_problem(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\ndim = 8\nwidth = 3\n")
    with pytest.raises(ValueError, match="width"):
        load_config(bad)
    bad.write_text("[train\n")
    with pytest.raises(ValueError, match="invalid TOML"):
        load_config(bad)
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "missing.toml")


def test_train_then_resume(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["train", "--config", str(TINY), "--out", str(out), "--epochs", "1", "--quiet"]) == 0
    for f in ("last.pt", "best.pt", "model.pt", "log.csv", "log.json", "training.png"):
        assert (out / f).exists(), f
    log = json.loads((out / "log.json").read_text())
    assert len(log) == 1 and log[0]["val_rmse"] > 0
    meta = read_checkpoint(out / "model.pt")["metadata"]
    assert meta["data_recipe"]["test_shapes"] and meta["seed"] == 0
    assert not set(meta["data_recipe"]["test_shapes"]) & set(meta["data_recipe"]["train_shapes"])
    # resume continues from epoch 1 to epoch 2
    assert cli.main(["train", "--config", str(TINY), "--out", str(out), "--epochs", "2", "--resume", "--quiet"]) == 0
    log = json.loads((out / "log.json").read_text())
    assert [r["epoch"] for r in log] == [1, 2]
    model, meta = load_model(out / "model.pt")
    assert model.config.patch_size == 64


def test_resume_without_checkpoint_fails_cleanly(tmp_path, capsys):
    rc = cli.main(["train", "--config", str(TINY), "--out", str(tmp_path / "none"), "--resume", "--quiet"])
    assert rc != 0
    assert "last.pt" in capsys.readouterr().err
