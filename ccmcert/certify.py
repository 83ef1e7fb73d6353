"""Verdicts: the branch-and-bound region check (the default), the leaf re-check of a
stored proof, the falsifier, the corrected Theorem 2 check, and the certified region
of attraction. Every function returns a `Report`; none prints.

A verdict is CERTIFIED (every leaf of a partition of X has lambda_max(Q) <= -delta,
or Theorem 2's rows all hold), FALSIFIED (a point x in X with lambda_max(Q(x)) > 0,
given), or UNKNOWN (budget spent, or a sufficient test failed without a counterexample).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from . import interval as iv
from .bounds import bytes_per_box, lambda_max_lower, q_enclosure_at, q_upper_bound
from .enclosures import algorithm1
from .loop import ClosedLoop
from .errors import ConfigError
from .gridbound import grid_bound
from ._rounding import UNIT
from .interval import Interval

DTYPE = torch.float64
CERTIFIED, FALSIFIED, UNKNOWN = "CERTIFIED", "FALSIFIED", "UNKNOWN"
DEFAULT_MAX_MEMORY = 4 << 30  # bytes the verifier may use (--max-memory)
MAX_BATCH = 1024  # boxes per torch call: larger batches leave the cache (measured 1.3-1.9x slower per box at 8192)


def plan_batch(loop: ClosedLoop, max_boxes: int, max_memory: int | None = None) -> int:
    """Boxes per torch call such that the search fits in `max_memory` bytes: the stored
    boxes of a level (at most `max_boxes`, three copies while splitting, plus one margin
    each) take their share first, the batch's working memory the rest. Refuses up front,
    with what to change, when even one box does not fit."""
    n = loop.plant.n
    max_memory = max_memory or DEFAULT_MAX_MEMORY
    store = max_boxes * (3 * 2 * n * 8 + 16)
    per_box = bytes_per_box(loop)
    free = max_memory - store - (256 << 20)  # interpreter, torch and the model itself
    if free < per_box:
        raise ConfigError(f"the verifier needs about {(store + per_box + (256 << 20)) >> 20} MiB for "
                          f"certificate.max_boxes = {max_boxes} boxes of a {n}-state system, over the limit of "
                          f"{max_memory >> 20} MiB: raise --max-memory or lower certificate.max_boxes")
    return int(max(1, min(MAX_BATCH, free // per_box)))


class NullProgress:
    """Progress is passed in; the default does nothing."""

    def start(self, total: float | None = None, description: str = "") -> None: ...
    def update(self, completed: float | None = None, **fields) -> None: ...
    def stop(self) -> None: ...


@dataclass
class Proof:
    """A partition of X as a split tree: one bit per node in breadth-first order
    (1 = bisected, 0 = leaf), the side bisected at each split node, and each leaf's bound."""

    bits: np.ndarray        # uint8 of 0/1, one per node
    margins: np.ndarray     # float64, lambda_max(Q) upper bound of each leaf, in leaf order
    dims: np.ndarray        # uint8, the side bisected at each split node, in node order

    @property
    def n_leaves(self) -> int:
        return int(self.margins.shape[0])


@dataclass
class Report:
    verdict: str
    method: str
    rho: float
    reason: str
    evidence: dict = field(default_factory=dict)
    counterexample: list | None = None
    counterexample_lambda: float | None = None
    proof: Proof | None = None
    roa: dict | None = None
    seconds: float = 0.0

    @property
    def certified(self) -> bool:
        return self.verdict == CERTIFIED

    def to_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k != "proof"}
        if self.proof is not None:
            d["proof"] = {"nodes": int(self.proof.bits.shape[0]), "leaves": self.proof.n_leaves,
                          "worst_leaf_bound": float(self.proof.margins.max()) if self.proof.n_leaves else None}
        return d


# --------------------------------------------------------------- the partition


def split(boxes: torch.Tensor, dims: torch.Tensor) -> torch.Tensor:
    """Bisect each box (N, n, 2) along its side dims[i]. Children in order: lower half,
    upper half. The decoder of a proof calls this with the recorded dims."""
    idx = torch.arange(boxes.shape[0])
    mid = 0.5 * (boxes[idx, dims, 0] + boxes[idx, dims, 1])
    lower, upper = boxes.clone(), boxes.clone()
    lower[idx, dims, 1] = mid
    upper[idx, dims, 0] = mid
    return torch.stack([lower, upper], dim=1).reshape(-1, *boxes.shape[1:])


