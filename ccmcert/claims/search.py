"""Branch and bound over sub-boxes of the domain (docs/theory.md, section 5.3), and the
re-check of a stored proof (section 5.4).

The search asks a list of obligations (ccmcert.claims.obligations) for a bound on every box of a
level, through an evaluator: a box whose every bound reaches its threshold is a leaf; at the
centres of the others each obligation may refute the claim (a proven counterexample:
FALSIFIED); the rest are bisected along the side whose worse child scores best, until none is
left (CERTIFIED, with the proof) or a budget is spent (UNKNOWN, with the open boxes).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from ccmcert.errors import ConfigError
from ccmcert.claims.obligations import InProcess, Obligation
from ccmcert.claims.proof import Proof, Tree, centres, leaves, shares, single_root, split, unbounded
from ccmcert.claims.report import CERTIFIED, FALSIFIED, UNKNOWN, Obstruction, Report
from ccmcert.run import DEFAULT_MAX_MEMORY, NullProgress

DTYPE = torch.float64
Tensor = torch.Tensor
MAX_BATCH = 1024  # boxes per torch call: larger batches leave the cache (docs/performance.md, Constants)
REFUTE_BATCH = 65536
MAX_NODES = 50_000_000  # nodes a stored proof may have
INTERPRETER_BYTES = 256 << 20  # the interpreter, torch and the model itself
RECHECK_GROUP = 16384  # leaves the re-check hands an evaluator in one call (several levels' leaves together)
MAX_ASPECT = 16  # `best` cuts no side thinner than 1/16 of the box's widest side (shares of the domain)


@dataclass(frozen=True)
class Budget:
    """How far a search may go."""

    max_boxes: int
    max_depth: int
    time_limit: float | None = None
    max_memory: int | None = None
    keep_failed: int = 4096     # open boxes returned to the learner on UNKNOWN
    split_rule: str = "best"    # best | widest


def store_bytes(n: int, max_boxes: int) -> int:
    """The stored boxes of a level: at most `max_boxes`, three copies while splitting, plus one margin each."""
    return max_boxes * (3 * 2 * n * 8 + 16)


def plan_batch(obligations: Sequence[Obligation], n: int, max_boxes: int, max_memory: int | None = None) -> int:
    """Boxes per torch call such that the search fits in `max_memory` bytes: the stored
    boxes of a level (at most `max_boxes`, three copies while splitting, plus one margin
    each) take their share first, the batch's working memory the rest. Refuses up front,
    with what to change, when even one box does not fit."""
    max_memory = max_memory or DEFAULT_MAX_MEMORY
    store = store_bytes(n, max_boxes)
    per_box = sum(ob.bytes_per_box() for ob in obligations)
    free = max_memory - store - INTERPRETER_BYTES
    if free < per_box:
        raise ConfigError(f"the verifier needs about {(store + per_box + INTERPRETER_BYTES) >> 20} MiB for "
                          f"certificate.max_boxes = {max_boxes} boxes of a {n}-state system, over the limit of "
                          f"{max_memory >> 20} MiB: raise --max-memory or lower certificate.max_boxes")
    return int(max(1, min(MAX_BATCH, free // per_box)))


def _scores(obligations: Sequence[Obligation], b: Tensor) -> Tensor:
    """(N, K) bounds -> (N,) the score the split choice minimises: the single obligation's bound,
    or the largest excess over its threshold among several."""
    if b.shape[1] == 1:
        return b[:, 0]
    th = torch.tensor([ob.threshold for ob in obligations], dtype=DTYPE)
    return (b - th).max(dim=1).values


def _passes(obligations: Sequence[Obligation], b: Tensor) -> Tensor:
    ok = torch.ones(b.shape[0], dtype=torch.bool)
    for k, ob in enumerate(obligations):
        ok &= b[:, k] <= ob.threshold
    return ok


def split_sides(obligations: Sequence[Obligation], n: int) -> Tensor:
    """(n,) bool: the sides the search may cut, those some obligation's bound depends on
    (`varies_along`); every side where an obligation does not say, or where none is named."""
    sides = torch.zeros(n, dtype=torch.bool)
    for ob in obligations:
        along = getattr(ob, "varies_along", None)
        if along is None:
            return torch.ones(n, dtype=torch.bool)
        sides |= along()
    return sides if bool(sides.any()) else torch.ones(n, dtype=torch.bool)


def choose_splits(obligations, evaluator, boxes: Tensor, domain: Tensor, rule: str = "best",
                  sides: Tensor | None = None) -> tuple:
    """The side to bisect for each failing box, its children and their bounds (N, K).

    `best` tries every side and keeps the one whose worse child has the smaller score
    (ties to the widest scaled side): it costs n bound evaluations per box instead of
    one, and stops the search from splitting coordinates the bound does not depend on.
    It looks one cut ahead only, so a side whose halves each bound as badly as the whole
    (theta in [-a, a] for cos theta) is never chosen while another side's cut gains a little:
    a side already MAX_ASPECT times thinner than the box's widest tried side is not cut again
    (the measurements that chose 16 are in docs/theory.md 5.3).
    `widest` bisects the widest side, measured as its share of the domain's (`proof.shares`).
    Only the `sides` the bounds depend on are tried (`split_sides`; all by default): cutting
    another leaves both children with the parent's bound. Either way the chosen sides are
    recorded in the proof, so the re-check does not depend on the rule."""
    N, n = boxes.shape[0], boxes.shape[1]
    sides = torch.ones(n, dtype=torch.bool) if sides is None else sides
    width = torch.where(sides, shares(boxes, domain), torch.full((N, n), -1.0, dtype=DTYPE))
    widest = width.argmax(dim=1)  # lowest index on ties
    tried = [k for k in range(n) if bool(sides[k])]
    if rule == "widest" or len(tried) == 1:
        kids = split(boxes, widest)
        return widest, kids, evaluator.bounds(obligations, kids)
    scores, kid_bounds = [torch.full((N,), math.inf, dtype=DTYPE)] * n, [None] * n
    cut = torch.cat([split(boxes, torch.full((N,), k, dtype=torch.long)) for k in tried])
    every = evaluator.bounds(obligations, cut)  # one call: full batches of every side's children
    for k, b in zip(tried, every.split(2 * N)):  # (2N, K) each
        s = _scores(obligations, b).reshape(N, 2)
        # a side of zero width cannot be split; prefer the widest side on equal scores
        scores[k] = torch.where(boxes[:, k, 1] > boxes[:, k, 0], s.max(dim=1).values,
                                torch.full((N,), math.inf, dtype=DTYPE))
        kid_bounds[k] = b.reshape(N, 2, -1)
    untried = torch.full_like(kid_bounds[tried[0]], math.nan)
    kid_bounds = [untried if kb is None else kb for kb in kid_bounds]
    S = torch.stack(scores, dim=1)  # (N, n)
    S = torch.where(torch.isnan(S), torch.full_like(S, math.inf), S)
    thin = width * MAX_ASPECT < width.max(dim=1, keepdim=True).values  # never the widest side
    S = torch.where(thin, torch.full_like(S, math.inf), S)
    best = S.min(dim=1, keepdim=True).values
    tie = S <= best  # sides achieving the best score
    dims = torch.where(tie, width, torch.full_like(width, -1.0)).argmax(dim=1)
    dims = torch.where(torch.isinf(best[:, 0]), widest, dims)
    chosen = torch.stack(kid_bounds, dim=1)[torch.arange(N), dims]  # (N, 2, K)
    return dims, split(boxes, dims), chosen.reshape(2 * N, -1)


def _volume(boxes: Tensor, domain: Tensor) -> float:
    """The boxes' share of the domain (Cauchy mass on unbounded sides, `proof.shares`)."""
    return float(shares(boxes, domain).prod(dim=1).sum())


