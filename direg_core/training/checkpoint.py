"""Checkpoints: everything a run needs to continue bit-identically, written atomically.

One file holds the config (as a plain dict), the student, the teacher (the deployed model), the
optimiser, the scheduler, step, epoch, the best validation metric, the RNG states (python, numpy,
torch) and mode-specific trainer state. It is written to a temporary file in the same folder and
moved into place with ``os.replace``, so a crash mid-write never leaves a truncated checkpoint.
Everything is stored as plain types and tensors so ``torch.load(weights_only=True)`` can read it:
a checkpoint passed to ``direg register`` cannot execute code.
"""

from __future__ import annotations

import os
import random
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from torch import nn

from direg_core import __version__
from direg_core.config import DiregConfig
from direg_core.config_io import from_dict, to_dict, with_registration, without_retired
from direg_core.errors import CheckpointError, ConfigError

# Bumped whenever the layout of the checkpoint dict changes incompatibly.
CHECKPOINT_FORMAT = 1
MODEL_VERSION = f"direg-resunet-{__version__}"


@dataclass
class Checkpoint:
    """The contents of one checkpoint file (``config`` parsed back into a ``DiregConfig``)."""

    config: DiregConfig
    model: dict[str, torch.Tensor]
    teacher: dict[str, torch.Tensor]
    optimizer: dict[str, Any] | None = None
    scheduler: dict[str, Any] | None = None
    step: int = 0
    epoch: int = 0
    best_metric: float | None = None
    rng: dict[str, Any] = field(default_factory=dict)
    trainer_state: dict[str, Any] = field(default_factory=dict)
    model_version: str = MODEL_VERSION


def rng_states() -> dict[str, Any]:
    """Python, numpy (legacy global) and torch RNG states as plain types / tensors."""
    # legacy=True (the default) gives the tuple; numpy's stub types the dict form too.
    name, keys, pos, has_gauss, cached = cast(
        tuple[str, np.ndarray, int, int, float], np.random.get_state()
    )
    return {
        "python": random.getstate(),
        "numpy": {
            "name": name,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "torch": torch.get_rng_state(),
    }


def set_rng_states(states: dict[str, Any]) -> None:
    """Restore what :func:`rng_states` captured (missing entries are left alone)."""
    if "python" in states:
        v, internal, gauss = states["python"]
        random.setstate((v, tuple(internal), gauss))
    if "numpy" in states:
        n = states["numpy"]
        np.random.set_state(
            (
                n["name"],
                n["keys"].numpy().astype(np.uint32),
                n["pos"],
                n["has_gauss"],
                n["cached_gaussian"],
            )
        )
    if "torch" in states:
        torch.set_rng_state(states["torch"])


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> Path:
    """Write ``ckpt`` atomically to ``path`` (temp file in the same folder, then ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    config = to_dict(ckpt.config)
    # The simulator made the data, not the model: a checkpoint's config is what registers.
    config.pop("sim", None)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model_version": ckpt.model_version,
        "config": config,
        "model": ckpt.model,
        "teacher": ckpt.teacher,
        "optimizer": ckpt.optimizer,
        "scheduler": ckpt.scheduler,
        "step": ckpt.step,
        "epoch": ckpt.epoch,
        "best_metric": ckpt.best_metric,
        "rng": ckpt.rng,
        "trainer_state": ckpt.trainer_state,
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        # Also on KeyboardInterrupt: never leave a half-written temp file behind.
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint; raise a ``CheckpointError`` naming the file if missing, corrupt or
    foreign."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated / non-torch files
        raise CheckpointError(
            f"checkpoint {path} is corrupt or not a direg checkpoint ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(raw, dict) or "format" not in raw:
        raise CheckpointError(f"{path} is not a direg checkpoint (no 'format' entry)")
    if raw["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has format {raw['format']}, this direg reads "
            f"format {CHECKPOINT_FORMAT}"
        )
    missing = [k for k in ("config", "model", "teacher", "step") if k not in raw]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {missing}")
    try:
        cfg = from_dict(DiregConfig, without_retired(raw["config"]))
    except ConfigError as e:
        raise CheckpointError(
            f"checkpoint {path} holds a config this direg cannot read: {e}"
        ) from None
    return Checkpoint(
        config=cfg,
        model=raw["model"],
        teacher=raw["teacher"],
        optimizer=raw.get("optimizer"),
        scheduler=raw.get("scheduler"),
        step=int(raw["step"]),
        epoch=int(raw.get("epoch", 0)),
        best_metric=raw.get("best_metric"),
        rng=raw.get("rng") or {},
        trainer_state=raw.get("trainer_state") or {},
        model_version=str(raw.get("model_version", "")),
    )


def load_resumable(path: str | Path, cfg: DiregConfig) -> Checkpoint:
    """A checkpoint that a run with ``cfg`` can continue: same voxels, network and mode."""
    ckpt = load_checkpoint(path)
    for part in ("voxel", "model"):
        if getattr(ckpt.config, part) != getattr(cfg, part):
            raise CheckpointError(
                f"cannot resume from {path}: its {part} config "
                f"{getattr(ckpt.config, part)} differs from this run's"
            )
    mode = ckpt.trainer_state.get("mode")
    if mode != cfg.train.mode:
        raise CheckpointError(
            f"cannot resume from {path}: it was trained with train.mode={mode!r}, "
            f"this run has {cfg.train.mode!r}"
        )
    return ckpt


def load_state(
    model: nn.Module, state: dict[str, torch.Tensor], path: str | Path, what: str
) -> None:
    """``model.load_state_dict(state)``, with a ``CheckpointError`` naming file and part on
    mismatch."""
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(
            f"checkpoint {path}: the {what} weights do not fit the model its config "
            f"builds ({str(e).splitlines()[0]})"
        ) from None


def load_model_for_inference(
    path: str | Path,
    device: str = "cpu",
    builder: Callable[[DiregConfig], nn.Module] | None = None,
    overrides: dict[str, Any] | None = None,
) -> tuple[DiregConfig, nn.Module]:
    """(config, model in eval mode on ``device``) from a checkpoint, using the *teacher* weights.

    The teacher is the deployed model (DiReg evaluates the EMA teacher). ``builder`` defaults to
    ``direg_core.model.build_model``. ``overrides``: nested registration settings
    (``config_io.REGISTRATION_SECTIONS``, e.g. ``{"registrar": {"views": 3}}``) applied to the
    returned config; the model is built from the checkpoint's own.
    """
    ckpt = load_checkpoint(path)
    if builder is None:
        from direg_core.model import build_model  # late: the model package is heavy to import

        builder = build_model
    model = builder(ckpt.config)
    load_state(model, ckpt.teacher, path, "teacher")
    return with_registration(ckpt.config, overrides), model.to(device).eval()
