"""Teacher labelling of the next step on a second core while the student trains on this one.

On a CPU the small radar batches leave torch's intra-op threads idle (one training step takes the
same time on 1 and on 2 threads), so the only way a second core shortens a ``direg`` step is to
run the teacher's half of step ``t + 1`` (voxels, network, matching, RANSAC, pseudo-labels) beside
the student's half of step ``t`` (forward, loss, backward, EMA). The price: step ``t + 1`` is
labelled by the teacher as it was before step ``t``'s EMA update, one update older than the
sequential trainer's (the EMA moves it by at most ``1 - alpha`` <= 10 % of the way per step).

The labelling teacher is a copy synced from the EMA teacher at fixed points of the step, so what
a step's labels are is a function of the run, not of thread timing: a run resumed from a
checkpoint (which stores the copy) continues bit-identically, and a worker process (the default
on CPU: it escapes the GIL) labels exactly as a worker thread would.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import torch
from torch import nn

from direg_core.training.label_worker import ProcessWorker, ThreadWorker
from direg_core.training.labelling import LabellerSpec

T = TypeVar("T")


class OverlappedLabeller(Generic[T]):
    """Runs ``label(step, registrar)`` for the next step on a worker (``label_worker.py``).

    ``teacher``: the EMA teacher (read at each sync, never written here); ``make_registrar``
    builds the registrar around the labelling copy. ``spec``: run the worker in a process of its
    own, which rebuilds the labeller from it (None: a thread of this process); ``threads``: the
    worker's share of the cores (``direg_core.threads``). The copy is written
    only between steps (by ``take``, in the caller's thread); while a step is pending the worker
    reads it (and so may a checkpoint's ``state_dict``).
    """

    def __init__(
        self,
        teacher: nn.Module,
        make_registrar: Callable[[nn.Module], Any],
        label: Callable[[int, Any], T],
        spec: LabellerSpec | None = None,
        threads: int = 1,
    ) -> None:
        self.teacher = teacher
        self.model = copy.deepcopy(teacher).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.registrar = make_registrar(self.model)
        self._label = label
        self._spec = spec
        self._threads = threads
        self._worker: ThreadWorker | ProcessWorker | None = None
        self._pending: int | None = None
        self.prefetched_steps = 0  # steps whose labels came ready-made from the worker

    def take(self, step: int, prefetch: bool) -> tuple[T, bool]:
        """The labels of ``step`` and whether they were ready-made on the worker.

        Then the copy takes the teacher's current weights (the teacher before ``step``'s update)
        and, with ``prefetch``, the worker starts on ``step + 1``.
        """
        if self._pending == step:
            assert self._worker is not None
            self._pending = None
            out, prefetched = self._worker.result(), True
            self.prefetched_steps += 1
        else:
            self.discard()
            out, prefetched = self._label(step, self.registrar), False
        self._sync()
        if prefetch:
            self.start()
            assert self._worker is not None
            self._worker.submit(step + 1)
            self._pending = step + 1
        return out, prefetched

    def start(self) -> None:
        """Start the worker now (a process takes seconds to import torch: the trainer starts it
        before its first validation, which hides that); ``take`` starts it otherwise."""
        if self._worker is None:
            self._worker = (
                ThreadWorker(self._label, self.registrar, self._threads)
                if self._spec is None
                else ProcessWorker(self._spec, self.model, self._threads)
            )

    def discard(self) -> None:
        """Wait for a pending step and drop it (a later ``take`` recomputes it identically)."""
        if self._pending is not None:
            assert self._worker is not None
            self._pending = None
            try:
                self._worker.result()
            except Exception:  # noqa: BLE001 - recomputed by the next take, which raises it there
                pass

    def close(self) -> None:
        """Drop any pending step and stop the worker."""
        self.discard()
        if self._worker is not None:
            self._worker.shutdown()
            self._worker = None

    def _sync(self) -> None:
        with torch.no_grad():
            for dst, src in zip(
                self.model.state_dict().values(), self.teacher.state_dict().values()
            ):
                dst.copy_(src)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The labelling copy's weights (checkpointed: they label the next step)."""
        return {k: v.detach().clone() for k, v in self.model.state_dict().items()}