def _refute(obligations: Sequence[Obligation], x: Tensor) -> tuple[int, int, float] | None:
    """(obligation, point index, lower bound) of the strongest proven violation at the points x, if any."""
    best = None
    for k, ob in enumerate(obligations):
        for s in range(0, x.shape[0], REFUTE_BATCH):
            low = ob.refute(x[s:s + REFUTE_BATCH])
            excess = low - ob.refuted_above
            if bool((excess > 0).any()):
                j = int(excess.argmax())
                if best is None or float(low[j]) > best[2]:
                    best = (k, s + j, float(low[j]))
    return best


@dataclass
class _Search:
    """The state of one search (private to `search`)."""

    obligations: Sequence[Obligation]
    domain: Tensor
    budget: Budget
    evaluator: object
    rho: float
    t0: float = field(default_factory=lambda: time.time())  # read through the module (tests move it)
    examined: int = 0
    depth: int = 0
    certified: float = 0.0
    worst_box: list | None = None
    worst_bound: float = -math.inf
    unbounded_leaves: int = 0
    sides: Tensor | None = None  # the sides worth cutting (split_sides)
    split_rate: float = 0.0  # seconds the last level's split choice took per failing box
    bits: list = field(default_factory=list)
    dims: list = field(default_factory=list)
    margins: list = field(default_factory=list)

    def report(self, verdict, reason: str, **kw) -> Report:
        return Report(verdict, "box", self.rho, reason, seconds=time.time() - self.t0, **kw)

    def falsified(self, k: int, x: Tensor, low: float) -> Report:
        ob = self.obligations[k]
        reason, value = ob.violation(x, low)
        return self.report(FALSIFIED, reason,
                           evidence={"boxes": self.examined, "depth": self.depth, "lambda_lower": low,
                                     "obligation": ob.name},
                           counterexample=x.tolist(), counterexample_lambda=value)

    def out_of_budget(self, failing: Tensor, scores: Tensor, why: str, timed: bool = False) -> Report:
        order = torch.argsort(scores, descending=True)[:self.budget.keep_failed]
        open_boxes = failing[order]
        return self.report(UNKNOWN, f"{why} was reached with boxes still open: {_percent_down(self.certified)} of X "
                           f"certified, the worst open box has {_worst(self.obligations)} <= {self.worst_bound:.4g}. "
                           "Try more "
                           "training (train.rounds or --time-limit), a smaller rho, a smaller domain, or a larger "
                           "certificate.max_boxes.",
                           evidence={"boxes": self.examined, "depth": self.depth, "certified_fraction": self.certified,
                                     "worst_box": self.worst_box, "worst_bound": self.worst_bound,
                                     "open_boxes": int(open_boxes.shape[0]), "out_of_time": timed,
                                     **_summary(self.obligations)},
                           open_boxes=open_boxes)

    def stuck(self, failing: Tensor, b: Tensor) -> Report | None:
        """UNKNOWN at once where an obligation says no split of the open boxes can finish (an
        unbounded box with a bound no cut improves: its `unfinishable`, where it has one)."""
        why = None
        for k, ob in enumerate(self.obligations):
            hook = getattr(ob, "unfinishable", None)
            why = None if hook is None else hook(failing, b[:, k], self.sides)
            if why is not None:
                break
        if why is None:
            return None
        return self.report(UNKNOWN, why.reason, evidence={"boxes": self.examined, "depth": self.depth,
                                                          "certified_fraction": self.certified,
                                                          "unbounded_failure": True, **_summary(self.obligations)},
                           open_boxes=failing[:self.budget.keep_failed], unbounded_failure=True,
                           obstruction=None if why.obstruction is None else Obstruction(why.obstruction))

    def proof(self) -> Proof:
        margins = np.concatenate(self.margins) if self.margins else np.zeros((0, len(self.obligations)))
        tree = Tree(np.concatenate(self.bits), np.concatenate(self.dims) if self.dims else np.zeros(0, dtype=np.uint8),
                    {ob.name: margins[:, k].copy() for k, ob in enumerate(self.obligations)})
        return single_root(tree)


