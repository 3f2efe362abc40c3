"""The overlapped labeller (``train.overlap_teacher``): step t + 1 is labelled on a worker thread
or process by the teacher as it was before step t's update, deterministically, resumably, and
only where an EMA teacher exists."""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
from pathlib import Path

import pytest
import torch
from trainer_support import state_copy, synthetic_pairs, tiny_cfg, tiny_trainer

from direg_core.errors import DiregInputError
from direg_core.registrar import Registrar
from direg_core.training.checkpoint import load_checkpoint


def _checksum(m: torch.nn.Module) -> float:
    return float(sum(p.detach().double().sum() for p in m.parameters()))


def _recording(log: list[tuple[str, float, str]]):
    """A registrar factory whose instances log (which model, its checksum, the thread) per call."""

    class Recording(Registrar):
        def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
            log.append((self.role, _checksum(self.model), threading.current_thread().name))
            return super().register_many(pairs, voxels, check_cycle, **kw)

    def make(cfg, model, device):
        reg = Recording(cfg, model, device)
        reg.role = "main" if not make.made else "labeller"
        make.made += 1
        return reg

    make.made = 0
    return make


def _run(tmp_path: Path, steps: int = 5, **train) -> tuple[object, list, list[float]]:
    """An overlapped direg run; the teacher's checksum after each update, the initial one first."""
    log: list = []
    cfg = tiny_cfg(
        max_steps=steps, val_every_steps=0, overlap_teacher=True, overlap_worker="thread", **train
    )
    tr = tiny_trainer(cfg, tmp_path, registrar_factory=_recording(log))
    teacher_sums = [_checksum(tr.teacher)]
    real = tr._train_step

    def step(**kw):
        out = real(**kw)
        teacher_sums.append(_checksum(tr.teacher))
        return out

    tr._train_step = step
    tr.fit(progress=False)
    return tr, log, teacher_sums


def test_the_next_step_is_labelled_on_a_worker_by_the_teacher_one_update_back(
    tmp_path: Path,
) -> None:
    tr, log, teacher = _run(tmp_path)
    labels = [(s, th) for role, s, th in log if role == "labeller"]
    assert len(labels) == 5  # one labelling per step, validation on the main registrar
    assert labels[0][1] == threading.main_thread().name  # nothing to overlap with yet
    assert all(th.startswith("direg-labeller") for _, th in labels[1:])
    # step t was labelled by the teacher after update t - 2 (the initial one for t = 0, 1)
    expected = [teacher[0], teacher[0]] + teacher[1:4]
    assert [s for s, _ in labels] == expected
    assert teacher[4] != teacher[3]  # the schedule moves the teacher: the lag is real
    assert not any(t.name.startswith("direg-labeller") for t in threading.enumerate())
    assert [r for r in tr.log.read() if r["kind"] == "train"][-1]["t_label_wait"] >= 0.0


def test_an_overlapped_run_resumes_bit_identically(tmp_path: Path) -> None:
    cfg = tiny_cfg(max_steps=4, overlap_teacher=True, overlap_worker="thread")
    straight = tiny_trainer(cfg, tmp_path / "a")
    straight.fit(progress=False)
    first = tiny_trainer(cfg, tmp_path / "b")
    first.fit(progress=False, until_step=2)
    ck = load_checkpoint(tmp_path / "b" / "last.pt")
    assert "label_teacher" in ck.trainer_state  # the weights that label step 2
    second = tiny_trainer(cfg, tmp_path / "b", resume_from=True)
    second.fit(progress=False)
    for part in ("student", "teacher"):
        a, b = state_copy(getattr(straight, part)), state_copy(getattr(second, part))
        for k in a:
            assert torch.equal(a[k], b[k]), f"{part}.{k} differs"


