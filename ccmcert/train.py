"""Training: co-train the controller and the metric, with the verifier in the loop.

Method `box` (docs/theory.md, section 8): the hinge of lambda_max(Q(x)) / lambda_max(M) + margin on
points sampled from X and from the boxes the verifier could not yet certify, plus the
interval hinge of the verifier's own bound on those boxes; in rounds, each ending with a
verifier run, until CERTIFIED or the budget is spent.

Method `thm2` (paper, eq. (training_problem)): l1 + nu * l2 with l2 the SUM of the per-row
hinges of the corrected Theorem 2 rows (docs/theory.md, section 4), never their mean.

The library never prints: progress goes through an injected object, and interruption
through a `should_stop` callable checked between steps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import torch

from . import interval as iv
from .bounds import q_upper_bound
from .enclosures import algorithm1
from .loop import ClosedLoop
from .falsify import falsify, sample_domain
from .obligations import Contraction
from .report import FALSIFIED, NullProgress, Report
from .search import plan_batch, region_search
from .theorem2 import theorem2
from .gridbound import grid_bound
from .errors import ConfigError
from .interval import Interval
from .metrics import make_metric
from .nets import Controller

DTYPE = torch.float64


@dataclass
class TrainResult:
    loop: ClosedLoop
    report: Report | None
    falsifier: dict | None
    history: list = field(default_factory=list)
    seconds: float = 0.0
    rounds: int = 0
    interrupted: bool = False
    lqr_gain: list | None = None


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, shift: float = 0.0):
    """LQR gain K and Riccati solution X for (A + shift I, B): the closed loop A - B K then
    has every eigenvalue's real part below -shift (prescribed degree of stability)."""
    As = A + shift * np.eye(A.shape[0])
    X = scipy.linalg.solve_continuous_are(As, B, Q, R)
    K = np.linalg.solve(R, B.T @ X)
    return K, X


def build_loop(spec, seed: int = 0) -> tuple[ClosedLoop, list | None]:
    """The untrained closed loop: controller (LQR-prestabilized by default) and metric,
    warm-started from the Riccati solution of the linearization (docs/theory.md, section 8)."""
    dyn = spec.plant
    cc, cert = spec.controller, spec.certificate
    n, m = spec.n, spec.m
    A = dyn.jacobian(dyn.x_star[None])[0].numpy()
    B = spec.g
    K = None
    M0 = None
    if cc.prestabilize == "lqr":
        Qw = np.asarray(cc.lqr.get("Q", np.eye(n)), dtype=float)  # validated by spec._lqr_weights
        Rw = np.asarray(cc.lqr.get("R", np.eye(m)), dtype=float)
        # Prescribed degree of stability 1.5 rho; if the linearization cannot reach it, a
        # weaker one, and failing that no prestabilization: training and the verifier then
        # say what holds (an uncontrollable mode slower than rho makes the claim false at x*).
        for shift in (1.5 * cert.rho, 1.05 * cert.rho, 0.0):
            try:
                K_np, X = lqr(A, B, Qw, Rw, shift=shift)
            except (np.linalg.LinAlgError, ValueError):
                continue
            if np.all(np.isfinite(K_np)) and np.all(np.isfinite(X)):
                K = torch.tensor(K_np, dtype=DTYPE)
                M0 = torch.tensor(X / np.linalg.eigvalsh(X)[-1], dtype=DTYPE)
                break
    ctrl = Controller(n, m, cc.hidden, cc.alpha, dyn.x_star, dyn.u_star, K, cc.scale, cc.anchor, seed)
    if cert.metric == "identity":
        M0 = None
    metric = make_metric(cert.metric, n, cert.eps, dyn.kernel, dyn.x_star, M0, seed=seed)
    return ClosedLoop(dyn, ctrl, metric, cert.rho), (K.tolist() if K is not None else None)


def _m_scale(loop: ClosedLoop, x: torch.Tensor) -> torch.Tensor:
    M = loop.metric(x[:1])[0]
    return torch.linalg.eigvalsh(M)[-1]


