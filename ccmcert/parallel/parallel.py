"""The verifier's batches on several cores (`ProcessPool`) or a Dask cluster (`Dask`).

Both are evaluators with the `bounds` method of `obligations.InProcess` and split a call into
exactly its batches (`batch` boxes, sliced the same way), send whole batches to workers and
concatenate the results in order. Bounds can depend on which boxes share a torch call (the
significance mask of `definiteness.sym_abs_terms` is taken over the batch), so the same
batches are what makes the results bit-identical to one process: same leaves, same margins,
same verdict. Which process computed a batch changes nothing, so a call whose work is too
small to pay for the transfer runs here.

Workers never receive pickled closures or compiled functions: they get a description made of
plain data (the system file's text, each module's config and state dict, rho, delta), saved
with `torch.save` and read back with `weights_only=True`, and rebuild the obligations once per
description (the plant once per system text and domain: under certificate.region grow the
domain is a sub-box of the text's, sent with it). The rebuilt plant is compared with this
process's on a fingerprint, and each worker checks that it runs the same ccmcert code, torch
and casadi, with the same float settings, before it computes anything (docs/cluster.md).
"""

from __future__ import annotations

import hashlib
import io
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import torch

from ccmcert.errors import CcmcertError, ConfigError
from ccmcert.run import DEFAULT_MAX_MEMORY
from ccmcert.model.loop import ClosedLoop
from ccmcert.model.metric_kinds import metric_from_config
from ccmcert.model.nets import Controller
from ccmcert.claims.obligations import InProcess, NotRegistered, Obligation, describe_obligation, rebuild_obligation
from ccmcert.claims.search import INTERPRETER_BYTES, plan_batch, store_bytes
from ccmcert.model.spec import loads_system

DTYPE = torch.float64
Tensor = torch.Tensor
WORKER_BYTES = 384 << 20    # one worker process: interpreter, torch, casadi, the rebuilt model (docs/performance.md)
LOCAL_MIN_SECONDS = 0.05    # a call expected to take less than this here stays here (process pool)
START_AFTER = 0.5           # seconds of bounds computed here after which the workers are started
PROBE = 8                   # where sending did not pay, every PROBE-th call is sent again
DASK_MIN_SECONDS = 0.25     # the same for a Dask cluster, whose round trip is longer
EAGER = False               # True: every call of two batches or more goes to the workers, waited for (tests)
CACHE = 4                   # descriptions a worker keeps rebuilt
CONNECT_TIMEOUT = 20.0      # seconds to reach a Dask scheduler
PKG = Path(__file__).resolve().parents[1]  # the ccmcert package


