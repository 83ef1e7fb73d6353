"""Training: co-train the controller and the metric, with the verifier in the loop.

Method `box` (docs/theory.md, section 8): the hinge of lambda_max(Q(x)) / lambda_max(M) + margin on
points sampled from X and from the boxes the verifier could not yet certify, plus the
interval hinge of the verifier's own bound on those boxes; in rounds, each ending with a
verifier run, until CERTIFIED or the budget is spent.

Method `thm2` (paper, eq. (training_problem)): l1 + nu * l2 with l2 the SUM of the per-row
hinges of the corrected Theorem 2 rows (docs/theory.md, section 4), never their mean.

The library never prints: progress goes through the run's `Progress`, and interruption through
its `should_stop`, checked between steps (ccmcert.run).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass, field
import torch

from ccmcert.arith import interval as iv
from ccmcert.claims.bounds import PlantBoxes, plant_boxes, q_upper_bound
from ccmcert.model.enclosures import algorithm1
from ccmcert.model.loop import ClosedLoop
from ccmcert.claims.falsify import falsify, parameters_named, sample_boxes, sample_domain
from ccmcert.claims.required import obligations_for, region_search
from ccmcert.train.objective import region_loss
from ccmcert.parallel.parallel import Backend, Workers
from ccmcert.run import NullProgress, Run
from ccmcert.design.prestabilize import (
    Prestabilization, baseline_time, candidates, high_gain, linear_part, lqr_first, prestabilize, region_volume, with_baseline)
from ccmcert.design.obstruction import constant_metric_obstruction, unobstructed_scale
from ccmcert.claims.report import FALSIFIED, UNKNOWN, Obstruction, Report
from ccmcert.claims.search import plan_batch
from ccmcert.claims.theorem2 import theorem2
from ccmcert.claims.gridbound import grid_bound
from ccmcert.errors import ConfigError
from ccmcert.arith.interval import Interval
from ccmcert.model.metric_kinds import metric_for
from ccmcert.model.nets import Controller

DTYPE = torch.float64
RESERVE_SHARE = 0.1   # the final verifier run keeps at least this share of the time limit
RESERVE_GROWTH = 2.0  # and twice the longest run before it (round runs have a smaller box budget)
FINAL_MIN = 10.0      # seconds the final run gets however short the limit


@dataclass(frozen=True)
class TrainResult:
    loop: ClosedLoop
    report: Report | None
    falsifier: dict | None
    history: list = field(default_factory=list)
    seconds: float = 0.0
    rounds: int = 0
    interrupted: bool = False
    prestabilization: dict | None = None  # Prestabilization.summary(): the linear part and its baseline


def build_loop(spec, seed: int = 0, pre: Prestabilization | None = None) -> tuple[ClosedLoop, Prestabilization]:
    """The untrained closed loop: the controller with its linear part (controller.prestabilize,
    ccmcert.design.prestabilize) and the metric warm-started from that design (docs/theory.md, section 8)."""
    plant = spec.plant
    cc, cert = spec.controller, spec.certificate
    pre = prestabilize(spec) if pre is None else pre
    ctrl = Controller(spec.n, spec.m, cc.hidden, cc.alpha, plant.x_star, plant.u_star, pre.K, cc.scale, cc.anchor,
                      seed)
    if pre.zero_network:  # the network adds to a linear design that already contracts on the samples
        ctrl.zero_network(bias=False)
    metric = metric_for(spec, pre.M0 if spec.metric_kind.learned else None, seed=seed)
    return ClosedLoop(plant, ctrl, metric, cert.rho), pre


def _m_scale(loop: ClosedLoop, x: torch.Tensor) -> torch.Tensor:
    M = loop.metric(x[:1])[0]
    return torch.linalg.eigvalsh(M)[-1]


def interval_boxes(plant, hard: torch.Tensor, gen: torch.Generator) -> torch.Tensor | None:
    """The boxes whose verifier bound enters the loss: up to 256 of the open ones, and on an
    unbounded X the domain itself, the global enclosure (a condition on the weights, docs/theory.md
    10.4); None where there are none."""
    rows = interval_rows(plant, hard, gen)
    return None if rows is None else _with_domain(plant, hard)[rows]


def interval_rows(plant, hard: torch.Tensor, gen: torch.Generator) -> torch.Tensor | None:
    """The rows of `_with_domain(plant, hard)` that `interval_boxes` takes (the same draws)."""
    rows = torch.randint(0, hard.shape[0], (min(256, hard.shape[0]),), generator=gen) if hard.shape[0] else None
    if not plant.spec.bounded:
        last = torch.tensor([hard.shape[0]])
        rows = last if rows is None else torch.cat([rows, last])
    return rows


def _with_domain(plant, hard: torch.Tensor) -> torch.Tensor:
    """The open boxes, and on an unbounded X the domain after them."""
    return hard if plant.spec.bounded else torch.cat([hard, plant.domain[None]])


class PlantCache:
    """The plant's enclosures over a round's open boxes (ccmcert.claims.bounds.PlantBoxes),
    computed when the boxes change and reused by every step of the round: no weight changes them."""

    def __init__(self):
        self._boxes, self._enc = None, None

    def rows(self, loop: ClosedLoop, hard: torch.Tensor, rows: torch.Tensor) -> PlantBoxes:
        if self._boxes is not hard:
            every = _with_domain(loop.plant, hard)
            with torch.no_grad():
                self._enc = plant_boxes(loop, Interval(every[:, :, 0], every[:, :, 1]))
            self._boxes = hard
        return self._enc.rows(rows)


def box_loss(loop: ClosedLoop, x: torch.Tensor, margin: float, hard_boxes: torch.Tensor | None,
             plant: PlantBoxes | None = None) -> tuple[torch.Tensor, dict]:
    """The box method's loss on the samples x and the open boxes (`plant`: the plant's enclosures
    over those boxes, where the caller keeps them)."""
    scale = _m_scale(loop, x)
    lam = loop.lambda_max(x) / scale
    hinge = torch.relu(lam + margin)
    loss = hinge.mean() + hinge.max()
    stats = {"sampled_max": float(lam.detach().max()), "sampled_ok": float((lam.detach() < 0).double().mean())}
    if not loop.controller.anchor:  # the paper's l1: without the anchor, training must hold x*
        xs = loop.plant.x_star[None]
        l1 = loop.plant.closed_loop(xs, loop.controller(xs)).norm()
        loss = loss + l1
        stats["equilibrium_residual"] = float(l1.detach())
    if hard_boxes is not None and hard_boxes.shape[0]:
        ub = q_upper_bound(loop, Interval(hard_boxes[:, :, 0], hard_boxes[:, :, 1]), plant, train=True) / scale
        ub = torch.where(torch.isfinite(ub), ub, torch.zeros_like(ub))
        loss = loss + 0.1 * torch.relu(ub + margin).mean()
        stats["open_bound_max"] = float(ub.detach().max())
    return loss, stats


def thm2_loss(loop: ClosedLoop, c12: float, margin: float, nu: float) -> tuple[torch.Tensor, dict]:
    dyn, ctrl, metric = loop.plant, loop.controller, loop.metric
    du = algorithm1(ctrl)
    M = metric(dyn.x_star[None])[0]
    theta = iv.matmul_point(M @ dyn.g, du)
    L, U = theta.lo, theta.hi
    off = torch.maximum((L + L.T).abs(), (U + U.T).abs())
    off = off - torch.diag(off.diagonal())
    rows = 2.0 * U.diagonal() + off.sum(1) + c12
    l2 = torch.relu(rows + margin).sum()  # summed over rows, never averaged
    x_star = dyn.x_star[None]
    l1 = dyn.closed_loop(x_star, ctrl(x_star)).norm()
    return l1 + nu * l2, {"rows_max": float(rows.detach().max()), "rows_ok": int((rows < 0).sum())}


@dataclass
class _Session:
    """One training run's state: the loop, the optimizer, the boxes to train on, the clock."""

    spec: object
    loop: ClosedLoop
    pre: dict
    opt: torch.optim.Optimizer
    gen: torch.Generator
    run: Run
    time_limit: float  # the run's, or the file's train.time_limit
    backend: Backend
    t0: float = 0.0
    start_round: int = 0
    history: list = field(default_factory=list)
    hard: torch.Tensor | None = None
    baseline: Report | None = None  # the verifier on the linear part alone, before any training
    searches: list = field(default_factory=list)  # wall seconds of each verifier run so far
    reserve_share: float = RESERVE_SHARE  # the reserve's floor (0 for a method with no final search)

    def elapsed(self) -> float:
        return time.time() - self.t0

    def reserve(self) -> float:
        """Seconds of the limit kept for the final verifier run: RESERVE_GROWTH times the longest
        verifier run so far (measured on this machine, under its load), at least RESERVE_SHARE and
        at most half of the limit (docs/performance.md, "The final search")."""
        longest = max(self.searches, default=0.0)
        return min(0.5 * self.time_limit, max(self.reserve_share * self.time_limit, RESERVE_GROWTH * longest))

    def out_of_time(self) -> bool:
        """Whether training's share of the limit is spent (the rest is the final search's reserve)."""
        return self.elapsed() > self.time_limit - self.reserve()

    def final_seconds(self) -> float:
        """The final verifier run's time limit: what is left of the run's, never less than the
        reserve nor than FINAL_MIN seconds (0.3.0's floor, for short limits)."""
        return max(FINAL_MIN, self.reserve(), self.time_limit - self.elapsed())

    def state(self, rnd: int) -> dict:
        return {"controller": self.loop.controller.state_dict(), "metric": self.loop.metric.state_dict(),
                "optimizer": self.opt.state_dict(), "round": rnd, "elapsed": self.elapsed(),
                "hard_boxes": self.hard, "history": self.history, "seed": self.run.seed, "system_yaml": self.spec.source,
                "searches": list(self.searches)}

    def search(self, budget: int, time_limit: float) -> Report:
        """The verifier's branch and bound on the loop as it is now, on the run's workers."""
        cert, domain = self.spec.certificate, self.loop.plant.domain
        report = region_search(self.loop, domain, cert.delta, budget, cert.max_depth, max_memory=self.run.max_memory,
                               should_stop=self.run.should_stop, time_limit=time_limit, backend=self.backend)
        self.searches.append(report.seconds)
        return report

    def result(self, report, falsifier, rounds: int, interrupted: bool) -> "TrainResult":
        return TrainResult(self.loop, report, falsifier, self.history, self.elapsed(), rounds, interrupted, self.pre)


