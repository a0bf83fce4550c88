"""`sne train` end to end on analytic shapes: logs, checkpoints, resume, config errors."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sne import cli
from sne.nn.checkpoint import load_model, read_checkpoint
from sne.train import load_config

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny-test.toml"


def test_shipped_configs_parse():
    for name in ("cpu-default", "paper", "tiny-test", "campaign"):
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


RESUME_TOML = """
[model]
patch_size = 64
k_graph = 8
dim = 16
layers = 1
heads = 2
[train]
batch_size = 8
epochs = 4
patches_per_epoch = 48
points_per_cloud = 3000
val_points = 3000
val_queries = 10
resample_every = 2
warmup_steps = 5
lr_decay = 0.9
variants = ["no_noise", "noise_range"]
"""


def _weights(path):
    return read_checkpoint(path)["state_dict"]


def test_interrupted_runs_equal_the_uninterrupted_run(tmp_path):
    """Resumed mid-epoch and at an odd epoch with resample_every=2: same batches, same weights.

    The data_crc column is a CRC of every batch's patch coordinates, so equal columns mean the
    resumed run saw the same clouds (the epoch-3 resume needs the generation-1 clouds) in the same order.
    """
    import torch

    cfg = tmp_path / "resume.toml"
    cfg.write_text(RESUME_TOML)
    base = ["train", "--config", str(cfg), "--quiet"]
    full, parts = tmp_path / "full", tmp_path / "parts"
    assert cli.main(base + ["--out", str(full)]) == 0
    # stop mid-epoch 2 (step 9 of 24), then at the end of epoch 3, then finish epoch 4
    assert cli.main(base + ["--out", str(parts), "--max-steps", "9"]) == 0
    state = json.loads(read_checkpoint(parts / "last.pt")["train_state"])
    assert (state["epoch"], state["epoch_step"]) == (1, 3)
    assert cli.main(base + ["--out", str(parts), "--epochs", "3", "--resume"]) == 0
    assert json.loads(read_checkpoint(parts / "last.pt")["train_state"])["epoch"] == 3
    assert cli.main(base + ["--out", str(parts), "--resume", str(parts / "last.pt")]) == 0
    log_a = json.loads((full / "log.json").read_text())
    log_b = json.loads((parts / "log.json").read_text())
    assert [r["epoch"] for r in log_b] == [1, 2, 3, 4]
    assert [r["data_crc"] for r in log_a] == [r["data_crc"] for r in log_b]
    assert len({r["data_crc"] for r in log_a}) == 4  # each epoch saw different batches
    for ra, rb in zip(log_a, log_b):
        assert rb["train_loss"] == pytest.approx(ra["train_loss"], rel=1e-5)
        assert rb["lr"] == pytest.approx(ra["lr"], rel=1e-12)
        assert rb["val_rmse"] == pytest.approx(ra["val_rmse"], abs=1e-3)
    wa, wb = _weights(full / "last.pt"), _weights(parts / "last.pt")
    for k in wa:
        torch.testing.assert_close(wb[k], wa[k], rtol=1e-5, atol=1e-6)
    assert read_checkpoint(parts / "last.pt")["metadata"]["patches_seen_total"] == 4 * 48


def test_changed_recipe_on_resume_is_refused_but_variants_may_change(tmp_path, capsys):
    cfg = tmp_path / "resume.toml"
    cfg.write_text(RESUME_TOML)
    out = tmp_path / "run"
    assert cli.main(["train", "--config", str(cfg), "--out", str(out), "--quiet", "--max-steps", "3"]) == 0
    cfg.write_text(RESUME_TOML.replace("lr_decay = 0.9", "lr_decay = 0.5"))
    assert cli.main(["train", "--config", str(cfg), "--out", str(out), "--quiet", "--resume"]) == 2
    assert "lr_decay" in capsys.readouterr().err
    cfg.write_text(RESUME_TOML.replace('"noise_range"]', '"med_noise"]').replace("epochs = 4", "epochs = 1"))
    assert cli.main(["train", "--config", str(cfg), "--out", str(out), "--quiet", "--resume"]) == 0
    log = json.loads((out / "log.json").read_text())
    assert log[0]["variants"] == "no_noise+med_noise" and "val_med_noise" in log[0]


def test_warm_start_carries_the_training_totals(tmp_path, capsys):
    cfg = tmp_path / "resume.toml"
    cfg.write_text(RESUME_TOML.replace("epochs = 4", "epochs = 1"))
    first, second = tmp_path / "first", tmp_path / "second"
    assert cli.main(["train", "--config", str(cfg), "--out", str(first), "--quiet"]) == 0
    m1 = read_checkpoint(first / "model.pt")["metadata"]
    assert cli.main(["train", "--config", str(cfg), "--out", str(second), "--quiet",
                     "--init-weights", str(first / "model.pt"), "--max-steps", "2"]) == 0
    m2 = read_checkpoint(second / "last.pt")["metadata"]
    start_row = json.loads((second / "log.json").read_text())[0]  # the starting model's own validation
    assert start_row["epoch"] == 0 and start_row["val_rmse"] == pytest.approx(m1["validation"]["average"], abs=1e-3)
    assert m2["init_weights"]["patches"] == m1["patches_seen_total"] == 48
    assert m2["patches_seen_total"] == 48 + 2 * 8
    assert m2["train_seconds_total"] == pytest.approx(m1["train_seconds_total"] + m2["train_seconds"])
    # the starting weights were loaded: the first step starts from model.pt, not a fresh init
    fresh = tmp_path / "fresh"
    assert cli.main(["train", "--config", str(cfg), "--out", str(fresh), "--quiet", "--max-steps", "1"]) == 0
    warm1 = tmp_path / "warm1"
    assert cli.main(["train", "--config", str(cfg), "--out", str(warm1), "--quiet", "--max-steps", "1",
                     "--init-weights", str(first / "model.pt")]) == 0
    w0, wf, ww = _weights(first / "model.pt"), _weights(fresh / "last.pt"), _weights(warm1 / "last.pt")
    k = next(iter(w0))
    assert (ww[k] - w0[k]).abs().max() < (wf[k] - w0[k]).abs().max()
    # a different model config is refused, naming the option
    cfg.write_text(RESUME_TOML.replace("dim = 16", "dim = 8"))
    assert cli.main(["train", "--config", str(cfg), "--out", str(tmp_path / "bad"), "--quiet",
                     "--init-weights", str(first / "model.pt")]) == 2
    assert "--init-weights" in capsys.readouterr().err


def test_noise_range_variant_draws_log_uniform_sigma():
    from sne.data import sampling

    prm = sampling.TRAIN_VARIANTS["noise_range"].params
    sigmas = []
    for seed in range(300):
        clean, nrm_ref = sampling.make_variant("sphere", "no_noise", 400, seed)
        noisy, nrm = sampling.make_variant("sphere", "noise_range", 400, seed)
        assert np.array_equal(nrm, nrm_ref)  # ground truth stays the clean normal
        diag = np.linalg.norm(clean.max(0) - clean.min(0))
        sigmas.append(np.std(noisy - clean) / diag)
    sigmas = np.array(sigmas)
    clean_frac = np.mean(sigmas == 0)
    assert 0.05 < clean_frac < 0.17
    s = np.log(sigmas[sigmas > 0])
    assert s.min() > np.log(prm["lo"]) - 0.2 and s.max() < np.log(prm["hi"]) + 0.2
    # log-uniform: the mean of log sigma is the midpoint of the log range
    assert abs(s.mean() - 0.5 * (np.log(prm["lo"]) + np.log(prm["hi"]))) < 0.5


def test_train_device_script_dry_run_on_cpu(tmp_path):
    """scripts/train-device.sh with the tiny config on the CPU: the GPU path minus the GPU."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "CONFIG": str(TINY), "DEVICE": "cpu", "MESHES": "", "INIT": "", "OUT": str(tmp_path),
           "MINUTES": "5", "PYTHON": sys.executable, "PYTHONPATH": str(ROOT)}
    # The timeout only guards against a hang: the run takes ~20 s alone, but over 120 s was
    # seen beside a 2-thread evaluation on 2 cores.
    r = subprocess.run(["bash", str(ROOT / "scripts" / "train-device.sh"), "--epochs", "1"], env=env,
                       capture_output=True, text=True, timeout=900, check=False)
    assert r.returncode == 0, r.stderr
    run = tmp_path / "device-run"
    assert json.loads(r.stdout.strip().splitlines()[-1])["epochs"] == 1
    meta = read_checkpoint(run / "last.pt")["metadata"]
    assert meta["device"] == "cpu" and meta["patches_seen_total"] == 160
    assert (run / "model.pt").exists()