def available_cores() -> int:
    """The cores this process may run on (the default of --workers)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


# ------------------------------------------------------------------ descriptions


def module_record(module: torch.nn.Module) -> dict:
    return {"config": module.config(), "state": {k: v.detach().clone() for k, v in module.state_dict().items()}}


def plant_fingerprint(plant) -> dict:
    """What a rebuilt plant must reproduce bit for bit: its constants, f and df/dx at x* and at
    a second point."""
    x = plant.x_star[None]
    y = x + 0.1234567 * torch.arange(1, plant.n + 1, dtype=DTYPE)[None] / plant.n
    with torch.no_grad():
        pts = torch.cat([x, y])
        return {"g": plant.g, "kernel": plant.kernel, "x_star": plant.x_star, "u_star": plant.u_star,
                "domain": plant.domain, "f": plant.f(pts), "jacobian": plant.jacobian(pts)}


def _system(plant) -> dict:
    """The system file's text and the plant's domain, which is a sub-box of the text's under
    certificate.region grow (spec.grown), with what the rebuilt plant must reproduce."""
    spec = plant.spec
    return {"yaml": spec.source, "path": spec.path, "domain": plant.domain.clone(),
            "fingerprint": plant_fingerprint(plant)}


def loop_description(loop: ClosedLoop) -> dict:
    return {"system": _system(loop.plant), "controller": module_record(loop.controller),
            "metric": module_record(loop.metric), "rho": float(loop.rho)}


NotDescribable = NotRegistered  # an obligation that is not a registered kind: the pool computes it in the caller


def obligations_description(obligations: Sequence[Obligation]) -> dict:
    """Plain data from which a worker rebuilds the obligations: each registered obligation's own
    description (ccmcert.claims.obligations), its loop an index into the loops described once each
    (loops shared by identity stay shared). Raises NotDescribable on an obligation that is not a
    registered kind: the local pool then computes everything in the caller, the Dask evaluator
    refuses."""
    loops, index = [], {}

    def loop_index(loop: ClosedLoop) -> int:
        if id(loop) not in index:
            index[id(loop)] = len(loops)
            loops.append(loop_description(loop))
        return index[id(loop)]

    obs = [describe_obligation(ob, loop_index) for ob in obligations]
    return {"job": "bounds", "loops": loops, "obligations": obs}


def grid_description(plant, metric) -> dict:
    return {"job": "c2", "system": _system(plant), "metric": module_record(metric)}


def pack(description: dict) -> tuple[str, bytes]:
    """(key, payload): the description saved with torch.save, and its SHA-256."""
    buf = io.BytesIO()
    torch.save(description, buf)
    payload = buf.getvalue()
    return hashlib.sha256(payload).hexdigest(), payload


def unpack(payload: bytes) -> dict:
    return torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)


# ------------------------------------------------------------------ rebuilding (in a worker)


_PLANTS: dict = {}
_CONTEXTS: dict = {}
_LOCK = threading.Lock()


def _plant(system: dict):
    domain = system["domain"].to(DTYPE)
    key = hashlib.sha256(system["yaml"].encode() + domain.numpy().tobytes()).hexdigest()
    plant = _PLANTS.get(key)
    if plant is None:
        spec = loads_system(system["yaml"], system["path"])
        plant = spec.with_overrides(domain=domain.numpy().copy()).plant  # the caller's (sub-)box
        _PLANTS.clear()
        _PLANTS[key] = plant
    mine = plant_fingerprint(plant)
    for k, v in system["fingerprint"].items():
        if not torch.equal(mine[k], v):
            raise ConfigError(f"{system['path']}: the plant rebuilt from the system file's text differs from the "
                              f"caller's in {k} (was the system changed after it was read?); run with --workers 1")
    return plant


def _metric(plant, rec: dict):
    metric = metric_from_config(rec["config"], plant.spec, plant.x_star)
    metric.load_state_dict(rec["state"], strict=True)
    return metric.requires_grad_(False)


def _controller(plant, rec: dict) -> Controller:
    ctrl = Controller.from_config(rec["config"], plant.x_star, plant.u_star)
    ctrl.load_state_dict(rec["state"], strict=True)
    return ctrl.requires_grad_(False)


def rebuild(description: dict):
    """The worker's side of `obligations_description` / `grid_description`."""
    if description["job"] == "c2":
        plant = _plant(description["system"])
        return plant, _metric(plant, description["metric"])
    loops = []
    for d in description["loops"]:
        plant = _plant(d["system"])
        loops.append(ClosedLoop(plant, _controller(plant, d["controller"]), _metric(plant, d["metric"]), d["rho"]))
    return [rebuild_obligation(o, loops) for o in description["obligations"]]


def _context(key: str, payload: bytes):
    with _LOCK:
        ctx = _CONTEXTS.get(key)
        if ctx is None:
            ctx = rebuild(unpack(payload))
            while len(_CONTEXTS) >= CACHE:
                _CONTEXTS.pop(next(iter(_CONTEXTS)))
            _CONTEXTS[key] = ctx
        return ctx


# ------------------------------------------------------------------ settings


