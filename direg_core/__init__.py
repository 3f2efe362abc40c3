"""direg_core: unsupervised point-cloud registration by self-distillation (DiReg), without ROS.

The one-call entry points are re-exported here (imported on first use: torch and open3d are heavy)::

    from direg_core import Registrar, load_cloud
    registrar = Registrar.from_checkpoint("runs/train/best.pt")
    source, target = load_cloud("a.npy", ("rcs",), dim=2), load_cloud("b.npy", ("rcs",), dim=2)
    reg = registrar.register(source, target)
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "Registrar": "direg_core.registrar",
    "Registration": "direg_core.registrar",
    "DiregConfig": "direg_core.config",
    "load_config": "direg_core.config",
    "Scan": "direg_core.cloud",
    "ScanPair": "direg_core.cloud",
    "load_cloud": "direg_core.io.files",
    "Trainer": "direg_core.training.trainer",
}
__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'direg_core' has no attribute {name!r}")
