"""A training run's state in and out of a checkpoint: what ``Trainer`` saves and resumes from.

Kept apart from the loop so the trainer reads as one step after another; the checkpoint file format
itself is ``checkpoint.py``'s.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from direg_core.errors import CheckpointError
from direg_core.training import checkpoint as ckpt_io
from direg_core.training import pseudo_labels as pl
from direg_core.training.validation import ValidationResult

if TYPE_CHECKING:
    from direg_core.training.trainer import Trainer


@dataclass
class TrainResult:
    """What one ``fit`` did; paths point at checkpoints loadable by ``load_model_for_inference``."""

    steps: int
    total_steps: int
    epochs: float
    stopped_by: str  # "steps", "time_budget" or "until_step" (Ctrl-C re-raises instead)
    elapsed_s: float
    pairs_per_s: float
    best_fmr: float | None
    best_step: int | None
    last_validation: ValidationResult | None
    last_checkpoint: Path
    best_checkpoint: Path | None
    timings: dict[str, float] = field(default_factory=dict)


def trainer_checkpoint(t: Trainer) -> ckpt_io.Checkpoint:
    """Everything a run needs to continue: weights, optimiser, schedule, RNGs, selection."""
    ts: dict[str, Any] = {
        "total_steps": t.total_steps,
        "elapsed_s": t.elapsed_s,
        "best_key": list(t.best_key) if t.best_key else None,
        "best_step": t.best_step,
        "last_val_step": t.last_val_step,
        "mode": t.mode,
        "mid_step": t._in_step,
        "sgp_round_epoch": t.sgp_round_epoch,
        "last_val": asdict(t.last_val) if t.last_val else None,
        "world_size": t.world,
    }
    if t.labelling.sgp_labels is not None:
        ts["sgp_labels"] = pl.labels_to_state(t.labelling.sgp_labels)
    if t.labeller is not None:
        ts["label_teacher"] = t.labeller.state_dict()
    return ckpt_io.Checkpoint(
        config=t.cfg,
        model=t.student.state_dict(),
        teacher=t.teacher.state_dict(),
        optimizer=t.optimizer.state_dict(),
        scheduler=t.scheduler.state_dict(),
        step=t.step,
        epoch=t.step // t.spe,
        best_metric=t.best_key[0] if t.best_key else None,
        rng=ckpt_io.rng_states(),
        trainer_state=ts,
    )


def restore_trainer(t: Trainer, path: Path) -> None:
    """Continue the run the checkpoint at ``path`` holds (any world size: the step continues)."""
    ck = ckpt_io.load_resumable(path, t.cfg)
    ts = ck.trainer_state
    ckpt_io.load_state(t.student, ck.model, path, "student")
    if t.teacher is not t.student:
        ckpt_io.load_state(t.teacher, ck.teacher, path, "teacher")
    if ck.optimizer is None or ck.scheduler is None:
        raise CheckpointError(
            f"cannot resume from {path}: it holds no optimizer / scheduler state (a model "
            "exported for inference?); train from it with a new run instead"
        )
    t.optimizer.load_state_dict(ck.optimizer)
    t.scheduler.load_state_dict(ck.scheduler)
    ckpt_io.set_rng_states(ck.rng)
    t.step, t.total_steps, t.elapsed_s = ck.step, int(ts["total_steps"]), ts["elapsed_s"]
    t.best_key = tuple(ts["best_key"]) if ts.get("best_key") else None
    t.best_step, t.last_val_step = ts.get("best_step"), int(ts.get("last_val_step", -1))
    t.sgp_round_epoch = int(ts.get("sgp_round_epoch", -1))
    t.last_val = ValidationResult(**ts["last_val"]) if ts.get("last_val") else None
    if "sgp_labels" in ts:
        t.labelling.sgp_labels = pl.labels_from_state(ts["sgp_labels"])
    if t.labeller is not None:
        # A checkpoint of a run without the overlap: its teacher labels the next step.
        state = ts.get("label_teacher") or ck.teacher
        ckpt_io.load_state(t.labeller.model, state, path, "label teacher")
    t.log.truncate_after(t.step)