def _start(spec, run: Run, fresh: bool, backend: Backend | None = None):
    """The untrained loop with the linear part training starts from, and the verifier's report on
    that linear part alone (box method, fresh runs): of the candidates (ccmcert.design.prestabilize), the
    first whose linear controller certifies X, else the one that certifies the most of it."""
    seed, max_memory = run.seed, run.max_memory
    if spec.certificate.method != "box" or not fresh or not spec.train.linear_first:
        loop, pre = build_loop(spec, seed)
        return loop, pre, None
    if spec.controller.prestabilize == "auto" and spec.input_bounds is None:
        # LQR first: where its linear controller alone certifies X, no SDP is solved
        loop, pre = build_loop(spec, seed, lqr_first(spec))
        pre, rep = with_baseline(pre, loop, max_memory, backend, probe=True)
        if rep is not None and rep.certified:
            return loop, pre, rep
    best, seconds = None, baseline_time(run.limit(spec.train.time_limit))
    for pre in _linear_parts(spec):
        loop, pre = build_loop(spec, seed, pre)
        pre, rep = with_baseline(pre, loop, max_memory, backend, seconds=seconds)
        if rep is not None and rep.certified and spec.input_bounds is None:
            return loop, pre, rep
        score = _baseline_score(pre, rep, loop)
        if best is None or score > best[0]:
            best = (score, loop, pre, rep)
    return best[1], best[2], best[3]


