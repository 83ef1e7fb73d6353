"""ccmcert.parallel.parallel: the verifier's batches on worker processes and on a Dask cluster give the
results of one process bit for bit (verdict, split bits and sides, leaf margins), because they
are the same batches; the run's memory limit holds for all processes together; a missing Dask
extra is a clear error.

`parallel.EAGER` makes every call of two batches or more go to the workers (waiting for them
to start), so that these small searches are computed there and not here."""

from __future__ import annotations

import builtins
import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from ccmcert.artifact import artifact

from ccmcert.parallel import parallel
from ccmcert.cli.cli import app
from ccmcert.errors import ConfigError
from ccmcert.claims.gridbound import grid_bound
from ccmcert.claims.contraction import Contraction
from ccmcert.claims.obligations import InProcess
from ccmcert.run import Run
from ccmcert.claims.required import region_search
from ccmcert.claims import search as search_mod
from ccmcert.claims.search import plan_batch, recheck
from ccmcert.model.spec import load_system, loads_system
from ccmcert.train.train import TrainResult, build_loop, record_from_training
from ccmcert.artifact.verify import Options, verify_certificate

ROOT = Path(__file__).resolve().parents[1]
SYSTEMS = ["pendulum", "inverted_pendulum", "vanderpol", "manchester3d", "coupled_oscillators", "quadrotor10"]
runner = CliRunner()


# A leaf margin large enough that the pendulum's proof has 25 leaves (its Riccati metric has
# lambda_max 1).
DELTA = 0.45


@pytest.fixture(autouse=True)
def eager(monkeypatch, one_thread):
    monkeypatch.setattr(parallel, "EAGER", True)


@pytest.fixture(scope="module")
def pool():
    """One worker process for the whole module (each test would otherwise start its own): with
    this process, the two computing processes of --workers 2."""
    runner_ = parallel._Local(1, parallel.settings(1))
    yield runner_
    runner_.close()


class _Shared:
    """The module's pool lent to a Backend, which would otherwise start (and close) its own."""

    def __init__(self, pool):
        self.pool, self.processes = pool, pool.processes

    def start(self, key, payload):
        self.pool.start(key, payload)

    def ready(self):
        return self.pool.ready()

    def map(self, *args, **kw):
        self.pool.calls = getattr(self.pool, "calls", 0) + 1
        return self.pool.map(*args, **kw)

    @property
    def stolen(self):
        return self.pool.stolen

    def resize(self, processes):
        pass

    def close(self):
        pass


@pytest.fixture
def lent_pool(pool, monkeypatch):
    """The module's pool for any Backend, with batches of 8 boxes: a search makes one call per
    level, and a call of one batch is computed here, so the small proofs need small batches to
    reach the workers."""
    monkeypatch.setattr(parallel, "_Local", lambda processes, wanted: _Shared(pool))
    monkeypatch.setattr(search_mod, "MAX_BATCH", 8)
    pool.calls = 0
    return pool


@pytest.fixture(scope="module")
def pendulum_cert(tmp_path_factory):
    """A certificate of the shipped pendulum with a large leaf margin (delta = DELTA), so that its
    proof has 25 leaves (with the shipped delta a single leaf, X itself, leaves nothing to
    spread): the linear controller's proof, written as `train` writes a record."""
    data = yaml.safe_load((ROOT / "systems/pendulum.yaml").read_text())
    data["certificate"]["delta"] = DELTA
    spec = loads_system(yaml.safe_dump(data, sort_keys=False), "pendulum-delta.yaml")
    loop, _ = build_loop(spec)
    report = region_search(loop, loop.plant.domain, DELTA, 20_000, 30)
    rec, final = record_from_training(spec, TrainResult(loop, report, None))
    assert final.report.certified and report.proof.n_leaves > 8
    out = tmp_path_factory.mktemp("par") / "p.pt"
    artifact.save(rec, out)
    return out


def bits(t) -> np.ndarray:
    """The float64 values as their bit patterns: equal means equal bit for bit, NaN included."""
    return np.ascontiguousarray(np.asarray(t, dtype=np.float64)).view(np.int64)


