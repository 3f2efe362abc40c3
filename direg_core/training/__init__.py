"""direg_core.training: DiReg self-distillation (EMA teacher -> pseudo-labels -> student) and its
baselines, one trainer with modes (``trainer.py``), each stage in its own module."""

from direg_core.training.checkpoint import (
    Checkpoint,
    load_checkpoint,
    load_model_for_inference,
    save_checkpoint,
)
from direg_core.training.trainer import Trainer, TrainResult

__all__ = [
    "Checkpoint",
    "Trainer",
    "TrainResult",
    "load_checkpoint",
    "load_model_for_inference",
    "save_checkpoint",
]