def choose_splits(loop: ClosedLoop, boxes: torch.Tensor, scale: torch.Tensor, batch: int,
                  rule: str = "best", rohn_above: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The side to bisect for each failing box, its children and their bounds.

    `best` tries every side and keeps the one whose worse child has the smaller bound
    (ties to the widest scaled side): it costs n bound evaluations per box instead of
    one, and stops the search from splitting coordinates the bound does not depend on.
    `widest` bisects the widest scaled side. Either way the chosen sides are recorded in
    the proof, so the re-check does not depend on the rule."""
    N, n = boxes.shape[0], boxes.shape[1]
    width = (boxes[:, :, 1] - boxes[:, :, 0]) / scale
    widest = width.argmax(dim=1)  # lowest index on ties
    if rule == "widest" or n == 1:
        kids = split(boxes, widest)
        return widest, kids, _bounds_chunked(loop, kids, batch, rohn_above)
    scores, kid_ubs = [], []
    for k in range(n):
        dims = torch.full((N,), k, dtype=torch.long)
        ub = _bounds_chunked(loop, split(boxes, dims), batch, rohn_above).reshape(N, 2)
        # a side of zero width cannot be split; prefer the widest side on equal scores
        score = torch.where(boxes[:, k, 1] > boxes[:, k, 0], ub.max(dim=1).values, torch.full((N,), math.inf, dtype=DTYPE))
        scores.append(score)
        kid_ubs.append(ub)
    S = torch.stack(scores, dim=1)  # (N, n)
    S = torch.where(torch.isnan(S), torch.full_like(S, math.inf), S)
    best = S.min(dim=1, keepdim=True).values
    tie = S <= best  # sides achieving the best score
    dims = torch.where(tie, width, torch.full_like(width, -1.0)).argmax(dim=1)
    dims = torch.where(torch.isinf(best[:, 0]), widest, dims)
    ubs = torch.stack(kid_ubs, dim=1)[torch.arange(N), dims]  # (N, 2)
    return dims, split(boxes, dims), ubs.reshape(-1)


def _as_interval(boxes: torch.Tensor) -> Interval:
    return Interval(boxes[:, :, 0], boxes[:, :, 1])


def _bounds_chunked(loop: ClosedLoop, boxes: torch.Tensor, batch: int, rohn_above: float = 0.0) -> torch.Tensor:
    out = []
    with torch.no_grad():
        for s in range(0, boxes.shape[0], batch):
            out.append(q_upper_bound(loop, _as_interval(boxes[s:s + batch]), rohn_above=rohn_above))
    return torch.cat(out) if out else torch.zeros(0, dtype=DTYPE)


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


def _volume(boxes: torch.Tensor, scale: torch.Tensor) -> float:
    return float(((boxes[:, :, 1] - boxes[:, :, 0]) / scale).prod(dim=1).sum())


def region_search(loop: ClosedLoop, domain: torch.Tensor, delta: float, max_boxes: int, max_depth: int,
                  batch: int | None = None, progress=None, time_limit: float | None = None,
                  keep_failed: int = 4096, should_stop=lambda: False, max_memory: int | None = None,
                  split_rule: str = "best") -> Report:
    """Branch and bound over sub-boxes of `domain` (n, 2) (docs/theory.md, section 5),
    within `max_memory` bytes (see `plan_batch`)."""
    progress = progress or NullProgress()
    batch = min(batch or MAX_BATCH, plan_batch(loop, max_boxes, max_memory))
    t0 = time.time()
    scale = (domain[:, 1] - domain[:, 0]).clamp(min=1e-300)
    level = domain[None].clone()
    bits: list[np.ndarray] = []
    margins: list[np.ndarray] = []
    examined, depth, certified_vol = 0, 0, 0.0
    worst_box, worst_bound = None, -math.inf
    progress.start(1.0, "verifying")
    level_ub = None
    dims_all: list[np.ndarray] = []
    while level.shape[0]:
        ub = _bounds_chunked(loop, level, batch, -delta) if level_ub is None else level_ub
        examined += level.shape[0]
        ok = ub <= -delta
        fail = ~ok
        certified_vol += _volume(level[ok], scale)
        margins.append(ub[ok].numpy())
        failing = level[fail]
        if failing.shape[0]:
            i = int(ub[fail].argmax())
            worst_box, worst_bound = failing[i].tolist(), float(ub[fail][i])
            centres = failing.mean(dim=2)
            lam = _lambda_chunked(loop, centres)
            suspect = torch.nonzero(lam > 0).flatten()
            if suspect.numel():
                low = confirmed_lower(loop, centres[suspect])
                if bool((low > 0).any()):
                    j = int(low.argmax())
                    x = centres[suspect[j]]
                    return Report(FALSIFIED, "box", loop.rho,
                                  f"lambda_max(Q(x)) >= {float(low[j]):.6g} > 0 at x = {x.tolist()} (a sound lower "
                                  f"bound): the closed loop does not contract at rate {loop.rho} there",
                                  evidence={"boxes": examined, "depth": depth, "lambda_lower": float(low[j])},
                                  counterexample=x.tolist(), counterexample_lambda=float(lam[suspect[j]]),
                                  seconds=time.time() - t0)
        progress.update(certified_vol, boxes=examined, depth=depth, pending=int(failing.shape[0]))
        over_time = (time_limit is not None and time.time() - t0 > time_limit) or should_stop()
        if failing.shape[0] and (examined + 2 * failing.shape[0] > max_boxes or depth >= max_depth or over_time):
            progress.stop()
            why = ("the time limit (or an interruption)" if over_time else f"the box budget ({max_boxes})"
                   if examined + 2 * failing.shape[0] > max_boxes else f"the depth limit ({max_depth})")
            order = torch.argsort(ub[fail], descending=True)[:keep_failed]
            return _unknown(loop, why, examined, depth, certified_vol, worst_box, worst_bound,
                            failing[order], delta, t0)
        bits.append(fail.to(torch.uint8).numpy())
        if failing.shape[0]:
            dims, level, level_ub = choose_splits(loop, failing, scale, batch, split_rule, -delta)
            dims_all.append(dims.to(torch.uint8).numpy())
        else:
            level = failing
        depth += 1
    progress.stop()
    proof = Proof(np.concatenate(bits), np.concatenate(margins),
                  np.concatenate(dims_all) if dims_all else np.zeros(0, dtype=np.uint8))
    return Report(CERTIFIED, "box", loop.rho,
                  f"every one of {proof.n_leaves} leaf boxes covering X has lambda_max(Q) <= -{delta:g}",
                  evidence={"boxes": examined, "leaves": proof.n_leaves, "depth": depth, "delta": delta,
                            "worst_leaf_bound": float(proof.margins.max()), "certified_fraction": 1.0},
                  proof=proof, seconds=time.time() - t0)


def _unknown(loop, why, examined, depth, vol, worst_box, worst_bound, open_boxes, delta, t0) -> Report:
    r = Report(UNKNOWN, "box", loop.rho,
               f"{why} was reached with boxes still open: {100 * vol:.2f}% of X certified, the worst open box has "
               f"lambda_max(Q) <= {worst_bound:.4g}. Try more training (train.rounds or --time-limit), a smaller "
               "rho, a smaller domain, or a larger certificate.max_boxes.",
               evidence={"boxes": examined, "depth": depth, "certified_fraction": vol, "worst_box": worst_box,
                         "worst_bound": worst_bound, "open_boxes": int(open_boxes.shape[0]), "delta": delta},
               seconds=time.time() - t0)
    r.open_boxes = open_boxes  # for the learner: where to train next (not serialized)
    return r


def decode_leaves(bits: np.ndarray, dims: np.ndarray, domain: torch.Tensor, max_nodes: int):
    """Regenerate the leaves of a split tree, level by level: yields (N, n, 2) tensors.
    Raises ValueError if the bits and sides do not describe a finished tree of X."""
    n = domain.shape[0]
    level = domain[None].clone()
    pos, dpos = 0, 0
    total, n_dims = int(bits.shape[0]), int(dims.shape[0])
    if total > max_nodes:
        raise ValueError(f"the proof has {total} nodes, over the limit {max_nodes}")
    if bits.size and int(bits.max()) > 1:
        raise ValueError("the proof's split bits are not 0 or 1")
    if dims.size and int(dims.max()) >= n:
        raise ValueError(f"the proof names a side {int(dims.max())} of a {n}-state box")
    while level.shape[0]:
        k = level.shape[0]
        if pos + k > total:
            raise ValueError("the proof's split tree ends early: some boxes have no bit")
        b = torch.from_numpy(bits[pos:pos + k].astype(bool))
        pos += k
        yield level[~b]
        s = int(b.sum())
        if dpos + s > n_dims:
            raise ValueError("the proof records fewer split sides than split nodes")
        d = torch.from_numpy(dims[dpos:dpos + s].astype(np.int64))
        dpos += s
        level = split(level[b], d) if s else level[:0]
    if pos != total:
        raise ValueError(f"the proof's split tree has {total - pos} bits left over")
    if dpos != n_dims:
        raise ValueError(f"the proof records {n_dims - dpos} split sides too many")


def recheck_leaves(loop: ClosedLoop, domain: torch.Tensor, proof: Proof, delta: float, batch: int | None = None,
                   max_nodes: int = 50_000_000, tolerance: float = 1e-9, progress=None,
                   max_memory: int | None = None) -> Report:
    """Re-check a stored proof without searching: decode the leaves (which partition X
    by construction), recompute each leaf's bound, require <= -delta, and compare with
    the recorded margins."""
    progress = progress or NullProgress()
    t0 = time.time()
    batch = min(batch or MAX_BATCH, plan_batch(loop, int(proof.bits.shape[0]), max_memory))
    got: list[torch.Tensor] = []
    worst, worst_box, failed = -math.inf, None, 0
    progress.start(float(proof.n_leaves), "re-checking leaves")
    try:
        for leaves in decode_leaves(proof.bits, proof.dims, domain, max_nodes):
            ub = _bounds_chunked(loop, leaves, batch, -delta)
            got.append(ub)
            bad = ub > -delta
            failed += int(bad.sum())
            if ub.numel() and float(ub.max()) > worst:
                i = int(ub.argmax())
                worst, worst_box = float(ub[i]), leaves[i].tolist()
            progress.update(float(sum(t.numel() for t in got)))
    except ValueError as exc:
        progress.stop()
        return Report(UNKNOWN, "box", loop.rho, f"the stored proof is malformed: {exc}", seconds=time.time() - t0)
    progress.stop()
    new = torch.cat(got).numpy() if got else np.zeros(0)
    ev = {"leaves": int(new.shape[0]), "nodes": int(proof.bits.shape[0]), "delta": delta,
          "worst_leaf_bound": worst, "failed_leaves": failed}
    if new.shape[0] != proof.n_leaves:
        return Report(UNKNOWN, "box", loop.rho,
                      f"the proof records {proof.n_leaves} leaf margins but its tree has {new.shape[0]} leaves",
                      evidence=ev, seconds=time.time() - t0)
    if failed:
        return Report(UNKNOWN, "box", loop.rho,
                      f"{failed} of {new.shape[0]} leaves fail lambda_max(Q) <= -{delta:g} on re-check "
                      f"(worst {worst:.4g} on box {worst_box}); `verify --search` looks again",
                      evidence=ev, seconds=time.time() - t0)
    diff = np.abs(new - proof.margins)
    mismatch = ~(diff <= tolerance * (1.0 + np.abs(new)))  # NaN in the file counts as a mismatch
    ev["max_margin_disagreement"] = float(diff.max()) if diff.size else 0.0
    if mismatch.any():
        return Report(UNKNOWN, "box", loop.rho,
                      f"field proof.margins disagrees with the recomputation on {int(mismatch.sum())} leaves "
                      f"(max difference {float(diff.max()):.3g}): the file was altered or made by another build",
                      evidence=ev, seconds=time.time() - t0)
    return Report(CERTIFIED, "box", loop.rho,
                  f"all {new.shape[0]} stored leaves re-checked: lambda_max(Q) <= -{delta:g} on each, and they partition X",
                  evidence=ev, proof=proof, seconds=time.time() - t0)


# ----------------------------------------------------------------- falsifier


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
    low = confirmed_lower(loop, cand[order])
    j = int(order[int(low.argmax())]) if bool((low > 0).any()) else int(order[0])
    lower = float(low.max()) if bool((low > 0).any()) else float(low[0])
    return {"samples": int(x.shape[0]), "worst_x": cand[j].tolist(), "worst_lambda": float(lam_c[j]),
            "lambda_lower": lower, "counterexample": lower > 0}


# --------------------------------------------------------------- Theorem 2


# Grid size behind the c1, c2 that a certificate file records and verify recomputes: fine for
# Theorem 2, whose verdict rests on them; coarse for the box method, where they are only reported.
RECORD_GRID_POINTS = {"thm2": 1_000_000, "box": 100_000}
RECORD_GRID_WORK = {"thm2": 10**9, "box": 2_000_000}  # points x n^2: the box method's c1, c2 are only reported


def record_grid_points(method: str, n: int) -> int:
    """The grid budget behind the c1, c2 a certificate records (and verify recomputes)."""
    method = method if method in RECORD_GRID_POINTS else "thm2"
    return max(1, min(RECORD_GRID_POINTS[method], RECORD_GRID_WORK[method] // (n * n)))


def theorem2_numbers(loop: ClosedLoop, domain: torch.Tensor, resolution: int = 201,
                     max_points: int = RECORD_GRID_POINTS["thm2"]) -> dict:
    """The quantities of Theorem 2 (docs/theory.md, section 4): Algorithm 1's bounds of du/dx,
    element-wise bounds [L, U] of Y = M g du/dx + Mdot / 2 over X, and c1, c2."""
    dyn, ctrl, metric = loop.plant, loop.controller, loop.metric
    with torch.no_grad():
        du = algorithm1(ctrl)
        gdu = iv.matmul_point(dyn.g, du)
        whole = Interval(domain[None, :, 0], domain[None, :, 1])
        me = metric.enclose(whole, loop.flow_box(whole))
        Y = me.plus_mdot(me.times(gdu), 0.5)
        gb = grid_bound(dyn, metric, loop.rho, domain, resolution, max_points=max_points)
    n = dyn.n
    return {"L": Y.lo.reshape(n, n), "U": Y.hi.reshape(n, n), "du_L": du.lo, "du_U": du.hi, "c1": gb.c1, "c2": gb.c2, "grid_bound": gb}


def theorem2(loop: ClosedLoop, domain: torch.Tensor, resolution: int = 201, numbers: dict | None = None) -> Report:
    """The corrected Theorem 2: Q < 0 on X if for every row i
    2 U_ii + sum_{j != i} max(|L_ij + L_ji|, |U_ij + U_ji|) + c1 + c2 < 0."""
    t0 = time.time()
    n, m = loop.plant.n, loop.plant.m
    nums = numbers or theorem2_numbers(loop, domain, resolution)
    L, U, c1, c2, gb = nums["L"], nums["U"], nums["c1"], nums["c2"], nums["grid_bound"]
    sL, sU = L + L.T, U + U.T
    off = torch.maximum(sL.abs(), sU.abs())
    off = off - torch.diag(off.diagonal())
    rows = 2.0 * U.diagonal() + off.sum(1) + c1 + c2
    rows = rows + 8 * (n + 4) * UNIT * (2.0 * U.diagonal().abs() + off.sum(1) + abs(c1) + abs(c2))
    evidence = {"c1": c1, "c2": c2, "eta": -(c1 + c2), "rows": rows.tolist(), "grid_bound": gb.to_dict()}
    if bool(torch.isfinite(rows).all()) and bool((rows < 0).all()):
        scope = "all of R^n" if not bool(torch.isfinite(domain).any()) else "X"
        return Report(CERTIFIED, "thm2", loop.rho,
                      f"Theorem 2 holds on {scope}: every row 2 U_ii + sum_j max(|L_ij+L_ji|, |U_ij+U_ji|) + c1 + c2 < 0 "
                      f"(worst row {float(rows.max()):.4g}, c1 = {c1:.4g}, c2 = {c2:.4g})",
                      evidence=evidence, seconds=time.time() - t0)
    failing = [i for i in range(n) if not (float(rows[i]) < 0)]
    reason = (f"Theorem 2 does not hold: rows {failing} are >= 0 (worst {float(rows.max()):.4g}; "
              f"c1 = {c1:.4g}, c2 = {c2:.4g}, c1 + c2 = {c1 + c2:.4g})")
    if m < n and c1 + c2 >= 0:
        reason += (f". No training can fix this: the system is under-actuated (m = {m} < n = {n}), so "
                   "Sym[M g du/dx] has a zero eigenvalue (for d in the kernel of du/dx, d^T Sym[M g du/dx] d = 0) "
                   "and Mdot(x*) = 0, so the Gershgorin rows cannot all be negative while c1 + c2 >= 0. "
                   "Theorem 2 certifies such a system only when its open loop already contracts in M "
                   "(c1 + c2 < 0). Use certificate.method: box, which certifies a region instead.")
        evidence["structural_limit"] = True
    return Report(UNKNOWN, "thm2", loop.rho, reason, evidence=evidence, seconds=time.time() - t0)
