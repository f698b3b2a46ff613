"""Executors: how the units of a run (bench.execution.worker.run_unit) reach workers, and how their rows reach the driver's
journal, one episode at a time as each finishes, whatever the executor.

- inline: --workers 1, in the driver's process (debuggable, no pickling).
- pool: a process pool on this machine (concurrent.futures over spawned interpreters: no forked torch thread pools or
  MuJoCo contexts); workers push each finished episode onto a queue that a driver thread drains while the units run.
  A worker process that dies (SIGKILL, the OOM killer) breaks the pool at once (BrokenProcessPool): the episodes not
  yet journalled run again in a new pool, up to POOL_RESTARTS times; after that the run stops with one line
  (`WorkersLost`) and `--resume` completes it. It never waits for an episode that nobody runs.
- ray: each unit is a Ray generator task on an existing cluster (--address) or on a local one started for the run
  (num_cpus = workers x threads; `connect`, before the run folder is written); the driver's ray.wait loop journals each episode as its task yields it. A worker
  lost mid-unit has the unit rerun by Ray (max_retries); the episodes it had already yielded come again and are
  dropped at the driver, which journals each (method, task, episode) once.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import os
import queue
import sys
import threading
import time
from collections import defaultdict
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from tqdm import tqdm

from bench.execution.journal import EPISODE_KEY
from bench.execution.worker import _W, ensure_worker, init_worker, run_unit
from common.cli import Refused
from common.paths import ROOT

EXECUTORS = ("pool", "ray")
POOL_RESTARTS = 2          # new pools after worker processes died, before the run stops (--resume completes it)
RAY_RETRIES = 3            # reruns of a unit whose worker process or node was lost (not of a unit that raised)
RAY_INSTALL = "pip install -e '.[ray]' (or pip install 'ray>=2.9,<3'), or --executor pool"


def make_units(jobs: list[tuple[int, str, int]], batch_envs: int, workers: int) -> list[tuple]:
    """(method, task, episode) jobs -> units (method, task, episodes). Batch 1: one episode a unit, in the jobs'
    order. Batch B: each (method, task)'s episodes split into as many units as keep every worker busy, but none with
    fewer than B episodes where it can be helped (its slots would idle); episodes are dealt round-robin, so that an
    interrupted run holds episodes from all over the range."""
    if batch_envs == 1:
        return [(mi, t, (e,)) for mi, t, e in jobs]
    groups: dict[tuple, list[int]] = defaultdict(list)
    for mi, t, e in jobs:
        groups[(mi, t)].append(e)
    per_group = math.ceil(workers / max(len(groups), 1))
    units = []
    for (mi, t), eps in groups.items():
        parts = max(1, min(math.ceil(len(eps) / batch_envs), per_group))
        units += [(mi, t, tuple(eps[k::parts])) for k in range(parts)]
    return units


class Sink:
    """The driver's end: each episode's rows into the journal once, a progress bar, a Parquet copy now and then."""

    def __init__(self, journal, total: int):
        self.journal, self.seen, self.duplicates = journal, journal.done(), 0
        self.bar = tqdm(total=total, desc="episodes", mininterval=1)

    def __call__(self, ep: dict, decs: list[dict]) -> None:
        key = tuple(ep[k] for k in EPISODE_KEY)
        if key in self.seen:                   # a rerun unit's episode that had reached us before its worker died
            self.duplicates += 1
            return
        self.seen.add(key)
        self.journal.append(ep, decs)
        self.bar.update()
        if self.bar.n % 50 == 0:
            self.journal.compact()

    def close(self):
        self.bar.close()


def execute(units, wcfg: dict, workers: int, journal, total: int, record: dict, executor: str = "pool",
            address: str | None = None) -> None:
    """Run every unit; `record` (meta.json's "cluster") is filled in with where they ran as soon as that is known."""
    sink = Sink(journal, total)
    try:
        if executor == "ray":
            return _ray(units, wcfg, sink, address, record)
        record.update(executor="pool", workers=workers, nodes=1, cpus=os.cpu_count())
        if workers == 1:
            init_worker(wcfg)
            for unit in units:
                for ep, decs in run_unit(unit):
                    sink(ep, decs)
        else:
            _pool(units, wcfg, workers, sink)
    finally:
        sink.close()


class WorkersLost(RuntimeError):
    """Worker processes died in every pool the run started: it stops, its journalled episodes kept."""

    def __init__(self, deaths: int, why: str):
        super().__init__(f"worker processes died {deaths} times ({why})")
        self.deaths = deaths


def _pool_init(cfg: dict, q) -> None:
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    init_worker(cfg)
    _W["queue"] = q


def _exit_with_parent(parent: int) -> None:
    """A pool worker whose driver was killed (SIGKILL: no cleanup ran) would otherwise go on to the end of its unit
    and then wait for work forever, holding its memory; it ends itself within a second instead."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _pool_unit(unit) -> int:
    n = 0
    for rows in run_unit(unit):
        _W["queue"].put(rows)          # a SimpleQueue: in the pipe before the unit's result is
        n += 1
    return n


class _Reader(threading.Thread):
    """Moves rows from the workers' pipe to the driver's thread. A worker killed while writing can leave half a
    message there, on which a read never returns: this thread is then left behind (a daemon, with the pool whose
    pipe it reads), never the driver."""

    def __init__(self, q):
        super().__init__(daemon=True)
        self.q, self.rows, self.error = q, queue.Queue(), None
        self.start()

    def run(self):
        try:
            while True:
                rows = self.q.get()
                if rows is None:
                    return
                self.rows.put(rows)
        except Exception as e:  # noqa: BLE001  (a garbled pipe after a worker died mid-write: the pool is broken)
            self.error = e

    def take(self, timeout: float) -> list:
        out = []
        try:
            out.append(self.rows.get(timeout=timeout))
            while True:
                out.append(self.rows.get_nowait())
        except queue.Empty:
            return out


def _pool(units, wcfg, workers, sink, restarts: int = POOL_RESTARTS) -> None:
    """Run the units in a pool; when a worker process dies, again in a new pool those of their episodes that are
    not journalled yet (sink.seen), up to `restarts` times."""
    labels = [m.label for m in wcfg["methods"]]
    for attempt in range(restarts + 1):
        if not units:                  # nothing left (a --resume of a whole run only compacts it again)
            return
        try:
            return _pool_once(units, wcfg, workers, sink)
        except BrokenProcessPool as e:
            units = [(mi, t, left) for mi, t, eps in units
                     if (left := tuple(ep for ep in eps if (labels[mi], t, ep) not in sink.seen))]
            why = " ".join(str(e).split()) or type(e).__name__
            if units and attempt == restarts:
                raise WorkersLost(attempt + 1, why) from e
            if units:
                tqdm.write(f"warning: a worker process died ({why}): rerunning the {sum(len(u[2]) for u in units)} "
                           f"episode(s) not yet journalled in a new pool ({attempt + 1} of {restarts})",
                           file=sys.stderr)


def _pool_once(units, wcfg, workers, sink) -> None:
    ctx = mp.get_context("spawn")
    q = ctx.SimpleQueue()
    reader = _Reader(q)
    pool = ProcessPoolExecutor(min(workers, len(units)), mp_context=ctx, initializer=_pool_init, initargs=(wcfg, q))
    healthy = False
    try:
        pending = {pool.submit(_pool_unit, u) for u in units}
        expected = got = 0
        while pending or got < expected:
            for rows in reader.take(timeout=0.2):
                sink(*rows)
                got += 1
            if reader.error is not None and got < expected and not pending:
                raise BrokenProcessPool(f"the workers' pipe broke ({reader.error})")
            done, pending = wait(pending, timeout=0.05, return_when=FIRST_COMPLETED)
            for f in done:
                expected += f.result()   # BrokenProcessPool when a worker died; a worker's exception (a bug) re-raised
        healthy = True
    except BrokenProcessPool:
        while batch := reader.take(timeout=0.5):       # rows that reached the pipe before the pool broke are kept
            for rows in batch:
                sink(*rows)
        raise
    finally:
        if healthy:
            q.put(None)                                # the reader's end; nobody else writes any more
            pool.shutdown(wait=True)
        else:
            _stop(pool)


def _stop(pool) -> None:
    """Stop a pool's workers now (an error, an interrupt, a broken pool): Python 3.11 has no public way to end
    running work, and shutdown would wait for it."""
    for p in list((getattr(pool, "_processes", None) or {}).values()):
        if p.is_alive():
            p.kill()
    pool.shutdown(wait=True, cancel_futures=True)


def ray_available() -> bool:
    try:
        import ray  # noqa: F401  (the optional [ray] extra: is it installed?)
    except ImportError:
        return False
    return True


def _ray_unit(cfg, unit):
    ensure_worker(cfg)
    yield from run_unit(unit)


def connect(executor: str, address: str | None, workers: int, threads: int):
    """Before anything is written: join the cluster at --address, or start a local one with workers x threads CPUs
    (Ray only). -> a function that leaves it again (shuts down a cluster started here; nothing for the pool)."""
    if executor != "ray":
        return lambda: None
    import ray  # ray: the optional [ray] extra, imported only with --executor ray
    if ray.is_initialized():                   # the caller's own cluster (the tests share one): theirs to close
        return lambda: None
    # workers import this checkout, not another copy of the package installed in the same environment
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    env = {"runtime_env": {"env_vars": {"PYTHONPATH": path}}}
    try:
        if address:
            ray.init(address=address, **env)
        else:
            ray.init(num_cpus=workers * threads, include_dashboard=False, **env)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise Refused(f"--executor ray{f' --address {address}' if address else ''}: Ray could not start or join a "
                      f"cluster ({type(e).__name__}: {e})",
                      "the address of a running cluster (`ray start --head` prints it; 'auto' for one on this "
                      "machine), or no --address for a local cluster") from e
    return ray.shutdown


def _ray(units, wcfg, sink, address, record: dict) -> None:
    import ray  # ray: the optional [ray] extra, imported only with --executor ray
    record.update(cluster_record(ray, address))
    try:
        task = ray.remote(num_cpus=wcfg["threads_per_worker"], max_retries=RAY_RETRIES,
                          retry_exceptions=False)(_ray_unit)
        cfg = ray.put(wcfg)
        pending = [task.remote(cfg, u) for u in units]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for gen in ready:
                try:
                    ref = next(gen)
                except StopIteration:
                    continue
                sink(*ray.get(ref))            # a unit out of retries raises here: the run stops, as the pool's would
                pending.append(gen)
    finally:
        record["duplicates_dropped"] = sink.duplicates


def cluster_record(ray, address) -> dict:
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return {"executor": "ray", "address": address or "local", "ray_version": ray.__version__, "nodes": len(nodes),
            "cpus": ray.cluster_resources().get("CPU"),
            "node_cpus": [n.get("Resources", {}).get("CPU") for n in nodes]}
