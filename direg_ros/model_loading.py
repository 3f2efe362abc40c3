"""Model loading for the nodes: a checkpoint's teacher in a ``Registrar`` with the checkpoint's
registration settings (and the node's overrides of them), validated by a dry run before anything
swaps it in (runs on a worker thread)."""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from direg_core.cloud import Scan
from direg_core.errors import ConfigError, DiregError, DiregInputError


@dataclass
class LoadedModel:
    """A validated registrar ready to be swapped in."""

    registrar: Any
    version: str
    path: str
    load_s: float


def resolve_device(requested: str, warn: Any = None) -> str:
    """``cuda`` where CUDA is there, else ``cpu`` (with a warning through ``warn``)."""
    import torch

    if requested.startswith("cuda") and not torch.cuda.is_available():
        if warn is not None:
            warn(f"device '{requested}' requested but CUDA is not available: falling back to cpu")
        return "cpu"
    return requested


def probe_scan(feature_names: Sequence[str], n: int = 200, seed: int = 0) -> Scan:
    """A synthetic planar scan for the dry-run forward pass when no real scan has arrived yet."""
    rng = np.random.default_rng(seed)
    r, a = rng.uniform(5, 60, n), rng.uniform(-1.0, 1.0, n)
    pts = np.stack([r * np.cos(a), r * np.sin(a), np.zeros(n)], axis=1)
    return Scan(
        points=pts,
        features=rng.normal(size=(n, len(feature_names))).astype(np.float32),
        feature_names=tuple(feature_names),
        frame_id="probe",
    )


def load_registrar(
    path: str, device: str, overrides: dict[str, Any] | None = None, probe: Scan | None = None
) -> LoadedModel:
    """Load a checkpoint's teacher into a ``Registrar`` with the checkpoint's own registration
    settings, ``overrides`` (``{"ransac.prior_sigma_m": 2.0}``: the node parameters the user set)
    applied, and dry-run it.

    The dry run registers ``probe`` (the newest real scan where one exists, so a checkpoint whose
    config wants fields the stream lacks is refused) against itself and checks that the forward
    pass and solver return a finite pose. Any problem raises ``DiregError`` naming the file.
    """
    from direg_core.config_io import with_overrides
    from direg_core.model import build_model
    from direg_core.registrar import STREAM_CACHE, Registrar
    from direg_core.training.checkpoint import load_checkpoint, load_state

    t0 = time.perf_counter()
    if not path:
        raise DiregInputError(
            "no checkpoint path (set the 'checkpoint' parameter or publish one on ~/checkpoint)"
        )
    ckpt = load_checkpoint(path)  # one read: weights and version come from the same file
    try:  # the node's overrides against the checkpoint's config (e.g. a 2-D option on a 3-D model)
        cfg = with_overrides(ckpt.config, dict(overrides or {}))
    except ConfigError as e:
        raise DiregInputError(f"checkpoint {path} with this node's parameters: {e}") from None
    model = build_model(cfg)
    # The teacher is the deployed model, as in
    # direg_core.training.checkpoint.load_model_for_inference.
    load_state(model, ckpt.teacher, path, "teacher")
    model = model.to(device).eval()
    registrar = Registrar(cfg, model, device, cached_scans=STREAM_CACHE)
    scan = probe if probe is not None else probe_scan(cfg.voxel.feature_fields)
    try:
        reg = registrar.register(scan, scan)
    except DiregError as e:
        raise DiregInputError(
            f"checkpoint {path}: dry run on a {len(scan)}-point scan failed: {e}"
        ) from None
    except Exception as e:  # a model that crashes on real input must never be swapped in
        raise DiregInputError(
            f"checkpoint {path}: dry run raised {type(e).__name__}: {e}"
        ) from None
    if not np.all(np.isfinite(reg.T_target_from_source)):
        raise DiregInputError(f"checkpoint {path}: dry run gave a non-finite pose")
    version = f"{ckpt.model_version}/step-{ckpt.step}/{Path(path).name}"
    digest = hashlib.sha1(f"{Path(path).resolve()}:{ckpt.step}:{ckpt.epoch}".encode()).hexdigest()
    return LoadedModel(registrar, f"{version}#{digest[:8]}", str(path), time.perf_counter() - t0)


class ModelHandoff:
    """A model loaded on the worker thread (or the errors of failed loads), waiting for the node's
    scan callbacks to take it: the active model is only ever swapped between two scans."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._loaded: LoadedModel | None = None
        self._errors: list[str] = []

    def offer(self, loaded: LoadedModel) -> None:
        with self._lock:
            self._loaded = loaded

    def fail(self, message: str) -> None:
        with self._lock:
            self._errors.append(message)

    def take(self) -> tuple[LoadedModel | None, list[str]]:
        """The newest loaded model (None: none since the last take) and the errors since then."""
        with self._lock:
            loaded, self._loaded = self._loaded, None
            errors, self._errors = self._errors, []
        return loaded, errors
