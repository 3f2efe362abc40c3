"""Thread counts per process, chosen so that a run's processes never oversubscribe the cores.

A ``direg`` step runs in two processes: the student in the training process and the overlapped
teacher in a labeller process (``training/overlap.py``). Each links several OpenMP and BLAS pools
(torch's libgomp, faiss's libgomp and OpenBLAS, numpy's OpenBLAS), each sized to every core by
default. On 2 cores that is 2 spinning OpenMP teams per process on 2 cores: ``direg train`` made
38 steps/min with 2 threads each against 137 with this split (``python -m bench.perf.threads``,
2026-12-18). So the available
cores (the affinity mask, not the machine's count: containers and ``taskset`` shrink it) are split
between the processes, and every pool of a process is capped at its share.
"""

from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass
from typing import Any

# Environment variables that size the OpenMP / BLAS pools of libraries loaded later in this
# process and of every child it starts (spawned children re-import torch, faiss and numpy).
POOL_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def available_cores() -> int:
    """Cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class ThreadPlan:
    """Threads of the training process (``student``) and of the labeller (``labeller``; 0: no
    labeller of its own) out of ``cores``."""

    cores: int
    student: int
    labeller: int

    def as_record(self) -> dict[str, Any]:
        return {"kind": "threads", **asdict(self)}


def plan_threads(num_threads: int, labeller: bool, cores: int | None = None) -> ThreadPlan:
    """The split for a run: ``num_threads`` > 0 gives each process that many (the user's
    choice, even if it oversubscribes); 0 splits the available cores, half (rounded down, at
    least one) to the student and the rest to a labeller where there is one."""
    n = available_cores() if cores is None else max(1, cores)
    if num_threads > 0:
        return ThreadPlan(n, num_threads, num_threads if labeller else 0)
    if not labeller:
        return ThreadPlan(n, n, 0)
    student = max(1, n // 2)
    return ThreadPlan(n, student, max(1, n - student))


def limit_threads(n: int) -> None:
    """Cap every thread pool of this process at ``n``: torch's intra-op pool, the OpenMP and BLAS
    pools already loaded (threadpoolctl) and, through the environment, those loaded later and
    those of child processes."""
    from threadpoolctl import threadpool_limits

    n = max(1, int(n))
    for var in POOL_VARIABLES:
        os.environ[var] = str(n)
    torch = sys.modules.get("torch")  # not imported yet: it reads OMP_NUM_THREADS when it is
    if torch is not None:
        torch.set_num_threads(n)
    threadpool_limits(limits=n)


def plan_workers(workers: int, jobs: int, cores: int | None = None) -> int:
    """Worker processes for ``jobs`` independent jobs of one thread each (``direg index``,
    ``direg simulate``): ``workers`` > 0 is the user's choice; 0 gives one per available core.
    Never more than there are jobs."""
    n = (available_cores() if cores is None else max(1, cores)) if workers <= 0 else workers
    return max(1, min(n, jobs))
