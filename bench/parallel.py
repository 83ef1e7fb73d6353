"""Issue 17, item 4: the verifier on 1 and 2 processes, and on Dask (docs/performance.md,
"Parallel verification").

0. the ceiling: one `verify --search --workers 1` alone, then two of them at once: on a machine
   whose other processes take cores, two processes cannot gain more than this.
1. verify: `ccmcert verify CERT [--search] --workers W --json` for W = 1, 2 (wall time of the
   command, start-up included, verify's own seconds, and the CPU seconds of the command and its
   workers), on the 10-state quadrotor's region (the hover box of systems/quadrotor10.yaml
   scaled by 6 and by 12, which the linear controller certifies with tens and about a thousand
   leaves) and on manchester3d over [-4, 4]^3 with a neural metric, whose proof
   has tens of thousands of leaves; the outputs of W = 1 and W = 2 must be the same but for the
   times.
2. train: `ccmcert train YAML --workers W` for W = 1, 2 (the quadrotor box x 12, and the
   manchester3d file of 1); the certificates must hold the same proof and weights.
3. the Dask path on one machine: a LocalCluster of one worker process, the time per batch of
   boxes above what the same batches take in this process (and the same for a pool of one
   worker process, the caller waiting).
4. a cluster of several workers on one machine, started as on a real cluster (`dask scheduler`,
   `dask worker --nworkers 4 --nthreads 1`, separate processes): the branch and bound of the
   manchester3d certificate on it, the batches and compute seconds of each worker (the
   scheduler's task stream), and the CPU seconds of the scheduler process and of the caller.
5. the parallelism in the searches themselves: the batches of every call of the evaluator, and
   from them the most that W workers could gain on the bounds (sum(b) / sum(ceil(b / W))).

    python3 bench/parallel.py            # about 15 minutes on 2 cores (the first run also trains
                                         # the certificates, about 8 minutes, kept under
                                         # bench/out/parallel/)
    python3 bench/parallel.py --out NAME # writes bench/out/NAME.json [default: parallel]

Certificates are trained once with --workers 1 and kept. Every command runs with one torch
thread per process (--threads 1, the default). Run it on an otherwise idle machine: a second
process only helps where a core is free.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from _common import ROOT, machine, table, write_json

WORK = ROOT / "bench" / "out" / "parallel"
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}


def quadrotor(scale: int) -> str:
    text = (ROOT / "systems/quadrotor10.yaml").read_text()
    h, a = 0.2 * scale, 0.05 * scale
    for s in ("px", "py", "pz", "vx", "vy", "vz"):
        text = re.sub(rf"(?m)^  {s}: \[.*\]$", f"  {s}: [-{h:g}, {h:g}]", text)
    text = re.sub(r"(?m)^  f: \[.*\]$", f"  f: [grav - {h:g}, grav + {h:g}]", text)
    for s in ("phi", "theta", "psi"):
        text = re.sub(rf"(?m)^  {s}: \[.*\]$", f"  {s}: [-{a:g}, {a:g}]", text)
    return text.replace("name: quadrotor10", f"name: quadrotor10_x{scale}")


def manchester(half: int, metric: str = "constant") -> str:
    text = (ROOT / "systems/manchester3d.yaml").read_text()
    for s in ("x1", "x2", "x3"):
        text = re.sub(rf"(?m)^  {s}: \[.*\]$", f"  {s}: [-{half}, {half}]", text)
    text = text.replace("metric: constant", f"metric: {metric}")
    return text.replace("name: manchester3d", f"name: manchester3d_{half}_{metric}")


def cli(*args, timeout: float = 3600) -> tuple[int, float, dict | None, str, float]:
    """Exit code, wall seconds, the JSON output, the end of stderr, and the CPU seconds of the
    command with its worker processes."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "ccmcert.cli.cli", *map(str, args)], capture_output=True, text=True,
                       env=ENV, timeout=timeout)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    try:
        data = json.loads(p.stdout)
    except json.JSONDecodeError:
        data = None
    return p.returncode, wall, data, p.stderr[-2000:], cpu


