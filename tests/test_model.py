"""SNEtransformer: shapes, invariances, the graph-conv formula, training, checkpoints, shipped weights."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from sne import patches
from sne.data import shapes
from sne.nn.checkpoint import DEFAULT_WEIGHTS, load_model, read_checkpoint, save_checkpoint
from sne.nn.edgeconv import EdgeConv
from sne.nn.model import ModelConfig, SNETransformer, sin_loss

TINY = ModelConfig(patch_size=48, k_graph=8, dim=16, layers=2, heads=2, ffn_ratio=2.0)


def _batch(cfg: ModelConfig, B: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    pts, nrm = shapes.sample_analytic("torus", 3000, rng)
    p = patches.extract(pts, pts[rng.choice(len(pts), B, replace=False)], patch_size=cfg.patch_size)
    g = patches.graph(p.local, k=cfg.k_graph)
    target = patches.to_local(nrm[p.indices], p.rotations)
    return torch.from_numpy(p.local), torch.from_numpy(g), torch.from_numpy(np.ascontiguousarray(target, np.float32))


def test_output_shape_dtype_and_unit_length():
    torch.manual_seed(0)
    net = SNETransformer(TINY).eval()
    x, g, _ = _batch(TINY)
    with torch.no_grad():
        out = net(x, g)
    assert out.shape == x.shape and out.dtype == torch.float32
    torch.testing.assert_close(out.norm(dim=-1), torch.ones(out.shape[:2]), atol=1e-5, rtol=0)


def test_point_order_equivariance():
    # Permuting the points inside a patch (and relabelling its graph) permutes the output the same way.
    torch.manual_seed(1)
    net = SNETransformer(TINY).eval()
    x, g, _ = _batch(TINY, B=2)
    perm = torch.randperm(x.shape[1])
    inv = torch.argsort(perm)
    x_p = x[:, perm]
    g_p = inv[g[:, perm]]
    with torch.no_grad():
        out, out_p = net(x, g), net(x_p, g_p)
    torch.testing.assert_close(out_p, out[:, perm], atol=2e-5, rtol=1e-4)


def _literal_edgeconv(conv: EdgeConv, x, f, g):
    B, P, k = g.shape
    xj = torch.stack([x[b][g[b]] for b in range(B)])  # (B, P, k, 3)
    fj = torch.stack([f[b][g[b]] for b in range(B)])
    xc = x[:, :, None].expand_as(xj)
    fc = f[:, :, None].expand_as(fj)
    e = torch.cat([xj - xc, xc, xj, fj, fj - fc], dim=-1)
    return torch.nn.functional.leaky_relu(conv.linear(e), conv.negative_slope).amax(dim=2)


def test_model_graph_conv_equals_literal_concatenation():
    torch.manual_seed(2)
    net = SNETransformer(TINY).eval()
    x, g, _ = _batch(TINY)
    f = torch.randn(x.shape[0], x.shape[1], TINY.dim)
    for conv, feats in ((net.convs[0], x), (net.convs[1], f)):
        torch.testing.assert_close(conv(x, feats, g), _literal_edgeconv(conv, x, feats, g), atol=1e-5, rtol=1e-4)


def test_sin_loss_is_unoriented_and_zero_at_target():
    n = torch.nn.functional.normalize(torch.randn(5, 7, 3), dim=-1)
    assert sin_loss(n, n).item() < 1e-6
    assert sin_loss(-n, n).item() < 1e-6
    ortho = torch.nn.functional.normalize(torch.cross(n, torch.randn(5, 7, 3), dim=-1), dim=-1)
    assert abs(sin_loss(ortho, n).item() - 1.0) < 1e-5


def test_overfitting_a_tiny_set_drives_the_loss_down():
    torch.manual_seed(3)
    net = SNETransformer(TINY)
    x, g, t = _batch(TINY, B=4, seed=4)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(120):
        loss = sin_loss(net(x, g), t)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.35 * first, (first, loss.item())


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(5)
    net = SNETransformer(TINY).eval()
    path = tmp_path / "m.pt"
    save_checkpoint(path, net, {"note": "round trip"})
    loaded, meta = load_model(path)
    assert meta == {"note": "round trip"}
    assert loaded.config == TINY
    x, g, _ = _batch(TINY)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, g), net(x, g))


def test_checkpoint_rejects_non_checkpoints(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        read_checkpoint(bad)
    torch.save({"a": torch.zeros(1)}, tmp_path / "plain.pt")
    with pytest.raises(ValueError, match="not an sne checkpoint"):
        read_checkpoint(tmp_path / "plain.pt")
    with pytest.raises(FileNotFoundError):
        read_checkpoint(tmp_path / "missing.pt")


def test_config_validation():
    with pytest.raises(ValueError, match="divisible"):
        SNETransformer(ModelConfig(dim=30, heads=4))
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({"dim": 8, "colour": 3})


def test_shipped_weights_are_accurate_on_a_noisy_torus():
    # A real quality bar: the shipped model must beat this on a deterministic
    # analytic shape with known normals (0.6% noise, per-point protocol).
    import sne
    from sne import metrics
    from sne.data import sampling

    assert DEFAULT_WEIGHTS.exists(), "the package must ship sne/weights/default.pt"
    ckpt = read_checkpoint(None)
    meta = ckpt["metadata"]
    for key in ("model_config", "train_config", "data_recipe", "seed", "commit", "train_seconds", "validation"):
        assert key in meta, key
    rng = np.random.default_rng(2024)
    pts, nrm = sampling.make_variant("torus", "med_noise", 40000, rng)
    q = rng.choice(len(pts), 300, replace=False)
    pred = sne.estimate_normals(pts, method="sne", query_indices=q)
    err_sne = metrics.rmse_deg(pred, nrm[q])
    err_pca = metrics.rmse_deg(sne.estimate_normals(pts, method="pca", k=32)[q], nrm[q])
    assert err_sne < 7.0, err_sne  # measured 5.1 for the shipped model; PCA k=128 gets 4.9, k=32 15.7
    assert err_sne < err_pca, (err_sne, err_pca)
