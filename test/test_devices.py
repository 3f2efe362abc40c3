"""Every module that runs on torch, on every device this machine has: cpu always, cuda where
present (skipped with the reason otherwise). Each test checks the device's answer against the
CPU's or against a known truth, so a CUDA-only bug fails here first."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_registrar import _pair_10m_apart

from direg_core.cloud import ScanPair
from direg_core.config import DiregConfig
from direg_core.matching import feature_correspondences
from direg_core.model import build_model
from direg_core.model.features import extract_features
from direg_core.registrar import Registrar
from direg_core.sparse import SparseConv, SparseTensor
from direg_core.training.hardest_contrastive import hardest_contrastive_loss
from direg_core.transforms import se2
from direg_core.voxelize import voxelize_points


@pytest.fixture(params=["cpu", "cuda"])
def device(request: pytest.FixtureRequest) -> str:
    if request.param == "cuda" and not torch.cuda.is_available():
        pytest.skip("no CUDA device (torch.cuda.is_available() is False)")
    return str(request.param)


def _small_cfg() -> DiregConfig:
    cfg = DiregConfig()
    cfg.model.encoder_channels, cfg.model.decoder_channels = [4, 8, 8, 8], [8, 8, 8, 8]
    cfg.model.out_channels = 8
    cfg.ransac.iterations = 2000
    return cfg


def test_sparse_conv_forward_and_backward_match_the_cpu(device: str) -> None:
    torch.manual_seed(0)
    coords = torch.unique(torch.randint(0, 12, (150, 2)), dim=0)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1)
    feats = torch.randn(len(coords), 3, dtype=torch.float64)
    outs, grads = [], []
    for dev in ("cpu", device):
        torch.manual_seed(1)
        conv = SparseConv(3, 4, 3, dim=2).double().to(dev)
        f = feats.to(dev).requires_grad_(True)
        out = conv(SparseTensor(coords.to(dev), f))
        out.feats.square().sum().backward()
        outs.append(out.feats.detach().cpu())
        grads.append(conv.weight.grad.detach().cpu())
        assert out.feats.device.type == torch.device(dev).type
    torch.testing.assert_close(outs[0], outs[1])
    torch.testing.assert_close(grads[0], grads[1])


def test_resunet_features_match_the_cpu(device: str) -> None:
    cfg = _small_cfg()
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    source, _ = _pair_10m_apart()
    v = voxelize_points(source.points[:, :2], source.features, cfg.voxel.voxel_size)
    (cpu,) = extract_features(model, [v], "cpu")
    (dev,) = extract_features(model.to(device), [v], device)
    assert dev.device.type == torch.device(device).type
    torch.testing.assert_close(dev.cpu(), cpu, rtol=1e-4, atol=1e-4)


def test_matching_on_the_device_finds_the_nearest_rows(device: str) -> None:
    g = torch.Generator().manual_seed(0)
    ft = torch.nn.functional.normalize(torch.randn(200, 16, generator=g), dim=1)
    perm = torch.randperm(200, generator=g)
    corr = feature_correspondences(ft[perm].to(device), ft.to(device), backend="torch")
    np.testing.assert_array_equal(corr[:, 1], perm.numpy())


def test_hardest_contrastive_loss_matches_the_cpu(device: str) -> None:
    g = torch.Generator().manual_seed(0)
    f0 = torch.nn.functional.normalize(torch.randn(120, 8, generator=g), dim=1)
    f1 = torch.nn.functional.normalize(f0 + 0.1 * torch.randn(120, 8, generator=g), dim=1)
    pos = np.stack([np.arange(100), np.arange(100)], 1)
    losses = []
    for dev in ("cpu", device):
        a, b = f0.to(dev).requires_grad_(True), f1.to(dev)
        out = hardest_contrastive_loss(a, b, pos, np.random.default_rng(0), 64, 32)
        out.loss.backward()
        assert out.loss.device.type == torch.device(dev).type
        losses.append((float(out.loss.detach()), a.grad.cpu()))
    assert losses[0][0] == pytest.approx(losses[1][0], rel=1e-5)
    torch.testing.assert_close(losses[0][1], losses[1][1], rtol=1e-4, atol=1e-6)


def test_registrar_on_the_device_finds_the_pose(device: str) -> None:
    cfg = _small_cfg()
    torch.manual_seed(0)
    source, target = _pair_10m_apart()
    reg = Registrar(cfg, build_model(cfg).eval().to(device), device).register(source, target)
    assert reg.ok
    np.testing.assert_allclose(reg.T_target_from_source[:2, 3], [10.0, 0.0], atol=0.05)


def test_a_training_step_on_the_device(device: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from direg_core.training.trainer import Trainer

    cfg = _small_cfg()
    cfg.train.device, cfg.train.batch_size, cfg.train.label_pool = device, 2, 1
    cfg.train.overlap_teacher, cfg.train.max_steps, cfg.train.val_pairs = False, 2, 2
    source, target = _pair_10m_apart()
    pairs = [
        ScanPair(source, target, se2(10.0, 0.0, 0.0), se2(10.0, 0.0, 0.0), f"p{k}")
        for k in range(4)
    ]
    trainer = Trainer(cfg, pairs, pairs[:2], tmp_path)
    before = [p.detach().clone() for p in trainer.student.parameters()]
    result = trainer.fit(progress=False)
    assert (
        result.steps == 2 and next(trainer.student.parameters()).device.type == device.split(":")[0]
    )
    assert any(not torch.equal(a, b.detach()) for a, b in zip(before, trainer.student.parameters()))
