"""The falsifier: sampling and gradient ascent on the exact lambda_max(Q(x)) over X, and the
sound confirmation a counterexample needs (docs/reliability.md): a point is a counterexample
only where a lower bound of lambda_max(Q(x)) by interval arithmetic is positive."""

from __future__ import annotations

import math

import torch

from ccmcert.claims.bounds import lambda_max_lower, q_enclosure_at
from ccmcert.arith.interval import Interval
from ccmcert.model.loop import ClosedLoop

DTYPE = torch.float64
FAR_SHARE = 16  # one sample of an unbounded side in this many lies at x* +- 10^U(0, 12)


def _lambda_chunked(loop: ClosedLoop, x: torch.Tensor, p: torch.Tensor | None, batch: int = 65536) -> torch.Tensor:
    out = []
    with torch.no_grad():
        for s in range(0, x.shape[0], batch):
            out.append(loop.lambda_max(x[s:s + batch], None if p is None else p[s:s + batch]))
    return torch.cat(out) if out else torch.zeros(0, dtype=DTYPE)


def confirmed_lower(loop: ClosedLoop, x: torch.Tensor, p: torch.Tensor | None = None) -> torch.Tensor:
    """A sound lower bound of lambda_max(Q(x)) at the points x (B, n) and parameters p (B, P; None:
    every parameter of the box at once): where it is > 0, x is a counterexample proven by
    interval arithmetic, not a float evaluation that may have cancelled."""
    with torch.no_grad():
        return lambda_max_lower(q_enclosure_at(loop, x, None if p is None else Interval(p, p)))


def parameters_named(plant, p: list | None) -> tuple[str, dict]:
    """A counterexample's parameters for its report: the phrase after "at x = ..." ("" where none
    is uncertain) and the evidence that names them (`counterexample_parameters`)."""
    if p is None:
        return "", {}
    named = dict(zip(plant.parameters, p))
    return f" with the parameters {named}", {"counterexample_parameters": named}


def sample_domain(domain: torch.Tensor, x_star: torch.Tensor, N: int, gen: torch.Generator) -> torch.Tensor:
    """Uniform in a bounded box; an unbounded side samples x* + 10 * Cauchy-like spread (clipped
    at 1e6), and one sample in FAR_SHARE at x* +- 10^U(0, 12), far out."""
    n = domain.shape[0]
    u = torch.rand(N, n, generator=gen, dtype=DTYPE)
    lo, hi = domain[:, 0], domain[:, 1]
    finite = torch.isfinite(lo) & torch.isfinite(hi)
    box = lo + u * (hi - lo)
    if bool(finite.all()):  # a bounded X draws nothing more (its seeded samples are as before)
        return torch.minimum(torch.maximum(box, lo), hi)
    far = torch.rand(N, n, generator=gen, dtype=DTYPE)
    wide = x_star + 10.0 * torch.tan(math.pi * (u - 0.5)).clamp(-1e6, 1e6)
    # far out along the side that is unbounded: up on [lo, inf), down on (-inf, hi], either on R
    way = torch.where(torch.isinf(hi) & ~torch.isinf(lo), 1.0, torch.where(torch.isinf(lo) & ~torch.isinf(hi), -1.0,
                                                                           torch.sign(u - 0.5)))
    out = x_star + way * 10.0 ** (12.0 * far * FAR_SHARE)
    wide = torch.where(far < 1.0 / FAR_SHARE, out, wide)
    x = torch.where(finite, box, wide)
    return torch.minimum(torch.maximum(x, lo), hi)