def _percent_down(fraction: float) -> str:
    """A fraction as a percentage rounded down to 2 decimals (never 100.00% while a box is open)."""
    return f"{math.floor(fraction * 1e4) / 100:.2f}%"


RESERVED = frozenset({"boxes", "leaves", "depth", "nodes", "roots", "certified_fraction", "worst_box", "worst_bound",
                      "worst_leaf_bound", "open_boxes", "failed_leaves", "max_margin_disagreement", "lambda_lower",
                      "obligation", "unbounded_failure", "unbounded_leaves", "out_of_time"})  # the search's own evidence


def _summary(obligations) -> dict:
    """The plain fields the obligations state in a report's evidence (contraction: its delta);
    an obligation may not restate the search's own fields."""
    out = {}
    for ob in obligations:
        fields = ob.summary()
        if set(fields) & RESERVED:
            raise ValueError(f"the obligation {ob.name!r} states evidence the search states itself: "
                             f"{sorted(set(fields) & RESERVED)}")
        out.update(fields)
    return out


def checked(obligations: Sequence[Obligation]) -> Sequence[Obligation]:
    """The obligations of a claim: at least one, each under its own name (the proof keys every
    leaf's bounds by it, so two of one name would leave one of them unrecorded)."""
    names = [ob.name for ob in obligations]
    if not names:
        raise ValueError("a claim needs at least one obligation")
    if len(set(names)) != len(names):
        raise ValueError(f"two obligations share a name: {names}")
    return obligations


def _worst(obligations) -> str:
    """What a box's score is, for reports: the one obligation's quantity, or the largest excess."""
    return obligations[0].quantity if len(obligations) == 1 else "the largest excess of a bound over its threshold"


def _claims(obligations) -> str:
    return " and ".join(ob.claim() for ob in obligations)