def test_sigterm_stops_with_a_resumable_checkpoint(tmp_path):
    """A stretch ended with SIGTERM checkpoints at the next step, so `--resume` loses nothing."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = tmp_path / "resume.toml"
    cfg.write_text(RESUME_TOML.replace("epochs = 4", "epochs = 1000"))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "sne", "train", "--config", str(cfg), "--out", str(out), "--quiet"],
                            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "log.json").exists() and time.time() < deadline:  # an epoch is done: in the loop
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "stopped by SIGTERM" in err and "epoch 1: loss" in err
    state = json.loads(read_checkpoint(out / "last.pt")["train_state"])
    assert state["step"] >= 6 and state["epoch"] < 1000


def test_changed_validation_protocol_rescores_the_best_so_far(tmp_path, capsys):
    """More validation queries on resume: the old best is re-scored under the new protocol, so a
    later epoch replaces best.pt only if it is better under that protocol."""
    cfg = tmp_path / "resume.toml"
    cfg.write_text(RESUME_TOML.replace("epochs = 4", "epochs = 1"))
    out = tmp_path / "run"
    assert cli.main(["train", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    best_before = (out / "best.pt").read_bytes()
    cfg.write_text(RESUME_TOML.replace("epochs = 4", "epochs = 2").replace("val_queries = 10", "val_queries = 25"))
    capsys.readouterr()
    assert cli.main(["train", "--config", str(cfg), "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "validation protocol changed (val_queries 10 -> 25)" in err
    rescored = float(err.split("re-scored as ")[1].split()[0])
    # the re-score is best.pt's validation under 25 queries, computed independently here
    from sne.train import build_clouds, discover_shapes, load_config, validate, validation_queries

    _, tcfg = load_config(cfg)
    clouds = build_clouds(discover_shapes(None, True, tcfg.split_seed)["val"], list(tcfg.val_variants or tcfg.variants),
                          tcfg.val_points, 12345, 0)
    if (out / "best.pt").read_bytes() == best_before:
        model, _ = load_model(out / "best.pt")
        assert validate(model, clouds, validation_queries(clouds, 25, seed=1), "cpu")["average"] == pytest.approx(
            rescored, abs=1e-6)
    # a resume with the same protocol does not re-score
    cfg.write_text(RESUME_TOML.replace("epochs = 4", "epochs = 3").replace("val_queries = 10", "val_queries = 25"))
    assert cli.main(["train", "--config", str(cfg), "--out", str(out), "--resume"]) == 0
    assert "validation protocol changed" not in capsys.readouterr().err
