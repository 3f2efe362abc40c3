"""Where the overlapped labeller runs the next step: a thread, or a process of its own.

A thread is simple but shares Python's GIL with the student: the sparse convolutions are many
small torch ops, so the two halves of a step slow each other down (bench.perf.training: the
student's half 0.32 -> 0.52 s beside the thread). A spawned process runs the teacher at full speed
on the second core: it rebuilds the labeller from a ``LabellerSpec`` and reads the labelling copy of
the teacher from shared memory, which the caller rewrites in place between steps. Batches come back
pickled (a few hundred kB of numpy arrays per step).

Both take one step at a time: ``submit(step)``, then ``result()`` before the next ``submit``.
"""

from __future__ import annotations

import os
import pickle
import signal
import threading
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from multiprocessing.connection import Connection
from typing import Any

import torch
from torch import nn

from direg_core.errors import DiregInputError
from direg_core.sparse.norm import forget_folded_weights
from direg_core.threads import POOL_VARIABLES, limit_threads
from direg_core.training.labelling import LabellerSpec

THREAD_NAME = "direg-labeller"
JOIN_TIMEOUT_S = 10.0


class ThreadWorker:
    """Labels on one worker thread of this process with the caller's registrar."""

    def __init__(self, label: Callable[[int, Any], Any], registrar: Any, threads: int) -> None:
        self._label, self._registrar = label, registrar
        # torch's intra-op pool is per thread: the labeller's share of the cores (threads.py).
        self._pool = ThreadPoolExecutor(
            1,
            thread_name_prefix=THREAD_NAME,
            initializer=torch.set_num_threads,
            initargs=(threads,),
        )
        self._future: Future | None = None

    def submit(self, step: int) -> None:
        self._future = self._pool.submit(self._label, step, self._registrar)

    def result(self) -> Any:
        assert self._future is not None, "result() without submit()"
        fut, self._future = self._future, None
        return fut.result()

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True)


class ProcessWorker:
    """Labels in a spawned process around ``model``, whose tensors move to shared memory here.

    The caller may rewrite ``model`` in place only while no step is submitted. A worker error is
    raised by ``result()`` with the worker's traceback as a note; a dead worker is a RuntimeError.
    """

    def __init__(self, spec: LabellerSpec, model: nn.Module, threads: int) -> None:
        model.share_memory()
        # spawn: fork would copy the caller's torch thread pools and locks mid-use; torch's
        # context pickles the shared tensors as handles, not copies.
        ctx = torch.multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(child, spec, model, threads), name=THREAD_NAME, daemon=True
        )
        try:
            with _sigint_ignored(), _pool_environment(threads):
                self._proc.start()
        except (pickle.PicklingError, AttributeError, TypeError) as e:
            child.close()
            self._conn.close()
            raise DiregInputError(
                f"train.overlap_worker=process pickles the labeller for its process and could not: "
                f"{e}; use train.overlap_worker=thread (e.g. with a locally defined registrar "
                f"factory)"
            ) from e
        child.close()  # so a worker that dies shows as EOF here
        self._submitted = False

    def submit(self, step: int) -> None:
        try:
            self._conn.send(step)
        except (BrokenPipeError, ConnectionError) as e:
            raise self._dead() from e
        self._submitted = True

    def result(self) -> Any:
        assert self._submitted, "result() without submit()"
        self._submitted = False
        try:
            kind, payload, tb = self._conn.recv()
        except (EOFError, ConnectionError) as e:
            raise self._dead() from e
        if kind == "error":
            payload.add_note(f"raised in the labeller process:\n{tb}")
            raise payload
        return payload

    def _dead(self) -> RuntimeError:
        self._proc.join(JOIN_TIMEOUT_S)
        return RuntimeError(
            f"the labeller process (pid {self._proc.pid}) exited with code "
            f"{self._proc.exitcode} before returning its step (a traceback of its "
            f"own, if any, is on stderr)"
        )

    def shutdown(self) -> None:
        try:
            self._conn.send(None)
        except (BrokenPipeError, ConnectionError, OSError):
            pass  # already gone
        self._proc.join(JOIN_TIMEOUT_S)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(JOIN_TIMEOUT_S)
        self._conn.close()


@contextmanager
def _pool_environment(threads: int) -> Iterator[None]:
    """The OpenMP / BLAS pool sizes of a child being started: the child's imports of torch,
    faiss and numpy size their pools from the environment before ``_serve`` runs."""
    old = {var: os.environ.get(var) for var in POOL_VARIABLES}
    os.environ.update({var: str(threads) for var in POOL_VARIABLES})
    try:
        yield
    finally:
        for var, value in old.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored in this process while a child is started, so the child starts ignoring it.

    A spawned labeller imports torch for its first seconds before ``_serve`` can ignore SIGINT
    itself, and Ctrl-C reaches the whole process group: without this it would die of it. An
    ignored signal stays ignored across exec and Python keeps it so (a handler or a blocked mask
    would not survive the spawn). Only the main thread can change handlers; elsewhere a no-op.
    A Ctrl-C during the start itself (milliseconds) is dropped.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _serve(conn: Connection, spec: LabellerSpec, model: nn.Module, threads: int) -> None:
    """The labelling process: one step per request until ``None`` or the caller is gone."""
    # Ctrl-C goes to the whole process group; the trainer finishes its step and stops us.
    # (Already ignored since the start where the parent's main thread started us: _sigint_ignored.)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    limit_threads(threads)
    labeller, registrar = spec.build(model)
    while True:
        try:
            step = conn.recv()
        except (EOFError, ConnectionError):
            return
        if step is None:
            return
        # The trainer rewrote the teacher in shared memory since the last step.
        forget_folded_weights(model)
        try:
            reply: tuple = ("ok", labeller(step, registrar), "")
        except Exception as e:  # noqa: BLE001 - every error goes back to the trainer
            try:
                pickle.dumps(e)
            except Exception:  # noqa: BLE001 - an unpicklable error is sent by its text
                e = RuntimeError(f"{type(e).__name__}: {e}")
            reply = ("error", e, traceback.format_exc())
        try:
            conn.send(reply)
        except (BrokenPipeError, ConnectionError):
            return  # the trainer is gone (killed): nobody to label for