def _why_stop(st: _Search, failing: int, should_stop: Callable[[], bool]) -> tuple[str | None, bool]:
    """Why the search stops before splitting `failing` boxes (None: it goes on), and whether the
    clock (or an interruption) stopped it. The time limit counts the split choice ahead, at the
    last level's rate per box: a level of a wide system can take minutes, and the clock is read
    only between levels."""
    b = st.budget
    used, ahead = time.time() - st.t0, st.split_rate * failing
    if (b.time_limit is not None and used > b.time_limit) or should_stop():
        return "the time limit (or an interruption)", True
    if b.time_limit is not None and used + ahead > b.time_limit:
        return (f"the time limit ({b.time_limit:g} s: the next split choice, about {ahead:.0f} s at the last "
                f"level's rate, would end past it)"), True
    if st.examined + 2 * failing > b.max_boxes:
        return f"the box budget ({b.max_boxes})", False
    if st.depth >= b.max_depth:
        return f"the depth limit ({b.max_depth})", False
    return None, False


def search(obligations: Sequence[Obligation], domain: Tensor, budget: Budget, rho: float = math.nan, evaluator=None,
           progress=None, should_stop: Callable[[], bool] = lambda: False) -> Report:
    """Branch and bound over sub-boxes of `domain` (n, 2) (module docstring), within
    `budget.max_memory` bytes (see `plan_batch`). `rho` is only stated in the report (the rate
    of the certificate it belongs to); the obligations carry everything the bounds use."""
    progress, obligations = progress or NullProgress(), checked(obligations)
    if evaluator is None:
        evaluator = InProcess(plan_batch(obligations, domain.shape[0], budget.max_boxes, budget.max_memory))
    st = _Search(obligations, domain, budget, evaluator, rho, sides=split_sides(obligations, domain.shape[0]))
    level, level_b = domain[None].clone(), None
    progress.start(1.0, "verifying")
    try:
        while level.shape[0]:
            b = evaluator.bounds(obligations, level) if level_b is None else level_b
            st.examined += level.shape[0]
            ok = _passes(obligations, b)
            st.certified += _volume(level[ok], st.domain)
            st.unbounded_leaves += int(unbounded(level[ok]).sum())
            st.margins.append(b[ok].numpy())
            failing, scores = level[~ok], _scores(obligations, b[~ok])
            if failing.shape[0]:
                i = int(scores.argmax())
                st.worst_box, st.worst_bound = failing[i].tolist(), float(scores[i])
                found = _refute(obligations, centres(failing))
                if found is not None:
                    return st.falsified(found[0], centres(failing[found[1]][None])[0], found[2])
                stuck = st.stuck(failing, b[~ok])  # after the refutation: a counterexample says more
                if stuck is not None:
                    return stuck
            progress.update(st.certified, boxes=st.examined, depth=st.depth, pending=int(failing.shape[0]))
            why, timed = _why_stop(st, failing.shape[0], should_stop) if failing.shape[0] else (None, False)
            if why is not None:
                return st.out_of_budget(failing, scores, why, timed)
            st.bits.append((~ok).to(torch.uint8).numpy())
            if failing.shape[0]:
                t_split = time.time()
                dims, level, level_b = choose_splits(obligations, evaluator, failing, st.domain, budget.split_rule,
                                                     st.sides)
                st.split_rate = (time.time() - t_split) / failing.shape[0]
                st.dims.append(dims.to(torch.uint8).numpy())
            else:
                level = failing
            st.depth += 1
    finally:
        progress.stop()
    proof = st.proof()
    worst = float(proof.margins(obligations[0].name).max())
    return _unbounded_note(
        st.report(CERTIFIED, f"every one of {proof.n_leaves} leaf boxes covering X has {_claims(obligations)}; "
                  "the leaves partition X", proof=proof,
                  evidence={"boxes": st.examined, "leaves": proof.n_leaves, "depth": st.depth,
                            **_summary(obligations), "worst_leaf_bound": worst, "certified_fraction": 1.0}),
        domain, st.unbounded_leaves)


# ------------------------------------------------------------------ re-check


def _groups(levels, size: int):
    """Consecutive levels of leaves (tree index, boxes), gathered until they hold `size` boxes."""
    group, count = [], 0
    for _, boxes in levels:
        group.append(boxes)
        count += boxes.shape[0]
        if count >= size:
            yield group
            group, count = [], 0
    if group:
        yield group