def test_overlap_changes_the_run_only_by_the_teacher_lag(tmp_path: Path) -> None:
    # With the EMA frozen at alpha = 1 the lagged teacher is the same teacher: identical runs.
    runs = [
        tiny_trainer(
            tiny_cfg(
                max_steps=3, ema_start=1.0, ema_end=1.0, overlap_teacher=o, overlap_worker="thread"
            ),
            tmp_path / str(o),
        )
        for o in (False, True)
    ]
    for tr in runs:
        tr.fit(progress=False)
    a, b = state_copy(runs[0].student), state_copy(runs[1].student)
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("mode", ["shared", "supervised", "sgp"])
def test_modes_without_an_ema_teacher_do_not_overlap(mode: str, tmp_path: Path) -> None:
    tr = tiny_trainer(
        tiny_cfg(mode, max_steps=2, overlap_teacher=True, overlap_worker="thread"), tmp_path
    )
    assert tr.labeller is None
    tr.fit(progress=False)


def test_a_worker_error_reaches_the_caller(tmp_path: Path) -> None:
    class Failing(Registrar):
        def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
            if threading.current_thread().name.startswith("direg-labeller"):
                raise ValueError("labeller broke")
            return super().register_many(pairs, voxels, check_cycle, **kw)

    tr = tiny_trainer(
        tiny_cfg(max_steps=4, overlap_teacher=True, overlap_worker="thread"),
        tmp_path,
        registrar_factory=Failing,
    )
    with pytest.raises(ValueError, match="labeller broke"):
        tr.fit(progress=False)
    assert not any(t.name.startswith("direg-labeller") for t in threading.enumerate())
    assert tr.step == 1  # step 0 trained; step 1's labels failed on the worker


class _FailsInTheLabeller(Registrar):
    """Raises in a labelling process only (top level: the process unpickles it by name)."""

    def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
        if multiprocessing.parent_process() is not None:
            raise ValueError("labeller broke")
        return super().register_many(pairs, voxels, check_cycle, **kw)


class _DiesInTheLabeller(Registrar):
    def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
        if multiprocessing.parent_process() is not None:
            os._exit(3)
        return super().register_many(pairs, voxels, check_cycle, **kw)


def test_a_labeller_process_labels_exactly_as_a_thread(tmp_path: Path) -> None:
    # The EMA moves the teacher every step, so equal weights mean equal labels at every step.
    runs = {
        w: tiny_trainer(tiny_cfg(max_steps=4, overlap_teacher=True, overlap_worker=w), tmp_path / w)
        for w in ("thread", "process")
    }
    for tr in runs.values():
        tr.fit(progress=False)
        assert tr.labeller is not None and tr.labeller.prefetched_steps == 3
    assert runs["process"].labeller._spec is not None and runs["thread"].labeller._spec is None
    for part in ("student", "teacher"):
        a, b = state_copy(getattr(runs["thread"], part)), state_copy(getattr(runs["process"], part))
        assert all(torch.equal(a[k], b[k]) for k in a), part
    assert not multiprocessing.active_children()  # no worker outlives fit


def test_a_labeller_process_follows_the_teacher_of_the_sparse_network(tmp_path: Path) -> None:
    """The ResUNet folds each BatchNorm into its conv in eval mode, cached by the tensors'
    version counters, which a write from the trainer's process does not move in the labeller's:
    the labeller process must drop the folds each step, or it labels with its first teacher."""
    from direg_core.model import build_model

    # A large step rate moves the teacher far in a few steps, so stale folds change its matches.
    cfg = tiny_cfg(max_steps=6, overlap_teacher=True, lr=2.0, ema_start=0.5)
    # a small ResUNet: the folds matter, not the width
    cfg.model.encoder_channels, cfg.model.decoder_channels = [8, 8, 8, 8], [8, 8, 8, 8]
    runs = {}
    for w in ("thread", "process"):
        cfg.train.overlap_worker = w
        torch.manual_seed(0)
        runs[w] = tiny_trainer(cfg, tmp_path / w, model=build_model(cfg))
        runs[w].fit(progress=False)
    for part in ("student", "teacher"):
        a, b = state_copy(getattr(runs["thread"], part)), state_copy(getattr(runs["process"], part))
        assert all(torch.equal(a[k], b[k]) for k in a), part


