"""Sinkhorn divergence between point clouds: geomloss's debiased entropic OT, the well-kept
alternative to the assignment-based EMD (docs/ops.md, "Sinkhorn divergence").

Convention (matching :func:`glissando.ops.emd`): uniform weights 1/N and 1/M, Euclidean (not
squared) ground cost ``|x_i - y_j|`` (geomloss ``p=1``), entropic temperature ``eps = blur``
(input units). With ``OT_eps(a, b) = min_pi <pi, C> + eps KL(pi | a x b)`` over couplings pi of
the two uniform measures,

    S_eps(x, y) = OT_eps(x, y) - OT_eps(x, x) / 2 - OT_eps(y, y) / 2

which is >= 0, 0 for identical clouds, and tends to the EMD (the 1-Wasserstein distance of the
uniform measures) as blur -> 0; N and M may differ. geomloss solves it by eps-scaling (eps from
the clouds' diameter down to blur, multiplied by ``scaling`` in (0, 1) per step: closer to 1 is
slower and more accurate) on the tensorized backend (dense (B, N, M) cost matrices: no KeOps
needed), and differentiates it through its dual potentials.
"""

from __future__ import annotations

import torch

from glissando.ops._checks import check_points, check_same_batch

#: Defaults of :func:`sinkhorn_divergence` (input units; docs/ops.md gives the measurements).
SINKHORN_BLUR = 0.01
SINKHORN_SCALING = 0.9


def _check(x: torch.Tensor, y: torch.Tensor, blur: float, scaling: float) -> None:
    check_points("x", x)
    check_points("y", y)
    check_same_batch("x", x, "y", y)
    if x.dtype != y.dtype:
        raise ValueError(f"x and y must have the same dtype, got {x.dtype} and {y.dtype}")
    if not blur > 0:
        raise ValueError(f"blur must be > 0 (the entropic temperature, input units), got {blur}")
    if not 0 < scaling < 1:
        raise ValueError(f"scaling must be in (0, 1) (eps-scaling ratio), got {scaling}")


def sinkhorn_divergence(
    x: torch.Tensor,
    y: torch.Tensor,
    blur: float = SINKHORN_BLUR,
    scaling: float = SINKHORN_SCALING,
) -> torch.Tensor:
    """Debiased Sinkhorn divergence ``S_eps(x, y)`` per cloud pair (geomloss, tensorized).

    Args:
        x: (B, N, 3) float tensor.
        y: (B, M, 3) float tensor, same dtype and device (M may differ from N).
        blur: entropic temperature eps in input units (> 0); the bias against EMD grows with
            it.
        scaling: geomloss's eps-scaling ratio in (0, 1).

    Returns:
        (B,) in input units, differentiable w.r.t. x and y. Memory: a few (B, N, M) tensors
        in x's dtype (B=32, N=M=2048, float32: docs/ops.md).
    """
    from geomloss import SamplesLoss

    _check(x, y, blur, scaling)
    loss = SamplesLoss(
        "sinkhorn", p=1, blur=blur, scaling=scaling, debias=True, backend="tensorized"
    )
    return loss(x, y)


def _entropic_ot(x: torch.Tensor, y: torch.Tensor, eps: float, iterations: int) -> torch.Tensor:
    """``OT_eps`` of the uniform measures on x (B, N, 3) and y (B, M, 3) by plain log-domain
    Sinkhorn at fixed eps (no scaling), in float64; the value is the dual ``<a, f> + <b, g>``
    with each potential the soft c-transform of the other, detached one, over costs whose
    second argument is detached (so that the gradient is the envelope theorem's: x_i receives
    ``sum_j pi_ij grad_x C(x_i, y_j)``, y_j its mirror)."""
    cost = torch.cdist(x, y.detach())  # (B, N, M)
    cost_t = torch.cdist(y, x.detach())  # (B, M, N)
    log_a = -torch.log(torch.tensor(float(x.shape[1]), dtype=x.dtype))
    log_b = -torch.log(torch.tensor(float(y.shape[1]), dtype=x.dtype))

    def softmin(c: torch.Tensor, potential: torch.Tensor, log_w: torch.Tensor) -> torch.Tensor:
        # -eps log sum_j w_j exp((potential_j - c_ij) / eps), over the last axis
        return -eps * torch.logsumexp(log_w + (potential[:, None, :] - c) / eps, dim=2)

    with torch.no_grad():
        c = cost.detach()
        g = torch.zeros(y.shape[:2], dtype=x.dtype, device=x.device)
        for _ in range(iterations):
            f = softmin(c, g, log_b)
            g = softmin(c.transpose(1, 2), f, log_a)
    f_final = softmin(cost, g, log_b)
    g = softmin(cost_t, f, log_a)
    f = f_final
    return f.mean(dim=1) + g.mean(dim=1)


def sinkhorn_divergence_naive(
    x: torch.Tensor, y: torch.Tensor, blur: float, iterations: int = 2000
) -> torch.Tensor:
    """Reference twin of :func:`sinkhorn_divergence`: ``OT_eps(x, y) - OT_eps(x, x) / 2 -
    OT_eps(y, y) / 2`` from plain fixed-eps Sinkhorn iterations in float64 (slow for small blur:
    convergence needs ~diameter / blur iterations); (B,) in x's dtype."""
    _check(x, y, blur, 0.5)
    xd, yd = x.double(), y.double()
    value = (
        _entropic_ot(xd, yd, blur, iterations)
        - 0.5 * _entropic_ot(xd, xd, blur, iterations)
        - 0.5 * _entropic_ot(yd, yd, blur, iterations)
    )
    return value.to(x.dtype)