def same_report(a, b):
    """Verdict, evidence, counterexample, open boxes and proof equal bit for bit."""
    assert a.verdict == b.verdict
    assert repr(a.evidence) == repr(b.evidence)  # repr of a float is exact; NaN equals NaN
    assert repr(a.counterexample) == repr(b.counterexample)
    assert (a.open_boxes is None) == (b.open_boxes is None)
    if a.open_boxes is not None:
        assert np.array_equal(bits(a.open_boxes), bits(b.open_boxes))
    assert (a.proof is None) == (b.proof is None)
    if a.proof is not None:
        for ta, tb in zip(a.proof.trees, b.proof.trees, strict=True):
            assert np.array_equal(ta.bits, tb.bits) and np.array_equal(ta.dims, tb.dims)
            assert ta.margins.keys() == tb.margins.keys()
            for k in ta.margins:
                assert np.array_equal(bits(ta.margins[k]), bits(tb.margins[k]))  # not to a tolerance


@pytest.mark.parametrize("name", [pytest.param(s, marks=pytest.mark.slow if s == "quadrotor10" else ()) for s in SYSTEMS])
def test_pool_search_is_the_single_process_search(name, pool):
    """Small batches (8 boxes) so that the levels span many batches, on the untrained loops of
    shipped systems: CERTIFIED, UNKNOWN and FALSIFIED searches alike."""
    spec = load_system(ROOT / f"systems/{name}.yaml")
    loop, _ = build_loop(spec)
    one = region_search(loop, loop.plant.domain, spec.certificate.delta, 600, 30, evaluator=InProcess(8))
    ev = parallel.ProcessPool(8, pool)
    two = region_search(loop, loop.plant.domain, spec.certificate.delta, 600, 30, evaluator=ev)
    same_report(one, two)
    if one.evidence["boxes"] > 8:
        assert ev.stats["remote_batches"] > 0  # the workers computed, not this process


def test_pool_recheck_is_the_single_process_recheck(pool):
    spec = load_system(ROOT / "systems/pendulum.yaml")
    loop, _ = build_loop(spec)
    obs = [Contraction(loop, DELTA)]  # a large margin: a proof of 25 leaves
    found = region_search(loop, loop.plant.domain, DELTA, 2000, 30, evaluator=InProcess(4))
    assert found.certified and found.proof.n_leaves > 8
    one = recheck(obs, loop.plant.domain, found.proof, loop.rho, evaluator=InProcess(4))
    ev = parallel.ProcessPool(4, pool)
    two = recheck(obs, loop.plant.domain, found.proof, loop.rho, evaluator=ev)
    assert one.certified and two.certified and one.evidence == two.evidence
    assert ev.stats["remote_batches"] > 0


@pytest.mark.slow
def test_the_batches_decide_the_bounds_not_the_process(pool):
    """The bounds of a box depend on the boxes that share its batch (the significance mask of
    definiteness.sym_abs_terms, here by an ulp); the same batches give the same numbers wherever
    they are computed."""
    spec = load_system(ROOT / "systems/manchester3d.yaml")
    loop, _ = build_loop(spec)
    obs = [Contraction(loop, spec.certificate.delta)]
    gen = torch.Generator().manual_seed(1)
    dom = loop.plant.domain
    lo = dom[:, 0] + torch.rand(64, 3, generator=gen, dtype=torch.float64) * (dom[:, 1] - dom[:, 0]) * 0.8
    width = torch.rand(64, 3, generator=gen, dtype=torch.float64) * torch.logspace(-6, -1, 64, dtype=torch.float64)[:, None]
    boxes = torch.stack([lo, lo + width * (dom[:, 1] - dom[:, 0])], -1)
    alone, together = InProcess(1).bounds(obs, boxes), InProcess(64).bounds(obs, boxes)
    assert not torch.equal(alone, together)  # other batches, other numbers
    for batch in (1, 7, 64):
        assert np.array_equal(bits(parallel.ProcessPool(batch, pool).bounds(obs, boxes)),
                              bits(InProcess(batch).bounds(obs, boxes)))


def test_verify_workers_2_is_workers_1(pendulum_cert, lent_pool):
    """The command line: re-check and fresh search, the same report with 1 and 2 workers."""
    outs = {}
    for w in ("1", "2"):
        for extra in ([], ["--search"]):
            r = runner.invoke(app, ["verify", str(pendulum_cert), "--json", "--workers", w, *extra])
            assert r.exit_code == 0, r.output
            data = json.loads(r.output[r.output.index("{"):])
            outs[w, tuple(extra)] = (data["verdict"], data["report"]["evidence"], data["checks"])
        if w == "1":
            assert lent_pool.calls == 0
    assert outs["1", ()] == outs["2", ()] and outs["1", ("--search",)] == outs["2", ("--search",)]
    assert lent_pool.calls >= 2  # the two-worker runs used the workers, in the re-check and the search