def code_fingerprint() -> str:
    """SHA-256 of ccmcert's own source files: workers must run the same code as the caller."""
    h = hashlib.sha256()
    for p in sorted(PKG.rglob("*.py")):
        h.update(p.relative_to(PKG).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def settings(threads: int) -> dict:
    """What a worker must share with this process for its bounds to be this process's."""
    import casadi

    return {"threads": int(threads), "dtype": str(torch.get_default_dtype()),
            "matmul": torch.get_float32_matmul_precision(), "deterministic": torch.are_deterministic_algorithms_enabled(),
            "code": code_fingerprint(), "torch": str(torch.__version__), "casadi": str(casadi.__version__)}


_APPLIED: dict = {}


def apply_settings(wanted: dict) -> None:
    """Refuse to compute with other code or libraries; take the caller's float settings."""
    with _LOCK:
        if _APPLIED == wanted:
            return
        here = settings(wanted["threads"])
        for k in ("code", "torch", "casadi"):
            if here[k] != wanted[k]:
                raise ConfigError(f"a worker runs another {'ccmcert source' if k == 'code' else k} "
                                  f"({here[k][:16]}) than the caller ({wanted[k][:16]}): install the same versions "
                                  "on every worker")
        torch.set_num_threads(wanted["threads"])
        torch.set_default_dtype(getattr(torch, wanted["dtype"].split(".")[-1]))
        torch.set_float32_matmul_precision(wanted["matmul"])
        torch.use_deterministic_algorithms(wanted["deterministic"])
        _APPLIED.clear()
        _APPLIED.update(wanted)


def work(key: str, payload: bytes, chunk: tuple, wanted: dict):
    """One batch in a worker: (batch, boxes) -> bounds (N, K), or (lo, hi) -> (c2 bound, its box)."""
    from ccmcert.claims.gridbound import c2_batch

    try:
        apply_settings(wanted)
        ctx = _context(key, payload)
        if isinstance(ctx, tuple):
            return c2_batch(ctx[0], ctx[1], chunk[0], chunk[1])
        return InProcess(chunk[0]).bounds(ctx, chunk[1])
    except CcmcertError as exc:  # its subclasses' constructors do not survive pickling
        raise ConfigError(str(exc)) from None


def _start_worker(wanted: dict) -> None:
    """Initializer of a pool process: Ctrl-C is the caller's to handle (it stops between levels)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    apply_settings(wanted)


def _warm(key: str, payload: bytes, wanted: dict) -> int:
    apply_settings(wanted)
    _context(key, payload)
    return os.getpid()


def _check_worker(wanted: dict) -> str:
    """Run on every Dask worker when connecting: '' if it can compute for this caller, else why not."""
    try:
        apply_settings(wanted)
    except CcmcertError as exc:
        return str(exc)
    return ""


# ------------------------------------------------------------------ where batches run


class _Local:
    """Worker processes ('spawn': torch and fork do not mix), started on demand and in the
    background: until they are ready the caller computes its batches itself. Once they are, the
    caller is one of the computing processes: it takes batches from the end of a call while the
    workers take them from the front (`map`)."""

    def __init__(self, processes: int, wanted: dict):
        self.processes, self.wanted = processes, wanted
        self._ex: ProcessPoolExecutor | None = None
        self._warming: list = []

    def start(self, key: str, payload: bytes) -> None:
        if self._ex is None:
            import multiprocessing

            self._ex = ProcessPoolExecutor(self.processes, mp_context=multiprocessing.get_context("spawn"),
                                           initializer=_start_worker, initargs=(self.wanted,))
            self._warming = [self._ex.submit(_warm, key, payload, self.wanted) for _ in range(self.processes)]

    def ready(self) -> bool:
        if self._ex is None:
            return False
        if EAGER:
            wait(self._warming)
        done = [f for f in self._warming if f.done()]
        for f in done:
            _result(f)  # a worker that could not start says why
        return len(done) == len(self._warming)

    def map(self, key: str, payload: bytes, chunks: list, here=None) -> list:
        """`work` on every chunk, in order. With `here` (the same computation in this process) the
        caller takes chunks from the end, each one no worker has started, until it meets one that
        a worker has (the first `processes` chunks are the workers')."""
        futures = [self._ex.submit(work, key, payload, c, self.wanted) for c in chunks]
        out, self.stolen = [None] * len(chunks), 0
        try:
            for i in range(len(chunks) - 1, self.processes - 1 if here is not None else len(chunks) - 1, -1):
                if not futures[i].cancel():
                    break
                out[i], self.stolen = here(chunks[i]), self.stolen + 1
            return [o if f.cancelled() else _result(f) for o, f in zip(out, futures)]
        finally:
            for f in futures:
                f.cancel()

    def resize(self, processes: int) -> None:
        """Fewer processes where a later plan needs more memory per batch (restarted on demand)."""
        if processes < self.processes:
            self.close()
            self.processes = processes

    def close(self) -> None:
        """Workers that are still starting are stopped rather than waited for (a short run that
        started them would otherwise wait seconds for their imports at its end)."""
        if self._ex is None:
            return
        procs = list(getattr(self._ex, "_processes", {}).values())
        if not all(f.done() for f in self._warming):
            stop = getattr(self._ex, "terminate_workers", None)  # Python 3.14
            if stop is not None:
                stop()
            else:
                for proc in procs:
                    proc.terminate()
            self._ex.shutdown(wait=False, cancel_futures=True)
        else:
            self._ex.shutdown(wait=True, cancel_futures=True)
        _reap(procs)
        self._ex, self._warming = None, []


def _reap(procs: list, grace: float = 5.0) -> None:
    """Wait for terminated workers; one still alive after `grace` seconds (a SIGTERM that landed
    while it was starting up) is killed, so that no worker outlives its pool."""
    for proc in procs:
        proc.join(timeout=grace)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=grace)


def _result(future):
    try:
        return future.result()
    except BrokenProcessPool:
        raise ConfigError("a worker process ended unexpectedly (out of memory?): lower --workers or "
                          "--max-memory") from None


def import_distributed():
    try:
        import distributed
    except ImportError:
        raise ConfigError("--scheduler needs Dask's distributed package, which is not installed: "
                          "pip install 'ccmcert[cluster]'") from None
    return distributed


class _Dask:
    """A client of a running Dask cluster: each description is scattered once to every worker, the
    batches are submitted as tasks and gathered in order."""

    def __init__(self, address: str, wanted: dict):
        distributed = import_distributed()
        self.address, self.wanted = address, wanted
        try:
            self.client = distributed.Client(address, timeout=CONNECT_TIMEOUT, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"--scheduler {address}: cannot connect to a Dask scheduler there ({exc})") from None
        problems = self.client.run(_check_worker, wanted)
        bad = {w: why for w, why in problems.items() if why}
        if not problems or bad:
            self.client.close()
            raise ConfigError(f"--scheduler {address}: " + ("the cluster has no workers" if not problems else
                              "; ".join(f"worker {w}: {why}" for w, why in sorted(bad.items()))))
        self._key, self._payload = None, None

    def start(self, key: str, payload: bytes) -> None:
        if key != self._key:
            if self._payload is not None:
                self._payload.release()
            self._payload = self.client.scatter(payload, broadcast=True, hash=False)
            self._key = key

    def ready(self) -> bool:
        return True

    def map(self, key: str, payload: bytes, chunks: list, here=None) -> list:
        """`work` on every chunk on the cluster, in order (`here` is not used: the caller waits)."""
        self.start(key, payload)
        futures = [self.client.submit(work, key, self._payload, c, self.wanted, pure=False) for c in chunks]
        try:
            return self.client.gather(futures)
        finally:
            for f in futures:
                f.release()

    def workers(self) -> int:
        return len(self.client.scheduler_info()["workers"])

    def close(self) -> None:
        self.client.close()


# ------------------------------------------------------------------ the evaluators


class _Spread:
    """What `ProcessPool` and `Dask` share (abstract): InProcess's batches, computed here when a
    call is small or the workers are not ready, else by the workers; the same numbers either way."""

    def __init__(self, batch: int, runner, threads: int = 1, min_seconds: float = LOCAL_MIN_SECONDS):
        self.batch, self.runner, self.threads, self.min_seconds = int(batch), runner, int(threads), min_seconds
        self.stats = {"calls": 0, "batches": 0, "remote_batches": 0, "local_seconds": 0.0, "remote_seconds": 0.0,
                      "sizes": []}  # sizes: the batches of each call, whose sum over ceil(size / W) bounds W workers
        self._rate: float | None = None  # seconds per box here, measured
        self._remote_rate: float | None = None  # seconds per box of a call sent to the workers
        self._skipped = 0
        self.described: str | None = None  # why the obligations cannot be sent, once known

    def bounds(self, obligations: Sequence[Obligation], boxes: Tensor) -> Tensor:
        """(N, n, 2) -> (N, K), exactly as InProcess(batch).bounds."""
        return self.bounds_many(obligations, [boxes])[0]

    def bounds_many(self, obligations: Sequence[Obligation], sets: Sequence[Tensor]) -> list[Tensor]:
        """[InProcess(batch).bounds(obligations, s) for s in sets], the batches of all sets at once."""
        n_batches = sum(-(-s.shape[0] // self.batch) for s in sets)
        self.stats["calls"] += 1
        self.stats["batches"] += n_batches
        self.stats["sizes"].append(n_batches)
        boxes = sum(s.shape[0] for s in sets)
        worth = EAGER or (self._rate is not None and boxes * self._rate >= self.min_seconds and self._pays())
        if n_batches >= 2 and self.described is None and (worth or self.stats["local_seconds"] >= START_AFTER):
            try:
                key, payload = pack(obligations_description(obligations))
            except NotDescribable as exc:
                if not self.computes_what_it_cannot_send:
                    raise
                self.described = str(exc)  # computed here: the same numbers
                return self._here(obligations, sets)
            self.runner.start(key, payload)  # in the background, for the calls to come
            if worth and self.runner.ready():
                return self._there(key, payload, obligations, sets, boxes)
        return self._here(obligations, sets)

    def _pays(self) -> bool:
        """Whether sending is faster than computing here, as last measured (on a machine whose other
        processes hold the cores it is not); every PROBE-th call measures again."""
        if self._remote_rate is None or self._remote_rate < self._rate:
            return True
        self._skipped += 1
        if self._skipped >= PROBE:
            self._skipped = 0
            return True
        return False

    def _here(self, obligations, sets) -> list[Tensor]:
        t = time.perf_counter()
        with _threads(self.threads):
            out = [InProcess(self.batch).bounds(obligations, s) for s in sets]
        dt, boxes = time.perf_counter() - t, sum(s.shape[0] for s in sets)
        self.stats["local_seconds"] += dt
        if boxes:
            self._rate = dt / boxes
        return out

    def _one(self, obligations, chunk) -> Tensor:
        with _threads(self.threads):
            return InProcess(chunk[0]).bounds(obligations, chunk[1])

    def _there(self, key: str, payload: bytes, obligations, sets, boxes: int) -> list[Tensor]:
        t = time.perf_counter()
        chunks, owner = [], []
        for i, s in enumerate(sets):
            for a in range(0, s.shape[0], self.batch):
                chunks.append((self.batch, s[a:a + self.batch].clone()))  # a copy: a view would send all of s
                owner.append(i)
        parts = self.runner.map(key, payload, chunks, here=lambda c: self._one(obligations, c))
        out = [[] for _ in sets]
        for i, p in zip(owner, parts):
            out[i].append(p)
        self.stats["remote_batches"] += len(chunks) - getattr(self.runner, "stolen", 0)
        dt = time.perf_counter() - t
        self.stats["remote_seconds"] += dt
        self._remote_rate = dt / boxes
        return [torch.cat(o) if o else torch.zeros(0, len(obligations), dtype=DTYPE) for o in out]

    def with_batch(self, batch: int):
        """The same workers with another batch size (another search's memory plan)."""
        return type(self)(batch, self.runner, self.threads, self.min_seconds)


class ProcessPool(_Spread):
    """The batches over worker processes of this machine (final)."""

    computes_what_it_cannot_send = True


class Dask(_Spread):
    """The batches over the workers of a Dask cluster (final): asked for explicitly, it refuses
    obligations it cannot send rather than compute them on the caller unannounced."""

    computes_what_it_cannot_send = False


class _threads:
    """torch's intra-op threads set to n for a block (the workers' setting, so that what is
    computed here is computed as there)."""

    def __init__(self, n: int):
        self.n = n

    def __enter__(self):
        self.old = torch.get_num_threads()
        if self.old != self.n:
            torch.set_num_threads(self.n)

    def __exit__(self, *exc):
        if self.old != self.n:
            torch.set_num_threads(self.old)


# ------------------------------------------------------------------ a run's workers


@dataclass(frozen=True)
class Workers:
    """How a run spreads its batches: `count` computing processes of this machine (this one and
    count - 1 workers), or the workers of the Dask cluster whose scheduler listens at
    `scheduler`; torch `threads` in each."""

    count: int = 1
    scheduler: str | None = None
    threads: int = 1
    notice: Callable[[str], None] | None = None  # told, once each, where fewer workers run than asked

    def __post_init__(self):
        if not isinstance(self.count, int) or self.count < 1:
            raise ConfigError(f"--workers {self.count!r}: must be at least 1")
        if self.scheduler is not None and not str(self.scheduler).strip():
            raise ConfigError("--scheduler: give the scheduler's address, e.g. tcp://10.0.0.5:8786")
        if not isinstance(self.threads, int) or self.threads < 1:
            raise ConfigError(f"--threads {self.threads!r}: must be at least 1")


def run_bytes(obligations: Sequence[Obligation], n: int, max_boxes: int, batch: int, processes: int) -> int:
    """The memory of a run on `processes` computing processes: this one's plan (the stored boxes,
    the interpreter, one batch) plus, for each of the other processes-1 workers, an interpreter
    with the model and one batch."""
    per_batch = batch * sum(ob.bytes_per_box() for ob in obligations)
    return store_bytes(n, max_boxes) + INTERPRETER_BYTES + per_batch + (processes - 1) * (WORKER_BYTES + per_batch)


def processes_within(obligations: Sequence[Obligation], n: int, max_boxes: int, max_memory: int | None,
                     batch: int, wanted: int) -> int:
    """The most computing processes (this one and its workers; at most `wanted`, at least 1)
    whose run fits in `max_memory`: the limit holds for the run, and the batch stays the
    one-process plan's."""
    limit = max_memory or DEFAULT_MAX_MEMORY
    p = wanted
    while p > 1 and run_bytes(obligations, n, max_boxes, batch, p) > limit:
        p -= 1
    return p


@dataclass
class Backend:
    """The workers of one run (a verification, a training): started once, on demand, and closed
    at the end (use as a context manager)."""

    workers: Workers = field(default_factory=Workers)
    notes: list = field(default_factory=list)

    def __post_init__(self):
        self._wanted = settings(self.workers.threads)
        self._runner = _Dask(self.workers.scheduler, self._wanted) if self.workers.scheduler else None

    def evaluator(self, obligations: Sequence[Obligation], n: int, max_boxes: int, max_memory: int | None = None):
        """The evaluator for one search or re-check: the one-process batch plan (search.plan_batch),
        on as many processes as the memory limit allows, or on the cluster."""
        batch = plan_batch(obligations, n, max_boxes, max_memory)
        w = self.workers
        if w.scheduler:
            return Dask(batch, self._runner, w.threads, DASK_MIN_SECONDS)
        p = processes_within(obligations, n, max_boxes, max_memory, batch, w.count)
        if p < w.count:
            need = run_bytes(obligations, n, max_boxes, batch, w.count)
            self._note(f"--workers {w.count}: {p} fit in --max-memory {(max_memory or DEFAULT_MAX_MEMORY) >> 20} MiB "
                       f"with batches of {batch} boxes and certificate.max_boxes = {max_boxes} ({w.count} need "
                       f"{-(-need >> 20)} MiB: raise --max-memory for them)")
        if p <= 1:
            return InProcess(batch)
        if self._runner is None:
            self._runner = _Local(p - 1, self._wanted)
        self._runner.resize(p - 1)
        return ProcessPool(batch, self._runner, w.threads, LOCAL_MIN_SECONDS)

    def grid_spread(self, plant, metric):
        """For gridbound.grid_bound: a function that computes its batches on the workers (None: here)."""
        w = self.workers
        if not w.scheduler and w.count <= 1:
            return None
        if self._runner is None:
            self._runner = _Local(w.count - 1, self._wanted)
        key, payload = pack(grid_description(plant, metric))

        def here(chunk: tuple):
            from ccmcert.claims.gridbound import c2_batch
            with _threads(w.threads):
                return c2_batch(plant, metric, chunk[0], chunk[1])

        def spread(chunks: list) -> list:
            self._runner.start(key, payload)
            self._runner.ready()  # a worker that cannot start says why
            return self._runner.map(key, payload, [(lo.clone(), hi.clone()) for lo, hi in chunks], here)
        return spread

    def _note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)
            if self.workers.notice is not None:
                self.workers.notice(text)

    def close(self) -> None:
        if self._runner is not None:
            self._runner.close()
            self._runner = None

    def __enter__(self) -> "Backend":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