def recheck(obligations: Sequence[Obligation], domain: Tensor, proof: Proof, rho: float, tolerance: float = 1e-9,
            evaluator=None, progress=None, max_memory: int | None = None, max_nodes: int = MAX_NODES) -> Report:
    """Re-check a stored proof without searching: decode the leaves (which partition X by
    construction), recompute every obligation's bound on each, require its threshold, and
    compare with the recorded margins."""
    progress, obligations = progress or NullProgress(), checked(obligations)
    t0 = time.time()
    if evaluator is None:
        evaluator = InProcess(plan_batch(obligations, domain.shape[0], proof.n_nodes, max_memory))
    got, worst, worst_box, failed, open_ = [], -math.inf, None, 0, 0
    progress.start(float(proof.n_leaves), "re-checking leaves")
    try:
        for group in _groups(leaves(proof, domain, max_nodes), RECHECK_GROUP):
            every = evaluator.bounds(obligations, torch.cat(group))  # one call: full batches across levels
            for boxes, b in zip(group, every.split([g.shape[0] for g in group])):
                got.append(b)
                open_ += int(unbounded(boxes).sum())
                failed += int((~_passes(obligations, b)).sum())
                s = _scores(obligations, b)
                if s.numel() and float(s.max()) > worst:
                    i = int(s.argmax())
                    worst, worst_box = float(s[i]), boxes[i].tolist()
            progress.update(float(sum(t.shape[0] for t in got)))
    except (ValueError, KeyError) as exc:
        return Report(UNKNOWN, "box", rho, f"the stored proof is malformed: {exc}", seconds=time.time() - t0)
    finally:
        progress.stop()
    new = torch.cat(got).numpy() if got else np.zeros((0, len(obligations)))
    return _unbounded_note(_recheck_verdict(obligations, proof, new, failed, worst, worst_box, rho, tolerance, t0),
                           domain, open_)


def _unbounded_note(report: Report, domain: Tensor, n_unbounded: int) -> Report:
    """On an unbounded X, a certified re-check says how many leaves are unbounded and what X is."""
    if not n_unbounded or not report.certified:
        return report
    what = " = R^n" if bool(torch.isinf(domain).all()) else ""
    return dataclasses.replace(report, reason=f"{report.reason}{what}, {n_unbounded} of them unbounded",
                               evidence={**report.evidence, "unbounded_leaves": n_unbounded})


def _recheck_verdict(obligations, proof: Proof, new: np.ndarray, failed: int, worst: float, worst_box, rho: float,
                     tolerance: float, t0: float) -> Report:
    ev = {"leaves": int(new.shape[0]), "nodes": proof.n_nodes, "roots": len(proof.trees), **_summary(obligations),
          "worst_leaf_bound": worst, "failed_leaves": failed}

    def unknown(reason: str) -> Report:
        return Report(UNKNOWN, "box", rho, reason, evidence=ev, seconds=time.time() - t0)

    if new.shape[0] != proof.n_leaves:
        return unknown(f"the proof records {proof.n_leaves} leaves but its trees have {new.shape[0]}")
    if failed:
        return unknown(f"{failed} of {new.shape[0]} leaves fail {_claims(obligations)} on re-check "
                       f"(worst {worst:.4g} on box {worst_box}); `verify --search` looks again")
    diff = np.zeros(0)
    for k, ob in enumerate(obligations):
        try:
            rec = proof.margins(ob.name)
        except KeyError:
            return unknown(f"field proof.margins has no bounds of the obligation {ob.name}")
        if rec.shape != new[:, k].shape:
            return unknown(f"field proof.margins of {ob.name} has {rec.shape[0]} entries for {new.shape[0]} leaves")
        diff = np.concatenate([diff, np.abs(new[:, k] - rec)])
        mismatch = ~(np.abs(new[:, k] - rec) <= tolerance * (1.0 + np.abs(new[:, k])))  # NaN counts as a mismatch
        if mismatch.any():
            ev["max_margin_disagreement"] = float(np.nanmax(diff)) if np.isfinite(diff).any() else math.inf
            return unknown(f"field proof.margins disagrees with the recomputation on {int(mismatch.sum())} leaves "
                           f"(max difference {float(np.abs(new[:, k] - rec).max()):.3g}): the file was altered or "
                           "made by another build")
    unknown_names = sorted({k for t in proof.trees for k in t.margins} - {ob.name for ob in obligations})
    if unknown_names:
        return unknown(f"field proof.margins names obligations this certificate does not have: "
                       f"{', '.join(map(repr, unknown_names[:4]))} (a record field that nothing checks is refused)")
    ev["max_margin_disagreement"] = float(diff.max()) if diff.size else 0.0
    leaves_ = "the 1 stored leaf" if new.shape[0] == 1 else f"all {new.shape[0]} stored leaves"
    return Report(CERTIFIED, "box", rho, f"{leaves_} re-checked: {_claims(obligations)} on each, and they "
                  "partition X", evidence=ev, proof=proof, seconds=time.time() - t0)
