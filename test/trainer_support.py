"""A tiny stand-in network and synthetic pairs with a known pose, for the trainer's tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.config_io import load_config
from direg_core.training.trainer import Trainer
from direg_core.transforms import apply, invert, se2


class TinyNet(nn.Module):
    """Stand-in descriptor: a per-voxel MLP with BatchNorm (fast; EMA has buffers to average)."""

    def __init__(self, c_in: int = 1, out: int = 16) -> None:
        super().__init__()
        self.lin1, self.bn, self.lin2 = nn.Linear(c_in, 16), nn.BatchNorm1d(16), nn.Linear(16, out)

    def forward(self, x) -> torch.Tensor:
        return F.normalize(self.lin2(torch.relu(self.bn(self.lin1(x.feats)))), dim=1)


class NoPeekPair(ScanPair):
    """A pair whose ground truth must never be read."""

    @property
    def T_gt(self):  # type: ignore[override]
        raise AssertionError("T_gt was read outside the supervised baseline")

    @T_gt.setter
    def T_gt(self, value) -> None:
        pass


def synthetic_world(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-10, 60, 500)
    walls = np.stack([x, np.where(rng.random(500) < 0.5, -6.0, 7.0) + rng.normal(0, 0.05, 500)], 1)
    posts = rng.uniform([-10, -15], [60, 15], (150, 2))
    pts = np.vstack([walls, posts])
    return np.hstack([pts, np.zeros((len(pts), 1))]), rng.uniform(0, 30, len(pts))


def synthetic_pairs(n: int, seed: int, cls: type = ScanPair) -> list[ScanPair]:
    world, rcs = synthetic_world()
    rng = np.random.default_rng(seed)

    def scan(T_map: np.ndarray) -> Scan:
        near = np.flatnonzero(np.linalg.norm(world[:, :2] - T_map[:2, 3], axis=1) < 22)
        idx = rng.choice(near, min(len(near), 160), replace=False)
        pts = (
            apply(invert(T_map), world[idx])
            + np.c_[rng.normal(0, 0.03, (len(idx), 2)), np.zeros(len(idx))]
        )
        return Scan(
            points=pts,
            features=(rcs[idx] + rng.normal(0, 1, len(idx)))[:, None].astype(np.float32),
            feature_names=("rcs",),
        )

    out = []
    for k in range(n):
        Ts = se2(4.0 * k, 0.0, rng.normal(0, 0.1))
        Tt = se2(4.0 * k + rng.uniform(-3, 3), 2.0, rng.normal(0, 0.1))
        T_gt = invert(Tt) @ Ts
        out.append(cls(scan(Ts), scan(Tt), se2(0.4, -0.3, 0.04) @ T_gt, T_gt, f"p{k}"))
    return out


def tiny_cfg(mode: str = "direg", **train) -> DiregConfig:
    # The paper's trainer (one batch per step, every label, no rivals, no overlap): the unit tests
    # below switch each departure on where they test it.
    cfg = load_config("paper")
    cfg.ransac.iterations = 200
    t = cfg.train
    t.mode, t.batch_size, t.max_steps, t.val_pairs = mode, 2, 4, 2
    t.val_every_steps, t.checkpoint_every_steps, t.num_pos_per_batch, t.num_neg_per_batch = (
        2,
        2,
        128,
        64,
    )
    t.sgp_every_epochs, t.sgp_min_fitness = 1, 0.0
    for k, v in train.items():
        setattr(t, k, v)
    return cfg


def tiny_trainer(cfg: DiregConfig, out: Path, pairs=None, val=None, **kw) -> Trainer:
    torch.manual_seed(0)
    kw.setdefault("model", TinyNet())
    return Trainer(
        cfg,
        pairs if pairs is not None else synthetic_pairs(6, 1),
        val if val is not None else synthetic_pairs(2, 2),
        out,
        **kw,
    )


def state_copy(m: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in m.state_dict().items()}