def system_file(name: str, text: str) -> Path:
    WORK.mkdir(parents=True, exist_ok=True)
    path = WORK / f"{name}.yaml"
    if not path.exists() or path.read_text() != text:
        path.write_text(text)
    return path


def certificate(name: str, text: str) -> Path:
    """The certificate of a system file, trained once (--workers 1) and kept, keyed by the text."""
    yaml_path = system_file(name, text)
    cert = WORK / f"{name}-{hashlib.sha256(text.encode()).hexdigest()[:12]}.pt"
    if not cert.exists():
        rc, wall, data, err, _ = cli("train", yaml_path, "-o", cert, "--workers", 1, "--json")
        print(f"  trained {name}: exit {rc} in {wall:.0f} s", flush=True)
        if not cert.exists():
            raise SystemExit(f"training {name} wrote no certificate: {err}")
    return cert


def _strip_times(data):
    if isinstance(data, dict):
        return {k: _strip_times(v) for k, v in data.items() if k not in ("seconds", "file")}
    if isinstance(data, list):
        return [_strip_times(v) for v in data]
    return data


def _times(got: dict, w: int, inner: str | None = "seconds") -> str:
    rc, wall, data, err, cpu = got[w]
    if data is None:
        return f"error ({err.strip().splitlines()[-1] if err.strip() else rc})"
    own = f" [{data[inner]:.1f}]" if inner else ""
    return f"{wall:.1f}{own}, CPU {cpu:.1f}"


def verify_rows(name: str, cert: Path, max_memory: int = 8192) -> list[dict]:
    rows = []
    for mode in ("re-check", "search"):
        extra = ["--search"] if mode == "search" else []
        got = {w: cli("verify", cert, "--workers", w, "--max-memory", max_memory, "--json", *extra) for w in (1, 2)}
        same = got[1][2] is not None and _strip_times(got[1][2]) == _strip_times(got[2][2])
        ev = (got[1][2] or {}).get("report", {}).get("evidence", {})
        ok = got[1][2] is not None and got[2][2] is not None
        rows.append({"run": f"verify {name} ({mode})", "verdict": (got[1][2] or {}).get("verdict"),
                     "boxes/leaves": f"{ev.get('boxes', ev.get('nodes'))}/{ev.get('leaves')}",
                     "1 process (s)": _times(got, 1), "2 processes (s)": _times(got, 2),
                     "speed-up": f"{got[1][1] / got[2][1]:.2f} [{got[1][2]['seconds'] / got[2][2]['seconds']:.2f}]"
                     if ok else "", "identical": same})
        print("  " + json.dumps(rows[-1]), flush=True)
    return rows


