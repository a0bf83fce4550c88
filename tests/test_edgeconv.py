"""EdgeConv and its C++ edge ops against the literal concatenation formula in plain torch."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F_

from sne import _core
from sne.nn.edgeconv import IMPLS, EdgeConv, edge_features, edge_features_torch, gather_max, gather_max_torch


def make_inputs(B, P, k, F, dtype=torch.float64, seed=0, self_loop=True):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(B, P, 3, dtype=dtype, generator=gen)
    f = torch.randn(B, P, F, dtype=dtype, generator=gen)
    graph = torch.randint(0, P, (B, P, k), generator=gen)
    if self_loop:
        graph[:, :, 0] = torch.arange(P)
    return x, f, graph


def literal(x, f, graph, W, b, slope):
    """Straight from the definition, one loop level at a time, no shared helpers."""
    B, P, k = graph.shape
    bi = torch.arange(B)[:, None, None]
    xj, fj = x[bi, graph], f[bi, graph]  # (B, P, k, ·)
    xc = x[:, :, None, :].expand_as(xj)
    fc = f[:, :, None, :].expand_as(fj)
    e = torch.cat([xj - xc, xc, xj, fj, fj - fc], dim=-1)
    z = e @ W.T + b
    z = torch.where(z >= 0, z, slope * z)
    return z.max(dim=2).values


SIZES = [(1, 1, 1, 0), (1, 5, 3, 2), (2, 17, 5, 4), (3, 40, 16, 8), (2, 64, 1, 3)]


@pytest.mark.parametrize("B,P,k,F", SIZES)
def test_edge_features_matches_torch(B, P, k, F):
    x, f, graph = make_inputs(B, P, k, F)
    for workers in (1, 2):
        E = edge_features(x, f, graph, workers=workers)
        assert E.shape == (B, P, k, 9 + 2 * F)
        torch.testing.assert_close(E, edge_features_torch(x, f, graph), rtol=0, atol=0)


@pytest.mark.parametrize("B,P,k,F", SIZES)
def test_gather_max_matches_torch(B, P, k, F):
    x, f, graph = make_inputs(B, P, k, F)
    C = F + 3
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(B, P, C, dtype=torch.float64, generator=gen, requires_grad=True)
    c = torch.randn(B, P, C, dtype=torch.float64, generator=gen, requires_grad=True)
    g = torch.randn(B, P, C, dtype=torch.float64, generator=gen)
    ref = gather_max_torch(a, c, graph)
    ra, rc = torch.autograd.grad(ref, [a, c], g)
    for workers in (1, 2):
        out = gather_max(a, c, graph, workers=workers)
        torch.testing.assert_close(out, ref, rtol=0, atol=0)
        da, dc = torch.autograd.grad(out, [a, c], g)
        torch.testing.assert_close(da, ra)
        torch.testing.assert_close(dc, rc)


def test_gradcheck_edge_features():
    x, f, graph = make_inputs(2, 4, 2, 1)
    x.requires_grad_(True)
    f.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, f: edge_features(x, f, graph, workers=1), (x, f))


def test_gradcheck_gather_max():
    _, _, graph = make_inputs(2, 7, 4, 3)
    gen = torch.Generator().manual_seed(3)
    a = torch.randn(2, 7, 5, dtype=torch.float64, generator=gen, requires_grad=True)
    c = torch.randn(2, 7, 5, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, c: gather_max(a, c, graph, workers=1), (a, c))


def test_gather_max_backward_channel_blocks():
    # B < workers: the backward splits channels between threads.
    _, _, graph = make_inputs(1, 30, 6, 1)
    gen = torch.Generator().manual_seed(4)
    a = torch.randn(1, 30, 48, dtype=torch.float64, generator=gen, requires_grad=True)
    c = torch.zeros(1, 30, 48, dtype=torch.float64)
    g = torch.randn(1, 30, 48, dtype=torch.float64, generator=gen)
    (ref,) = torch.autograd.grad(gather_max_torch(a, c, graph), [a], g)
    for workers in (1, 2, 3):
        (da,) = torch.autograd.grad(gather_max(a, c, graph, workers=workers), [a], g)
        torch.testing.assert_close(da, ref)


@pytest.mark.parametrize("impl", IMPLS)
def test_gradcheck_edgeconv(impl):
    x, f, graph = make_inputs(2, 5, 3, 1)
    torch.manual_seed(0)
    m = EdgeConv(1, 3, impl=impl).double()
    x.requires_grad_(True)
    f.requires_grad_(True)
    # fast_mode checks random projections of the Jacobian: the torch-heavy impls
    # would otherwise need one backward per output element.
    assert torch.autograd.gradcheck(lambda x, f, W, b: _with_params(m, W, b, x, f, graph),
                                    (x, f, m.linear.weight, m.linear.bias), fast_mode=impl != "fused")


def _with_params(m, W, b, x, f, graph):
    return torch.func.functional_call(m, {"linear.weight": W, "linear.bias": b}, (x, f, graph))


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("B,P,k,F,out,slope", [(1, 1, 1, 1, 1, 0.2), (2, 9, 4, 3, 5, 0.0),
                                               (3, 50, 16, 8, 12, 0.2), (2, 33, 7, 0, 6, 0.5)])
def test_edgeconv_matches_literal(impl, dtype, B, P, k, F, out, slope):
    x, f, graph = make_inputs(B, P, k, F, dtype=dtype, seed=B * P + k)
    torch.manual_seed(1)
    m = EdgeConv(F, out, negative_slope=slope, impl=impl).to(dtype)
    W = m.linear.weight.detach().clone().requires_grad_(True)
    b = m.linear.bias.detach().clone().requires_grad_(True)
    xr, fr = x.clone().requires_grad_(True), f.clone().requires_grad_(True)
    ref = literal(xr, fr, graph, W, b, slope)
    g = torch.randn(ref.shape, dtype=dtype, generator=torch.Generator().manual_seed(2))
    ref_grads = torch.autograd.grad(ref, [xr, fr, W, b], g)

    xi, fi = x.clone().requires_grad_(True), f.clone().requires_grad_(True)
    y = m(xi, fi, graph)
    assert y.dtype == dtype and y.shape == (B, P, out)
    grads = torch.autograd.grad(y, [xi, fi, m.linear.weight, m.linear.bias], g)
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(y, ref, **tol)
    for name, a, r in zip("x f W b".split(), grads, ref_grads):
        torch.testing.assert_close(a, r, **tol, msg=lambda s: f"grad {name}: {s}")


def test_impl_switch_keeps_weights():
    x, f, graph = make_inputs(2, 20, 5, 6, dtype=torch.float32)
    m = EdgeConv(6, 8)
    assert m.impl == "fused"
    outs = []
    for impl in IMPLS:
        m.impl = impl
        outs.append(m(x, f, graph))
    for o in outs[1:]:
        torch.testing.assert_close(o, outs[0], rtol=1e-5, atol=1e-5)
    sd = m.state_dict()
    m2 = EdgeConv(6, 8, impl="torch")
    m2.load_state_dict(sd)
    torch.testing.assert_close(m2(x, f, graph), outs[0], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("impl", IMPLS)
def test_noncontiguous_inputs(impl):
    x, f, graph = make_inputs(2, 15, 4, 5)
    # Same values laid out transposed, and a graph seen through a strided view.
    xn = x.transpose(1, 2).contiguous().transpose(1, 2)
    fn = f.transpose(0, 2).contiguous().transpose(0, 2)
    gbig = torch.stack([graph, torch.zeros_like(graph)], dim=-1)
    gn = gbig[..., 0]
    assert not (xn.is_contiguous() or fn.is_contiguous() or gn.is_contiguous())
    m = EdgeConv(5, 3, impl=impl).double()
    torch.testing.assert_close(m(xn, fn, gn), m(x, f, graph), rtol=0, atol=0)
    torch.testing.assert_close(edge_features(xn, fn, gn), edge_features_torch(x, f, graph))
    a = f.clone()
    an = a.transpose(0, 2).contiguous().transpose(0, 2)
    torch.testing.assert_close(gather_max(an, an, gn), gather_max_torch(a, a, graph))


def test_int32_graph_accepted():
    x, f, graph = make_inputs(2, 10, 3, 2)
    m = EdgeConv(2, 4).double()
    torch.testing.assert_close(m(x, f, graph.int()), m(x, f, graph))


def test_bad_graph_indices():
    x, f, graph = make_inputs(2, 10, 3, 2)
    m = EdgeConv(2, 4).double()
    for bad in (10, -1, 1000):
        g = graph.clone()
        g[1, 3, 2] = bad
        for impl in IMPLS:
            m.impl = impl
            with pytest.raises(ValueError, match=r"graph indices must lie in \[0, P\)"):
                m(x, f, g)
        with pytest.raises(ValueError, match="graph indices"):
            edge_features(x, f, g)
        with pytest.raises(ValueError, match="graph indices"):
            gather_max(f, f, g)


def test_core_checks_indices_itself():
    # The C++ kernels must stay memory-safe even when called without the Python checks.
    x, f, graph = make_inputs(2, 10, 3, 2)
    for bad in (10, -1):
        graph[0, 0, 1] = bad
        with pytest.raises(ValueError, match=rf"graph indices must lie in \[0, P\) = \[0, 10\), got {bad}"):
            _core.edge_gather_f64(x.numpy(), f.numpy(), graph.numpy(), 1)
        with pytest.raises(ValueError, match="graph indices must lie"):
            _core.gather_max_f64(torch.cat([f, f], -1).numpy(), graph.numpy(), 1.0, 2)
    with pytest.raises(ValueError, match="must be even"):
        _core.gather_max_f64(x.numpy(), graph.numpy(), 1.0, 1)
    with pytest.raises(ValueError, match="dimension"):
        _core.gather_max_f64(f.numpy(), graph[:1].numpy(), 1.0, 1)
    with pytest.raises(ValueError, match="dimension"):
        _core.edge_gather_backward_f64(np.zeros((2, 10, 3, 12)), graph.numpy(), 2, 1)


@pytest.mark.parametrize("slope", [None, 0.0, 0.2])
def test_gather_max_activation(slope):
    _, _, graph = make_inputs(2, 25, 6, 1)
    gen = torch.Generator().manual_seed(5)
    a = torch.randn(2, 25, 9, dtype=torch.float64, generator=gen, requires_grad=True)
    c = torch.randn(2, 25, 9, dtype=torch.float64, generator=gen, requires_grad=True)
    g = torch.randn(2, 25, 9, dtype=torch.float64, generator=gen)
    ref = gather_max_torch(a, c, graph)
    if slope is not None:
        ref = F_.leaky_relu(ref, slope)
    out = gather_max(a, c, graph, negative_slope=slope)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    for d, r in zip(torch.autograd.grad(out, [a, c], g), torch.autograd.grad(ref, [a, c], g)):
        torch.testing.assert_close(d, r)
    small = (a[:, :8, :4].detach().clone().requires_grad_(True), c[:, :8, :4].detach().clone().requires_grad_(True))
    gs = graph[:, :8] % 8
    assert torch.autograd.gradcheck(lambda a, c: gather_max(a, c, gs, negative_slope=slope, workers=1), small)
    with pytest.raises(ValueError, match="negative_slope"):
        gather_max(a, c, graph, negative_slope=-1.0)


def test_bad_shapes():
    x, f, graph = make_inputs(2, 10, 3, 2)
    m = EdgeConv(2, 4).double()
    with pytest.raises(ValueError, match=r"x must have shape \(B, P, 3\)"):
        m(x[..., :2], f, graph)
    with pytest.raises(ValueError, match="x must have 3 dimensions"):
        m(x[0], f, graph)
    with pytest.raises(ValueError, match="f must have shape"):
        m(x, f[:, :5], graph)
    with pytest.raises(ValueError, match="f must have 2 channels"):
        m(x, torch.cat([f, f], -1), graph)
    with pytest.raises(ValueError, match="graph must have shape"):
        m(x, f, graph[:1])
    with pytest.raises(ValueError, match="graph must have shape"):
        m(x, f, graph[..., 0])
    with pytest.raises(ValueError, match="k >= 1"):
        m(x, f, graph[..., :0])
    with pytest.raises(ValueError, match="non-empty"):
        m(x[:, :0], f[:, :0], graph[:, :0])
    with pytest.raises(ValueError, match="centre must have the shape"):
        gather_max(f, f[..., :1], graph)


def test_bad_dtypes_and_values():
    x, f, graph = make_inputs(2, 10, 3, 2)
    m = EdgeConv(2, 4).double()
    with pytest.raises(TypeError, match="x must be float32 or float64"):
        m(x.half(), f, graph)
    with pytest.raises(TypeError, match="x must be float32 or float64"):
        edge_features(x.long(), f, graph)
    with pytest.raises(TypeError, match="same dtype"):
        m(x, f.float(), graph)
    with pytest.raises(TypeError, match="integer indices"):
        m(x, f, graph.double())
    with pytest.raises(TypeError, match="torch.Tensor"):
        m(x.numpy(), f, graph)
    with pytest.raises(TypeError, match="same dtype"):
        gather_max(f, f.float(), graph)
    xbad = x.clone()
    xbad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        edge_features(xbad, f, graph)
    with pytest.raises(ValueError, match="NaN or inf"):
        gather_max(f, torch.full_like(f, float("inf")), graph)
    with pytest.raises(ValueError, match="workers"):
        edge_features(x, f, graph, workers=0)
    with pytest.raises(ValueError, match="workers"):
        gather_max(f, f, graph, workers=-2)
    with pytest.raises(ValueError, match="impl must be one of"):
        EdgeConv(2, 4, impl="cuda")
    with pytest.raises(ValueError, match="negative_slope"):
        EdgeConv(2, 4, negative_slope=-0.1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("impl", IMPLS)
def test_cuda_falls_back_to_torch(impl):
    x, f, graph = make_inputs(2, 12, 4, 3, dtype=torch.float32)
    m = EdgeConv(3, 5, impl=impl)
    ref = m(x, f, graph)
    out = m.cuda()(x.cuda(), f.cuda(), graph.cuda())
    torch.testing.assert_close(out.cpu(), ref, rtol=1e-4, atol=1e-4)


def test_inference_path_without_argmax():
    # Under no_grad the kernel skips the arg-max bookkeeping; results must not change.
    x, f, graph = make_inputs(3, 30, 8, 5, dtype=torch.float32)
    m = EdgeConv(5, 16)
    y = m(x, f, graph)
    with torch.no_grad():
        y0 = m(x, f, graph)
    torch.testing.assert_close(y0, y.detach(), rtol=0, atol=0)
    arr = torch.cat([f, f], -1).numpy()
    out, arg = _core.gather_max_f32(arr, graph.numpy(), 0.2, 1, False)
    assert arg.shape == (0, 0, 0)
    torch.testing.assert_close(torch.from_numpy(out), F_.leaky_relu(gather_max_torch(f, f, graph), 0.2))


@pytest.mark.parametrize("C", [64, 40, 8, 12])
@pytest.mark.parametrize("slope", [1.0, 0.2])
def test_inference_gather_max_f32_matches_torch(C, slope):
    # Without the arg-max (inference) and C % 8 == 0, float32 takes the AVX2 row kernel
    # where the CPU has it (C = 40: a block of 4 vectors plus one of 1); C = 12 the generic loop.
    _, _, graph = make_inputs(3, 50, 7, 1)
    gen = torch.Generator().manual_seed(C)
    ac = torch.randn(3, 50, 2 * C, generator=gen)
    out, arg = _core.gather_max_f32(ac.numpy(), graph.numpy(), slope, 2, False)
    ref = F_.leaky_relu(gather_max_torch(ac[..., :C], ac[..., C:], graph), slope)
    assert arg.size == 0
    np.testing.assert_allclose(out, ref.numpy(), rtol=0, atol=1e-6)
    bad = graph.clone()
    bad[2, 49, 6] = 50
    with pytest.raises(ValueError, match=r"graph indices must lie in \[0, P\) = \[0, 50\), got 50"):
        _core.gather_max_f32(ac.numpy(), bad.numpy(), slope, 1, False)
