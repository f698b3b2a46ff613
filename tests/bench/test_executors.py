"""--executor ray: the same episodes as the process pool, --resume, a worker killed mid-unit (its unit rerun, no
episode recorded twice), the cluster in meta.json; and the refusals. One local Ray cluster for the module (a start
costs seconds); without Ray installed only the refusals run."""
import json
import os
import sys
from pathlib import Path

import pandas as pd
import pytest
from conftest import importorskip_extra

from bench import run as bench_run

ROOT = Path(__file__).resolve().parents[2]
KEY = ["method", "task", "episode", "seed", "steps", "success"]


def run(args):
    return bench_run.main(["--suite", "metaworld", "--no-plots", "--tasks", "reach", *args])


def outcomes(folder):
    return pd.read_parquet(folder / "episodes.parquet")[KEY].sort_values(KEY).values.tolist()


@pytest.fixture(scope="module")
def cluster():
    ray = importorskip_extra("ray")
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def pool_run(tiny_ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("pool") / "run"
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--episodes", "3", "--workers", "1",
                "--out", str(out)]) == 0
    return out


def test_ray_gives_the_pool_episodes_and_records_the_cluster(cluster, tiny_ckpt, pool_run, tmp_path):
    out = tmp_path / "ray"
    address = cluster.get_runtime_context().gcs_address       # the module's cluster, as an existing one
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--episodes", "3", "--executor", "ray",
                "--address", address, "--out", str(out)]) == 0
    assert outcomes(out) == outcomes(pool_run)
    assert len(pd.read_parquet(out / "decodes.parquet")) == len(pd.read_parquet(pool_run / "decodes.parquet"))
    meta = json.loads((out / "meta.json").read_text())
    c = meta["cluster"]
    assert c["address"] == address and c["executor"] == "ray" and c["nodes"] == 1 and c["cpus"] == 2 and c["ray_version"] == cluster.__version__
    assert meta["config"]["executor"] == "ray"


def test_resume_under_ray(cluster, tiny_ckpt, pool_run, tmp_path):
    out = tmp_path / "resumed"
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--episodes", "1", "--executor", "ray",
                "--out", str(out)]) == 0
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--episodes", "3", "--executor", "ray",
                "--out", str(out), "--resume"]) == 0
    assert outcomes(out) == outcomes(pool_run)
    assert not pd.read_parquet(out / "decodes.parquet").duplicated(["task", "episode", "step"]).any()


def test_killed_worker_has_its_unit_rerun_and_nothing_recorded_twice(cluster, tiny_ckpt, tmp_path, monkeypatch):
    marker = tmp_path / "killed"
    # one unit of episodes 0, 1, 2 on 2 slots: the worker dies as episode 2 finishes, after 0 and 1 reached the
    # driver, so the rerun unit brings them again
    monkeypatch.setenv("VLA_TEST_CRASH", f"reach:2:{marker}")
    out = tmp_path / "crash"
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--episodes", "3", "--executor", "ray",
                "--batch-envs", "2", "--workers", "1", "--out", str(out)]) == 0
    assert marker.exists()                                     # the worker did die once
    assert int(marker.read_text()) != os.getpid()
    eps = pd.read_parquet(out / "episodes.parquet")
    assert sorted(eps.episode) == [0, 1, 2] and eps.error.isna().all()
    assert not pd.read_parquet(out / "decodes.parquet").duplicated(["task", "episode", "step"]).any()
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 3


def test_driver_journals_an_episode_that_comes_twice_once(tmp_path):
    """Ray may or may not hand over again what a rerun unit yields a second time: the driver keeps the first."""
    from bench.execution.executors import Sink
    from bench.execution.journal import Journal
    sink = Sink(Journal(tmp_path), total=2)
    ep = {"method": "ar@tiny", "task": "reach", "episode": 0, "steps": 5}
    for _ in range(2):
        sink(dict(ep), [{"method": "ar@tiny", "task": "reach", "episode": 0, "step": 0}])
    sink({**ep, "episode": 1}, [])
    sink.close()
    assert sink.duplicates == 1 and len(Journal(tmp_path).episodes) == 2 and len(Journal(tmp_path).decodes) == 1


@pytest.mark.parametrize("args,needle", [
    (["--address", "10.0.0.1:6379"], "--address 10.0.0.1:6379 without --executor ray would be ignored — valid: "
                                     "--executor ray --address ADDR"),
    (["--executor", "dask"], "--executor 'dask' is not a choice — valid: pool, ray"),
])
def test_executor_refusals(args, needle, capsys):
    assert bench_run.main(["--workers", "1", *args]) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize("address,needle", [
    ("127.0.0.1:1", "--address 127.0.0.1:1: nothing answers there"),     # ray.init would wait for minutes
    ("nowhere", "--address nowhere is not an address — valid: HOST:PORT"),
])
def test_bad_address_is_refused_before_anything_is_written(address, needle, capsys, tmp_path):
    importorskip_extra("ray")
    out = tmp_path / "x"
    assert bench_run.main(["--workers", "1", "--executor", "ray", "--address", address, "--out", str(out)]) == 2
    assert needle in capsys.readouterr().err and not out.exists()


def test_ray_missing_is_refused_with_how_to_install(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)             # `import ray` raises ImportError
    assert bench_run.main(["--workers", "1", "--executor", "ray", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "--executor ray: Ray is not installed" in err and "pip install -e '.[ray]'" in err
    assert not (tmp_path / "x").exists()