def ceiling_rows(name: str, cert: Path) -> list[dict]:
    """What the machine gives two processes at the time: one `verify --search --workers 1` alone,
    then two at once (no ccmcert code shared). 2 x alone / slower of the pair is the most two
    processes could gain then."""
    args = [sys.executable, "-m", "ccmcert.cli.cli", "verify", str(cert), "--search", "--workers", "1", "--json"]
    t = time.perf_counter()
    subprocess.run(args, env=ENV, capture_output=True, check=True)
    alone = time.perf_counter() - t
    t = time.perf_counter()
    pair = [subprocess.Popen(args, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(2)]
    ends = []
    for p in pair:
        p.wait()
        ends.append(time.perf_counter() - t)
    row = {"run": f"two independent verify --search {name} at once", "verdict": "",
           "boxes/leaves": "", "1 process (s)": f"{alone:.1f} alone", "2 processes (s)": f"{max(ends):.1f} the pair",
           "speed-up": f"{2 * alone / max(ends):.2f} at most", "identical": ""}
    print("  " + json.dumps(row), flush=True)
    return [row]


def library_search(cert: Path, workers, evaluator_stats: dict | None = None):
    """`verify --search`'s branch and bound of a certificate, called as a library, on `workers`."""
    from ccmcert.artifact import artifact
    from ccmcert.parallel import parallel
    from ccmcert.claims.contraction import Contraction
    from ccmcert.claims.required import region_search

    c = artifact.load_certificate(cert)
    loop = c.loop()
    spec = c.system.certificate
    t = time.perf_counter()
    with parallel.Backend(workers) as be:
        ev = be.evaluator([Contraction(loop, c.delta)], c.domain.shape[0], spec.max_boxes)
        rep = region_search(loop, c.domain, c.delta, spec.max_boxes, spec.max_depth, evaluator=ev)
        stats = getattr(ev, "stats", None)
    wall = time.perf_counter() - t
    if evaluator_stats is not None and stats is not None:
        evaluator_stats.update(stats)
    return wall, rep


def train_rows(name: str, text: str) -> list[dict]:
    yaml_path = system_file(name, text)
    got, recs = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for w in (1, 2):
            out = Path(tmp) / f"{name}-{w}.pt"
            got[w] = cli("train", yaml_path, "-o", out, "--workers", w, "--json")
            recs[w] = torch.load(out, weights_only=True) if out.exists() else None
    same = all(recs[w] is not None for w in (1, 2)) and _same_record(recs[1], recs[2])
    ev = (got[1][2] or {}).get("report", {}).get("evidence", {})
    ok = got[1][2] is not None and got[2][2] is not None
    row = {"run": f"train {name}", "verdict": (got[1][2] or {}).get("verdict"),
           "boxes/leaves": f"{ev.get('nodes')}/{ev.get('leaves')}", "1 process (s)": _times(got, 1),
           "2 processes (s)": _times(got, 2),
           "speed-up": f"{got[1][1] / got[2][1]:.2f} [{got[1][2]['seconds'] / got[2][2]['seconds']:.2f}]" if ok else "",
           "identical": same}
    print("  " + json.dumps(row), flush=True)
    return [row]


def _same_record(a: dict, b: dict) -> bool:
    """The same proof (bits, sides, margins) and the same weights."""
    def tensors(x, prefix=""):
        if isinstance(x, torch.Tensor):
            yield prefix, x
        elif isinstance(x, dict):
            for k, v in x.items():
                yield from tensors(v, f"{prefix}.{k}")
    parts = [(k, v) for key in ("proof", "controller", "metric") for k, v in tensors(a.get(key), key)]
    other = dict(tensors(b.get("proof"), "proof")) | dict(tensors(b.get("controller"), "controller")) \
        | dict(tensors(b.get("metric"), "metric"))
    return len(parts) == len(other) and all(k in other and torch.equal(v, other[k]) for k, v in parts)


def overhead_rows(cert: Path, batches: int = 60) -> list[dict]:
    """Seconds per batch above this process's own time for the same batches, through one worker
    (a pool of one process; a LocalCluster of one worker process), for small and full batches."""
    import distributed

    from ccmcert.artifact import artifact

    from ccmcert.parallel import parallel
    from ccmcert.claims.contraction import Contraction
    from ccmcert.claims.obligations import InProcess

    c = artifact.load_certificate(cert)
    obs = [Contraction(c.loop(), c.delta)]
    rows, old = [], parallel.EAGER
    parallel.EAGER = True  # every call to the worker, however small
    try:
        for size in (16, 1024):
            sets = [_boxes(c.domain, size, seed) for seed in range(batches)]
            local = []
            for _ in range(2):  # the second run: the first allocates and warms up
                t = time.perf_counter()
                here = [InProcess(size).bounds(obs, s) for s in sets]
                local.append(time.perf_counter() - t)
            local = local[1]
            pool = parallel._Local(1, parallel.settings(1))
            t_pool, same_pool = _timed_twice(parallel.ProcessPool(size, _Waiting(pool)), obs, sets, here)
            pool.close()
            with distributed.LocalCluster(n_workers=1, processes=True, threads_per_worker=1,
                                          dashboard_address=None) as cluster:
                with parallel.Backend(parallel.Workers(scheduler=cluster.scheduler_address)) as be:
                    t_dask, same_dask = _timed_twice(be.evaluator(obs, 3, 10_000).with_batch(size), obs, sets, here)
            rows.append({"batch (boxes)": size, "batches": batches, "here (ms/batch)": f"{1e3 * local / batches:.1f}",
                         "pool overhead (ms/batch)": f"{1e3 * (t_pool - local) / batches:.1f}",
                         "Dask overhead (ms/batch)": f"{1e3 * (t_dask - local) / batches:.1f}",
                         "identical": same_pool and same_dask})
            print("  " + json.dumps(rows[-1]), flush=True)
    finally:
        parallel.EAGER = old
    return rows


class _Waiting:
    """A pool whose caller takes no batches itself: what is measured is the round trip alone."""

    def __init__(self, pool):
        self.pool = pool

    def start(self, key, payload):
        self.pool.start(key, payload)

    def ready(self):
        return self.pool.ready()

    def map(self, key, payload, chunks, here=None):
        return self.pool.map(key, payload, chunks)


def _boxes(domain: torch.Tensor, count: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    span = domain[:, 1] - domain[:, 0]
    lo = domain[:, 0] + 0.95 * span * torch.rand(count, domain.shape[0], generator=g, dtype=torch.float64)
    return torch.stack([lo, lo + 0.05 * span], -1)


def _timed_twice(ev, obs, sets, here) -> tuple[float, bool]:
    """The second of two runs (the first starts the worker and rebuilds the model there)."""
    ev.bounds_many(obs, sets)
    t = time.perf_counter()
    got = ev.bounds_many(obs, sets)
    return time.perf_counter() - t, all(torch.equal(a, b) for a, b in zip(here, got))


class _Never:
    """A runner whose workers never start: the evaluator computes everything here and records
    the batches of each call."""

    def start(self, key, payload):
        pass

    def ready(self):
        return False


def available_rows(certs: dict) -> list[dict]:
    """How far more workers can go on these searches: a call of b batches takes at least
    ceil(b / W) batch times on W workers, so sum(b) / sum(ceil(b / W)) bounds the speed-up of the
    bounds (the rest of the search, splitting and bookkeeping, is the caller's)."""
    from ccmcert.artifact import artifact
    from ccmcert.parallel import parallel
    from ccmcert.claims.required import region_search

    rows = []
    for name, cert in certs.items():
        c = artifact.load_certificate(cert)
        ev = parallel.ProcessPool(1024, _Never(), 1, float("inf"))
        t = time.perf_counter()
        region_search(c.loop(), c.domain, c.delta, c.system.certificate.max_boxes, c.system.certificate.max_depth,
                      evaluator=ev)
        wall = time.perf_counter() - t
        sizes = ev.stats["sizes"]
        row = {"search": name, "calls": len(sizes), "batches": sum(sizes), "largest call": max(sizes),
               "bounds share": f"{ev.stats['local_seconds'] / wall:.0%}"}
        for w in (2, 4, 16, 64):
            row[f"bound W={w}"] = f"{sum(sizes) / sum(-(-b // w) for b in sizes):.1f}"
        rows.append(row)
        print("  " + json.dumps(row), flush=True)
    return rows


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cluster_rows(cert: Path, n_workers: int = 4) -> list[dict]:
    """Section 5 of the module docstring: per worker batches and compute seconds, the scheduler's CPU."""
    import distributed
    import psutil

    from ccmcert.parallel import parallel

    address = f"tcp://127.0.0.1:{_free_port()}"
    sched = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                              address.rsplit(":", 1)[1], "--no-dashboard"], env=ENV, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    workers = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers",
                                str(n_workers), "--nthreads", "1", "--no-dashboard"], env=ENV,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with distributed.Client(address, timeout=60) as client:
            client.wait_for_workers(n_workers, timeout=180)
            client.run_on_scheduler(_record_tasks)
            library_search(cert, parallel.Workers(scheduler=address))  # warm: every worker rebuilds the model
            proc, t0, cpu0 = psutil.Process(sched.pid), time.time(), time.process_time()
            s0 = sum(proc.cpu_times()[:2])
            stats = {}
            wall, rep = library_search(cert, parallel.Workers(scheduler=address), stats)
            sched_cpu, caller_cpu = sum(proc.cpu_times()[:2]) - s0, time.process_time() - cpu0
            stream = client.get_task_stream(start=t0)
        return _share_rows(stream, wall, sched_cpu, caller_cpu, stats, rep)
    finally:
        for p in (workers, sched):
            p.terminate()
        for p in (workers, sched):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def _record_tasks(dask_scheduler) -> None:
    """The scheduler's task stream (what the dashboard shows; without a dashboard, added here)."""
    from distributed.diagnostics.task_stream import TaskStreamPlugin

    if not any(isinstance(p, TaskStreamPlugin) for p in dask_scheduler.plugins.values()):
        dask_scheduler.add_plugin(TaskStreamPlugin(dask_scheduler))


