"""The falsifier: sampling and gradient ascent on the exact lambda_max(Q(x)) over X, and the
sound confirmation a counterexample needs (docs/reliability.md): a point is a counterexample
only where a lower bound of lambda_max(Q(x)) by interval arithmetic is positive."""

from __future__ import annotations

import math

import torch

from .bounds import lambda_max_lower, q_enclosure_at
from .loop import ClosedLoop

DTYPE = torch.float64


def _lambda_chunked(loop: ClosedLoop, x: torch.Tensor, batch: int = 65536) -> torch.Tensor:
    out = []
    with torch.no_grad():
        for s in range(0, x.shape[0], batch):
            out.append(loop.lambda_max(x[s:s + batch]))
    return torch.cat(out) if out else torch.zeros(0, dtype=DTYPE)


def confirmed_lower(loop: ClosedLoop, x: torch.Tensor) -> torch.Tensor:
    """A sound lower bound of lambda_max(Q(x)) at the points x (B, n): where it is > 0, x is a
    counterexample proven by interval arithmetic, not a float evaluation that may have cancelled."""
    with torch.no_grad():
        return lambda_max_lower(q_enclosure_at(loop, x))


def sample_domain(domain: torch.Tensor, x_star: torch.Tensor, N: int, gen: torch.Generator) -> torch.Tensor:
    """Uniform in a bounded box; an unbounded side samples x* + 10 * Cauchy-like spread."""
    n = domain.shape[0]
    u = torch.rand(N, n, generator=gen, dtype=DTYPE)
    lo, hi = domain[:, 0], domain[:, 1]
    finite = torch.isfinite(lo) & torch.isfinite(hi)
    box = lo + u * (hi - lo)
    wide = x_star + 10.0 * torch.tan(math.pi * (u - 0.5)).clamp(-1e6, 1e6)
    x = torch.where(finite, box, wide)
    return torch.minimum(torch.maximum(x, lo), hi)


def falsify(loop: ClosedLoop, domain: torch.Tensor, x_star: torch.Tensor, N: int, seed: int = 0,
            ascent_steps: int = 60, top: int = 256) -> dict:
    """Sample N points of X, then gradient ascent on the exact lambda_max(Q(x)) from the
    worst `top` of them, projected onto X. Returns the worst point found."""
    gen = torch.Generator().manual_seed(seed)
    x = sample_domain(domain, x_star, max(N, 1), gen)
    lam = _lambda_chunked(loop, x)
    k = min(top, x.shape[0])
    idx = torch.topk(lam, k).indices
    z = x[idx].clone().requires_grad_(True)
    lo, hi = domain[:, 0], domain[:, 1]
    span = torch.where(torch.isfinite(hi - lo), hi - lo, torch.full_like(lo, 20.0))
    opt = torch.optim.Adam([z], lr=1e-2)
    params = [p for p in list(loop.controller.parameters()) + list(loop.metric.parameters())]
    req = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        for _ in range(ascent_steps):
            opt.zero_grad()
            (-loop.lambda_max(z).sum()).backward()
            z.grad = z.grad * span  # scale-free steps
            opt.step()
            with torch.no_grad():
                z.copy_(torch.minimum(torch.maximum(z, lo), hi))
    finally:
        for p, r in zip(params, req):
            p.requires_grad_(r)
    cand = torch.cat([x[idx], z.detach()])
    lam_c = _lambda_chunked(loop, cand)
    # the float values rank the candidates; the best few are then bounded soundly from below
    order = torch.argsort(lam_c, descending=True)[:64]
    order = order[lam_c[order] > 0]  # a float value <= 0 is never a counterexample (a second guard)
    if order.numel() == 0:
        j = int(lam_c.argmax())
        return {"samples": int(x.shape[0]), "worst_x": cand[j].tolist(), "worst_lambda": float(lam_c[j]),
                "lambda_lower": -math.inf, "counterexample": False}
    low = confirmed_lower(loop, cand[order])
    j = int(order[int(low.argmax())]) if bool((low > 0).any()) else int(order[0])
    lower = float(low.max()) if bool((low > 0).any()) else float(low[0])
    return {"samples": int(x.shape[0]), "worst_x": cand[j].tolist(), "worst_lambda": float(lam_c[j]),
            "lambda_lower": lower, "counterexample": lower > 0}


