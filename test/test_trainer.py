"""The trainer: every mode learns on tiny synthetic pairs, no GT outside `supervised`, resume and
Ctrl-C continue bit-identically, logs / checkpoints / budget behave."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from trainer_support import NoPeekPair, TinyNet, state_copy, synthetic_pairs, tiny_cfg, tiny_trainer

from direg_core.errors import CheckpointError, DiregInputError
from direg_core.training.checkpoint import load_checkpoint, load_model_for_inference
from direg_core.training.logging import StepStats
from direg_core.training.trainer import Trainer


@pytest.mark.parametrize("mode", ["direg", "shared", "teacher_aug", "sgp"])
def test_unsupervised_modes_learn_without_reading_gt(mode: str, tmp_path: Path) -> None:
    tr = tiny_trainer(
        tiny_cfg(mode, max_steps=2),
        tmp_path,
        synthetic_pairs(4, 1, NoPeekPair),
        synthetic_pairs(2, 2, NoPeekPair),
    )
    s0, t0 = state_copy(tr.student), state_copy(tr.teacher)
    res = tr.fit(progress=False)
    assert res.steps == 2 and res.stopped_by == "steps"
    s1, t1 = state_copy(tr.student), state_copy(tr.teacher)
    assert any(not torch.equal(s0[k], s1[k]) for k in s0)
    if mode in ("direg", "teacher_aug"):
        # EMA teacher: moved, but only part of the way.
        assert tr.teacher is not tr.student
        assert any(not torch.equal(t0[k], t1[k]) for k in t0)
        assert any(not torch.equal(s1[k], t1[k]) for k in t0 if t1[k].is_floating_point())
    else:
        assert tr.teacher is tr.student
    kinds = {r["kind"] for r in tr.log.read()}
    assert {"train", "val"} <= kinds and (mode != "sgp" or "labels" in kinds)


def test_supervised_uses_gt_and_demands_it(tmp_path: Path) -> None:
    pairs = synthetic_pairs(4, 1)
    tr = tiny_trainer(tiny_cfg("supervised", max_steps=2), tmp_path, pairs)
    idx = np.array([0, 3])
    students = [tr.train_data.student_pair(i, np.random.default_rng(0)) for i in idx]
    labels = tr.labelling.labels(idx, students, StepStats(), tr.registrar)
    for lab, i in zip(labels, idx):
        np.testing.assert_array_equal(lab.T_target_from_source, pairs[i].T_gt)
    s0 = state_copy(tr.student)
    tr.fit(progress=False)
    assert any(not torch.equal(s0[k], v) for k, v in tr.student.state_dict().items())
    no_gt = synthetic_pairs(4, 1)
    no_gt[2].T_gt = None
    with pytest.raises(DiregInputError, match="supervised needs T_gt.*p2"):
        tiny_trainer(tiny_cfg("supervised"), tmp_path / "x", no_gt)
    tiny_trainer(tiny_cfg("direg"), tmp_path / "y", no_gt).fit(progress=False, until_step=1)


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> dict[str, dict[str, torch.Tensor]]:
    """Four direg steps in one go (6 pairs, batch 2: an epoch boundary and a validation inside)."""
    tr = tiny_trainer(tiny_cfg(), tmp_path_factory.mktemp("straight"))
    res = tr.fit(progress=False)
    assert res.steps == 4
    return {
        "student": state_copy(tr.student),
        "teacher": state_copy(tr.teacher),
        "momentum": {str(k): v["momentum_buffer"].clone() for k, v in tr.optimizer.state.items()},
    }


def _assert_same_run(tr: Trainer, straight: dict) -> None:
    for part, m in (("student", tr.student), ("teacher", tr.teacher)):
        for k, v in m.state_dict().items():
            assert torch.equal(v, straight[part][k]), f"{part}.{k} differs"
    for k, v in tr.optimizer.state.items():
        assert torch.equal(v["momentum_buffer"], straight["momentum"][str(k)])


def test_resume_continues_bit_identically(straight, tmp_path: Path) -> None:
    first = tiny_trainer(tiny_cfg(), tmp_path)
    assert first.fit(progress=False, until_step=2).stopped_by == "until_step"
    second = tiny_trainer(tiny_cfg(), tmp_path, resume_from=tmp_path / "last.pt")
    assert second.step == 2
    assert second.fit(progress=False).steps == 4
    _assert_same_run(second, straight)
    steps = [r["step"] for r in second.log.read() if r["kind"] == "val"]
    assert steps == sorted(steps) and len(steps) == len(set(steps))  # one run's log, no repeats


def test_ctrl_c_checkpoints_the_finished_step_and_resumes_identically(
    straight, tmp_path: Path
) -> None:
    tr = tiny_trainer(tiny_cfg(), tmp_path)
    real_step = tr._train_step

    def step_then_ctrl_c(**kw):
        if tr.step == 1:
            os.kill(os.getpid(), signal.SIGINT)  # arrives mid-step; the step still finishes
        return real_step(**kw)

    tr._train_step = step_then_ctrl_c
    # whatever SIGINT did before (default, or ignored under nohup / a background CI job) comes back
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        tr.fit(progress=False)
    ck = load_checkpoint(tmp_path / "last.pt")
    assert ck.step == 2 and ck.trainer_state["mid_step"] is False
    assert signal.getsignal(signal.SIGINT) is before
    resumed = tiny_trainer(tiny_cfg(), tmp_path, resume_from=tmp_path / "last.pt")
    resumed.fit(progress=False)
    _assert_same_run(resumed, straight)


def test_outputs_checkpoints_and_inference_model(tmp_path: Path) -> None:
    tr = tiny_trainer(tiny_cfg(), tmp_path)
    res = tr.fit(progress=False)
    assert (tmp_path / "metrics.jsonl").is_file() and (
        tmp_path / "curves.png"
    ).stat().st_size > 1000
    assert (
        res.best_checkpoint == tmp_path / "best.pt" and res.last_checkpoint == tmp_path / "last.pt"
    )
    assert res.best_fmr is not None and res.last_validation is not None
    assert set(res.timings) >= {"data", "teacher", "student_fwd_loss", "backward_ema"}
    cfg, model = load_model_for_inference(res.last_checkpoint, "cpu", builder=lambda c: TinyNet())
    for k, v in model.state_dict().items():
        assert torch.equal(v, tr.teacher.state_dict()[k])


def test_time_budget_fits_the_schedule_and_stops(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tr = tiny_trainer(
        tiny_cfg(max_steps=0, epochs=1000, time_budget_s=2.0, val_every_steps=0), tmp_path
    )
    assert tr.total_steps == 3000
    res = tr.fit(progress=True)
    assert res.total_steps < 3000 and res.elapsed_s < 6.0
    assert res.stopped_by in ("steps", "time_budget")
    # The bar shows the fitted plan, never the unfitted 3,000 steps (an ETA of a budget's x1000).
    bar = capsys.readouterr().err
    assert "train[direg]" in bar and "/3000" not in bar
    assert f"/{res.total_steps}" in bar


def test_request_stop_and_incompatible_resume(tmp_path: Path) -> None:
    tr = tiny_trainer(tiny_cfg(), tmp_path)
    tr.request_stop()  # e.g. from trainer_node's service thread
    with pytest.raises(KeyboardInterrupt):
        tr.fit(progress=False)
    assert load_checkpoint(tmp_path / "last.pt").step == 1
    assert tiny_trainer(tiny_cfg(), tmp_path, resume_from=True).step == 1
    with pytest.raises(CheckpointError, match="last.pt.*train.mode='direg'"):
        tiny_trainer(tiny_cfg("shared"), tmp_path, resume_from=True)


def test_the_progress_bar_names_a_skipped_step_and_keeps_nan_for_a_diverged_loss() -> None:
    from direg_core.training.trainer import progress_postfix

    assert progress_postfix(2.5, None, None) == "stage=train epoch=2.50 loss=skipped fmr=-"
    assert progress_postfix(3.0, 1.6543, 0.081) == "stage=train epoch=3.00 loss=1.654 fmr=0.08"
    assert "loss=nan" in progress_postfix(3.0, float("nan"), 0.1)  # a real NaN stays visible