def test_library_verify_with_workers(pendulum_cert, lent_pool):
    cert = artifact.load_certificate(pendulum_cert)
    one = verify_certificate(cert, Options(search=True)).report
    two = verify_certificate(cert, Options(search=True), Run(workers=parallel.Workers(2))).report
    same_report(dataclass_without_time(one), dataclass_without_time(two))
    assert lent_pool.calls > 0


def dataclass_without_time(report):
    import dataclasses
    return dataclasses.replace(report, seconds=0.0)


def test_grid_bound_on_workers(pool):
    spec = load_system(ROOT / "systems/pendulum.yaml")
    loop, _ = build_loop(spec)
    args = (loop.plant, loop.metric, loop.rho, loop.plant.domain, 101, 1000)
    with parallel.Backend(parallel.Workers(2)) as be:
        be._runner = pool  # the module's processes
        spread = be.grid_spread(loop.plant, loop.metric)
        two = grid_bound(*args, spread=spread)
        be._runner = None
    assert grid_bound(*args) == two


# ------------------------------------------------------------------ memory, descriptions, errors


@pytest.mark.slow
def test_memory_limit_holds_for_the_run_not_per_worker():
    spec = load_system(ROOT / "systems/quadrotor10.yaml")
    loop, _ = build_loop(spec)
    obs = [Contraction(loop, 1e-6)]
    per_batch = plan_batch(obs, 10, 100_000) * obs[0].bytes_per_box()
    roomy = parallel.processes_within(obs, 10, 100_000, 64 << 30, plan_batch(obs, 10, 100_000, 64 << 30), 8)
    assert roomy == 8
    tight = 1 << 30  # the single-process plan fits, a second process does not
    batch = plan_batch(obs, 10, 100_000, tight)
    assert parallel.processes_within(obs, 10, 100_000, tight, batch, 8) == 1
    with parallel.Backend(parallel.Workers(8)) as be:
        ev = be.evaluator(obs, 10, 100_000, tight)
        assert isinstance(ev, InProcess) and ev.batch == batch  # the batches of one process, on one
        assert be.notes and "fit in --max-memory" in be.notes[0]
        mid = 4 << 30
        ev = be.evaluator(obs, 10, 100_000, mid)
        p = be._runner.processes + 1  # the workers and this process
        assert ev.batch == plan_batch(obs, 10, 100_000, mid) and 1 < p < 8
        total = parallel.store_bytes(10, 100_000) + parallel.INTERPRETER_BYTES + p * ev.batch * \
            obs[0].bytes_per_box() + (p - 1) * parallel.WORKER_BYTES
        assert total <= mid < total + ev.batch * obs[0].bytes_per_box() + parallel.WORKER_BYTES
        assert per_batch > 0


def test_description_rebuilds_the_same_obligations():
    spec = load_system(ROOT / "systems/vanderpol.yaml")
    loop, _ = build_loop(spec)
    with torch.no_grad():
        loop.controller.W_o.add_(0.01)  # trained weights, not the initial ones
    obs = [Contraction(loop, 1e-6)]
    key, payload = parallel.pack(parallel.obligations_description(obs))
    again = parallel.rebuild(parallel.unpack(payload))
    boxes = torch.tensor([[[-0.5, 0.0], [0.1, 0.4]], [[0.2, 0.3], [-1.0, -0.9]]], dtype=torch.float64)
    assert torch.equal(InProcess(4).bounds(again, boxes), InProcess(4).bounds(obs, boxes))
    desc = parallel.obligations_description(obs)
    desc["loops"][0]["system"]["fingerprint"]["g"] = desc["loops"][0]["system"]["fingerprint"]["g"] * 2
    with pytest.raises(ConfigError, match="differs from the caller's in g"):
        parallel.rebuild(desc)


def test_unknown_obligation_is_refused():
    class Other:
        name = "other"

    with pytest.raises(ConfigError, match="--workers 1"):
        parallel.obligations_description([Other()])


def test_workers_must_be_positive():
    r = runner.invoke(app, ["grid-bound", str(ROOT / "systems/pendulum.yaml"), "--workers", "0"])
    assert r.exit_code == 2 and "--workers 0" in r.output


def test_scheduler_without_distributed_is_a_clear_error(pendulum_cert, monkeypatch):
    real = builtins.__import__

    def no_distributed(name, *args, **kw):
        if name == "distributed" or name.startswith("distributed."):
            raise ImportError("No module named 'distributed'")
        return real(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_distributed)
    r = runner.invoke(app, ["verify", str(pendulum_cert), "--scheduler", "tcp://127.0.0.1:8786"])
    assert r.exit_code == 2
    assert "--scheduler" in r.output and "pip install 'ccmcert[cluster]'" in r.output