def _linear_parts(spec):
    """The candidates (ccmcert.design.prestabilize), then, only if none of them certified X alone (the
    caller stops at the first that does), the high-gain design: its SDP is not solved otherwise."""
    yield from candidates(spec)
    high = high_gain(spec)
    if high is not None:
        yield high


def _baseline_score(pre: Prestabilization, rep, loop=None) -> tuple:
    """How good a linear part is: certified on X first, then (under input limits) the volume of
    its certified region, else the fraction of X it certifies, and then the fraction of sampled
    points of X where its linear controller contracts (a design that is right on its samples
    but not between them, an LMI that ignores sum_j u_j dg_j/dx say, loses there)."""
    if rep is None:
        return (False, -1.0, 0.0)
    if rep.certified:
        return (True, pre.baseline.get("region_volume", 0.0), 1.0)
    return (False, rep.evidence.get("certified_fraction", 0.0), _sampled_contraction(loop))


def _sampled_contraction(loop, N: int = 4096) -> float:
    """The fraction of N seeded points of X where the linear part alone has lambda_max(Q) < 0."""
    if loop is None:
        return 0.0
    lin = linear_part(loop)
    x = sample_domain(lin.plant.domain, lin.plant.x_star, N, torch.Generator().manual_seed(0))
    with torch.no_grad():
        lam = lin.lambda_max(x)
    return float((lam < 0).to(DTYPE).mean())


