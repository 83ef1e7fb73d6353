"""c1 and c2 of Theorem 2 (docs/theory.md, section 7): by gridding with Lipschitz constants
(the paper's Proposition 1) and by interval enclosure over cells. Both are sound upper
bounds; callers use the smaller.

    c1 >= 2 rho sup_X lambda_max(M),   c2 >= sup_X lambda_max(Sym[M df/dx])

Grid bound, per coordinate: |h(x) - h(x')| <= sum_k L_k |x_k - x'_k| with
L_k = 2 ||M|| sup_X ||d(df/dx)/dx_k||_F (constant M), so with spacing s_k the bound is
max_grid h + sum_k L_k s_k / 2 (never larger than Proposition 1's L_h tau with
L_h = ||(L_k)||_2, tau the Euclidean covering radius; both are reported). A
coordinate that df/dx does not depend on (L_k = 0) needs a single grid value.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import UNIT
from ccmcert.arith.interval import Interval

DTYPE = torch.float64
MAX_POINTS = 4_000_000


@dataclass(frozen=True)
class GridBoundReport:
    c1: float
    c2: float                    # min of the sound bounds below
    c2_grid: float | None        # Proposition 1 (None: domain unbounded or metric not constant)
    c2_interval: float
    lambda_max_M: float
    grid_shape: list
    spacing: list
    covering_radius: float | None
    lipschitz: list              # per coordinate L_k
    lipschitz_h: float | None    # Proposition 1's L_h
    grid_max: float | None       # max over the grid of h
    grid_argmax: list | None
    S_M: float
    S_df: float | None
    rho: float

    def to_dict(self) -> dict:
        return asdict(self)


def _active_dims(dyn, domain: torch.Tensor, metric) -> list[bool]:
    """Coordinates on which df/dx (or the metric) can vary over the domain. Where df/dx
    is not smooth (|.| or sign: d2f/dx2 misses its jumps) every coordinate counts."""
    if not dyn.smooth:
        return [True] * dyn.n
    H = dyn.hessian_box(Interval(domain[None, :, 0], domain[None, :, 1]))
    mag = H.mag[0]  # [i, j, k]
    active = [(bool((mag[:, :, k] > 0).any())) for k in range(dyn.n)]
    return [a or v for a, v in zip(active, metric.varies_along().tolist())]


def _axis_counts(domain: torch.Tensor, active: list[bool], resolution: int, max_points: int) -> list[int]:
    """Grid points (or cells) per coordinate: one on the coordinates df/dx does not vary with
    (and on unbounded sides), on the others as many as `resolution` allows with the product at
    most `max_points`, one at least (so the budget holds for any number of states)."""
    n = domain.shape[0]
    act = [k for k in range(n) if active[k] and math.isfinite(float(domain[k, 1] - domain[k, 0]))]
    counts = [1] * n
    if not act:
        return counts
    base = 1
    while base < resolution and (base + 1) ** len(act) <= max_points:
        base += 1
    total = base ** len(act)
    for k in act:  # what the budget leaves: one more point on the first coordinates
        counts[k] = base
        if base < resolution and total // base * (base + 1) <= max_points:
            counts[k] = base + 1
            total = total // base * (base + 1)
    return counts


def _cells(domain: torch.Tensor, counts: list[int]) -> list[torch.Tensor]:
    """Cell edges per coordinate; consecutive cells share their edges exactly and the ends are
    the domain's (torch.linspace's ends are exact), so the cells cover the domain."""
    return [torch.linspace(float(domain[k, 0]), float(domain[k, 1]), c + 1, dtype=DTYPE) if c > 1
            else domain[k].clone() for k, c in enumerate(counts)]


def _points(domain: torch.Tensor, counts: list[int]) -> tuple[list[torch.Tensor], list[float]]:
    """Grid points per coordinate and a covering half-spacing h_k: every x of the domain lies
    within h_k of a grid point in coordinate k (with the rounding of the grid's positions)."""
    axes, half = [], []
    for k, c in enumerate(counts):
        lo, hi = float(domain[k, 0]), float(domain[k, 1])
        finite = math.isfinite(lo) and math.isfinite(hi)
        if c > 1:
            axes.append(torch.linspace(lo, hi, c, dtype=DTYPE))
            half.append(0.5 * (hi - lo) / (c - 1) + 4 * UNIT * max(abs(lo), abs(hi)))
        else:
            axes.append(torch.tensor([0.5 * (lo + hi) if finite else 0.0], dtype=DTYPE))
            half.append(0.5 * (hi - lo) + 4 * UNIT * max(abs(lo), abs(hi)) if finite else math.inf)
    return axes, half


def _sym_lambda_upper(S: Interval) -> torch.Tensor:
    """Upper bound of lambda_max over a symmetric interval matrix: lambda_max(mid) + ||rad||_inf."""
    mid, rad = S.mid, S.rad
    mid = 0.5 * (mid + mid.transpose(-1, -2))
    finite = torch.isfinite(mid).flatten(-2).all(-1) & torch.isfinite(rad).flatten(-2).all(-1)
    mid = torch.where(finite[..., None, None], mid, torch.zeros_like(mid))  # an unbounded enclosure: +inf below
    lam = torch.linalg.eigvalsh(mid)[..., -1]
    n = mid.shape[-1]
    slack = 16 * n * UNIT * mid.flatten(-2).norm(dim=-1) + 1e-300
    out = lam + slack + rad.sum(-1).max(-1).values
    return torch.where(finite & ~torch.isnan(out), out, torch.full_like(out, math.inf))


def c2_batch(dyn, metric, lo: torch.Tensor, hi: torch.Tensor) -> tuple[float, list]:
    """max over one batch of boxes [lo, hi] of an upper bound of lambda_max(Sym[M df/dx]), by
    interval arithmetic (outward rounded, so degenerate boxes give sound point values even where
    the products cancel), and the box where it is attained."""
    with torch.no_grad():
        box = Interval(lo, hi)
        MD = metric.enclose(box).times(dyn.jacobian_box(box))
        ub = _sym_lambda_upper(iv.sym(MD))
        i = int(ub.argmax())
        return float(ub[i]), box.lo[i].tolist()


def _c2_over_boxes(dyn, metric, lows: torch.Tensor, highs: torch.Tensor, batch: int,
                   spread=None) -> tuple[float, list | None]:
    """`c2_batch` over all the boxes, batch by batch (on workers where `spread` is given: the same
    batches, combined in the same order, so the same result), and its maximum."""
    chunks = [(lows[s:s + batch], highs[s:s + batch]) for s in range(0, lows.shape[0], batch)]
    parts = spread(chunks) if spread is not None and len(chunks) > 1 else \
        [c2_batch(dyn, metric, lo, hi) for lo, hi in chunks]
    best, arg = -math.inf, None
    for value, at in parts:
        if value > best:
            best, arg = value, at
    return best, arg


def grid_bound(dyn, metric, rho: float, domain: torch.Tensor | None = None, resolution: int = 201,
               batch: int | None = None, max_points: int = MAX_POINTS, spread=None) -> GridBoundReport:
    """c1 and c2 over the domain by both methods (docs/theory.md, section 7), each grid within
    `max_points` points or cells, evaluated in batches of about 2^22 matrix entries (on worker
    processes with `spread`, from ccmcert.parallel.parallel.Backend.grid_spread)."""
    domain = dyn.domain if domain is None else domain
    n = dyn.n
    batch = batch or max(1, min(65536, 2**22 // (n * n)))
    active = _active_dims(dyn, domain, metric)
    counts = _axis_counts(domain, active, resolution, max_points)
    lam_M = metric.eig_bounds(domain, dyn)[1]
    c1 = 2.0 * rho * lam_M * (1 + 4 * UNIT)

    edges = _cells(domain, counts)
    lows = torch.cartesian_prod(*[e[:-1] for e in edges]).reshape(-1, n)
    highs = torch.cartesian_prod(*[e[1:] for e in edges]).reshape(-1, n)
    c2_int, _ = _c2_over_boxes(dyn, metric, lows, highs, batch, spread)

    # Grid with Lipschitz constants (Proposition 1): bounded domain, constant metric, smooth
    # df/dx (a jump of |.| or sign has zero second derivative in CasADi's graph). The grid
    # values are enclosed like the cells, on degenerate boxes: a float evaluation of
    # Sym[M df/dx] can cancel terms far larger than its result, and no relative allowance on
    # the result covers that.
    axes, half = _points(domain, counts)
    rep = dict(c2_grid=None, covering_radius=None, lipschitz_h=None, grid_max=None, grid_argmax=None, S_df=None)
    lips = [0.0] * n
    if metric.fixed() is not None and dyn.smooth and bool(torch.isfinite(domain).all()):
        whole = Interval(domain[None, :, 0], domain[None, :, 1])
        H = dyn.hessian_box(whole).mag[0]  # [i, j, k]
        lips = [2.0 * lam_M * float(H[:, :, k].square().sum().sqrt()) * (1 + 8 * n * n * UNIT) for k in range(n)]
        S_df = float(dyn.jacobian_box(whole).mag[0].square().sum().sqrt())
        pts = torch.cartesian_prod(*axes).reshape(-1, n)
        best, arg = _c2_over_boxes(dyn, metric, pts, pts, batch, spread)
        slack = sum(L * h for L, h in zip(lips, half) if L > 0)
        bound = best + slack
        rep.update(c2_grid=bound * (1 + 8 * UNIT) + 1e-300 if bound > 0 else bound * (1 - 8 * UNIT) + 1e-300,
                   covering_radius=math.sqrt(sum(h * h for h, L in zip(half, lips) if L > 0)),
                   lipschitz_h=math.sqrt(sum(L * L for L in lips)), grid_max=best, grid_argmax=arg, S_df=S_df)
    c2 = c2_int if rep["c2_grid"] is None else min(c2_int, rep["c2_grid"])
    return GridBoundReport(c1=c1, c2=c2, c2_interval=c2_int, lambda_max_M=lam_M,
                           grid_shape=[len(a) for a in axes], spacing=[2.0 * h for h in half], lipschitz=lips,
                           S_M=lam_M, rho=rho, **rep)