@pytest.mark.slow
def test_unreachable_scheduler_is_a_clear_error(pendulum_cert, monkeypatch):
    pytest.importorskip("distributed", reason="the cluster extra (distributed) is not installed")
    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT", 2.0)
    r = runner.invoke(app, ["verify", str(pendulum_cert), "--scheduler", "tcp://127.0.0.1:9"])
    assert r.exit_code == 2 and "cannot connect" in r.output


# ------------------------------------------------------------------ Dask


@pytest.mark.slow
def test_dask_local_cluster_is_the_single_process_run(pendulum_cert):
    distributed = pytest.importorskip("distributed", reason="the cluster extra (distributed) is not installed")
    cert = artifact.load_certificate(pendulum_cert)
    spec = load_system(ROOT / "systems/manchester3d.yaml")
    loop, _ = build_loop(spec)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster:
        workers = parallel.Workers(scheduler=cluster.scheduler_address)
        two = verify_certificate(cert, Options(search=True), Run(workers=workers)).report
        with parallel.Backend(workers) as be:
            ev = be.evaluator([Contraction(loop, 1e-6)], 3, 600)
            ev = ev.with_batch(2)  # a level is one call: batches of 2 boxes make even the first levels several
            dask_search = region_search(loop, loop.plant.domain, 1e-6, 600, 30, evaluator=ev)
            assert isinstance(ev, parallel.Dask) and ev.stats["remote_batches"] > 0
    one = verify_certificate(cert, Options(search=True)).report
    same_report(dataclass_without_time(one), dataclass_without_time(two))
    same_report(region_search(loop, loop.plant.domain, 1e-6, 600, 30, evaluator=InProcess(2)), dask_search)


def test_a_short_run_does_not_wait_for_starting_workers():
    spec = load_system(ROOT / "systems/pendulum.yaml")
    loop, _ = build_loop(spec)
    local = parallel._Local(1, parallel.settings(1))
    local.start(*parallel.pack(parallel.obligations_description([Contraction(loop, 1e-6)])))
    procs = list(local._ex._processes.values())
    local.close()  # the worker is still importing torch: closing stops it (no timing asserted:
    for p in procs:  # speed belongs in bench/parallel.py, and this machine may be loaded)
        # generous: a loaded 2-core CI machine may take seconds to reap it. join() is repeated:
        # the pool's own thread may reap the worker at the same moment, and a join racing it
        # returns before the exit code is stored, so one is_alive() may still say True
        deadline = time.monotonic() + 60
        while p.is_alive() and time.monotonic() < deadline:
            p.join(timeout=0.05)
        assert not p.is_alive()


class _Half:
    """An obligation parallel cannot describe: half the first side's width."""

    name, threshold, refuted_above = "half", 1.0, 0.0

    def bounds(self, box):
        return 0.5 * (box.hi[:, 0] - box.lo[:, 0])

    def bytes_per_box(self):
        return 64


def test_obligations_the_pool_cannot_send_are_computed_here(pool):
    boxes = torch.rand(40, 2, 1, dtype=torch.float64).sort(dim=-1).values.reshape(40, 1, 2).repeat(1, 2, 1)
    ev = parallel.ProcessPool(4, pool)
    assert torch.equal(ev.bounds([_Half()], boxes), InProcess(4).bounds([_Half()], boxes))
    assert ev.described and "--workers 1" in ev.described and ev.stats["remote_batches"] == 0
    with pytest.raises(parallel.NotDescribable):
        parallel.Dask(4, pool).bounds([_Half()], boxes)


def test_a_grown_sub_box_is_rebuilt_on_the_callers_domain():
    """certificate.region grow: the caller's plant lies on a sub-box of the text's X; the worker
    rebuilds that plant (it refused before: 'differs from the caller's in domain')."""
    spec = load_system(ROOT / "systems/vanderpol.yaml").grown(0.5)
    loop, _ = build_loop(spec)
    obs = [Contraction(loop, 1e-6)]
    again = parallel.rebuild(parallel.unpack(parallel.pack(parallel.obligations_description(obs))[1]))
    assert torch.equal(again[0].loop.plant.domain, loop.plant.domain)
    assert not torch.equal(loop.plant.domain, load_system(ROOT / "systems/vanderpol.yaml").plant.domain)
    boxes = torch.tensor([[[-0.5, 0.0], [0.1, 0.4]], [[0.2, 0.3], [-1.0, -0.9]]], dtype=torch.float64)
    assert torch.equal(InProcess(4).bounds(again, boxes), InProcess(4).bounds(obs, boxes))