def test_a_ctrl_c_while_the_labeller_process_starts_does_not_kill_it(tmp_path: Path) -> None:
    """Ctrl-C reaches the whole process group; in its first seconds the spawned labeller is
    still importing torch, before it can ignore SIGINT itself."""
    from direg_core.model import build_model
    from direg_core.training.label_worker import ProcessWorker
    from direg_core.training.labelling import LabellerSpec

    cfg = tiny_cfg(max_steps=2)
    worker = ProcessWorker(
        LabellerSpec(cfg, "direg", synthetic_pairs(4, 1), 1, Registrar, "cpu"),
        build_model(cfg).eval(),
        threads=1,
    )
    try:
        os.kill(worker._proc.pid, signal.SIGINT)  # at once: the child is importing
        worker.submit(0)
        batch = worker.result()
        assert len(batch.students) == cfg.train.batch_size and worker._proc.is_alive()
    finally:
        worker.shutdown()
    assert not multiprocessing.active_children()


def test_a_kept_labeller_process_serves_the_next_fit_as_a_straight_run(tmp_path: Path) -> None:
    """trainer_node trains in chunks (``until_step``); the process need not restart per chunk."""
    cfg = tiny_cfg(max_steps=4, overlap_teacher=True, overlap_worker="process")
    straight = tiny_trainer(cfg, tmp_path / "a")
    straight.fit(progress=False)
    chunked = tiny_trainer(cfg, tmp_path / "b")
    chunked.fit(progress=False, until_step=2, keep_labeller=True)
    worker = chunked.labeller._worker
    assert worker is not None and worker._proc.is_alive()
    chunked.fit(progress=False, keep_labeller=True)
    assert chunked.labeller._worker is worker and chunked.labeller.prefetched_steps == 2
    chunked.close()
    assert chunked.labeller._worker is None and not multiprocessing.active_children()
    a, b = state_copy(straight.student), state_copy(chunked.student)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_labeller_process_resumes_bit_identically(tmp_path: Path) -> None:
    cfg = tiny_cfg(max_steps=4, overlap_teacher=True, overlap_worker="process")
    straight = tiny_trainer(cfg, tmp_path / "a")
    straight.fit(progress=False)
    tiny_trainer(cfg, tmp_path / "b").fit(progress=False, until_step=2)
    second = tiny_trainer(cfg, tmp_path / "b", resume_from=True)
    second.fit(progress=False)
    a, b = state_copy(straight.student), state_copy(second.student)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_labeller_process_error_reaches_the_caller(tmp_path: Path) -> None:
    tr = tiny_trainer(
        tiny_cfg(max_steps=4, overlap_teacher=True, overlap_worker="process"),
        tmp_path,
        registrar_factory=_FailsInTheLabeller,
    )
    with pytest.raises(ValueError, match="labeller broke") as err:
        tr.fit(progress=False)
    assert any("labeller process" in n for n in getattr(err.value, "__notes__", []))
    assert tr.step == 1 and not multiprocessing.active_children()


def test_a_dead_labeller_process_is_a_clear_error(tmp_path: Path) -> None:
    tr = tiny_trainer(
        tiny_cfg(max_steps=4, overlap_teacher=True, overlap_worker="process"),
        tmp_path,
        registrar_factory=_DiesInTheLabeller,
    )
    with pytest.raises(RuntimeError, match="labeller process .* exited with code 3"):
        tr.fit(progress=False)
    assert not multiprocessing.active_children()


def test_an_unpicklable_registrar_factory_names_the_thread_worker(tmp_path: Path) -> None:
    class Local(Registrar):
        pass

    tr = tiny_trainer(
        tiny_cfg(max_steps=2, overlap_teacher=True, overlap_worker="process"),
        tmp_path,
        registrar_factory=Local,
    )
    with pytest.raises(DiregInputError, match="overlap_worker=thread"):
        tr.fit(progress=False)
    assert not multiprocessing.active_children()