def check_checkpoint_source(spec, resume: dict) -> None:
    """A checkpoint resumes only the system text it was made for (one that names none is refused too)."""
    if resume.get("system_yaml") != spec.source:
        raise ConfigError(f"{spec.path}: the checkpoint was made for another version of this system file; "
                          "delete it or train without --resume")


def _session(spec, run: Run, resume, backend: Backend) -> _Session:
    """A fresh run, or one resumed from a checkpoint of the same system file."""
    cfg = spec.train
    torch.manual_seed(run.seed)
    loop, pre, baseline = _start(spec, run, resume is None, backend)
    params = list(loop.controller.parameters()) + list(loop.metric.parameters())
    s = _Session(spec, loop, pre.summary(), torch.optim.Adam(params, lr=cfg.lr), torch.Generator().manual_seed(run.seed),
                 run, run.limit(cfg.time_limit), backend, hard=torch.zeros(0, spec.n, 2, dtype=DTYPE))
    elapsed0 = 0.0
    if resume is not None:
        check_checkpoint_source(spec, resume)
        loop.controller.load_state_dict(resume["controller"])
        loop.metric.load_state_dict(resume["metric"])
        if "optimizer" in resume:  # a checkpoint (a resume dict without one starts a fresh optimizer)
            s.opt.load_state_dict(resume["optimizer"])
        s.start_round, elapsed0 = int(resume["round"]), float(resume["elapsed"])
        s.hard = resume.get("hard_boxes", s.hard)
        s.history = list(resume.get("history", []))
        s.searches = [float(t) for t in resume.get("searches", [])]  # the reserve is measured again where absent
    s.t0 = time.time() - elapsed0
    s.baseline = baseline
    return s


