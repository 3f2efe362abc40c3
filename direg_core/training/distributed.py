"""Training across processes with torch.distributed: torchrun starts the ranks, DDP the student.

``direg train --nproc N`` runs ``python -m torch.distributed.run --standalone --nproc_per_node N
-m direg_core.cli train ...`` (``launch``); any torchrun invocation works the same, on one node or
many (``--nnodes``, ``--rdzv-backend c10d``, ``--rdzv-endpoint HOST:PORT``, ``--max-restarts``).
Inside, ``Dist.from_env`` reads torchrun's environment and joins the process group: gloo on CPU,
nccl on CUDA.

What keeps the ranks one run:
- data: rank r of W takes rows ``r*B : (r+1)*B`` of the step's global batch of ``W*B`` pairs
  (``training.data.batch_indices``), a pure function of (seed, epoch, rank, W);
- the student is wrapped in ``DistributedDataParallel``, which averages gradients in backward;
  BatchNorm running statistics are averaged over the ranks after every step (``sync_buffers``), so
  the students stay bitwise equal and the EMA teachers, updated on every rank, stay equal without
  sending them;
- decisions: the step count fitted to a time budget and the stop request are agreed (rank 0's
  budget, any rank's stop); validation, checkpoints, logs, plots and the progress bar are rank 0's.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn


@dataclass(frozen=True)
class Dist:
    """This process's place in a torchrun group."""

    rank: int
    world_size: int
    local_rank: int
    local_world_size: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @staticmethod
    def from_env() -> Dist | None:
        """The group torchrun started this process in; None outside torchrun (or one rank)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1 or "RANK" not in os.environ:
            return None
        return Dist(
            rank=int(os.environ["RANK"]),
            world_size=world,
            local_rank=int(os.environ.get("LOCAL_RANK", "0")),
            local_world_size=int(os.environ.get("LOCAL_WORLD_SIZE", str(world))),
        )

    def join(self, device: str) -> str:
        """Join the process group (gloo on CPU, nccl on CUDA); returns this rank's device."""
        import torch.distributed as tdist

        cuda = torch.device(device).type == "cuda"
        if cuda:
            device = f"cuda:{self.local_rank}"
            torch.cuda.set_device(device)
        if not tdist.is_initialized():
            backend = "nccl" if cuda else "gloo"
            store = _round_store()
            if store is None:
                tdist.init_process_group(backend)
            else:
                tdist.init_process_group(
                    backend, store=store, rank=self.rank, world_size=self.world_size
                )
        return device


def _round_store() -> Any:
    """The agent's store with this restart round's prefix, or None to let torch make the store.

    torchrun (torch >= 2.5) keeps one TCPStore for all restart rounds and hands it to the
    workers unprefixed, so after ``--max-restarts`` a rank can read the previous round's gloo or
    nccl addresses and fail with "connection refused" (pytorch/pytorch#135712, #167288). The
    round's prefix keeps each round's keys apart. Every node's agent counts the same restarts
    when the whole group restarts together, which torchrun does after any rank fails."""
    import torch.distributed as tdist

    if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") != "True":
        return None
    from torch.distributed.constants import default_pg_timeout

    client = tdist.TCPStore(
        os.environ["MASTER_ADDR"],
        int(os.environ["MASTER_PORT"]),
        is_master=False,
        timeout=default_pg_timeout,
    )
    return tdist.PrefixStore(f"direg/round_{restart_count()}", client)


def restart_count() -> int:
    """How often torchrun restarted this group (``--max-restarts``): > 0 means resume."""
    return int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0"))


def wrap(model: nn.Module, device: str) -> nn.Module:
    """The student as DDP sees it. ``static_graph``: every step is one forward (sources and
    targets together, ``norm_groups``) and one backward through the same layers, so DDP can skip
    its per-step search for unused parameters. Buffers start as rank 0's and are then averaged by
    ``sync_buffers`` after each step instead of broadcast in every forward."""
    from torch.nn.parallel import DistributedDataParallel

    ids = [torch.device(device).index] if torch.device(device).type == "cuda" else None
    return DistributedDataParallel(
        model, device_ids=ids, static_graph=True, forward_sync_buffers=False
    )


def sync_buffers(model: nn.Module) -> None:
    """Average the floating-point buffers (BatchNorm running statistics) over the ranks, in one
    all-reduce of them all (one per buffer cost 81 ms a step on gloo, 2 ranks on 2 cores)."""
    import torch.distributed as tdist

    bufs = [b for b in model.buffers() if b.is_floating_point()]
    if not bufs:
        return
    flat = torch.cat([b.reshape(-1) for b in bufs])
    tdist.all_reduce(flat)
    flat.div_(tdist.get_world_size())
    offset = 0
    for b in bufs:
        b.copy_(flat[offset : offset + b.numel()].view_as(b))
        offset += b.numel()


def any_rank(flag: bool, device: str) -> bool:
    """Whether ``flag`` holds on any rank (every rank gets the same answer)."""
    import torch.distributed as tdist

    t = torch.tensor([int(flag)], device=device)
    tdist.all_reduce(t, op=tdist.ReduceOp.MAX)
    return bool(t.item())


def from_main(value: int, device: str) -> int:
    """Rank 0's ``value`` on every rank."""
    import torch.distributed as tdist

    t = torch.tensor([int(value)], dtype=torch.int64, device=device)
    tdist.broadcast(t, src=0)
    return int(t.item())


def digest(model: nn.Module) -> str:
    """A hash of every parameter and buffer, bit for bit (for checking the ranks agree)."""
    h = hashlib.sha1()
    for k, v in model.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def ranks_agree(model: nn.Module) -> bool:
    """Whether ``model`` is bitwise the same on every rank."""
    import torch.distributed as tdist

    mine = digest(model)
    every: list[str | None] = [None] * tdist.get_world_size()
    tdist.all_gather_object(every, mine)
    return all(d == mine for d in every)


def ranks_record(step: int, world: int, student: nn.Module, teacher: nn.Module) -> dict[str, Any]:
    """The metrics record saying whether the ranks' student and teacher are bitwise equal."""
    agree = {"student": ranks_agree(student), "teacher": ranks_agree(teacher)}
    return {"kind": "ranks", "step": step, "world_size": world, **agree}


def leave() -> None:
    """Leave the process group (after the last collective)."""
    import torch.distributed as tdist

    if tdist.is_initialized():
        tdist.barrier()
        tdist.destroy_process_group()


def launch(nproc: int, argv: Sequence[str], max_restarts: int = 0) -> int:
    """``direg train --nproc N``: this machine's N ranks under torchrun; its exit code."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    cmd += [f"--nproc_per_node={nproc}", f"--max-restarts={max_restarts}"]
    cmd += ["-m", "direg_core.cli", *argv]
    return subprocess.call(cmd)