def _share_rows(stream, wall, sched_cpu, caller_cpu, stats, rep) -> list[dict]:
    per = {}
    for task in stream:
        w = per.setdefault(task["worker"], {"batches": 0, "compute": 0.0, "transfer": 0.0})
        w["batches"] += 1
        for ss in task.get("startstops", ()):
            key = "compute" if ss["action"] == "compute" else "transfer"
            w[key] += ss["stop"] - ss["start"]
    rows = [{"worker": k.rsplit(":", 1)[-1], "batches": v["batches"], "compute (s)": f"{v['compute']:.1f}",
             "transfer (s)": f"{v['transfer']:.2f}", "share of wall": f"{v['compute'] / wall:.0%}"}
            for k, v in sorted(per.items())]
    total = sum(v["compute"] for v in per.values())
    rows.append({"worker": "all", "batches": sum(v["batches"] for v in per.values()),
                 "compute (s)": f"{total:.1f}", "transfer (s)": f"{sum(v['transfer'] for v in per.values()):.2f}",
                 "share of wall": f"wall {wall:.1f} s, {rep.evidence['boxes']} boxes, {stats.get('remote_batches')} of "
                                  f"{stats.get('batches')} batches on the cluster"})
    rows.append({"worker": "scheduler", "batches": "", "compute (s)": f"{sched_cpu:.2f} CPU",
                 "transfer (s)": "", "share of wall": f"{sched_cpu / wall:.1%} of the wall, "
                                                      f"{sched_cpu / max(total, 1e-9):.1%} of the workers' compute"})
    rows.append({"worker": "caller", "batches": "", "compute (s)": f"{caller_cpu:.2f} CPU", "transfer (s)": "",
                 "share of wall": f"{caller_cpu / wall:.1%} (the search itself, small levels, serialization)"})
    for r in rows:
        print("  " + json.dumps(r), flush=True)
    return rows


