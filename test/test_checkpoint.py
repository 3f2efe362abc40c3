"""Checkpoints: atomic writes, full round trip, clear errors, inference loading (teacher)."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch

from direg_core.config import DiregConfig
from direg_core.errors import CheckpointError
from direg_core.model import build_model
from direg_core.training import checkpoint as ck


def _small_cfg() -> DiregConfig:
    cfg = DiregConfig()
    cfg.model.encoder_channels = [4, 8, 8, 8]
    cfg.model.decoder_channels = [8, 8, 8, 8]
    cfg.model.out_channels = 8
    return cfg


def _ckpt(cfg: DiregConfig) -> ck.Checkpoint:
    torch.manual_seed(0)
    student, teacher = build_model(cfg), build_model(cfg)
    opt = torch.optim.SGD(student.parameters(), lr=0.1, momentum=0.8)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, 0.99)
    return ck.Checkpoint(
        config=cfg,
        model=student.state_dict(),
        teacher=teacher.state_dict(),
        optimizer=opt.state_dict(),
        scheduler=sched.state_dict(),
        step=12,
        epoch=3,
        best_metric=0.5,
        rng=ck.rng_states(),
        trainer_state={"total_steps": 40},
    )


def test_round_trip_restores_everything_and_rng(tmp_path: Path) -> None:
    cfg = _small_cfg()
    c = _ckpt(cfg)
    path = ck.save_checkpoint(tmp_path / "last.pt", c)
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    back = ck.load_checkpoint(path)
    assert back.config == cfg and (back.step, back.epoch, back.best_metric) == (12, 3, 0.5)
    assert back.trainer_state == {"total_steps": 40} and back.model_version == ck.MODEL_VERSION
    for k, v in c.teacher.items():
        assert torch.equal(back.teacher[k], v)
    ck.set_rng_states(back.rng)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]  # no temp files left


def test_failed_write_keeps_the_old_file_and_no_temp(tmp_path: Path, monkeypatch) -> None:
    cfg = _small_cfg()
    path = ck.save_checkpoint(tmp_path / "last.pt", _ckpt(cfg))
    before = path.read_bytes()

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(path, _ckpt(cfg))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not found.*nope.pt"):
        ck.load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"definitely not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt.*corrupt"):
        ck.load_checkpoint(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt.*not a direg checkpoint"):
        ck.load_checkpoint(foreign)
    path = ck.save_checkpoint(tmp_path / "old.pt", _ckpt(_small_cfg()))
    raw = torch.load(path, weights_only=True)
    raw["format"] = 999
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match="old.pt.*format 999"):
        ck.load_checkpoint(path)
    raw["format"] = ck.CHECKPOINT_FORMAT
    raw["config"]["train"]["no_such_option"] = 1
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match="old.pt.*config.*no_such_option"):
        ck.load_checkpoint(path)


def test_inference_model_has_the_teacher_weights(tmp_path: Path) -> None:
    cfg = _small_cfg()
    c = _ckpt(cfg)
    path = ck.save_checkpoint(tmp_path / "best.pt", c)
    cfg2, model = ck.load_model_for_inference(path, "cpu")
    assert cfg2 == cfg and not model.training
    for k, v in model.state_dict().items():
        assert torch.equal(v, c.teacher[k])
    assert any(not torch.equal(c.teacher[k], c.model[k]) for k in c.model)
    # A checkpoint whose weights do not fit the model its config describes.
    raw = torch.load(path, weights_only=True)
    raw["config"]["model"]["out_channels"] = 16
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match="best.pt.*teacher weights do not fit"):
        ck.load_model_for_inference(path, "cpu")
