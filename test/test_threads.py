"""Thread counts: a run's processes split the cores instead of each taking all of them (on 2 cores
two processes of 2 OpenMP threads each made `direg train` ~30x slower than one thread each)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from direg_core.threads import ThreadPlan, available_cores, plan_threads

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "cores, labeller, plan",
    [
        (2, True, (1, 1)),  # this machine and CI: one core each, never 2 + 2
        (2, False, (2, 0)),  # supervised / shared: no labeller, every core to the student
        (1, True, (1, 1)),  # one core: the two processes take turns
        (4, True, (2, 2)),
        (16, True, (8, 8)),
        (5, True, (2, 3)),
    ],
)
def test_automatic_plan_never_gives_more_threads_than_cores(
    cores: int, labeller: bool, plan: tuple[int, int]
) -> None:
    p = plan_threads(0, labeller, cores=cores)
    assert (p.student, p.labeller) == plan
    assert p.student + p.labeller <= max(cores, 2)


def test_a_set_thread_count_is_the_users_choice_per_process() -> None:
    assert plan_threads(3, True, cores=2) == ThreadPlan(2, 3, 3)
    assert plan_threads(3, False, cores=2) == ThreadPlan(2, 3, 0)


def test_available_cores_follow_the_affinity_mask() -> None:
    # taskset / containers shrink the mask below os.cpu_count(): the plan must follow the mask.
    code = (
        "import os; os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]}); "
        "from direg_core.threads import available_cores; print(available_cores())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        check=True,
    )
    assert out.stdout.strip() == "1"
    assert available_cores() == len(os.sched_getaffinity(0))


def _pool_sizes() -> dict[str, int]:
    from threadpoolctl import threadpool_info

    return {
        f"{i['internal_api']}:{Path(i['filepath']).name}": i["num_threads"]
        for i in threadpool_info()
    }


def test_default_trainer_caps_every_pool_at_its_share(tmp_path: Path, monkeypatch) -> None:
    """The trainer with the default train.num_threads (0) on 2 cores: the student's process runs
    1 thread in torch, faiss and every BLAS, and hands the labeller process 1 as well."""
    import faiss  # noqa: F401 - its OpenMP and BLAS pools must be capped too
    from trainer_support import tiny_cfg, tiny_trainer

    from direg_core.threads import POOL_VARIABLES

    monkeypatch.setattr("direg_core.training.trainer.available_cores", lambda: 2)
    for var in POOL_VARIABLES:
        monkeypatch.setenv(var, "2")
    torch.set_num_threads(2)
    cfg = tiny_cfg(overlap_teacher=True, overlap_worker="process", num_threads=0)
    tr = tiny_trainer(cfg, tmp_path)
    try:
        assert tr.threads == ThreadPlan(2, 1, 1)
        assert torch.get_num_threads() == 1
        assert all(n == 1 for n in _pool_sizes().values()), _pool_sizes()
        assert all(os.environ[v] == "1" for v in POOL_VARIABLES)
        assert tr.labeller is not None and tr.labeller._threads == 1
        records = [r for r in tr.log.read() if r.get("kind") == "threads"]
        assert records and records[0]["student"] == 1 and records[0]["labeller"] == 1
    finally:
        tr.close()
        torch.set_num_threads(1)


def _report_pools(queue) -> None:  # runs in a spawned child
    import faiss  # noqa: F401
    import numpy  # noqa: F401
    import torch as t
    from threadpoolctl import threadpool_info

    queue.put((t.get_num_threads(), {i["filepath"]: i["num_threads"] for i in threadpool_info()}))


def test_a_spawned_labeller_starts_with_its_share(monkeypatch) -> None:
    """The labeller process imports torch, faiss and numpy before it can cap anything itself:
    the environment it is started with sizes those pools."""
    import multiprocessing

    from direg_core.training.label_worker import _pool_environment

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    with _pool_environment(1):
        proc = ctx.Process(target=_report_pools, args=(q,))
        proc.start()
    assert "OMP_NUM_THREADS" not in os.environ  # the parent's environment is restored
    torch_threads, pools = q.get(timeout=120)
    proc.join(30)
    assert torch_threads == 1
    assert pools and all(n == 1 for n in pools.values()), pools