def main() -> None:
    out = sys.argv[sys.argv.index("--out") + 1] if "--out" in sys.argv else "parallel"
    torch.set_num_threads(1)
    info = {**machine(), "usable cores": len(os.sched_getaffinity(0)), "load before": os.getloadavg()}
    print(json.dumps(info), flush=True)
    q6, q12, mn = quadrotor(6), quadrotor(12), manchester(4, "neural")
    certs = {"quadrotor10 x6": certificate("quadrotor10_x6", q6), "quadrotor10 x12": certificate("quadrotor10_x12", q12),
             "manchester3d [-4,4]^3 neural": certificate("manchester3d_4_neural", mn)}
    print("verify", flush=True)
    timing = ceiling_rows("manchester3d [-4,4]^3 neural", certs["manchester3d [-4,4]^3 neural"])
    timing += [r for name, cert in certs.items() for r in verify_rows(name, cert)]
    print("train", flush=True)
    timing += train_rows("quadrotor10_x12", q12) + train_rows("manchester3d_4_neural", mn)
    print("overhead per batch", flush=True)
    overhead = overhead_rows(certs["manchester3d [-4,4]^3 neural"])
    print("a cluster of 4 workers on this machine", flush=True)
    share = cluster_rows(certs["manchester3d [-4,4]^3 neural"])
    print("the parallelism in the searches", flush=True)
    available = available_rows({k: v for k, v in certs.items() if "x6" not in k})
    info["load after"] = os.getloadavg()
    cols = ["run", "verdict", "boxes/leaves", "1 process (s)", "2 processes (s)", "speed-up", "identical"]
    print("\n" + table(timing, cols))
    print("\n" + table(overhead, list(overhead[0])))
    print("\n" + table(share, list(share[0])))
    print("\n" + table(available, list(available[0])))
    print(json.dumps({"load after": info["load after"]}))
    print(write_json(out, {"machine": info, "timing": timing, "overhead": overhead, "cluster": share,
                           "available": available}))


if __name__ == "__main__":
    main()
