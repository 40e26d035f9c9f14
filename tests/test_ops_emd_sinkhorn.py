"""Sinkhorn divergence (geomloss): against its plain-Sinkhorn twin, geomloss's own evaluation,
and exact EMD; the ``loss.shape: sinkhorn`` shape loss."""

from __future__ import annotations

import pytest
import torch

from glissando import losses
from glissando.ops import emd, emd_assignment, sinkhorn_divergence, sinkhorn_divergence_naive


def _clouds(seed: int, batch: int, n: int, m: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.rand(batch, n, 3, generator=g, dtype=dtype),
        torch.rand(batch, m, 3, generator=g, dtype=dtype),
    )


def _shape_like(seed: int, batch: int, n: int):
    # A trained decoder's output and its ground truth: two samplings of one sphere, one jittered.
    g = torch.Generator().manual_seed(seed)

    def sphere():
        v = torch.randn(batch, n, 3, generator=g, dtype=torch.float64)
        return 0.5 * v / v.norm(dim=-1, keepdim=True)

    return sphere(), sphere() + 0.01 * torch.randn(batch, n, 3, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("n,m", [(1, 1), (1, 5), (7, 7), (40, 25), (90, 90)])
@pytest.mark.parametrize("blur", [0.1, 0.3])
def test_sinkhorn_matches_plain_sinkhorn_twin_values_and_gradients(n, m, blur):
    # geomloss's eps-scaling with scaling near 1 converges to the fixed-eps Sinkhorn solution
    # (at scaling 0.9 its annealing leaves ~0.4% value and ~12% gradient differences at blur
    # 0.1: measured, docs/ops.md).
    x, y = _clouds(n * 31 + m, 2, n, m)
    xs, ys = x.clone().requires_grad_(), y.clone().requires_grad_()
    xr, yr = x.clone().requires_grad_(), y.clone().requires_grad_()
    fast = sinkhorn_divergence(xs, ys, blur=blur, scaling=0.999)
    ref = sinkhorn_divergence_naive(xr, yr, blur=blur, iterations=1500)
    assert fast.shape == (2,)
    torch.testing.assert_close(fast, ref, rtol=2e-3, atol=1e-5)
    weights = torch.tensor([1.0, 2.0], dtype=torch.float64)
    grads = torch.autograd.grad((fast * weights).sum(), (xs, ys))
    grads_ref = torch.autograd.grad((ref * weights).sum(), (xr, yr))
    for a, b in zip(grads, grads_ref):
        scale = b.abs().max().clamp(min=1e-12)
        assert float((a - b).abs().max() / scale) < 1e-2


def test_sinkhorn_is_geomloss_own_evaluation():
    from geomloss import SamplesLoss

    x, y = _clouds(3, 3, 64, 48, torch.float32)
    for blur, scaling in ((0.01, 0.9), (0.05, 0.5)):
        ours = sinkhorn_divergence(x, y, blur=blur, scaling=scaling)
        theirs = SamplesLoss(
            "sinkhorn", p=1, blur=blur, scaling=scaling, debias=True, backend="tensorized"
        )(x, y)
        torch.testing.assert_close(ours, theirs, rtol=0, atol=0)
        # One cloud pair at a time (geomloss's unbatched (N, 3) form): the same values up to
        # the eps schedule, which starts from the batch's diameter there, the pair's here.
        for b in range(3):
            single = SamplesLoss("sinkhorn", p=1, blur=blur, scaling=scaling, backend="tensorized")
            torch.testing.assert_close(ours[b], single(x[b], y[b]), rtol=1e-3, atol=1e-6)


def test_sinkhorn_approaches_exact_emd_value_and_gradient():
    # Small blur on cube clouds (EMD ~0.1, many times the blur): value within 2% of exact EMD
    # (measured -1.0% / -1.3%), gradient nearly parallel to the exact assignment's (mean unit
    # vectors of the matched pairs; measured cosine 0.92 / 0.88).
    x, y = _clouds(5, 2, 200, 200)
    x = x.requires_grad_()
    value = sinkhorn_divergence(x, y, blur=0.001, scaling=0.95)
    (grad,) = torch.autograd.grad(value.sum(), x)
    exact = emd(x.detach(), y, method="exact")
    relative = (value.detach() - exact).abs() / exact
    assert bool((relative < 0.02).all()), relative
    perm = emd_assignment(x.detach(), y, method="exact")
    diff = x.detach() - torch.gather(y, 1, perm[..., None].expand(-1, -1, 3))
    exact_grad = diff / diff.norm(dim=-1, keepdim=True) / x.shape[1]
    cosine = torch.nn.functional.cosine_similarity(grad.flatten(1), exact_grad.flatten(1))
    assert bool((cosine > 0.8).all()), cosine
    # The entropic bias grows with the blur (-6% at 0.01, -43% at 0.05 here).
    previous = relative
    for blur in (0.01, 0.05):
        blurred = (sinkhorn_divergence(x.detach(), y, blur=blur) - exact).abs() / exact
        assert bool((blurred > previous).all())
        previous = blurred


def test_sinkhorn_identical_clouds_and_errors():
    x, _ = _clouds(0, 2, 30, 30)
    assert float(sinkhorn_divergence(x, x.clone()).abs().max()) < 1e-6
    with pytest.raises(ValueError, match=r"blur must be > 0"):
        sinkhorn_divergence(x, x, blur=0.0)
    with pytest.raises(ValueError, match=r"scaling must be in \(0, 1\)"):
        sinkhorn_divergence(x, x, scaling=1.0)
    with pytest.raises(ValueError, match=r"same batch size, got 2 and 1"):
        sinkhorn_divergence(x, x[:1])
    with pytest.raises(ValueError, match=r"x must have shape \(B, N, 3\)"):
        sinkhorn_divergence(x[0], x[0])
    with pytest.raises(ValueError, match=r"same dtype"):
        sinkhorn_divergence(x, x.float())


def test_sinkhorn_shape_loss():
    assert "sinkhorn" in losses.SHAPE_LOSSES
    losses.LossConfig(shape="sinkhorn")  # accepted
    pred, gt = _clouds(1, 2, 50, 70, torch.float32)
    pred.requires_grad_()
    value = losses.shape_loss(pred, gt, "sinkhorn", "auction")
    torch.testing.assert_close(value, sinkhorn_divergence(pred.detach(), gt))
    (grad,) = torch.autograd.grad(value.sum(), pred)
    assert bool(torch.isfinite(grad).all()) and float(grad.abs().sum()) > 0