def _sample_in(boxes: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    idx = torch.randint(0, boxes.shape[0], (k,), generator=gen)
    b = boxes[idx]
    return b[:, :, 0] + torch.rand(k, boxes.shape[1], generator=gen, dtype=DTYPE) * (b[:, :, 1] - b[:, :, 0])


def box_loss(loop: ClosedLoop, x: torch.Tensor, margin: float, hard_boxes: torch.Tensor | None) -> tuple[torch.Tensor, dict]:
    scale = _m_scale(loop, x)
    lam = loop.lambda_max(x) / scale
    hinge = torch.relu(lam + margin)
    loss = hinge.mean() + hinge.max()
    stats = {"sampled_max": float(lam.detach().max()), "sampled_ok": float((lam.detach() < 0).double().mean())}
    if not loop.controller.anchor:  # the paper's l1: without the anchor, training must hold x*
        xs = loop.plant.x_star[None]
        l1 = (loop.plant.f(xs) + loop.controller(xs) @ loop.plant.g.T).norm()
        loss = loss + l1
        stats["equilibrium_residual"] = float(l1.detach())
    if hard_boxes is not None and hard_boxes.shape[0]:
        ub = q_upper_bound(loop, Interval(hard_boxes[:, :, 0], hard_boxes[:, :, 1]), train=True) / scale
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
    l1 = (dyn.f(x_star) + ctrl(x_star) @ dyn.g.T).norm()
    return l1 + nu * l2, {"rows_max": float(rows.detach().max()), "rows_ok": int((rows < 0).sum())}


def train(spec, seed: int = 0, time_limit: float | None = None, progress=None, should_stop=lambda: False,
          checkpoint=None, resume: dict | None = None, max_memory: int | None = None) -> TrainResult:
    """Train until the verifier certifies, the rounds or the time run out, or `should_stop()`.

    `checkpoint(state: dict)` is called periodically and on interruption with a
    resumable state (tensors and plain data); `resume` is such a state."""
    progress = progress or NullProgress()
    cfg, cert = spec.train, spec.certificate
    time_limit = cfg.time_limit if time_limit is None else time_limit
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    loop, K = build_loop(spec, seed)
    if cert.method == "box":
        plan_batch([Contraction(loop, cert.delta)], spec.n, cert.max_boxes, max_memory)  # refuse up front
    dyn = loop.plant
    domain = dyn.domain
    params = list(loop.controller.parameters()) + list(loop.metric.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    history: list[dict] = []
    start_round, elapsed0 = 0, 0.0
    hard = torch.zeros(0, spec.n, 2, dtype=DTYPE)
    if resume is not None:
        if resume.get("system_yaml", spec.source) != spec.source:
            raise ConfigError(f"{spec.path}: the checkpoint was made for another version of this system file; "
                              "delete it or train without --resume")
        loop.controller.load_state_dict(resume["controller"])
        loop.metric.load_state_dict(resume["metric"])
        opt.load_state_dict(resume["optimizer"])
        start_round, elapsed0 = int(resume["round"]), float(resume["elapsed"])
        hard = resume.get("hard_boxes", hard)
        history = list(resume.get("history", []))
    t0 = time.time() - elapsed0
    last_ckpt = time.time()

    def state(rnd: int) -> dict:
        return {"controller": loop.controller.state_dict(), "metric": loop.metric.state_dict(),
                "optimizer": opt.state_dict(), "round": rnd, "elapsed": time.time() - t0,
                "hard_boxes": hard, "history": history, "seed": seed}

    c12 = None
    rounds = cfg.rounds
    if cert.method == "thm2":
        with torch.no_grad():
            gb = grid_bound(dyn, loop.metric, loop.rho, domain)
        c12 = gb.c1 + gb.c2
        if spec.m < spec.n and c12 >= 0 and cert.metric == "identity":
            rounds = start_round  # structural limit (docs/theory.md, section 4): no training can make the rows hold

    report: Report | None = None
    final_done = False  # whether a full-budget search already ran
    rnd = start_round
    progress.start(float(rounds), "training")
    interrupted = False
    for rnd in range(start_round, rounds):
        for step in range(cfg.steps):
            if should_stop():
                interrupted = True
                break
            if step and time.time() - t0 > time_limit:
                break  # out of time: this round's verifier run decides
            opt.zero_grad()
            if cert.method == "thm2":
                loss, stats = thm2_loss(loop, c12, cfg.margin, cfg.nu)
            else:
                k_hard = min(cfg.batch // 2, 8 * hard.shape[0])
                x = sample_domain(domain, dyn.x_star, cfg.batch - k_hard, gen)
                if k_hard:
                    x = torch.cat([x, _sample_in(hard, k_hard, gen)])
                hb = hard[torch.randint(0, hard.shape[0], (min(256, hard.shape[0]),), generator=gen)] if hard.shape[0] else None
                loss, stats = box_loss(loop, x, cfg.margin, hb)
                loss = cfg.nu * loss
            if float(loss.detach()) == 0.0 and step > 0:
                break  # every hinge inactive: time for the verifier
            loss.backward()
            opt.step()
        if interrupted:
            break
        elapsed = time.time() - t0
        entry = {"round": rnd + 1, "loss": float(loss.detach()), "elapsed": elapsed, **stats}
        if cert.method == "thm2":
            if c12 is not None and cert.metric == "constant":
                with torch.no_grad():
                    gb = grid_bound(dyn, loop.metric, loop.rho, domain)
                c12 = gb.c1 + gb.c2
            report = theorem2(loop, domain) if stats["rows_ok"] == spec.n else None
            entry["certified_fraction"] = 1.0 if report is not None and report.certified else 0.0
        elif stats["sampled_max"] < 0 or rnd == rounds - 1 or elapsed > time_limit:
            remaining = max(5.0, time_limit - elapsed)
            # Early rounds get a small budget: their job is to find the boxes to train on.
            final = rnd >= rounds - 1 or elapsed > time_limit
            final_done = final
            budget = cert.max_boxes if final else min(cert.max_boxes, max(20_000, cert.max_boxes // 8))
            report = region_search(loop, domain, cert.delta, budget, cert.max_depth,
                                   max_memory=max_memory, should_stop=should_stop,
                                   time_limit=remaining if final else min(remaining, max(10.0, 0.25 * time_limit)))
            entry["certified_fraction"] = report.evidence.get("certified_fraction", 0.0)
            entry["boxes"] = report.evidence.get("boxes")
            if report.verdict == FALSIFIED:
                cex = torch.tensor(report.counterexample, dtype=DTYPE)
                w = 0.02 * (domain[:, 1] - domain[:, 0])
                hard = torch.cat([hard, torch.stack([cex - w, cex + w], -1)[None]])[-4096:]
            elif not report.certified:
                hard = torch.cat([hard, report.open_boxes])[-4096:]
        else:
            entry["certified_fraction"] = 0.0
            report = None
        history.append(entry)
        progress.update(float(rnd + 1), **entry)
        if should_stop():
            interrupted, rnd = True, rnd + 1
            break
        if checkpoint is not None and time.time() - last_ckpt > cfg.checkpoint_every:
            checkpoint(state(rnd + 1))
            last_ckpt = time.time()
        if report is not None and report.certified:
            break
        if time.time() - t0 > time_limit:
            break
    progress.stop()
    if interrupted:
        if checkpoint is not None:
            checkpoint(state(rnd))
        return TrainResult(loop, None, None, history, time.time() - t0, rnd, True, K)

    # Final verdict: search once more with the full budget if needed, then the falsifier.
    if report is None or not (report.certified or final_done):
        if cert.method == "thm2":
            report = theorem2(loop, domain)
        else:
            report = region_search(loop, domain, cert.delta, cert.max_boxes, cert.max_depth,
                                   max_memory=max_memory, should_stop=should_stop,
                                   time_limit=max(10.0, time_limit - (time.time() - t0)))
            if should_stop():
                if checkpoint is not None:
                    checkpoint(state(rnd + 1))
                return TrainResult(loop, None, None, history, time.time() - t0, rnd + 1, True, K)
    fals = falsify(loop, domain, dyn.x_star, cfg.falsify, seed=seed + 17)
    if fals["counterexample"]:
        report = Report(FALSIFIED, cert.method, loop.rho,
                        f"the falsifier found lambda_max(Q(x)) = {fals['worst_lambda']:.4g} > 0 at x = {fals['worst_x']}",
                        evidence=report.evidence, counterexample=fals["worst_x"],
                        counterexample_lambda=fals["worst_lambda"])
    return TrainResult(loop, report, fals, history, time.time() - t0, rnd + 1, False, K)


def record_from_training(spec, result: TrainResult, seed: int):
    """The certificate file's content for a finished training run, and its verdict: the record is
    built from the training's last report, then verified by `ccmcert.verify`'s own checks, whose
    verdict is what the file holds (and what `ccmcert verify FILE` will say). Returns
    (record, VerifyResult)."""
    import copy

    from .artifact import build_record, certificate_from_record, verdict_record
    from .record import CertificateRecord, plain
    from .theorem2 import record_grid_points, theorem2_numbers
    from .region import region_of_attraction
    from .verify import verify_certificate

    loop, report = result.loop, result.report
    dyn = loop.plant
    nums = theorem2_numbers(loop, dyn.domain, max_points=record_grid_points(spec.certificate.method, spec.n))
    roa = region_of_attraction(loop, dyn.domain, dyn.x_star, loop.residual()) if report.certified else None
    training = {"rounds": result.rounds, "seconds": result.seconds, "history": result.history,
                "lqr_gain": result.lqr_gain,
                "search": {"verdict": report.verdict, "reason": report.reason, "evidence": report.evidence}}
    rec = build_record(spec, loop, report, L=nums["L"], U=nums["U"], du_L=nums["du_L"], du_U=nums["du_U"],
                       c1=nums["c1"], c2=nums["c2"], roa=roa, falsifier=result.falsifier, seed=seed,
                       training=training)
    checked = CertificateRecord.from_plain(copy.deepcopy(rec.to_plain()), spec.path)  # as a reader would see it
    final = verify_certificate(certificate_from_record(checked, spec.path))
    return rec.replace(verdict=verdict_record(final.report), roa=plain(final.report.roa)), final