class _BoxMethod:
    """Training for the region certificate: sampled and interval hinges, a verifier run per round."""

    def __init__(self, s: _Session):
        cert = s.spec.certificate
        plan_batch(obligations_for(s.spec, s.loop), s.spec.n, cert.max_boxes, s.run.max_memory)  # refuse up front
        self.final_done = False  # whether a full-budget search already ran
        self.plant_cache = PlantCache()

    def rounds(self, s: _Session) -> int:
        return s.spec.train.rounds

    def loss(self, s: _Session) -> tuple[torch.Tensor, dict]:
        cfg, plant, hard = s.spec.train, s.loop.plant, s.hard
        k_hard = min(cfg.batch // 2, 8 * hard.shape[0])
        x = sample_domain(plant.domain, plant.x_star, cfg.batch - k_hard, s.gen)
        if k_hard:
            x = torch.cat([x, sample_boxes(hard, k_hard, s.gen)])
        rows = interval_rows(plant, hard, s.gen)
        boxes = None if rows is None else _with_domain(plant, hard)[rows]
        enc = None if rows is None else self.plant_cache.rows(s.loop, hard, rows)
        loss, stats = box_loss(s.loop, x, cfg.margin, boxes, enc)
        return cfg.nu * loss, stats

    def end_round(self, s: _Session, rnd: int, rounds: int, stats: dict, entry: dict) -> Report | None:
        """A verifier run when the samples all contract, in the last round, or out of time: early
        rounds get a small budget (their job is to find the boxes to train on)."""
        cert, domain = s.spec.certificate, s.loop.plant.domain
        late = s.out_of_time()
        if not (stats["sampled_max"] < 0 or rnd == rounds - 1 or late):
            entry["certified_fraction"] = 0.0
            return None
        final = rnd >= rounds - 1 or late
        self.final_done = final
        budget = cert.max_boxes if final else min(cert.max_boxes, max(20_000, cert.max_boxes // 8))
        # a round's run: a quarter of the limit (at least 10 s), never past the reserve (at least 5 s)
        round_limit = min(max(5.0, s.time_limit - s.reserve() - s.elapsed()), max(10.0, 0.25 * s.time_limit))
        report = s.search(budget, s.final_seconds() if final else round_limit)
        if final:
            report = _timed_out(s, report)
        entry["certified_fraction"] = report.evidence.get("certified_fraction", 0.0)
        entry["boxes"] = report.evidence.get("boxes")
        if report.verdict == FALSIFIED:
            cex = torch.tensor(report.counterexample, dtype=DTYPE)
            width = domain[:, 1] - domain[:, 0]
            w = 0.02 * torch.where(torch.isfinite(width), width, cex.abs().clamp(min=1.0))
            s.hard = torch.cat([s.hard, torch.stack([cex - w, cex + w], -1)[None]])[-4096:]
        elif not report.certified:
            s.hard = torch.cat([s.hard, report.open_boxes])[-4096:]
        return report

    def done(self, report: Report | None) -> bool:
        return report is not None and (report.certified or report.unbounded_failure)

    def final(self, s: _Session, report: Report | None) -> Report | None:
        """The full-budget search if none ran yet (None if interrupted during it)."""
        if report is not None and (report.certified or self.final_done or report.unbounded_failure):
            return report
        report = _timed_out(s, s.search(s.spec.certificate.max_boxes, s.final_seconds()))
        return None if s.run.should_stop() else report


def _timed_out(s: _Session, report: Report) -> Report:
    """A final search the clock stopped says how long the whole search would take, at the rate it
    certified X (an estimate: the open boxes may be harder than the finished ones)."""
    ev = report.evidence
    if report.verdict is not UNKNOWN or not ev.get("out_of_time") or s.run.should_stop():
        return report
    done, t = ev.get("certified_fraction", 0.0), report.seconds
    need = t / done if done > 0 else None
    rate = (f"it certified {100 * done:.3g}% of X in {t:.0f} s, so the whole search needs about {need:.0f} s at "
            f"that rate: run `ccmcert verify --search` on the file, or train with --time-limit "
            f"{s.time_limit + need:.0f} or more" if need is not None else
            f"it certified none of X in {t:.0f} s, so there is no rate to estimate the whole search's time from: "
            "run `ccmcert verify --search` on the file, or train longer")
    return dataclasses.replace(report, reason=f"{report.reason} The final verifier run had {t:.0f} s of the "
                               f"run's {s.time_limit:g} s; {rate}.",
                               evidence={**ev, "final_search_seconds": t, "seconds_needed_estimate": need})


class _Theorem2Method:
    """Training for the corrected Theorem 2: the summed row hinges with c1 + c2 from the grid."""

    def __init__(self, s: _Session):
        spec = s.spec
        s.reserve_share = 0.0  # no final search to keep time for
        with torch.no_grad():
            gb = grid_bound(s.loop.plant, s.loop.metric, s.loop.rho, s.loop.plant.domain)
        self.c12 = gb.c1 + gb.c2
        # the structural limit (docs/theory.md, section 4): no training can make the rows hold
        self.hopeless = spec.m < spec.n and self.c12 >= 0 and not spec.metric_kind.learned

    def rounds(self, s: _Session) -> int:
        return s.start_round if self.hopeless else s.spec.train.rounds

    def loss(self, s: _Session) -> tuple[torch.Tensor, dict]:
        cfg = s.spec.train
        return thm2_loss(s.loop, self.c12, cfg.margin, cfg.nu)

    def end_round(self, s: _Session, rnd: int, rounds: int, stats: dict, entry: dict) -> Report | None:
        if s.spec.metric_kind.fixed_kind and s.spec.metric_kind.learned:  # c1, c2 follow the trained constant metric
            with torch.no_grad():
                gb = grid_bound(s.loop.plant, s.loop.metric, s.loop.rho, s.loop.plant.domain)
            self.c12 = gb.c1 + gb.c2
        report = theorem2(s.loop, s.loop.plant.domain) if stats["rows_ok"] == s.spec.n else None
        entry["certified_fraction"] = 1.0 if report is not None and report.certified else 0.0
        return report

    def done(self, report: Report | None) -> bool:
        return report is not None and report.certified

    def final(self, s: _Session, report: Report | None) -> Report:
        return report if report is not None else theorem2(s.loop, s.loop.plant.domain)


class _RegionMethod(_BoxMethod):
    """Training for the largest certified region (ccmcert.train.objective): the box method's loss plus
    the shape and input terms; every certified round's region is computed (under the input
    limits), the best state is kept, and training goes on for train.region_rounds rounds after
    the first certificate. The result is the best certified state (the linear part alone where
    the network never beat it)."""

    def __init__(self, s: _Session):
        super().__init__(s)
        self.best: tuple[float, dict, Report] | None = None
        self.after, self.rounds_after = 0, s.spec.train.region_rounds
        if s.baseline is not None and s.baseline.certified:  # the linear part alone: the region to beat
            s.loop.controller.zero_network()
            self.keep(s, s.baseline)

    def keep(self, s: _Session, report: Report) -> None:
        volume = region_volume(s.loop)
        if self.best is None or volume > self.best[0]:
            state = {"controller": copy.deepcopy(s.loop.controller.state_dict()),
                     "metric": copy.deepcopy(s.loop.metric.state_dict())}
            self.best = (volume, state, report)

    def loss(self, s: _Session) -> tuple[torch.Tensor, dict]:
        loss, stats = super().loss(s)
        extra, more = region_loss(s.loop, s.spec.train.batch // 4, s.gen)
        return loss + extra, {**stats, **more}

    def end_round(self, s: _Session, rnd: int, rounds: int, stats: dict, entry: dict) -> Report | None:
        report = super().end_round(s, rnd, rounds, stats, entry)
        if self.best is not None:
            self.after += 1
        if report is not None and report.certified:
            self.keep(s, report)
            entry["region_volume"] = self.best[0]
        return report

    def done(self, report: Report | None) -> bool:
        return self.best is not None and self.after >= self.rounds_after

    def final(self, s: _Session, report: Report | None) -> Report | None:
        if self.best is None:
            return super().final(s, report)
        _, state, best = self.best
        s.loop.controller.load_state_dict(state["controller"])
        s.loop.metric.load_state_dict(state["metric"])
        return best


def _steps(s: _Session, method) -> tuple[torch.Tensor | None, dict, bool]:
    """One round of gradient steps; returns the last loss, its statistics, and whether stopped."""
    loss, stats = None, {}
    for step in range(s.spec.train.steps):
        if s.run.should_stop():
            return loss, stats, True
        if step and s.out_of_time():
            break  # out of time: this round's verifier run decides
        s.opt.zero_grad()
        loss, stats = method.loss(s)
        if float(loss.detach()) == 0.0 and step > 0:
            break  # every hinge inactive: time for the verifier
        loss.backward()
        s.opt.step()
    return loss, stats, False


def train(spec, run: Run | None = None, checkpoint=None, resume: dict | None = None) -> TrainResult:
    """Train until the verifier certifies, the rounds or the run's time run out, or the run is
    asked to stop (ccmcert.run.Run: its seed, time limit, memory cap, workers, progress).

    `checkpoint(state: dict)` is called periodically and on interruption with a
    resumable state (tensors and plain data); `resume` is such a state. The verifier's runs
    spread their batches over the run's workers (ccmcert.parallel.parallel; the same results on any number)."""
    run = run or Run()
    with Backend(run.workers or Workers()) as backend:
        return _train(spec, run, checkpoint, resume, backend)


def _train(spec, run: Run, checkpoint, resume, backend) -> TrainResult:
    s = _session(spec, run, resume, backend)
    progress, should_stop = run.progress, run.should_stop
    method = _method(s)
    if s.baseline is not None and s.baseline.certified and not isinstance(method, _RegionMethod):
        # the linear controller alone is certified on X: the network has nothing to add
        s.loop.controller.zero_network()
        return _falsified_or(s, s.baseline, 0)
    if s.baseline is not None and s.baseline.unbounded_failure:
        # an unbounded box no split can finish, for any weights (ccmcert.claims.globality): nothing to train
        return _falsified_or(s, s.baseline, 0)
    hopeless = _obstructed(s)
    if hopeless is not None:
        return _falsified_or(s, hopeless, 0)
    rounds, report, rnd, last_ckpt = method.rounds(s), None, s.start_round, time.time()
    progress.start(float(rounds), "training")
    for rnd in range(s.start_round, rounds):
        loss, stats, stopped = _steps(s, method)
        if stopped:
            progress.stop()
            return _interrupted(s, checkpoint, rnd)
        entry = {"round": rnd + 1, "loss": float(loss.detach()), "elapsed": s.elapsed(), **stats}
        report = method.end_round(s, rnd, rounds, stats, entry)
        s.history.append(entry)
        progress.update(float(rnd + 1), **entry)
        if should_stop():
            progress.stop()
            return _interrupted(s, checkpoint, rnd + 1)
        if checkpoint is not None and time.time() - last_ckpt > spec.train.checkpoint_every:
            checkpoint(s.state(rnd + 1))
            last_ckpt = time.time()
        if method.done(report) or s.out_of_time():
            break
    progress.stop()
    report = method.final(s, report)
    if report is None:
        return _interrupted(s, checkpoint, rnd + 1)
    return _falsified_or(s, report, rnd + 1)


def _obstructed(s: _Session) -> Report | None:
    """UNKNOWN, before any round, where the linear part's baseline failed and no constant metric
    can contract on X at the rate with any controller (ccmcert.design.obstruction): no weights of the
    network can make the certificate true, so training would spend its time for nothing."""
    spec, base = s.spec, s.baseline
    kind = spec.metric_kind
    if base is None or base.certified or spec.certificate.method != "box" or not (kind.fixed_kind and kind.learned):
        return None
    ob = constant_metric_obstruction(spec, s.loop.rho)
    if ob is None or not ob.proved:
        return None
    heaviest = ", ".join(f"{spec.states[k]} = {v:.4g}" for k, v in enumerate(ob.heaviest[0]) if v != spec.x_star[k])
    why = (f"{ob.message}; training stopped before its first round, since no network can make a certificate "
           f"with a constant metric of that conditioning true here (the dual weighs most at {heaviest or 'x*'}). "
           "A metric that varies with the state (certificate.metric: neural), a lower rate or a smaller domain "
           f"may certify{_smaller_domain_hint(spec, s.loop.rho)}")
    found = Obstruction(ob.message, ob.kappa, ob.margin, ob.states, tuple(map(tuple, ob.heaviest.tolist())),
                        round(ob.seconds, 3))
    evidence = {**base.evidence, "obstruction": {"kappa": ob.kappa, "margin": ob.margin, "states": ob.states,
                                                 "heaviest": ob.heaviest.tolist(), "seconds": round(ob.seconds, 3)}}
    return Report(UNKNOWN, "box", s.loop.rho, why, evidence=evidence, obstruction=found)


def _smaller_domain_hint(spec, rho: float) -> str:
    """Where a grown region may still get a constant-metric certificate (not for region: grow,
    whose sub-boxes are the file's business)."""
    if spec.certificate.region == "grow":
        return ""
    s = unobstructed_scale(spec, rho)
    if s is None:
        return ""
    return (f": it is not proved on x* + {s:g} (X - x*), and certificate.region: grow trains on growing "
            "sub-boxes of X")


def _method(s: _Session):
    """The training strategy: Theorem 2's rows, the region of a constant metric under input
    limits (with train.region_rounds > 0), or contraction on X."""
    spec = s.spec
    if spec.certificate.method == "thm2":
        return _Theorem2Method(s)
    kind = spec.metric_kind
    if spec.input_bounds is not None and kind.fixed_kind and kind.learned and spec.train.region_rounds > 0:
        return _RegionMethod(s)
    return _BoxMethod(s)


def _interrupted(s: _Session, checkpoint, rnd: int) -> TrainResult:
    if checkpoint is not None:
        checkpoint(s.state(rnd))
    return s.result(None, None, rnd, True)


def _falsified_or(s: _Session, report: Report, rounds: int) -> TrainResult:
    """The falsifier's last word on the report (only a confirmed counterexample changes it)."""
    fals = falsify(s.loop, s.loop.plant.domain, s.loop.plant.x_star, s.spec.train.falsify, seed=s.run.seed + 17)
    if fals["counterexample"]:
        at, named = parameters_named(s.loop.plant, fals.get("worst_p"))
        evidence = {**report.evidence, **named}
        why = f"; {report.reason}" if report.unbounded_failure or report.obstruction is not None else ""
        report = Report(FALSIFIED, s.spec.certificate.method, s.loop.rho,
                        f"the falsifier found lambda_max(Q(x)) >= {fals['lambda_lower']:.4g} > 0 (a sound lower bound) "
                        f"at x = {fals['worst_x']}{at}{why}", evidence=evidence, counterexample=fals["worst_x"],
                        counterexample_lambda=fals["worst_lambda"], unbounded_failure=report.unbounded_failure,
                        obstruction=report.obstruction)
    return s.result(report, fals, rounds, False)


def record_from_training(spec, result: TrainResult, run: Run | None = None, domain_scale: float | None = None):
    """The certificate file's content for a finished training run, and its verdict: the record is
    built from the training's last report, then verified by `ccmcert.artifact.verify`'s own checks (on the
    run's workers), whose verdict is what the file holds (and what `ccmcert verify FILE` will say).
    Returns (record, VerifyResult)."""
    import copy

    from ccmcert.artifact.artifact import build_record, certificate_from_record, verdict_record
    from ccmcert.artifact.record import CertificateRecord
    from ccmcert.claims.theorem2 import record_grid_points, theorem2_numbers
    from ccmcert.region.region import conservative, region_of_attraction
    from ccmcert.artifact.verify import verify_certificate

    run = run or Run()
    loop, report = result.loop, result.report
    dyn = loop.plant
    nums = theorem2_numbers(loop, dyn.domain, max_points=record_grid_points(spec.certificate.method, spec.n))
    roa = conservative(region_of_attraction(loop, dyn.domain, dyn.x_star, loop.residual())) if report.certified else None
    training = {"rounds": result.rounds, "seconds": result.seconds, "history": result.history,
                "prestabilization": result.prestabilization,
                "search": {"verdict": report.verdict, "reason": report.reason, "evidence": report.evidence}}
    rec = build_record(spec, loop, report, L=nums["L"], U=nums["U"], du_L=nums["du_L"], du_U=nums["du_U"],
                       c1=nums["c1"], c2=nums["c2"], roa=roa, falsifier=result.falsifier, seed=run.seed,
                       training=training, domain_scale=domain_scale)
    checked = CertificateRecord.from_plain(copy.deepcopy(rec.to_plain()), spec.path)  # as a reader would see it
    final = verify_certificate(certificate_from_record(checked, spec.path), run=run.replace(
        progress=NullProgress(), seed=0))
    written = rec.roa if final.report.certified else None  # the shaded region verify accepted
    return rec.replace(verdict=verdict_record(final.report), roa=written), final