def sample_boxes(boxes: torch.Tensor, N: int, gen: torch.Generator) -> torch.Tensor:
    """N points in boxes (K, n, 2) picked at random: uniform on bounded sides; on a half-line,
    its finite end plus 10 |Cauchy|; on the whole line, 10 * Cauchy about 0 (clipped at 1e6)."""
    idx = torch.randint(0, boxes.shape[0], (N,), generator=gen)
    lo, hi = boxes[idx, :, 0], boxes[idx, :, 1]
    u = torch.rand(N, boxes.shape[1], generator=gen, dtype=DTYPE)
    spread = 10.0 * torch.tan(0.5 * math.pi * u).clamp(max=1e6)
    x = torch.where(torch.isfinite(hi), lo + u * (hi - lo), lo + spread)
    x = torch.where(torch.isinf(lo) & torch.isfinite(hi), hi - spread, x)
    both = torch.isinf(lo) & torch.isinf(hi)
    x = torch.where(both, 10.0 * torch.tan(math.pi * (u - 0.5)).clamp(-1e6, 1e6), x)
    return torch.minimum(torch.maximum(x, lo), hi)


def falsify(loop: ClosedLoop, domain: torch.Tensor, x_star: torch.Tensor, N: int, seed: int = 0,
            ascent_steps: int = 60, top: int = 256) -> dict:
    """Sample N points of X (and of the parameter box, its corners first), then gradient ascent
    on the exact lambda_max(Q(x)) from the worst `top` of them, projected onto X. Returns the
    worst point found (and its parameters, `worst_p`, where some are uncertain)."""
    gen = torch.Generator().manual_seed(seed)
    x = sample_domain(domain, x_star, max(N, 1), gen)
    p = loop.plant.sample_parameters(x.shape[0], gen)
    lam = _lambda_chunked(loop, x, p)
    k = min(top, x.shape[0])
    idx = torch.topk(lam, k).indices
    p_top = None if p is None else p[idx]
    z = _ascent(loop, x[idx].clone(), p_top, domain, ascent_steps)
    cand = torch.cat([x[idx], z])
    p_c = None if p_top is None else torch.cat([p_top, p_top])
    lam_c = _lambda_chunked(loop, cand, p_c)
    # the float values rank the candidates; the best few are then bounded soundly from below
    order = torch.argsort(lam_c, descending=True)[:64]
    order = order[lam_c[order] > 0]  # a float value <= 0 is never a counterexample (a second guard)
    def pick(j: int) -> list | None:
        return None if p_c is None else p_c[j].tolist()
    if order.numel() == 0:
        j = int(lam_c.argmax())
        return {"samples": int(x.shape[0]), "worst_x": cand[j].tolist(), "worst_p": pick(j),
                "worst_lambda": float(lam_c[j]), "lambda_lower": -math.inf, "counterexample": False}
    low = confirmed_lower(loop, cand[order], None if p_c is None else p_c[order])
    j = int(order[int(low.argmax())]) if bool((low > 0).any()) else int(order[0])
    lower = float(low.max()) if bool((low > 0).any()) else float(low[0])
    return {"samples": int(x.shape[0]), "worst_x": cand[j].tolist(), "worst_p": pick(j), "worst_lambda": float(lam_c[j]),
            "lambda_lower": lower, "counterexample": lower > 0}


def _ascent(loop: ClosedLoop, z: torch.Tensor, p: torch.Tensor | None, domain: torch.Tensor, steps: int) -> torch.Tensor:
    """Projected gradient ascent on lambda_max(Q(x)) from the points z (the parameters held)."""
    z.requires_grad_(True)
    lo, hi = domain[:, 0], domain[:, 1]
    span = torch.where(torch.isfinite(hi - lo), hi - lo, torch.full_like(lo, 20.0))
    opt = torch.optim.Adam([z], lr=1e-2)
    params = [q for q in list(loop.controller.parameters()) + list(loop.metric.parameters())]
    req = [q.requires_grad for q in params]
    for q in params:
        q.requires_grad_(False)
    try:
        for _ in range(steps):
            opt.zero_grad()
            (-loop.lambda_max(z, p).sum()).backward()
            z.grad = z.grad * span  # scale-free steps
            opt.step()
            with torch.no_grad():
                z.copy_(torch.minimum(torch.maximum(z, lo), hi))
    finally:
        for q, r in zip(params, req):
            q.requires_grad_(r)
    return z.detach()
