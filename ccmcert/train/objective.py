"""The region objective of training (docs/theory.md, section 8.1): besides contraction on X,
a constant metric M and the controller are trained so that the certified ellipsoid
E = {(x - x*)' M (x - x*) <= c} is large:

- the shape term, -log vol(E at c_X(M)) with c_X(M) = min_i h_i^2 / (M^-1)_ii the largest
  level inside X (h the distances from x* to X's faces): scale free, it rounds M towards the
  ellipsoid that fills X instead of a thin one;
- the input term, the mean relative excess of u over U, (u_j - hi_j)_+ / ubar_j and
  (lo_j - u_j)_+ / ubar_j, at sampled points inside E at c_X(M): where it is zero on the
  samples, the inputs do not cut the level below c_X.

Nothing here certifies: the verifier and ccmcert.region.limits decide the region, and training keeps
the state whose certified region is the largest.
"""

from __future__ import annotations

import math

import torch

from ccmcert.region.limits import input_cap
from ccmcert.model.loop import ClosedLoop

DTYPE = torch.float64
Tensor = torch.Tensor
SHAPE_WEIGHT = 0.05
INPUT_WEIGHT = 1.0


def domain_level(M: Tensor, domain: Tensor, x_star: Tensor) -> Tensor:
    """c_X(M), differentiable in M."""
    h = torch.minimum(x_star - domain[:, 0], domain[:, 1] - x_star)
    return (h.square() / torch.linalg.inv(M).diagonal()).min()


def log_volume(M: Tensor, level: Tensor) -> Tensor:
    """log vol(E) up to the unit ball's constant: (n/2) log c - (1/2) log det M."""
    n = M.shape[0]
    return 0.5 * n * torch.log(level) - 0.5 * torch.logdet(M)


def in_ellipsoid(M: Tensor, level: Tensor, x_star: Tensor, k: int, gen: torch.Generator) -> Tensor:
    """k points uniform in E (no gradient: where to look, not what to move)."""
    n = M.shape[0]
    with torch.no_grad():
        L = torch.linalg.cholesky(torch.linalg.inv(M))
        z = torch.randn(k, n, generator=gen, dtype=DTYPE)
        r = torch.rand(k, 1, generator=gen, dtype=DTYPE) ** (1.0 / n)
        z = z / z.norm(dim=-1, keepdim=True) * r
        return x_star + math.sqrt(float(level)) * z @ L.T


def input_excess(loop: ClosedLoop, x: Tensor) -> Tensor:
    """The mean relative excess of u(x) over the limits (module docstring)."""
    U, u_star = loop.plant.input_bounds, loop.plant.u_star
    ubar = torch.minimum(u_star - U[:, 0], U[:, 1] - u_star)
    u = loop.controller(x)
    return (torch.relu(u - U[:, 1]) / ubar + torch.relu(U[:, 0] - u) / ubar).sum(-1).mean()


def region_loss(loop: ClosedLoop, k: int, gen: torch.Generator) -> tuple[Tensor, dict]:
    """The shape and input terms (module docstring) for a constant metric, and their values."""
    plant = loop.plant
    M = loop.metric.fixed()
    level = domain_level(M, plant.domain, plant.x_star)
    if not bool(torch.isfinite(level)):  # an unbounded X: the level the input search looks up to
        ctrl = loop.controller
        level = torch.tensor(input_cap(M, ctrl.K, ctrl.u_star, plant.input_bounds), dtype=DTYPE) \
            if plant.input_bounds is not None else level
    shape = -log_volume(M, level)
    loss = SHAPE_WEIGHT * shape
    stats = {"log_volume": float(-shape.detach())}
    if plant.input_bounds is not None:
        x = in_ellipsoid(M, level.detach(), plant.x_star, k, gen)
        excess = input_excess(loop, x)
        loss = loss + INPUT_WEIGHT * excess
        stats["input_excess"] = float(excess.detach())
    return loss, stats
