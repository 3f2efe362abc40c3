"""Teacher labelling of the next step on a second core while the student trains on this one.

On a CPU the small radar batches leave torch's intra-op threads idle (one training step takes the
same time on 1 and on 2 threads), so the only way a second core shortens a ``direg`` step is to
run the teacher's half of step ``t + 1`` (voxels, network, matching, RANSAC, pseudo-labels) beside
the student's half of step ``t`` (forward, loss, backward, EMA). The price: step ``t + 1`` is
labelled by the teacher as it was before step ``t``'s EMA update, one update older than the
sequential trainer's (the EMA moves it by at most ``1 - alpha`` <= 10 % of the way per step).

The labelling teacher is a copy synced from the EMA teacher at fixed points of the step, so what
a step's labels are is a function of the run, not of thread timing: a run resumed from a
checkpoint (which stores the copy) continues bit-identically.
"""
from __future__ import annotations

import copy
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, Generic, TypeVar

import torch
from torch import nn

T = TypeVar("T")


class OverlappedLabeller(Generic[T]):
    """Runs ``label(step, registrar)`` for the next step on a worker thread.

    ``teacher``: the EMA teacher (read at each sync, never written here); ``make_registrar``
    builds the registrar around the labelling copy. The copy is written only between steps (by
    ``take``, in the caller's thread); while a step is pending the worker reads it (and so may a
    checkpoint's ``state_dict``).
    """

    def __init__(self, teacher: nn.Module, make_registrar: Callable[[nn.Module], Any],
                 label: Callable[[int, Any], T]) -> None:
        self.teacher = teacher
        self.model = copy.deepcopy(teacher).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.registrar = make_registrar(self.model)
        self._label = label
        self._pool: ThreadPoolExecutor | None = None
        self._pending: tuple[int, Future] | None = None

    def take(self, step: int, prefetch: bool) -> tuple[T, bool]:
        """The labels of ``step`` and whether they were ready-made on the worker.

        Then the copy takes the teacher's current weights (the teacher before ``step``'s update)
        and, with ``prefetch``, the worker starts on ``step + 1``.
        """
        if self._pending is not None and self._pending[0] == step:
            out, prefetched = self._pending[1].result(), True
            self._pending = None
        else:
            self.discard()
            out, prefetched = self._label(step, self.registrar), False
        self._sync()
        if prefetch:
            if self._pool is None:
                # Same intra-op thread count as the caller: the point is one more core, not more
                # threads per op.
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="direg-labeller",
                                                initializer=torch.set_num_threads,
                                                initargs=(torch.get_num_threads(),))
            self._pending = (step + 1, self._pool.submit(self._label, step + 1, self.registrar))
        return out, prefetched

    def discard(self) -> None:
        """Wait for a pending step and drop it (a later ``take`` recomputes it identically)."""
        if self._pending is not None:
            _, fut = self._pending
            self._pending = None
            try:
                fut.result()
            except Exception:  # noqa: BLE001 - recomputed by the next take, which raises it there
                pass

    def close(self) -> None:
        """Drop any pending step and stop the worker thread."""
        self.discard()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _sync(self) -> None:
        with torch.no_grad():
            for dst, src in zip(self.model.state_dict().values(), self.teacher.state_dict().values()):
                dst.copy_(src)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The labelling copy's weights (checkpointed: they label the next step)."""
        return {k: v.detach().clone() for k, v in self.model.state_dict().items()}
