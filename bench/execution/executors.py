"""Executors: how the units of a run (bench.execution.worker.run_unit) reach workers, and how their rows reach the driver's
journal, one episode at a time as each finishes, whatever the executor.

- inline: --workers 1, in the driver's process (debuggable, no pickling).
- pool: a process pool on this machine (spawned interpreters: no forked torch thread pools or MuJoCo contexts);
  workers push each finished episode onto a queue the driver drains while the units run.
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
from collections import defaultdict
from pathlib import Path

from tqdm import tqdm

from common.cli import Refused

from bench.execution.journal import EPISODE_KEY
from bench.execution.worker import _W, ensure_worker, init_worker, run_unit
from common.paths import ROOT

EXECUTORS = ("pool", "ray")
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


def _pool_init(cfg: dict, q) -> None:
    init_worker(cfg)
    _W["queue"] = q


def _pool_unit(unit) -> int:
    n = 0
    for rows in run_unit(unit):
        _W["queue"].put(rows)
        n += 1
    return n


def _pool(units, wcfg, workers, sink) -> None:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    with ctx.Pool(workers, initializer=_pool_init, initargs=(wcfg, q)) as pool:
        result = pool.map_async(_pool_unit, units, chunksize=1)
        got, expected = 0, None
        while expected is None or got < expected:
            try:
                rows = q.get(timeout=0.5)
            except queue.Empty:
                if expected is None and result.ready():
                    expected = sum(result.get())       # re-raises a worker's exception (a bug, not an episode's)
                continue
            sink(*rows)
            got += 1


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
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
    import ray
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
    import ray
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
