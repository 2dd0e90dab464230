"""The auto-tuner gives the same certificate on every executor (issue 13): serial, the
local process pool and a real Dask cluster (``distributed.LocalCluster``)."""

from __future__ import annotations

import pytest

from afmcore.autotune import TuneSpec, tune
from afmcore.autotune.executor import make_executor, task_seed


def _strip(cert: dict) -> dict:
    return {k: v for k, v in cert.items() if k not in ("elapsed_s", "executor")}


def _spec(executor: str) -> TuneSpec:
    return TuneSpec(
        executor=executor,
        grid="small",
        twin=False,
        scan_rates_hz=(30.0, 150.0),
        modes=("dc", "inv"),
        n_perturbed=4,
        max_workers=2,
    )


def test_task_seed_depends_only_on_parameters():
    assert task_seed(0, "rate", "inv", 150.0) == task_seed(0, "rate", "inv", 150.0)
    assert task_seed(0, "rate", "inv", 150.0) != task_seed(0, "rate", "dc", 150.0)
    assert task_seed(1, "rate", "inv", 150.0) != task_seed(0, "rate", "inv", 150.0)
    assert 0 <= task_seed(7, "x") < 2**31


def _square(x):
    return x * x


def test_local_pool_keeps_order():
    with make_executor("local", 2) as ex:
        seen = []
        assert ex.map(_square, range(7), lambda s, d, t: seen.append((s, d, t)), "sq") == [
            i * i for i in range(7)
        ]
    assert seen[-1] == ("sq", 7, 7) and len(seen) == 7


def test_dask_local_cluster_matches_local_pool():
    distributed = pytest.importorskip("distributed")
    serial = tune(_spec("serial"))
    local = tune(_spec("local"))
    with distributed.LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,
        protocol="tcp://",  # a real TCP scheduler, as a lab's cluster would be
        dashboard_address=None,
        host="127.0.0.1",
    ) as cluster:
        addr = cluster.scheduler_address.removeprefix("tcp://")
        dask = tune(_spec("dask://" + addr))
    assert dask["executor"].startswith("dask://")
    assert _strip(local) == _strip(serial)
    assert _strip(dask) == _strip(local)  # identical numbers, not merely close
